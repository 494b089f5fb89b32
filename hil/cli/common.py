"""Helpers shared by the subcommands: error handling, logging, scenario and output options."""

from __future__ import annotations

import argparse
import functools
import logging
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

from hil.errors import ConfigError, HilError

log = logging.getLogger("hil")


def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argument parser with the options every subcommand shares (``--debug``, ``-v``)."""
    p = argparse.ArgumentParser(prog=f"hil {prog}", description=description)
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (repeatable)")
    return p


def add_scenario_options(p: argparse.ArgumentParser, *, positional: bool = True) -> None:
    """``SCENARIO`` and ``--set dotted.key=value`` (repeatable)."""
    if positional:
        p.add_argument("scenario", help="scenario YAML file, or the name of a shipped one such as "
                                        "paper_case2 (see docs/scenarios.md)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set master.controller.kp=20 (repeatable)",
    )


def output_path(path: str | os.PathLike[str], option: str, *, directory: bool = False,
                create: bool = True) -> Path:
    """Check (and prepare) a path a subcommand will write to; every output option goes through it.

    Parameters
    ----------
    path
        The file or directory the command will write.
    option
        The option that gave it (``--output``, ``--out``, ``--plot``, ...), named in the error.
    directory
        ``path`` is a directory to write files into (created, with its parents), not a file
        (whose parent directories are created).
    create
        Create the directories now; with ``False`` only check that they can be created (for a
        command that validates its other input before it writes anything).

    Returns
    -------
    Path
        ``path`` as a :class:`~pathlib.Path`.

    Raises
    ------
    ConfigError
        Naming the option and the path: when the path is a directory where a file is expected
        or the other way round, when one of its parents is not a directory, when the nearest
        existing parent is not writable, or when creating the directories fails.
    """
    path = Path(path)
    where = f"{option} {path}"
    kind = "directory" if directory else "file"
    if path.is_dir() and not directory:
        raise ConfigError("expected a file to write, found a directory", field=where)
    if path.exists() and directory and not path.is_dir():
        raise ConfigError("expected a directory to write into, found a file", field=where)
    target = path if directory else path.parent
    existing = target
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise ConfigError(f"expected {existing} to be a directory (a parent of the output {kind}), "
                          f"found a file", field=where)
    if existing.is_dir() and not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"expected a directory this user can write to, found {existing} "
                          f"not writable", field=where)
    if create:
        try:
            target.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the directory {target}: {exc.strerror or exc}",
                              field=where) from None
    return path


#: A network interface name a printed command can carry unquoted: at most 15 characters (the
#: kernel's IFNAMSIZ less the NUL) of letters, digits, ``_``, ``-`` and ``.``, not ``.`` or ``..``.
_INTERFACE = re.compile(r"[A-Za-z0-9_.-]{1,15}")


def interface_name(name: str, option: str) -> str:
    """Check a network interface name given on the command line (``--dev``, ``--channels``).

    Parameters
    ----------
    name
        The name as typed.
    option
        The option that gave it, named in the error.

    Returns
    -------
    str
        ``name``, which pastes into a shell as it is (it needs no quoting).

    Raises
    ------
    ConfigError
        Naming the option, when ``name`` is not a name the kernel takes or needs quoting.
    """
    if not _INTERFACE.fullmatch(name) or name in (".", ".."):
        raise ConfigError(f"expected an interface name of at most 15 letters, digits, '_', '-' or '.', "
                          f"found {name!r}", field=option)
    return name


def setup_logging(verbose: int = 0, debug: bool = False) -> None:
    level = logging.DEBUG if debug or verbose > 1 else logging.INFO if verbose == 1 else logging.WARNING
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def cli_entry(func: Callable[[argparse.Namespace], int], build: Callable[[], argparse.ArgumentParser]):
    """Wrap a subcommand body: parse arguments, report :class:`HilError` as ``error: ...`` (exit 2)."""

    @functools.wraps(func)
    def main(argv: list[str] | None = None) -> int:
        p = build()
        try:
            args = p.parse_args(argv)
        except SystemExit as exc:  # argparse already printed its message
            return int(exc.code or 0)
        args.argv = list(sys.argv[2:] if argv is None else argv)  # this subcommand's own arguments
        setup_logging(getattr(args, "verbose", 0), getattr(args, "debug", False))
        try:
            return int(func(args) or 0)
        except HilError as exc:
            if getattr(args, "debug", False):
                raise
            print(f"error: {exc}", file=sys.stderr)
            return getattr(exc, "exit_status", 2)
        except KeyboardInterrupt:
            return 130

    return main
