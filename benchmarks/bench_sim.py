"""Speed of the reference simulator: simulated seconds per wall second for a 1 kHz paper scenario.

    .venv/bin/python benchmarks/bench_sim.py [--scenario scenarios/paper_case2.yaml] [--repeat 3]

Reports the best of ``--repeat`` runs for: the loop alone (summary only, as ``hil sweep`` runs
it), with an MCAP recording of telemetry and relay events (``--no-links``), and with every
channel the runtime records (``hil sim -o``). A fourth line runs the loop with the netem
samplers replaced by a fixed-delay stub (each direction's mean delay, no draws): not a mode of
``hil sim``, it shows what the loop costs without the network emulation, i.e. the ceiling of
any speed-up of the sampler. Results are written down in BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from hil.netem.sampler import PacketFate
from hil.scenario import load_scenario
from hil.simulation import run_simulation


class FixedDelay:
    """A sampler stub: every packet delivered once after ``delay_ns`` (no random draws)."""

    def __init__(self, delay_ns: int):
        self._fate = PacketFate(False, ((0, delay_ns, False),))

    def send(self, t_in_ns: int, size_bytes: int = 64) -> PacketFate:
        return self._fate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="scenarios/paper_case2.yaml")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--duration", type=float, default=40.0)
    args = p.parse_args()
    scen = load_scenario(args.scenario, [f"duration={args.duration}", "rate=1000"])
    print(f"{scen.name}: {args.duration:g} s at {scen.spec.rate:g} Hz ({int(args.duration * scen.spec.rate)} ticks)")
    with tempfile.TemporaryDirectory() as tmp:
        stubs = (FixedDelay(round(scen.forward.delay.mean * 1e9)),
                 FixedDelay(round(scen.backward.delay.mean * 1e9)))
        cases = [("loop only (no recording)", None, True, None),
                 ("recording telemetry + relay events", Path(tmp) / "a.mcap", False, None),
                 ("recording every channel", Path(tmp) / "b.mcap", True, None),
                 ("loop only, fixed-delay network stub", None, True, stubs)]
        for label, out, links, samplers in cases:
            best = float("inf")
            for _ in range(args.repeat):
                t = time.perf_counter()
                run_simulation(scen, output=out, links=links, samplers=samplers)
                best = min(best, time.perf_counter() - t)
            size = f", {out.stat().st_size / 1e6:.1f} MB" if out else ""
            print(f"  {label:38s} {best:6.2f} s wall  {args.duration / best:6.1f}x real time"
                  f"  {best / (args.duration * scen.spec.rate) * 1e6:5.1f} us/tick{size}")


if __name__ == "__main__":
    main()
