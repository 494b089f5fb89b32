"""What ``hil run`` plans: peer sessions the router only introduces (or clients), the commands it
prints, and the CAN options it checks before anything starts."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from hil import launcher
from hil.errors import HilError
from hil.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _plan(tmp_path, **kw):
    scen = load_scenario(ROOT / "scenarios" / "paper_case2.yaml")
    return launcher.plan(scen, scenario_arg="scenarios/paper_case2.yaml", overrides=[], out_dir=tmp_path,
                         can={"master": "virtual:m", "slave": "virtual:s"}, port=7447, t0_ns=1, duration=1.0,
                         rig="hil/default", verbose=False, **kw)


def _zenoh(argv: list[str]) -> tuple[str | None, list[str], list[str]]:
    mode = argv[argv.index("--mode") + 1] if "--mode" in argv else None
    listen = [argv[i + 1] for i, a in enumerate(argv) if a == "--listen"]
    connect = [argv[i + 1] for i, a in enumerate(argv) if a == "--connect"]
    return mode, listen, connect


def test_peers_listen_on_ports_of_their_own_and_meet_at_the_router(tmp_path):
    procs = {p.name: p.argv for p in _plan(tmp_path).processes}
    ports = []
    for name, argv in procs.items():
        mode, listen, connect = _zenoh(argv)
        if name == "router":
            assert listen == ["tcp/127.0.0.1:7447"] and mode is None
            continue
        assert mode == "peer" and connect == ["tcp/127.0.0.1:7447"], (name, argv)
        assert len(listen) == 1 and listen[0].startswith("tcp/127.0.0.1:"), (name, argv)
        ports.append(int(listen[0].rsplit(":", 1)[1]))
    assert len(ports) == 6 and len(set(ports)) == 6 and 7447 not in ports


def test_client_sessions_go_through_the_router(tmp_path):
    for p in _plan(tmp_path, sessions="client").processes:
        if p.name != "router":
            assert _zenoh(p.argv) == (None, [], ["tcp/127.0.0.1:7447"]), p.argv


def test_an_unknown_session_mode_is_refused(tmp_path):
    with pytest.raises(HilError, match="sessions: expected one of peer, client, found 'router'"):
        _plan(tmp_path, sessions="router")


def _hil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_print_commands_is_a_script_that_pastes_as_it_is(tmp_path):
    proc = _hil("run", "scenarios/paper_case2.yaml", "--netns", "always", "--print-commands")
    assert proc.returncode == 0, proc.stderr
    script = tmp_path / "stack.sh"
    script.write_text(proc.stdout)
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    lines = proc.stdout.splitlines()
    body = [line for line in lines if not line.startswith("#")]
    assert body[-1] == "wait"
    argvs = [shlex.split(line) for line in body[:-1]]
    assert [a[:2] for a in argvs] == [["hil", "router"], ["hil", "record"], ["hil", "relay"], ["hil", "device"],
                                      ["hil", "device"], ["hil", "slave"], ["hil", "master"]]
    assert all(a[-1] == "&" for a in argvs)
    # the namespace wrapper in the comment is one quoted command: its setup script stays one word
    wrapper = shlex.split(next(line for line in lines if "unshare" in line).lstrip("# "))
    assert wrapper[-2:] == ["sh", "stack.sh"] and wrapper[wrapper.index("-c") + 1].startswith("/")
    assert "ip link set lo up" in wrapper[wrapper.index("-c") + 1]


@pytest.mark.parametrize(("command", "option"), [
    (("run", "scenarios/paper_case2.yaml", "--print-commands", "--can-master", "vcan0"), "--can-master"),
    (("run", "scenarios/paper_case2.yaml", "--print-commands", "--can-slave", "udp_multicast:10.0.0.1"),
     "--can-slave"),
    (("record", "-o", "x.mcap", "--can-slave", "vcan1"), "--can-slave"),
])
def test_can_options_are_checked_where_they_are_parsed(command, option):
    proc = _hil(*command)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: {option}: expected a CAN bus such as"), proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("role", ["master", "slave"])
def test_a_node_checks_its_can_option_before_it_starts_anything(role, monkeypatch, capsys):
    import hil.node

    def must_not_start(*args, **kwargs):
        raise AssertionError("the node went on to start with a bad --can")

    monkeypatch.setattr(hil.node, "ZenohNode", must_not_start)
    monkeypatch.setattr(hil.node, "tune_process", must_not_start)
    assert hil.node.node_main(role, ["--scenario", "scenarios/paper_case2.yaml", "--can", "vcan0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --can: expected a CAN bus such as"), err
    assert "Traceback" not in err
