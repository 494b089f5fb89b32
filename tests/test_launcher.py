"""The loop rate ``hil run`` runs at, and what it hands the recorder, the relay and the devices."""

from __future__ import annotations

import os
import shlex
from pathlib import Path

import pytest

from hil import launcher
from hil.cli import main
from hil.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "scenarios" / "paper_case2.yaml")  # rate: 1000
VIRTUAL_CAN = ["--can-master", "virtual:m", "--can-slave", "virtual:s"]  # no namespace needed


def printed_commands(capsys, *args: str) -> dict[str, list[str]]:
    """``hil run --print-commands``: process name (``device-master`` for a device) -> argv."""
    assert main(["run", SCENARIO, "--print-commands", *VIRTUAL_CAN, *args]) == 0
    out: dict[str, list[str]] = {}
    for line in capsys.readouterr().out.splitlines():
        argv = shlex.split(line, comments=True)
        if argv[-1:] == ["&"]:  # the printed commands form a script that starts each in the background
            argv.pop()
        if not argv or argv[0] != "hil":
            continue
        name = {"record": "recorder"}.get(argv[1], argv[1])
        if name == "device":
            name = f"device-{argv[argv.index('--role') + 1]}"
        out[name] = argv
    # the live view is a process of the plan only with --live
    assert set(out) == set(launcher.STOP_ORDER) - ({"live"} if "--live" not in args else set())
    return out


def overrides_of(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]


def test_the_scenario_rate_runs_whatever_the_host(capsys, monkeypatch):
    """No cap by CPU count (nor by interpreter speed): one CPU still runs the scenario's 1 kHz; the
    run's rig check says when a host cannot keep up."""
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    procs = printed_commands(capsys)
    for name, argv in procs.items():
        assert not any(o.startswith("rate=") for o in overrides_of(argv)), name
    for role in ("master", "slave"):
        argv = procs[f"device-{role}"]
        assert argv[argv.index("--rate") + 1] == "1000"


def test_a_requested_rate_reaches_every_process(capsys):
    procs = printed_commands(capsys, "--rate", "250")
    for name in ("recorder", "relay", "master", "slave", "device-master", "device-slave"):
        assert "rate=250" in overrides_of(procs[name]), name
    for role in ("master", "slave"):
        argv = procs[f"device-{role}"]
        assert argv[argv.index("--rate") + 1] == "250"
    assert "--set" not in procs["router"]


@pytest.mark.parametrize("rate", [10.0, 250.0, 20000.0])
def test_a_rate_from_10_to_20000_hz_is_taken_as_requested(rate):
    assert launcher.host_rate(1000.0, rate) == rate
    assert launcher.host_rate(100.0, rate) == rate


@pytest.mark.parametrize("rate", ["9.5", "20001", "0", "-1000"])
def test_a_rate_outside_10_to_20000_hz_is_bad_input(capsys, rate):
    assert main(["run", SCENARIO, "--print-commands", *VIRTUAL_CAN, "--rate", rate]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("error: --rate: expected a rate between 10 and 20000 Hz, found ")
    assert captured.out == ""


def _plan(tmp_path, overrides):
    scen = load_scenario(SCENARIO, overrides)
    return launcher.plan(scen, scenario_arg=SCENARIO, overrides=overrides, out_dir=tmp_path,
                         can={"master": "virtual:m", "slave": "virtual:s"}, port=7447, t0_ns=1, duration=1.0,
                         rig="hil/default", verbose=False)


def test_the_plan_records_no_bus_and_the_oracle_gets_live_events(tmp_path):
    for estimator, live in (("echo", False), ("oracle", True)):
        procs = {p.name: p.argv for p in _plan(tmp_path, [f"master.estimator.use={estimator}"]).processes}
        assert not {"--can", "--can-master", "--can-slave"} & set(procs["recorder"])
        assert ("--live-events" in procs["relay"]) is live


def test_devices_run_at_the_loop_rate(tmp_path):
    devices = [p for p in _plan(tmp_path, ["rate=250"]).processes if p.name.startswith("device-")]
    assert [p.name for p in devices] == ["device-master", "device-slave"]
    for p in devices:
        assert p.argv[p.argv.index("--rate") + 1] == "250"
        assert p.argv[p.argv.index("--can") + 1] == {"device-master": "virtual:m", "device-slave": "virtual:s"}[p.name]


class _DeadStack:
    """A stand-in for launcher.Stack with processes that have exited (isolates _check_dead)."""

    def __init__(self, dead, plan):
        self._dead, self.exit_codes, self.logs = dead, {}, {n: f"/logs/{n}.log" for n, _ in dead}
        self.plan = plan

    def dead(self):
        return [(n, c) for n, c in self._dead if n not in self.exit_codes]

    def tail(self, name):
        return "last lines"


def test_an_expendable_observer_may_die_and_the_run_goes_on(caplog):
    from hil.launcher import LaunchError, _check_dead, plan

    lp = plan(load_scenario(ROOT / "scenarios" / "paper_case2.yaml"), scenario_arg="scenarios/paper_case2.yaml",
              overrides=[], out_dir=Path("/tmp/x"), can={"master": "virtual:m", "slave": "virtual:s"}, port=7447,
              t0_ns=1, duration=1.0, rig="hil", live_port=8765)
    assert lp.expendable == {"live"}  # the live view only: never the recorder
    stack = _DeadStack([("live", -9)], lp)
    _check_dead(stack)
    assert stack.exit_codes == {"live": -9} and "live exited early with status -9" in caplog.text
    _check_dead(stack)  # reported once, then done
    assert caplog.text.count("exited early") == 1
    with pytest.raises(LaunchError, match="recorder exited early with status 1"):
        _check_dead(_DeadStack([("recorder", 1)], lp))


def test_host_cpu_reads_busy_and_steal_from_proc_stat(tmp_path, monkeypatch):
    """The steal share from ``/proc/stat`` readings 2 s apart (derived by hand: 100 ticks a
    second), and the worst one-second steal between samples."""
    from hil import launcher

    stat = tmp_path / "stat"
    clock = [100.0]
    monkeypatch.setattr(launcher.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(launcher.os, "sysconf", lambda name: 100)
    host = launcher.HostCpu(str(stat))
    host.cpus = 2
    # user nice system idle iowait irq softirq steal
    for t, row in ((100.0, [1000, 0, 500, 9000, 10, 5, 5, 0]),
                   (101.0, [1080, 0, 520, 9090, 10, 5, 5, 10]),  # 10 ticks of steal in 1 s: 10 % of one CPU
                   (102.0, [1180, 0, 540, 9150, 10, 5, 15, 50])):  # 40 in the next: 40 %
        clock[0] = t
        stat.write_text("cpu  " + " ".join(map(str, row)) + "\ncpu0 0 0 0 0 0 0 0 0\n")
        host.sample()
    s = host.summary()
    # steal: 50 ticks in 2 s at 100 Hz = 25 % of one CPU
    assert s == {"cpus": 2, "steal_percent": 25.0, "steal_max_1s_percent": 40.0}
    assert launcher.HostCpu(str(tmp_path / "missing")).summary() == {}


def test_the_recording_names_the_hil_run_command(capsys):
    from hil.provenance import run_metadata
    from hil.recorder import parse_meta

    args = [SCENARIO, "--print-commands", *VIRTUAL_CAN, "--set", "seed=7", "--duration", "3"]
    assert main(["run", *args]) == 0
    recorder = next(shlex.split(line) for line in capsys.readouterr().out.splitlines()
                    if line.startswith("hil record "))
    metas = [recorder[i + 1] for i, a in enumerate(recorder) if a == "--meta"]
    command = next(m for m in metas if m.startswith("command=")).partition("=")[2]
    assert shlex.split(command) == ["hil", "run", *args]
    # what the recorder stores: the run's command, not its own argv
    meta = run_metadata(load_scenario(SCENARIO), source="hil run", rig="hil/default", extra=parse_meta(metas))
    assert meta["command"] == command
