"""``hil netem``: show network profiles, their ``tc netem`` equivalent, and sampled statistics.

``hil netem show PROFILE`` prints every effective value with its unit, the equivalent
``tc qdisc`` line and what netem cannot express; ``hil netem sample PROFILE`` runs the packet
sampler and prints empirical statistics; ``hil netem list`` lists the shipped profiles.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from hil.cli.common import cli_entry, interface_name, parser
from hil.errors import ConfigError
from hil.netem import (
    PROFILE_DIR,
    NetemProfile,
    NetemSampler,
    caveats,
    load_profile,
    profile_to_mapping,
    resolve_profile_path,
    tc_command,
    unsupported,
)
from hil.netem.profile import GilbertElliottLoss, RandomLoss, StateLoss
from hil.netem.tc import TC_SEED_IPROUTE2


def _build() -> argparse.ArgumentParser:
    p = parser("netem", "Show network profiles, their tc netem equivalent, and sampled statistics.")
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        # accepted after the action too; SUPPRESS keeps the value given before it
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks and debug logging")
        sp.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                        help="more log output (repeatable)")
        sp.add_argument("--json", action="store_true", help="print JSON instead of text")

    show = sub.add_parser("show", help="print a profile, its tc line and what netem cannot do")
    show.add_argument("profile", help="profile file or name (e.g. lan, netem_profiles/lan.yaml)")
    show.add_argument("--dev", default="eth0", help="network device for the tc line (eth0)")
    show.add_argument("--no-seed", dest="seed", action="store_false",
                      help=f"leave the profile's seed out of the tc line: only iproute2 "
                           f"{TC_SEED_IPROUTE2} and newer take `seed` (Debian 12's 6.1 answers "
                           f"'What is \"seed\"?')")
    common(show)
    sample = sub.add_parser("sample", help="sample packets through a profile, print statistics")
    sample.add_argument("profile", help="profile file or name")
    sample.add_argument("-n", "--packets", type=int, default=100_000, metavar="N",
                        help="number of packets (100000)")
    sample.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                        help="packet rate in packets per second (1000)")
    sample.add_argument("--size", type=int, default=64, metavar="BYTES",
                        help="packet size in bytes, for the profile's rate (64)")
    sample.add_argument("--seed", type=int, default=None, help="override the profile's seed")
    common(sample)
    lst = sub.add_parser("list", help="list the profiles shipped in netem_profiles/")
    common(lst)
    return p


# ---------------------------------------------------------------------------------------------
# show
# ---------------------------------------------------------------------------------------------


def _dur(seconds: float) -> str:
    if seconds == 0:
        return "0 s"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.4g} us"
    if seconds < 1:
        return f"{seconds * 1e3:.4g} ms"
    return f"{seconds:.4g} s"


def _pct(percent: float) -> str:
    return f"{percent:.6g} %"


def _rate(bits: float) -> str:
    for unit, scale in (("Gbit/s", 1e9), ("Mbit/s", 1e6), ("kbit/s", 1e3)):
        if bits >= scale:
            return f"{bits / scale:.6g} {unit}"
    return f"{bits:.6g} bit/s"


def stationary_loss(loss: Any) -> float | None:
    """Long-run loss rate in percent of a loss section (closed form), ``None`` if none."""
    if isinstance(loss, RandomLoss):
        return loss.percent
    if isinstance(loss, GilbertElliottLoss):
        p, r = loss.p / 100, loss.r / 100
        if p + r == 0:
            return loss.one_minus_k
        bad = p / (p + r)
        return 100 * ((1 - bad) * loss.one_minus_k / 100 + bad * loss.one_minus_h / 100)
    return None


def _settings_lines(s: Any, indent: str) -> list[str]:
    d = s.delay
    lines = [f"{indent}delay      mean {_dur(d.mean)}, jitter {_dur(d.jitter)}, distribution "
             f"{d.distribution}, correlation {_pct(d.correlation)}"]
    loss = s.loss
    if loss is None:
        lines.append(f"{indent}loss       none")
    elif isinstance(loss, RandomLoss):
        lines.append(f"{indent}loss       random {_pct(loss.percent)}, correlation "
                     f"{_pct(loss.correlation)}")
    elif isinstance(loss, GilbertElliottLoss):
        burst = f"{100 / loss.r:.4g} packets" if loss.r > 0 else "forever"
        lines.append(f"{indent}loss       gilbert_elliott p {_pct(loss.p)}, r {_pct(loss.r)}, "
                     f"1-h {_pct(loss.one_minus_h)}, 1-k {_pct(loss.one_minus_k)} "
                     f"(stationary loss {stationary_loss(loss):.4g} %, mean bad-state sojourn "
                     f"{burst})")
    elif isinstance(loss, StateLoss):
        lines.append(f"{indent}loss       state p13 {_pct(loss.p13)}, p31 {_pct(loss.p31)}, "
                     f"p32 {_pct(loss.p32)}, p23 {_pct(loss.p23)}, p14 {_pct(loss.p14)}")
    for name in ("duplicate", "corrupt"):
        spec = getattr(s, name)
        text = "none" if spec is None else (f"{_pct(spec.percent)}, correlation "
                                            f"{_pct(spec.correlation)}")
        lines.append(f"{indent}{name:<10} {text}")
    r = s.reorder
    lines.append(f"{indent}reorder    " + ("none" if r is None else
                 f"{_pct(r.percent)}, correlation {_pct(r.correlation)}, gap {r.gap}"))
    rate = s.rate
    lines.append(f"{indent}rate       " + ("none (jitter may reorder packets)" if rate is None
                 else f"{_rate(rate.rate)}, packet overhead {rate.packet_overhead} B, cell size "
                      f"{rate.cell_size} B, cell overhead {rate.cell_overhead} B (FIFO)"))
    return lines


def describe(profile: NetemProfile, path: Path | None = None, dev: str = "eth0", *,
             seed: bool = True) -> str:
    """Human-readable description of every effective value of a profile.

    Parameters
    ----------
    profile
        The profile.
    path
        The file it came from, shown next to its name.
    dev
        Network device of the ``tc`` line.
    seed
        Put the profile's ``seed`` in the ``tc`` line (see :func:`hil.netem.tc_command`).

    Returns
    -------
    str
        The lines, without a final newline.
    """
    lines = [f"profile    {profile.name}" + (f"  ({path})" if path else "")]
    if profile.description:
        lines += [f"           {line}" for line in profile.description.strip().splitlines()]
    lines += _settings_lines(profile, "")
    lines.append(f"limit      {profile.limit} packets" if profile.limit else
                 "limit      none (unbounded queue)")
    lines.append(f"seed       {profile.seed if profile.seed is not None else 'derived from name'}")
    lines.append(f"correlation model  {profile.correlation_model}")
    if profile.wander:
        w = profile.wander
        lines.append(f"wander     amplitude {_dur(w.amplitude)}, period {_dur(w.period)}, "
                     f"phase {w.phase:g} rad")
    if profile.trace:
        t = profile.trace
        lines.append(f"trace      {t.file} (time {t.time_column} [{t.time_unit}], delay "
                     f"{t.delay_column} [{t.delay_unit}], loss {t.loss_column or 'none'}, "
                     f"loop {'yes' if t.loop else 'no'}, interpolation {t.interpolation})")
    base = _settings_lines(profile, "  ")
    if profile.schedule:
        lines.append("schedule   (the settings above apply from time zero; each point lists what "
                     "it changes)")
    for i, point in enumerate(profile.schedule):
        lines.append(f"schedule[{i}] from {_dur(point.at)}" +
                     (" (delay mean ramps linearly up to here)" if point.ramp == "linear" else ""))
        changed = [ln for ln, b in zip(_settings_lines(point, "  "), base, strict=True) if ln != b]
        lines += changed or ["  (same settings as the base profile)"]
    lines += ["", f"tc: {tc_command(profile, dev=dev, seed=seed)}", "", "netem cannot express:"]
    lines += [f"  - {item}" for item in unsupported(profile)]
    notes = caveats(profile)
    if notes:
        lines += ["", "netem behaviour to know:"] + [f"  - {item}" for item in notes]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# sample
# ---------------------------------------------------------------------------------------------


def sample_stats(profile: NetemProfile, packets: int, rate_hz: float, size: int = 64,
                 seed: int | None = None) -> dict[str, Any]:
    """Send ``packets`` packets at ``rate_hz`` through a fresh sampler; empirical statistics.

    Delays are in ms, rates in percent. ``reorder_percent`` counts delivered copies that
    arrive before a copy of an earlier packet; ``mean_loss_burst`` is the mean length of runs
    of consecutive packets of which no copy arrived.
    """
    import numpy as np

    sampler = NetemSampler(profile, seed=seed, t0_ns=0)
    period = 1e9 / rate_hz
    delays: list[int] = []
    arrivals: list[int] = []
    dropped = dup = corrupted = 0
    bursts: list[int] = []
    run = 0
    for i in range(packets):
        t_in = round(i * period)
        fate = sampler.send(t_in, size)
        if fate.dropped:
            dropped += 1
            run += 1
            continue
        if run:
            bursts.append(run)
            run = 0
        if len(fate.deliveries) > 1:
            dup += 1
        for _, delay, bad in fate.deliveries:
            delays.append(delay)
            arrivals.append(t_in + delay)
            corrupted += bad
    if run:
        bursts.append(run)
    d = np.asarray(delays, dtype=float) / 1e6
    arr = np.asarray(arrivals, dtype=np.int64)
    late = int(np.count_nonzero(arr[1:] < np.maximum.accumulate(arr)[:-1])) if len(arr) else 0
    n_del = len(delays)

    def stat(fn: Any) -> float | None:
        return float(fn(d)) if n_del else None

    return {
        "profile": profile.name, "packets": packets, "rate_hz": rate_hz, "seed": sampler.seed,
        "delivered": n_del,
        "delay_mean_ms": stat(np.mean), "delay_std_ms": stat(np.std),
        "delay_min_ms": stat(np.min), "delay_p50_ms": stat(lambda a: np.percentile(a, 50)),
        "delay_p99_ms": stat(lambda a: np.percentile(a, 99)), "delay_max_ms": stat(np.max),
        "loss_percent": 100 * dropped / packets if packets else 0.0,
        "mean_loss_burst": float(np.mean(bursts)) if bursts else 0.0,
        "duplicate_percent": 100 * dup / packets if packets else 0.0,
        "reorder_percent": 100 * late / n_del if n_del else 0.0,
        "corrupt_percent": 100 * corrupted / n_del if n_del else 0.0,
    }


def _format_stats(st: dict[str, Any]) -> str:
    def ms(key: str) -> str:
        return "n/a" if st[key] is None else f"{st[key]:.4f} ms"

    return "\n".join([
        f"profile     {st['profile']}: {st['packets']} packets at {st['rate_hz']:g} Hz, "
        f"seed {st['seed']}",
        f"delay       mean {ms('delay_mean_ms')}, std {ms('delay_std_ms')}",
        f"            min {ms('delay_min_ms')}, p50 {ms('delay_p50_ms')}, "
        f"p99 {ms('delay_p99_ms')}, max {ms('delay_max_ms')}",
        f"loss        {st['loss_percent']:.4f} % of packets, mean burst "
        f"{st['mean_loss_burst']:.3f} packets",
        f"duplicate   {st['duplicate_percent']:.4f} % of packets",
        f"reorder     {st['reorder_percent']:.4f} % of delivered copies arrive out of order",
        f"corrupt     {st['corrupt_percent']:.4f} % of delivered copies",
    ])


# ---------------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------------


def _run(args: argparse.Namespace) -> int:
    if args.action == "list":
        rows = []
        for path in sorted(PROFILE_DIR.glob("*.yaml")):
            prof = load_profile(path)
            first = " ".join(prof.description.split())
            if len(first) > 90:
                first = first[:90].rsplit(" ", 1)[0] + " ..."
            rows.append({"name": path.stem, "file": str(path), "description": first})
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            width = max((len(r["name"]) for r in rows), default=0)
            for r in rows:
                print(f"{r['name'].ljust(width)}  {r['description']}")
        return 0
    if args.action == "show":  # the tc line pastes into a shell as it is
        interface_name(args.dev, "--dev")
    path = resolve_profile_path(args.profile, option="profile")
    profile = load_profile(path)
    if args.action == "show":
        if args.json:
            out = {"file": str(path), "profile": profile_to_mapping(profile),
                   "tc": tc_command(profile, dev=args.dev, seed=args.seed),
                   "unsupported": unsupported(profile),
                   "caveats": caveats(profile)}
            print(json.dumps(out, indent=2))
        else:
            print(describe(profile, path, dev=args.dev, seed=args.seed))
        return 0
    if args.packets < 1:
        raise ConfigError(f"expected a positive number of packets, found {args.packets}",
                          field="--packets")
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ConfigError(f"expected a positive packet rate in Hz, found {args.rate:g}",
                          field="--rate")
    if args.size < 0:
        raise ConfigError(f"expected a non-negative packet size, found {args.size}", field="--size")
    st = sample_stats(profile, args.packets, args.rate, args.size, args.seed)
    print(json.dumps(st, indent=2) if args.json else _format_stats(st))
    return 0


main = cli_entry(_run, _build)

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
