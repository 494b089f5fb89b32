"""``hil run``: the whole stack as separate OS processes, started, watched and stopped in order.

The launcher starts exactly the per-process commands a user would type (router, recorder, relay,
both devices, master, slave, and with ``--live`` the live view), waits until each has declared its
liveliness token, lets the scenario run from its common start time ``t0`` for its duration, stops the processes in order
(nodes first, router last) with SIGINT, checks their exit codes, and computes the summary from
the recording. A child that dies early stops the run: the others are stopped, its log tail is
shown, and the launcher exits 1. Children die with the launcher (``PR_SET_PDEATHSIG``), so no
process outlives it.

CAN transport: SocketCAN ``vcan0``/``vcan1`` when the host has them; otherwise python-can's
``udp_multicast`` inside a private network namespace that the launcher creates for the whole
stack (it re-executes itself under ``unshare``; see :mod:`hil.netns`).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import HilError
from hil.observe import CLOSE_WAIT_MAX_S
from hil.scenario import Scenario
from hil.transport import DEFAULT_ROUTER, StopFlag, ZenohNode, ZenohOptions

log = logging.getLogger(__name__)

# Stopped a stage at a time, every process of a stage signalled at once: the two nodes together
# (one stopping alone would leave the other a stale link), the recorder after everything it
# records (a stopping process waits for the recorder's receipt of its last batches), the router last.
# The live view (``hil run --live``) is an observer too: it stops with the recorder.
STOP_STAGES = (("master", "slave"), ("device-master", "device-slave"), ("relay",), ("recorder", "live"),
               ("router",))
STOP_ORDER = tuple(name for stage in STOP_STAGES for name in stage)
# The nodes start before the devices and wait in their handshake (idle) until their driver
# answers; the devices start last, when the rest is up, so the scenario clock t0 they are given
# is not eaten by the others' start-up on a small machine.
START_STAGES = (("recorder", "live", "relay", "slave", "master"), ("device-master", "device-slave"))
DEVICE_T0_MARGIN = 4.0  # default s from launching the devices to the scenario start


class LaunchError(HilError):
    """The stack could not be started or a process failed (exit status 1: not a bad input)."""

    exit_status = 1


FAULT_ACTIONS = ("kill", "term", "restart", "stop", "cont")


@dataclass(frozen=True)
class Fault:
    """A fault the launcher injects: ``kill`` (SIGKILL), ``term`` (SIGTERM), ``restart``, or
    ``stop`` (SIGSTOP: the process freezes, as a starved or swapped-out one would) and ``cont``
    (SIGCONT) a process at ``at`` seconds of scenario time."""

    action: str
    target: str
    at: float

    @classmethod
    def parse(cls, text: str) -> Fault:
        """``ACTION:PROCESS@SECONDS``, e.g. ``kill:relay@5`` or ``restart:relay@7.5``."""
        from hil.errors import ConfigError

        head, sep, when = text.partition("@")
        action, sep2, target = head.partition(":")
        try:
            at = float(when.rstrip("s"))
        except ValueError:
            at = -1.0
        names = [p for p in STOP_ORDER if p != "router"]
        if not sep or not sep2 or action not in FAULT_ACTIONS or target not in names or at < 0:
            raise ConfigError(f"expected ACTION:PROCESS@SECONDS with ACTION one of {', '.join(FAULT_ACTIONS)} "
                              f"and PROCESS one of {', '.join(names)}, found {text!r}", field="--fault")
        if action == "restart" and target == "recorder":
            raise ConfigError("restarting the recorder would overwrite the recording; kill it and rebuild the "
                              "file with `hil recover`", field="--fault")
        return cls(action, target, at)


T0 = "{t0_ns}"  # placeholder in a command line, filled when the process starts


@dataclass
class ProcessSpec:
    name: str
    argv: list[str]  # as a user types it: starts with "hil"
    alive: str | None  # liveliness token name to wait for (None: wait for the router port)
    # an observer whose death the run survives (reported, not fatal): it may lose or lag, and
    # never holds the control path; the recorder is not one (the run exists to be recorded)
    expendable: bool = False

    def resolved(self, t0_ns: int) -> list[str]:
        """The command line with ``t0`` filled in; before ``t0`` is fixed (``0``) an option whose
        value is only the placeholder is left out (the relay then takes ``t0`` from ``run/start``)."""
        if not t0_ns:
            argv: list[str] = []
            for a in self.argv:
                if a == T0 and argv and argv[-1].startswith("--"):
                    argv.pop()
                else:
                    argv.append(a)
            return argv
        return [a.replace(T0, str(t0_ns)) for a in self.argv]


@dataclass
class LaunchPlan:
    scenario: Scenario
    out_dir: Path
    recording: Path
    port: int
    can: dict[str, str]
    t0_ns: int
    duration: float
    rig: str
    processes: list[ProcessSpec] = field(default_factory=list)

    def commands(self) -> str:
        return "\n".join(shlex.join(p.resolved(self.t0_ns)) for p in self.processes)

    @property
    def expendable(self) -> frozenset[str]:
        """The processes whose death the run survives (:attr:`ProcessSpec.expendable`)."""
        return frozenset(p.name for p in self.processes if p.expendable)


def commands_script(lp: LaunchPlan, netns_argv: list[str] | None = None) -> str:
    """The plan as a shell script that pastes as it is: every process in the background, in
    start order, then ``wait``. ``netns_argv`` (the private-namespace wrapper of the script, saved
    as ``stack.sh``) is shown in a comment first."""
    lines = ["# the processes hil run starts, in order (a shell script: paste it, or save it as stack.sh)"]
    if netns_argv is not None:
        lines += ["# run it inside a private network namespace, as hil run does:", f"#   {shlex.join(netns_argv)}"]
    lines += [f"{shlex.join(p.resolved(lp.t0_ns))} &" for p in lp.processes]
    lines.append("wait")
    return "\n".join(lines)


def default_can() -> dict[str, str]:
    """SocketCAN vcan0/vcan1 when the host has them, else udp_multicast groups (distinct ports)."""
    from hil.can.bus import default_can_specs

    return default_can_specs()


def host_rate(scenario_rate: float, requested: float | None, *, quiet: bool = False) -> float:
    """The loop rate to run at: ``requested`` if given, else the scenario's.

    There is no cap by host any more: the stack's wake-up economy (observer batches, polled CAN,
    event-driven drivers) holds the paper's 1 kHz on a 2-vCPU machine, and a run whose rig could
    not keep up says so itself (its ``rig`` check makes it ``invalid``, exit status 3, with the
    process that fell behind). ``quiet`` is kept for callers that passed it.
    """
    if requested is not None:
        if not 10 <= requested <= 20000:
            from hil.errors import ConfigError

            raise ConfigError(f"expected a rate between 10 and 20000 Hz, found {requested:g}", field="--rate")
        return float(requested)
    return float(scenario_rate)


class CpuSampler:
    """CPU time of the stack's processes from ``/proc``, over a window of the run."""

    def __init__(self, stack: Stack):
        self.stack = stack
        self._start: dict[str, float] = {}
        self._t0 = 0.0

    def _read(self) -> dict[str, float]:
        tick = os.sysconf("SC_CLK_TCK")
        out = {}
        for name, proc in self.stack.procs.items():
            try:
                fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                out[name] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                continue
        return out

    def start(self) -> None:
        self._start, self._t0 = self._read(), time.monotonic()

    def percent(self) -> dict[str, float]:
        """% of one core per process since :meth:`start` (processes that lived throughout)."""
        end, elapsed = self._read(), time.monotonic() - self._t0
        if not self._start or elapsed <= 0:
            return {}
        return {k: round(100 * (end[k] - self._start[k]) / elapsed, 1) for k in end if k in self._start}


class HostCpu:
    """How much CPU the hypervisor took from this (virtual) host over a window of the run: the
    ``steal`` time of ``/proc/stat`` (the paravirtual steal clock), in total and in the worst
    second. Call :meth:`sample` often (the launcher's loop does, every 0.2 s).

    A run that falls behind while the hypervisor did not run its virtual CPUs failed for that
    reason: the rig section says so beside the processes. (The busy and idle columns of
    ``/proc/stat`` are not reported: they are sampled at the timer tick, which the 1 kHz loops'
    wake-ups alias with -- measured here, they showed 36 % busy while the stack's processes used
    65 % of a core by their own accounting.)
    """

    def __init__(self, path: str = "/proc/stat"):
        self.path = path
        self.cpus = os.cpu_count() or 1
        self._first: tuple[float, int] | None = None  # (time, cumulative steal ticks)
        self._last: tuple[float, int] | None = None
        self._window: list[tuple[float, int]] = []  # the same, over the last second
        self.steal_max_1s = 0.0  # % of one CPU, summed over the CPUs

    def _read_steal(self) -> int | None:
        try:
            with open(self.path) as f:
                fields = f.readline().split()
        except OSError:
            return None
        if not fields or fields[0] != "cpu" or len(fields) < 9:
            return None
        return int(fields[8])  # cpu user nice system idle iowait irq softirq steal

    def sample(self) -> None:
        now, steal = time.monotonic(), self._read_steal()
        if steal is None:
            return
        if self._first is None:
            self._first = (now, steal)
        self._last = (now, steal)
        self._window.append((now, steal))
        while len(self._window) > 2 and now - self._window[1][0] >= 1.0:
            self._window.pop(0)
        t0, s0 = self._window[0]
        if now - t0 >= 0.9:
            hz = os.sysconf("SC_CLK_TCK")
            self.steal_max_1s = max(self.steal_max_1s, 100.0 * (steal - s0) / hz / (now - t0))

    def summary(self) -> dict[str, float]:
        """``cpus``, ``steal_percent`` (% of one CPU, summed over the CPUs) and
        ``steal_max_1s_percent``; empty before two samples."""
        if self._first is None or self._last is None or self._last[0] <= self._first[0]:
            return {}
        (t0, a), (t1, b) = self._first, self._last
        per = 100.0 / os.sysconf("SC_CLK_TCK") / (t1 - t0)
        return {"cpus": self.cpus, "steal_percent": round((b - a) * per, 1),
                "steal_max_1s_percent": round(self.steal_max_1s, 1)}


def free_port(preferred: int = 7447) -> int:
    for port in (preferred, 0):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise LaunchError("no free TCP port on 127.0.0.1")  # pragma: no cover


SESSION_MODES = ("peer", "client")


def _free_ports(n: int) -> list[int]:
    ports: list[int] = []
    while len(ports) < n:
        p = free_port(0)
        if p not in ports:
            ports.append(p)
    return ports


def plan(scen: Scenario, *, scenario_arg: str, overrides: list[str], out_dir: Path, can: dict[str, str],
         port: int, t0_ns: int, duration: float, rig: str, verbose: bool = True,
         sessions: str = "peer", live_port: int | None = None, live_hz: float | None = None,
         command: str | None = None) -> LaunchPlan:
    """The processes of one ``hil run``, as the commands a user would type.

    ``sessions`` is the Zenoh mode of every process but the router. ``peer`` (the default): each
    process listens on a loopback port of its own and connects to the router, which introduces
    the peers to each other (gossip), so every sample goes straight from process to process:
    measured on 2 vCPUs at 1 kHz this saves the router's ~15 % of a core and most of the
    recorder's lag. ``client``: every sample goes through the router.

    ``live_port`` adds the live view (``hil live``, :mod:`hil.live`) on ``ws://127.0.0.1:PORT``,
    at most ``live_hz`` messages a second per channel (its default without), writing its summary
    to ``live.json`` in ``out_dir``.

    ``command`` is the ``hil run`` command line, stored in the recording's ``hil.run`` metadata
    (without it the recording names the recorder's own command).
    """
    if sessions not in SESSION_MODES:
        raise LaunchError(f"sessions: expected one of {', '.join(SESSION_MODES)}, found {sessions!r}")
    endpoint = f"tcp/127.0.0.1:{port}"
    rig_args = ["--rig", rig] if rig != "hil/default" else []
    names = ("recorder", "relay", "device-master", "device-slave", "slave", "master",
             *(("live",) if live_port is not None else ()))
    listen = dict(zip(names, _free_ports(len(names)), strict=True)) if sessions == "peer" else {}

    def zenoh_args(name: str) -> list[str]:
        if sessions == "peer":
            return ["--mode", "peer", "--listen", f"tcp/127.0.0.1:{listen[name]}", "--connect", endpoint, *rig_args]
        return ["--connect", endpoint, *rig_args]

    sets = [a for o in overrides for a in ("--set", o)]
    scen_args = ["--scenario", scenario_arg, *sets]
    v = ["-v"] if verbose else []
    recording = out_dir / "run.mcap"
    # the drivers integrate and stream force at the loop rate: faster buys the nodes nothing (they
    # read one reply per tick) and its multicast frames cost every reader on the bus CPU
    device_rate = ["--rate", f"{scen.spec.rate:g}"]
    # the oracle estimator reads the relay's events live (two more Zenoh messages per tick)
    live_events = ["--live-events"] if scen.spec.master.estimator.use == "oracle" else []
    procs = [
        ProcessSpec("router", ["hil", "router", "--listen", endpoint, *v], None),
        # the recorder gets every channel, both sites' CAN buses included, in the processes'
        # observer batches: it subscribes to no control key and opens no bus
        ProcessSpec("recorder", ["hil", "record", "-o", str(recording), *scen_args, "--meta",
                                 f"duration_s={duration!r}", *(["--meta", f"command={command}"] if command else []),
                                 *zenoh_args("recorder"), *v], "recorder"),
        # first started before t0 is fixed (it takes t0 from run/start); a restart gets --t0-ns
        ProcessSpec("relay", ["hil", "relay", *scen_args, "--t0-ns", T0, *live_events, *zenoh_args("relay"), *v],
                    "relay"),
        ProcessSpec("device-master", ["hil", "device", "--role", "master", "--can", can["master"], *scen_args,
                                      *device_rate, "--t0-ns", T0, *zenoh_args("device-master"), *v], "device-master"),
        ProcessSpec("device-slave", ["hil", "device", "--role", "slave", "--can", can["slave"], *scen_args,
                                     *device_rate, "--t0-ns", T0, *zenoh_args("device-slave"), *v], "device-slave"),
        ProcessSpec("slave", ["hil", "slave", *scen_args, "--can", can["slave"], *zenoh_args("slave"), *v], "slave"),
        ProcessSpec("master", ["hil", "master", *scen_args, "--can", can["master"], *zenoh_args("master"), *v],
                    "master"),
    ]
    if live_port is not None:
        # an observer like the recorder: the observer batches only, at the normal priority
        hz = ["--max-hz", f"{live_hz:g}"] if live_hz is not None else []
        procs.insert(2, ProcessSpec("live", ["hil", "live", "--port", str(live_port), *hz, *scen_args, "--summary",
                                             str(out_dir / "live.json"), *zenoh_args("live"), *v], "live",
                                    expendable=True))
    return LaunchPlan(scen, out_dir, recording, port, can, t0_ns, duration, rig, procs)


def _executable_argv(argv: list[str]) -> list[str]:
    """Run ``hil ...`` with the ``hil`` script of this interpreter (or ``python -m hil``)."""
    script = Path(sys.executable).with_name("hil")
    if script.exists():
        return [str(script), *argv[1:]]
    found = shutil.which("hil")
    return [found, *argv[1:]] if found else [sys.executable, "-m", "hil", *argv[1:]]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class Stack:
    """The running processes of a plan (a context manager that always stops them)."""

    def __init__(self, lp: LaunchPlan):
        self.plan = lp
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.exit_codes: dict[str, int] = {}
        self.injected: set[str] = set()  # killed on purpose, not (yet) restarted
        self.restarts: dict[str, int] = {}
        self._files: list[Any] = []

    def start_one(self, spec: ProcessSpec, t0_ns: int = 0) -> None:
        log_dir = self.plan.out_dir / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        path = log_dir / f"{spec.name}.log"
        f = path.open("ab")  # a restarted process appends to its log
        self._files.append(f)
        argv = spec.resolved(t0_ns)
        f.write(f"$ {shlex.join(argv)}\n".encode())
        f.flush()
        self.procs[spec.name] = subprocess.Popen(
            _executable_argv(argv), stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, preexec_fn=_die_with_parent)
        self.logs[spec.name] = path

    def rss_kib(self) -> dict[str, int]:
        """Resident memory of each running process (KiB, from /proc)."""
        out = {}
        for name, proc in self.procs.items():
            try:
                for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        out[name] = int(line.split()[1])
            except OSError:
                continue
        return out

    def dead(self) -> list[tuple[str, int]]:
        """Processes that exited on their own (not those the launcher killed on purpose)."""
        return [(n, p.returncode) for n, p in self.procs.items()
                if p.poll() is not None and n not in self.exit_codes and n not in self.injected]

    def inject(self, fault: Fault, spec: ProcessSpec, t0_ns: int) -> None:
        proc = self.procs.get(fault.target)
        if fault.action == "restart":
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
            self.injected.discard(fault.target)
            self.start_one(spec, t0_ns)
            self.restarts[fault.target] = self.restarts.get(fault.target, 0) + 1
            log.warning("fault: restarted %s", fault.target)
            return
        if fault.action in ("stop", "cont"):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGSTOP if fault.action == "stop" else signal.SIGCONT)
                log.warning("fault: sent %s to %s", "SIGSTOP" if fault.action == "stop" else "SIGCONT", fault.target)
            return
        if proc is not None and proc.poll() is None:
            self.injected.add(fault.target)
            proc.send_signal(signal.SIGKILL if fault.action == "kill" else signal.SIGTERM)
            log.warning("fault: sent %s to %s", "SIGKILL" if fault.action == "kill" else "SIGTERM", fault.target)

    def tail(self, name: str, lines: int = 15) -> str:
        try:
            text = self.logs[name].read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def stop(self, *, timeout: float = 8.0 + CLOSE_WAIT_MAX_S) -> None:
        for stage in STOP_STAGES:
            running = {name: proc for name in stage if (proc := self.procs.get(name)) is not None
                       and name not in self.exit_codes}
            for proc in running.values():
                if proc.poll() is None:
                    proc.send_signal(signal.SIGCONT)  # a process paused by a stop fault must hear SIGINT
                    proc.send_signal(signal.SIGINT)
            for name, proc in running.items():
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop within %.0f s of SIGINT; sending SIGTERM", name, timeout)
                    proc.terminate()
                    try:
                        proc.wait(3)
                    except subprocess.TimeoutExpired:
                        log.warning("%s ignored SIGTERM; killing it", name)
                        proc.kill()
                        proc.wait()
                self.exit_codes[name] = proc.returncode
        for f in self._files:
            f.close()

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _wait_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            return
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise LaunchError(f"the router did not listen on tcp/127.0.0.1:{port} within {timeout:.0f} s")


class Progress:
    """Live status line from the master's telemetry (a line every few seconds when not a TTY)."""

    def __init__(self, lp: LaunchPlan, stream=sys.stderr):
        self.plan = lp
        self.stream = stream
        self.tty = stream.isatty()
        self.last: Any = None
        self.slave: Any = None
        self._printed = 0.0
        from hil.messages import MasterTelemetry, decode_batch, decoder

        self._dm = decoder(MasterTelemetry).decode
        self._batch = decode_batch
        self._n = 0

    def on_master(self, _s: str, payload: bytes, _t: int) -> None:
        """A batch of the master's observer stream: keep its newest telemetry, now and then."""
        self._n += 1
        if self._n % 10 == 0:
            with contextlib.suppress(Exception):
                batch = self._batch(payload)
                for topic, _log, data in reversed(batch.messages):
                    if topic == "master/telemetry":
                        self.last = self._dm(data)
                        break

    def show(self, now_ns: int, final: bool = False) -> None:
        t = (now_ns - self.plan.t0_ns) / 1e9
        if not self.tty and not final and time.monotonic() - self._printed < 5.0:
            return
        self._printed = time.monotonic()
        m, s = self.last, self.slave
        parts = [f"t = {max(t, 0):6.1f} / {self.plan.duration:g} s"]
        if m is not None:
            parts.append(f"F_h {m.f_h:+.3f}  F_r {m.f_r:+.3f}  u_m {m.u_m:+.3f}  T~ {m.delay_used * 1e3:.1f} ms")
        if m is not None and s is None:
            parts.append(f"x_m {m.x_m:+.4f}{'  STALE' if m.stale else ''}")
        line = "  ".join(parts)
        end = "\n" if (final or not self.tty) else ""
        self.stream.write(("\r" if self.tty else "") + line.ljust(100) + end)
        self.stream.flush()


def execute(lp: LaunchPlan, stop: StopFlag, *, startup_timeout: float = 60.0, progress: bool = True,
            t0_margin: float = DEVICE_T0_MARGIN, faults: list[Fault] | tuple[Fault, ...] = ()) -> dict[str, int]:
    """Start the stack, run it until ``t0 + duration``, stop it; returns the exit codes.

    ``faults`` are injected at their scenario times; a process killed on purpose is not an
    early death, and its exit status is reported as it is (negative: the signal).
    """
    expected = {p.alive for p in lp.processes if p.alive}
    alive: set[str] = set()
    seen_gone: list[str] = []
    cond = threading.Condition()

    def on_alive(name: str, is_alive: bool) -> None:
        with cond:
            if is_alive:
                alive.add(name)
            elif name in alive:
                alive.discard(name)
                seen_gone.append(name)
            cond.notify_all()

    with Stack(lp) as stack:
        by_name = {p.name: p for p in lp.processes}
        stack.start_one(by_name["router"])
        _wait_port(lp.port, stack.procs["router"], 15.0)
        _check_dead(stack)
        zopts = ZenohOptions(connect=[f"tcp/127.0.0.1:{lp.port}"], rig=lp.rig)
        with ZenohNode(zopts, "launcher") as zn:
            zn.watch_alive(on_alive)
            prog = Progress(lp) if progress else None
            if prog is not None:
                zn.subscribe("observe/master", prog.on_master)
            end = time.monotonic() + startup_timeout

            def wait_for(names: set[str]) -> None:
                with cond:
                    while not names <= alive:
                        _check_dead(stack)
                        if stop.is_set():
                            raise LaunchError("interrupted while starting")
                        if time.monotonic() > end:
                            missing = ", ".join(sorted(names - alive))
                            raise LaunchError(f"the stack did not come up within {startup_timeout:.0f} s: "
                                              f"no liveliness from {missing} (see {lp.out_dir / 'logs'})")
                        cond.wait(0.2)

            first, devices = ({n for n in stage if n in by_name} for stage in START_STAGES)
            for name in (n for n in START_STAGES[0] if n in by_name):
                stack.start_one(by_name[name])
            # the nodes too: once live they are past their imports and real-time, so the devices'
            # 1 kHz SCHED_FIFO loops cannot starve their start on a small machine
            wait_for(first)
            # the scenario starts DEVICE_T0_MARGIN after the devices are launched
            lp.t0_ns = time.time_ns() + int(t0_margin * 1e9)
            from hil.messages import RunStart, encode

            start_pub = zn.publisher("run/start", control=False)
            start_msg = encode(RunStart(t0_ns=lp.t0_ns, duration_s=lp.duration, scenario=lp.scenario.name))
            for name in devices:
                stack.start_one(by_name[name], lp.t0_ns)
            wait_for(expected)
            start_pub.put(start_msg)  # recorded: the analysis reads t0 from it
            (lp.out_dir / "commands.sh").write_text("#!/bin/sh\n# the processes hil run started, in order\n"
                                                    + lp.commands() + "\n")
            rss_start = stack.rss_kib()
            cpu = CpuSampler(stack)
            host = HostCpu()
            cpu_started = False
            ready_ns = time.time_ns()
            if ready_ns > lp.t0_ns:
                log.warning("the stack came up %.2f s after the scenario start t0; the recording covers the "
                            "scenario from then on", (ready_ns - lp.t0_ns) / 1e9)
            finish_ns = lp.t0_ns + int(lp.duration * 1e9)
            pending = sorted(faults, key=lambda f: f.at)
            faulted = {f.target for f in faults if f.action not in ("stop", "cont")}
            injected: list[dict[str, Any]] = []
            while time.time_ns() < finish_ns and not stop.is_set():
                if not cpu_started and time.time_ns() >= lp.t0_ns:  # CPU over the scenario, not the start-up
                    cpu.start()
                    cpu_started = True
                if cpu_started:
                    host.sample()
                while pending and time.time_ns() >= lp.t0_ns + int(pending[0].at * 1e9):
                    fault = pending.pop(0)
                    stack.inject(fault, by_name[fault.target], lp.t0_ns)
                    injected.append({"action": fault.action, "target": fault.target, "at": fault.at,
                                     "t_s": (time.time_ns() - lp.t0_ns) / 1e9})
                    (lp.out_dir / "faults.json").write_text(json.dumps(injected, indent=1) + "\n")
                _check_dead(stack)
                gone = [g for g in seen_gone if g not in faulted and g not in lp.expendable]  # (process names)
                if gone:
                    raise LaunchError(f"{gone[0]} disappeared during the run (see {lp.out_dir / 'logs'})")
                if prog is not None:
                    prog.show(time.time_ns())
                wait = 0.2
                if pending:  # wake for the next fault on time
                    wait = min(wait, max(0.0, (lp.t0_ns + pending[0].at * 1e9 - time.time_ns()) / 1e9))
                stop.wait(wait)
            if prog is not None:
                prog.show(time.time_ns(), final=True)
            rss_end = stack.rss_kib()
            cpu_percent = cpu.percent() if cpu_started else {}
            host.sample()
            (lp.out_dir / "resources.json").write_text(json.dumps(
                {"rss_kib_start": rss_start, "rss_kib_end": rss_end, "cpu_percent": cpu_percent,
                 "cpu_total_percent": round(sum(cpu_percent.values()), 1), "host": host.summary()},
                indent=1) + "\n")
            # a restarted process may still be starting on a loaded machine: let it come up, so
            # that it stops through its signal handler instead of dying half-initialised
            restarted = {n for n in stack.restarts if n not in stack.injected}
            settle = time.monotonic() + 30.0
            with cond:
                while not restarted <= alive and time.monotonic() < settle and not stop.is_set():
                    cond.wait(0.2)
        stack.stop()
        return dict(stack.exit_codes)


def _check_dead(stack: Stack) -> None:
    for name, code in stack.dead():
        if name in stack.plan.expendable:  # an observer the run does without: say so, and go on
            stack.exit_codes[name] = code
            log.warning("%s exited early with status %s; the run goes on without it (its log: %s)", name, code,
                        stack.logs[name])
            continue
        raise LaunchError(f"{name} exited early with status {code}; the end of its log "
                          f"({stack.logs[name]}):\n{stack.tail(name)}")


def write_run_files(lp: LaunchPlan) -> None:
    lp.out_dir.mkdir(parents=True, exist_ok=True)
    (lp.out_dir / "commands.sh").write_text("#!/bin/sh\n# the processes hil run started, in order\n"
                                            + lp.commands() + "\n")


def save_summary(lp: LaunchPlan, summary: dict[str, Any]) -> None:
    from hil.provenance import json_safe

    (lp.out_dir / "summary.json").write_text(json.dumps(json_safe(summary), indent=1) + "\n")


def reexec_in_netns(argv: list[str], *, live_port: int | None = None) -> int:
    """Run ``hil run ...`` again inside a private network namespace and relay its exit status.

    ``live_port``: the live view's port, which the namespace's own loopback hides, is carried
    from the host's ``127.0.0.1:live_port`` through a Unix socket to the namespace's
    (:mod:`hil.portfwd`).
    """
    import tempfile

    from hil import netns, portfwd

    netns.require()
    cmd = netns.wrap([sys.executable, "-m", "hil", *argv])
    env = dict(os.environ)
    with contextlib.ExitStack() as cleanup:
        if live_port is not None:
            where = cleanup.enter_context(tempfile.TemporaryDirectory(prefix="hil-live-"))
            path = os.path.join(where, "live.sock")
            cleanup.enter_context(portfwd.host_to_unix("127.0.0.1", live_port, path))
            env[portfwd.SOCKET_ENV] = path
        return _relay_child(subprocess.Popen(cmd, env=env))


def _relay_child(proc: subprocess.Popen) -> int:
    forwarded = []

    def forward(signum: int, _frame: Any) -> None:
        forwarded.append(signum)
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return proc.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def default_out_dir(scen: Scenario) -> Path:
    return Path("runs") / f"{scen.name}-{time.strftime('%Y%m%d-%H%M%S')}"


__all__ = ["DEFAULT_ROUTER", "LaunchError", "LaunchPlan", "default_can", "default_out_dir", "execute", "free_port",
           "plan", "reexec_in_netns", "save_summary", "write_run_files"]


