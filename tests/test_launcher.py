"""The loop rate ``hil run`` chooses for a host, and what it hands the devices."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil import launcher
from hil.rt import python_speed_ns
from hil.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("cpus", "speed_ns", "limit"),
    [
        (1, 100.0, 250.0),
        (2, 140.0, 500.0),
        (3, 199.0, 500.0),
        (2, 270.0, 250.0),  # the slow day of BENCHMARKS.md
        (3, 201.0, 250.0),
        (1, 400.0, 250.0),  # never below 250 Hz
        (4, 400.0, None),
        (8, 100.0, None),
    ],
)
def test_rate_limit_by_cpus_and_interpreter_speed(cpus, speed_ns, limit):
    got, why = launcher.host_rate_limit(cpus, speed_ns)
    assert got == limit
    assert f"{cpus} CPU" in why
    assert ("slow interpreter" in why) == (limit is not None and speed_ns > 200.0 and cpus in (2, 3))


def test_requested_rate_wins_and_is_checked():
    assert launcher.host_rate(1000.0, 1000.0) == 1000.0
    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match="between 10 and 20000 Hz, found 5"):
        launcher.host_rate(1000.0, 5.0)


def test_cap_never_raises_the_scenario_rate(monkeypatch):
    monkeypatch.setattr(launcher, "host_rate_limit", lambda: (250.0, "2 CPU(s)"))
    assert launcher.host_rate(100.0, None) == 100.0
    assert launcher.host_rate(1000.0, None, quiet=True) == 250.0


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
