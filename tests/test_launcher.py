"""The loop rate ``hil run`` chooses, and what it hands the recorder, the relay and the devices."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil import launcher
from hil.rt import python_speed_ns
from hil.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def test_requested_rate_wins_and_is_checked():
    assert launcher.host_rate(1000.0, 1000.0) == 1000.0
    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match="between 10 and 20000 Hz, found 5"):
        launcher.host_rate(1000.0, 5.0)


def test_the_scenario_rate_runs_on_any_host():
    # no cap by CPU count or interpreter speed any more: the rig check says when a host cannot keep up
    assert launcher.host_rate(1000.0, None) == 1000.0
    assert launcher.host_rate(100.0, None, quiet=True) == 100.0


def test_the_plan_records_no_bus_and_the_oracle_gets_live_events(tmp_path):
    for estimator, live in (("echo", False), ("oracle", True)):
        overrides = [f"master.estimator.use={estimator}"]
        scen = load_scenario(ROOT / "scenarios" / "paper_case2.yaml", overrides)
        plan = launcher.plan(scen, scenario_arg="scenarios/paper_case2.yaml", overrides=overrides, out_dir=tmp_path,
                             can={"master": "virtual:m", "slave": "virtual:s"}, port=7447, t0_ns=1, duration=1.0,
                             rig="hil/default", verbose=False)
        procs = {p.name: p.argv for p in plan.processes}
        assert not {"--can-master", "--can-slave"} & set(procs["recorder"])
        assert ("--live-events" in procs["relay"]) is live


def test_probe_reads_a_plausible_time_per_step():
    ns = python_speed_ns(iterations=2000, repeat=2)
    assert 5.0 < ns < 20_000.0  # an interpreted step: more than a few ns, far less than 20 us


def test_devices_run_at_the_loop_rate(tmp_path):
    scen = load_scenario(ROOT / "scenarios" / "paper_case2.yaml", ["rate=250"])
    plan = launcher.plan(scen, scenario_arg="scenarios/paper_case2.yaml", overrides=["rate=250"],
                         out_dir=tmp_path, can={"master": "virtual:m", "slave": "virtual:s"}, port=7447,
                         t0_ns=1, duration=1.0, rig="hil/default", verbose=False)
    devices = [p for p in plan.processes if p.name.startswith("device-")]
    assert len(devices) == 2
    for p in devices:
        i = p.argv.index("--rate")
        assert p.argv[i + 1] == "250"
