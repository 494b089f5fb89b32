"""``hil vcan-setup [--run] [--channels vcan0 vcan1]``: commands creating SocketCAN vcan buses."""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
from pathlib import Path

from hil.cli.common import cli_entry, interface_name, parser
from hil.errors import HilError


class VcanSetupError(HilError):
    """The vcan interfaces could not be created."""


def build() -> argparse.ArgumentParser:
    p = parser(
        "vcan-setup",
        "Print the commands that create the virtual SocketCAN buses (vcan0 for the master "
        "site, vcan1 for the slave site); with --run, run them (needs root and the vcan "
        "kernel module).",
    )
    p.add_argument("--run", action="store_true", help="run the commands instead of printing them")
    p.add_argument(
        "--channels",
        nargs="+",
        default=["vcan0", "vcan1"],
        metavar="NAME",
        help="interface names (default: vcan0 vcan1)",
    )
    return p


def commands(channels: list[str]) -> list[list[str]]:
    out = [["modprobe", "vcan"]]
    for ch in channels:
        out.append(["ip", "link", "add", "dev", ch, "type", "vcan"])
        out.append(["ip", "link", "set", "up", ch])
    return out


def _module_state() -> str | None:
    """None when vcan is loaded or built in; otherwise why it looks unavailable."""
    release = os.uname().release
    if Path("/sys/module/vcan").exists():
        return None
    base = Path("/lib/modules") / release
    builtin = base / "modules.builtin"
    if builtin.is_file() and "/vcan.ko" in builtin.read_text(errors="replace"):
        return None
    if not base.is_dir():
        return (
            f"there are no kernel modules for kernel {release} (/lib/modules/{release} is missing)"
        )
    return None  # modprobe will tell


def _exists(ch: str) -> bool:
    from hil.can.bus import vcan_available

    return vcan_available(ch)


def run(args: argparse.Namespace) -> int:
    channels = list(dict.fromkeys(args.channels))
    for ch in channels:
        interface_name(ch, "--channels")
    cmds = commands(channels)
    if not args.run:
        for c in cmds:
            print(shlex.join(c))
        return 0
    if os.geteuid() != 0:
        raise VcanSetupError(
            "creating vcan interfaces needs root; run 'sudo hil vcan-setup --run' or run "
            "the commands above as root"
        )
    todo = [ch for ch in channels if not _exists(ch)]
    if not todo:
        print(f"{', '.join(channels)} already exist")
        return 0
    fallback = "use udp_multicast buses instead (hil run picks them when there is no vcan)"
    why = _module_state()
    if why is not None:
        raise VcanSetupError(
            f"the vcan kernel module is not available: {why}; install the kernel's "
            f"modules package or {fallback}"
        )
    for c in commands(todo):
        if shutil.which(c[0]) is None:
            raise VcanSetupError(
                f"{c[0]} is not installed (needed for: {shlex.join(c)}); install it "
                f"(kmod / iproute2) or {fallback}"
            )
        print(f"+ {shlex.join(c)}", flush=True)
        proc = subprocess.run(c, capture_output=True, text=True)
        if proc.returncode != 0:
            detail = proc.stderr.strip() or proc.stdout.strip() or f"exit status {proc.returncode}"
            raise VcanSetupError(f"{shlex.join(c)} failed: {detail}; {fallback}")
    return 0


main = cli_entry(run, build)
