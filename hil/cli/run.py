"""``hil run SCENARIO``: the whole HIL stack as separate processes, then the run's summary."""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import time
from pathlib import Path

from hil.cli.common import add_scenario_options, cli_entry, output_path, parser

log = logging.getLogger(__name__)


def build() -> argparse.ArgumentParser:
    p = parser("run", "Run the whole HIL stack for a scenario: router, relay, both virtual CAN devices, "
                      "master, slave and recorder as separate processes, in real time.")
    add_scenario_options(p)
    p.add_argument("--duration", type=float, help="run time in seconds (default: the scenario's)")
    p.add_argument("--rate", type=float,
                   help="loop rate of both nodes and drivers in Hz (default: the scenario's; a rig that cannot "
                        "hold it makes the run invalid, exit status 3)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/<scenario>-<time>)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--print-commands", action="store_true", help="print the per-process commands and exit")
    p.add_argument("--netns", choices=("auto", "always", "none"), default="auto",
                   help="run the stack in a private network namespace: auto = when CAN uses udp_multicast")
    p.add_argument("--can-master", metavar="INTERFACE:CHANNEL",
                   help="master site bus (default: vcan0 or udp_multicast)")
    p.add_argument("--can-slave", metavar="INTERFACE:CHANNEL", help="slave site bus (default: vcan1 or udp_multicast)")
    p.add_argument("--rig", default="hil/default", help="key prefix of this rig")
    p.add_argument("--sessions", choices=("peer", "client"), default="peer",
                   help="Zenoh mode of the stack's processes: peer (default: each links straight to the others, "
                        "the router only introduces them) or client (every sample through the router)")
    p.add_argument("--startup", type=float, default=4.0,
                   help="seconds from launching the devices (the last processes) to the scenario start t0 "
                        "(default 4)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no live status line")
    p.add_argument("--live", action="store_true",
                   help="also serve the running rig over the Foxglove WebSocket protocol (hil live): in Foxglove, "
                        "Open connection -> Foxglove WebSocket -> ws://localhost:LIVE_PORT")
    p.add_argument("--live-port", type=int, default=8765, metavar="PORT",
                   help="the live view's port on 127.0.0.1 (default 8765)")
    p.add_argument("--live-hz", type=float, metavar="HZ",
                   help="most messages a second per channel the live view serves (default 50)")
    p.add_argument("--fault", action="append", default=[], metavar="ACTION:PROCESS@SECONDS",
                   help="inject a fault at a scenario time: kill (SIGKILL), term (SIGTERM), restart, stop "
                        "(SIGSTOP) or cont (SIGCONT) a process, e.g. --fault kill:relay@5 --fault restart:relay@7 "
                        "or --fault stop:recorder@4 --fault cont:recorder@7 (repeatable)")
    return p


def run(args: argparse.Namespace) -> int:
    from hil import launcher, netns
    from hil.errors import ConfigError
    from hil.provenance import json_safe
    from hil.scenario import load_scenario

    faults = [launcher.Fault.parse(f) for f in args.fault]
    if not 1 <= args.live_port <= 65535:
        raise ConfigError(f"expected a TCP port from 1 to 65535, found {args.live_port}", field="--live-port")
    if args.live_hz is not None and not 1 <= args.live_hz <= 1000:
        raise ConfigError(f"expected 1 to 1000 messages a second, found {args.live_hz:g}", field="--live-hz")
    if not args.live and any(f.target == "live" for f in faults):
        raise ConfigError("a fault for the live view needs --live", field="--fault")
    scen = load_scenario(args.scenario, args.overrides)
    rate = launcher.host_rate(scen.spec.rate, args.rate)
    capped = rate != scen.spec.rate
    if capped:
        args.overrides = [*args.overrides, f"rate={rate:g}"]
        scen = load_scenario(args.scenario, args.overrides)
    duration = float(args.duration if args.duration is not None else scen.spec.duration)
    if not duration > 0:
        raise ConfigError(f"expected a positive duration, found {duration}", field="--duration")
    if args.out is not None and not args.print_commands:  # before the stack (or its namespace) starts
        output_path(args.out, "--out", directory=True, create=False)
    from hil.can.bus import parse_can_spec

    can = launcher.default_can()
    if args.can_master:  # checked here, not in a child process that would fail later
        can["master"] = str(parse_can_spec(args.can_master, "--can-master"))
    if args.can_slave:
        can["slave"] = str(parse_can_spec(args.can_slave, "--can-slave"))
    multicast = any(v.startswith("udp_multicast") for v in can.values())
    needs_ns = args.netns == "always" or (args.netns == "auto" and multicast)
    if args.live and not netns.inside() and not args.print_commands:
        _check_live_port(args.live_port)  # here, not in a child that would fail after the others started
    if needs_ns and not netns.inside() and not args.print_commands:
        argv = list(args.argv)
        if args.rate is None and capped:
            argv += ["--rate", f"{rate:g}"]
        return launcher.reexec_in_netns(["run", *argv], live_port=args.live_port if args.live else None)
    if args.netns == "none" and not netns.inside():
        import os

        # the user accepts multicast on this host's network: tell the CAN layer (and the children)
        os.environ["HIL_ALLOW_MULTICAST"] = "1"
    out_dir = args.out or launcher.default_out_dir(scen)
    if not args.print_commands:
        output_path(out_dir, "--out", directory=True, create=False)
    port = 7447 if netns.inside() else launcher.free_port()
    t0_ns = time.time_ns() + int(args.startup * 1e9)
    lp = launcher.plan(scen, scenario_arg=args.scenario, overrides=args.overrides, out_dir=out_dir, can=can,
                       port=port, t0_ns=t0_ns, duration=duration, rig=args.rig, sessions=args.sessions,
                       live_port=args.live_port if args.live else None, live_hz=args.live_hz,
                       command=shlex.join(["hil", "run", *args.argv]))
    if args.print_commands:
        print(launcher.commands_script(lp, netns.wrap(["sh", "stack.sh"]) if needs_ns else None))
        return 0
    from hil.analysis.recorded import summary_from_recording
    from hil.analysis.rig import apply_rig
    from hil.transport import StopFlag

    launcher.write_run_files(lp)
    stop = StopFlag().install()
    started = time.perf_counter()
    with _live_forward(args):
        codes = launcher.execute(lp, stop, progress=args.progress, t0_margin=args.startup, faults=faults)
    killed = ({f.target for f in faults if f.action in ("kill", "term")}
              - {f.target for f in faults if f.action == "restart"})
    failed = {n: c for n, c in codes.items() if c != 0 and n not in killed and n not in lp.expendable}
    summary = summary_from_recording(lp.recording, scen, wall_s=time.perf_counter() - started, duration=duration,
                                     rig=False)  # its own check below adds the CPU and the faults
    summary["source"] = "hil run"
    summary["recording"] = str(lp.recording)
    summary["exit_codes"] = codes
    if faults:
        summary["faults"] = [f"{f.action}:{f.target}@{f.at:g}" for f in faults]
    if args.live:
        summary["live"] = live_summary(lp.out_dir / "live.json")
        if codes.get("live", 0) != 0:
            summary["live"]["exit_status"] = codes["live"]
            print(f"hil run: the live view exited with status {codes['live']} during the run; the run and its "
                  f"recording went on without it (see {lp.out_dir / 'logs' / 'live.log'})", file=sys.stderr)
    rig, rig_text = check_rig(lp.recording, lp.out_dir, scen)
    apply_rig(summary, rig)
    launcher.save_summary(lp, summary)
    if args.json:
        json.dump(json_safe(summary), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        from hil.cli.sim import format_summary

        print(format_summary({k: v for k, v in summary.items() if k not in ("exit_codes", "rig")}))
        print(f"\n{rig_text}")
        if args.live:
            print(format_live(summary["live"]))
        print(f"\nrecording: {lp.recording}\nlogs:      {lp.out_dir / 'logs'}")
    if rig["status"] == "invalid":
        print(f"hil run: invalid run: {'; '.join(rig['reasons'])}", file=sys.stderr)
    if failed:
        print(f"error: processes exited with a failure status: {failed} (see {lp.out_dir / 'logs'})", file=sys.stderr)
    return exit_status(failed, rig["status"])


def _live_forward(args: argparse.Namespace):
    """Inside the private namespace: the Unix socket the outer ``hil run`` listens behind, carried
    on to the live view's port (:mod:`hil.portfwd`); otherwise nothing to do."""
    import contextlib
    import os

    from hil import netns, portfwd

    path = os.environ.get(portfwd.SOCKET_ENV)
    if not args.live or not netns.inside() or not path:
        return contextlib.nullcontext()
    return portfwd.unix_to_namespace(path, args.live_port)


def _check_live_port(port: int) -> None:
    from hil import portfwd
    from hil.errors import ConfigError, TransportError

    try:
        portfwd.tcp_listener("127.0.0.1", port).close()
    except TransportError as exc:
        raise ConfigError(f"{exc}; choose another port", field="--live-port") from None


def live_summary(path: Path) -> dict:
    """What the live view wrote when it stopped (``live.json``): served, lost, lag and CPU; the
    reason when it wrote nothing."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return {"error": f"no summary from the live view ({path}: {exc})"}


def format_live(live: dict) -> str:
    """The live view's line of the text summary."""
    if "error" in live:
        return f"live  {live['error']}"
    return (f"live  {live.get('url')}: served {live.get('served_messages')} of {live.get('received_messages')} "
            f"messages (at most {live.get('max_hz'):g}/s per channel), lost {live.get('lost_messages')} in "
            f"{live.get('missed_batches')} missed batches, lag p99 {live.get('lag_p99_ns', 0) / 1e6:.0f} ms, "
            f"cpu {live.get('cpu_percent')} % of a core")


#: exit statuses of ``hil run`` (2, bad input, comes from :func:`hil.cli.common.cli_entry`)
EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 3


def exit_status(failed: dict[str, int], rig_status: str) -> int:
    """``hil run``'s exit status: 1 when a process failed, else 3 for an invalid run, else 0
    (a valid or inconclusive run)."""
    if failed:
        return EXIT_FAILED
    return EXIT_INVALID if rig_status == "invalid" else EXIT_OK


def check_rig(recording: Path, out_dir: Path, scen) -> tuple[dict, str]:
    """:func:`hil.analysis.rig.rig_check` of a finished run, with the launcher's ``resources.json``
    (``cpu_percent``) and ``faults.json``; ``(rig section, its text lines)``. A check that fails
    is inconclusive, not a lost run."""
    from hil.analysis.rig import rig_check
    from hil.recording import open_recording

    def read(name: str):
        path = out_dir / name
        try:
            return json.loads(path.read_text()) if path.is_file() else None
        except (OSError, ValueError):
            log.warning("%s is unreadable; the rig check goes without it", path)
            return None

    resources = read("resources.json")
    cpu = resources.get("cpu_percent") if isinstance(resources, dict) else None
    faults = read("faults.json")
    try:
        with open_recording(recording) as rec:
            host = resources.get("host") if isinstance(resources, dict) else None
            check = rig_check(rec, scen, cpu_percent=cpu if isinstance(cpu, dict) else None,
                              faults=faults if isinstance(faults, list) else None,
                              host=host if isinstance(host, dict) else None)
        return check.as_dict(), check.format()
    except Exception as exc:  # the run's metrics stand; only its validity is unknown
        log.warning("the rig check failed: %s", exc, exc_info=True)
        return ({"status": "inconclusive", "valid": None, "reasons": [], "behind": [], "error": str(exc)},
                f"rig  inconclusive: the check failed ({exc})")


main = cli_entry(run, build)
