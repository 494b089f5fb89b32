"""Inside a container: the image's entrypoint (``exec``) and the health checks (``health``).

:func:`expand_args` rewrites a service's command line (fills ``{t0_ns}`` from the conductor's
file, drops options left empty by variable substitution, splits multi-word ``--set`` values)
before :func:`cmd_exec` replaces itself with it; :func:`cmd_health` checks a TCP port, a
liveliness token, or that the conductor has written a current scenario start (see
:mod:`hil.compose`).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

T0_PLACEHOLDER = "{t0_ns}"  # the same placeholder hil.launcher puts in the devices' command lines
T0_FILE_ENV = "HIL_T0_FILE"
DEFAULT_T0_FILE = "/run/hil/t0_ns"
# options whose value may be empty after substitution and then mean "not given"
SET_OPTIONS = ("--set", "--meta")


# ---------------------------------------------------------------------------------------------
# the entrypoint
# ---------------------------------------------------------------------------------------------


def read_t0(path: str | Path, *, wait: float = 120.0) -> int:
    """The scenario start the conductor wrote to ``path`` (waits for the file to appear)."""
    path = Path(path)
    end = time.monotonic() + wait
    while True:
        try:
            words = path.read_text().split()
            if words:
                return int(words[0])
        except (OSError, ValueError):
            pass
        if time.monotonic() > end:
            raise SystemExit(
                f"error: no scenario start time in {path} after {wait:.0f} s "
                "(is the conductor service running?)"
            )
        time.sleep(0.05)


def expand_args(argv: list[str], *, t0: Any = None) -> list[str]:
    """The entrypoint's rewriting of a command line (see the module doc).

    ``t0`` is the scenario start, or a callable returning it (called only when the command
    line holds the ``{t0_ns}`` placeholder).
    """
    if any(T0_PLACEHOLDER in a for a in argv):
        value = t0() if callable(t0) else t0
        if value is None:
            raise SystemExit(
                f"error: the command line holds {T0_PLACEHOLDER} but no start time is known"
            )
        argv = [a.replace(T0_PLACEHOLDER, str(int(value))) for a in argv]
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if a.startswith("--") and "=" not in a and nxt is not None and i > 0:
            words = nxt.split()
            if a in SET_OPTIONS:
                kept = [w for w in words if not w.endswith("=")]
                for w in kept:
                    out += [a, w]
                i += 2
                continue
            if nxt.strip() == "":
                i += 2  # an option whose value came out empty: not given
                continue
        out.append(a)
        i += 1
    return out


def cmd_exec(argv: list[str]) -> int:
    if argv and argv[0] == "--":
        argv = argv[1:]
    if not argv:
        print("usage: python -m hil.compose exec -- COMMAND [ARGS...]", file=sys.stderr)
        return 2
    t0_file = os.environ.get(T0_FILE_ENV, DEFAULT_T0_FILE)
    wait = float(os.environ.get("HIL_T0_WAIT", "120"))
    args = expand_args(argv, t0=lambda: read_t0(t0_file, wait=wait))
    sys.stdout.flush()
    try:
        os.execvp(args[0], args)
    except OSError as exc:
        print(f"error: cannot run {args[0]}: {exc}", file=sys.stderr)
        return 127
    return 0  # pragma: no cover - execvp does not return


# ---------------------------------------------------------------------------------------------
# health checks
# ---------------------------------------------------------------------------------------------


def _tcp_ok(spec: str, timeout: float = 2.0) -> bool:
    host, _, port = spec.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout):
            return True
    except (OSError, ValueError):
        return False


def t0_current(path: str | Path) -> bool:
    """True when ``path`` holds the start of a run that has not ended (``t0_ns end_ns``)."""
    try:
        words = Path(path).read_text().split()
        end_ns = int(words[1]) if len(words) > 1 else int(words[0])
    except (OSError, ValueError, IndexError):
        return False
    return time.time_ns() < end_ns + 10_000_000_000


def cmd_health(argv: list[str]) -> int:
    from hil.transport import add_zenoh_arguments

    p = argparse.ArgumentParser(
        prog="python -m hil.compose health", description="container health check"
    )
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--tcp", metavar="HOST:PORT", help="healthy when the port accepts connections")
    g.add_argument("--alive", metavar="NAME", help="healthy when <rig>/alive/NAME is visible")
    g.add_argument(
        "--t0-file", metavar="FILE", help="healthy when FILE holds the start of the current run"
    )
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for an answer (3)")
    add_zenoh_arguments(p)
    args = p.parse_args(argv)
    if args.tcp:
        return 0 if _tcp_ok(args.tcp, args.timeout) else 1
    if args.t0_file:
        return 0 if t0_current(args.t0_file) else 1
    import logging

    logging.basicConfig(level=logging.ERROR)
    from hil.errors import HilError
    from hil.transport import ZenohNode, zenoh_options

    try:
        with ZenohNode(zenoh_options(args), "health") as zn:
            end = time.monotonic() + args.timeout
            while time.monotonic() < end:
                if args.alive in zn.alive_nodes(timeout=min(1.0, args.timeout)):
                    return 0
                time.sleep(0.1)
    except HilError as exc:
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1
    print(f"unhealthy: no liveliness token alive/{args.alive}", file=sys.stderr)
    return 1
