"""The conductor service: what ``hil run`` does besides starting processes.

It waits for the recorder and the relay, fixes the scenario start ``t0`` and writes it for the
devices (:func:`write_t0`), waits for every process's liveliness token, publishes
``<rig>/run/start``, and exits at ``t0 + duration`` (1 when a process never came up or
disappeared, or when it is stopped early); see :mod:`hil.compose`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
import time
from pathlib import Path

EVERYONE = ("recorder", "relay", "device-master", "device-slave", "master", "slave")


def write_t0(path: Path, t0_ns: int, end_ns: int) -> None:
    """Write ``t0_ns end_ns`` atomically (readers never see a partial file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(f"{t0_ns} {end_ns}\n")
    os.replace(tmp, path)


def cmd_conductor(argv: list[str]) -> int:
    from hil.cli.common import add_scenario_options

    p = argparse.ArgumentParser(
        prog="python -m hil.compose conductor",
        description="fix the scenario start t0, announce it, end the run at t0 + duration",
    )
    p.add_argument("--scenario", required=True, help="scenario YAML file")
    add_scenario_options(p, positional=False)
    p.add_argument("--duration", type=float, help="run time in seconds (default: the scenario's)")
    p.add_argument(
        "--startup",
        type=float,
        default=8.0,
        help="seconds from fixing t0 (when the recorder and the relay are up) to t0 (8)",
    )
    p.add_argument(
        "--t0-file", type=Path, help="write t0 here for the devices (read by exec's {t0_ns})"
    )
    p.add_argument(
        "--t0-ns",
        type=int,
        metavar="NS",
        help="use this scenario start (a time.time_ns() value, e.g. agreed between sites) "
        "instead of now + startup",
    )
    p.add_argument(
        "--before",
        default="recorder,relay",
        help="comma-separated processes that must be alive before t0 is fixed (recorder,relay)",
    )
    p.add_argument(
        "--expect",
        default=",".join(EVERYONE),
        help="comma-separated processes that must be alive for the run (all seven but the router)",
    )
    p.add_argument(
        "--startup-timeout", type=float, default=120.0, help="give up after this many seconds (120)"
    )
    from hil.transport import add_zenoh_arguments

    add_zenoh_arguments(p)
    args = p.parse_args(argv)
    if args.t0_file is None:
        return _conduct(args)
    with contextlib.suppress(FileNotFoundError):
        args.t0_file.unlink()  # a previous run's start must never reach this run's devices
    try:
        return _conduct(args)
    finally:
        with contextlib.suppress(FileNotFoundError):
            args.t0_file.unlink()


def _conduct(args: argparse.Namespace) -> int:
    import logging

    from hil.cli.common import setup_logging
    from hil.errors import HilError
    from hil.messages import RunStart, encode
    from hil.scenario import load_scenario
    from hil.transport import StopFlag, ZenohNode, zenoh_options

    setup_logging(0)
    log = logging.getLogger("hil.conductor")
    stop = StopFlag().install()
    say = lambda text: print(f"hil conductor: {text}", flush=True)  # noqa: E731
    try:
        scen = load_scenario(args.scenario, args.overrides)
        duration = args.duration if args.duration is not None else scen.spec.duration
        if not duration > 0:
            print(f"error: expected a positive duration, found {duration}", file=sys.stderr)
            return 2
        zn = ZenohNode(zenoh_options(args), "conductor")
    except HilError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    before = {n for n in args.before.split(",") if n}
    expect = {n for n in args.expect.split(",") if n} | before
    alive: set[str] = set()
    gone: list[str] = []
    cond = threading.Condition()

    def on_alive(name: str, is_alive: bool) -> None:
        with cond:
            if is_alive:
                alive.add(name)
            elif name in alive:
                alive.discard(name)
                gone.append(name)
            cond.notify_all()

    deadline = time.monotonic() + args.startup_timeout

    def wait_for(names: set[str]) -> bool:
        with cond:
            while not names <= alive:
                if stop.is_set() or time.monotonic() > deadline:
                    return False
                cond.wait(0.2)
        return True

    with zn:
        zn.watch_alive(on_alive)
        if not wait_for(before):
            say(
                f"no liveliness from {', '.join(sorted(before - alive))} "
                f"within {args.startup_timeout:.0f} s"
            )
            return 1
        t0 = args.t0_ns if args.t0_ns is not None else time.time_ns() + int(args.startup * 1e9)
        end = t0 + int(duration * 1e9)
        if args.t0_file is not None:
            write_t0(args.t0_file, t0, end)
        # a start agreed in advance (--t0-ns) may be far off: the others have until shortly after it
        deadline = max(deadline, time.monotonic() + (t0 - time.time_ns()) / 1e9 + 60.0)
        say(
            f"scenario {scen.name}: t0 = {t0} (in {(t0 - time.time_ns()) / 1e9:.1f} s), "
            f"duration {duration:g} s"
            + (f"; wrote {args.t0_file}" if args.t0_file is not None else "")
        )
        start_pub = zn.publisher("run/start", control=False)
        if not wait_for(expect):
            missing = ", ".join(sorted(expect - alive))
            say(
                f"the stack did not come up within {args.startup_timeout:.0f} s: "
                f"no liveliness from {missing}"
            )
            return 1
        start_pub.put(encode(RunStart(t0_ns=t0, duration_s=duration, scenario=scen.name)))
        late = (time.time_ns() - t0) / 1e9
        if late > 0:
            log.warning(
                "the stack came up %.2f s after t0; the recording covers the scenario from then on "
                "(raise HIL_STARTUP)",
                late,
            )
        say(f"all of {', '.join(sorted(expect))} alive; published run/start")
        while time.time_ns() < end:
            if stop.is_set():
                say(
                    f"stopped by signal {stop.signal} "
                    f"{max(0.0, (end - time.time_ns()) / 1e9):.1f} s before the end"
                )
                return 1
            if gone:
                say(f"{gone[0]} disappeared during the run")
                return 1
            stop.wait(min(0.2, max(0.0, (end - time.time_ns()) / 1e9)))
        say(f"scenario over after {duration:g} s")
    return 0
