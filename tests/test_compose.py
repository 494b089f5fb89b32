"""docker-compose.yml without a Docker engine: schema, commands, and the stack run as processes.

* The compose files validate against the Compose Specification's JSON schema (the copy
  check-jsonschema ships as ``vendor.compose-spec``), before and after variable substitution.
* Every service's command is the process's own CLI (the same subcommands and options as
  ``hil run --print-commands``, accepted by that command's parser once the image's entrypoint
  has filled ``{t0_ns}`` and dropped the options left empty).
* The vcan override changes nothing but the network mode, the CAN buses and the router's
  listen address.
* ``python -m hil.compose up docker-compose.yml`` runs every service's command as a local
  process inside a private network namespace (service hostnames mapped to 127.0.0.1, volumes to
  folders), ends when the conductor does, stops the rest in reverse dependency order with SIGINT,
  and leaves a recording that ``summary_from_recording`` (and ``hil analyze``, where it exists)
  accepts.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hil import compose, netns
from tests.stackrun import NOT_UNSTABLE, assert_not_unstable

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
VCAN = ROOT / "docker-compose.vcan.yml"
PROCESSES = {
    "router": "router",
    "recorder": "record",
    "relay": "relay",
    "device-master": "device",
    "device-slave": "device",
    "slave": "slave",
    "master": "master",
}
EXPECTED = {  # as hil run records them (tests/test_e2e.py)
    "link/m2s/tx",
    "link/m2s/rx",
    "link/s2m/tx",
    "link/s2m/rx",
    "master/telemetry",
    "slave/telemetry",
    "relay/events",
    "master/timing",
    "slave/timing",
    "relay/timing",
    "device/master/timing",
    "device/slave/timing",
    "run/start",
    "can/master/raw",
    "can/slave/raw",
    "can/master/motor_command",
    "can/slave/motor_command",
    "can/master/motor_reply",
    "can/slave/motor_reply",
    "can/master/force",
    "can/slave/force",
}
NO_GAPS = ("link/m2s/tx", "link/s2m/tx", "master/telemetry", "slave/telemetry")
# services of a profile (off by default: docker compose --profile NAME)
PROFILED = {"live": "live"}  # the live view (hil live), profile "live"
DEFAULTS: dict[str, str] = {}  # an empty environment: every variable at its default


def project(*files: Path, env: dict[str, str] | None = None, profiles: tuple[str, ...] = ()) -> dict:
    """The merged files as ``docker compose --profile P ...`` runs them (default: no profile)."""
    out: dict = {}
    for f in files:
        out = compose.merge_compose(out, compose.load_compose(f, DEFAULTS if env is None else env))
    return compose.with_profiles(out, profiles)


# --- variable substitution and the entrypoint ---------------------------------------------------


@pytest.mark.parametrize(
    ("text", "env", "expected"),
    [
        ("${A:-x}", {}, "x"),
        ("${A:-x}", {"A": ""}, "x"),
        ("${A-x}", {"A": ""}, ""),
        ("${A-x}", {}, "x"),
        ("${A:-x}", {"A": "y"}, "y"),
        ("rate=${R-500}", {}, "rate=500"),
        ("$A/${B}", {"A": "1", "B": "2"}, "1/2"),
        ("$$A ${A:+set}", {"A": "v"}, "$A set"),
        ("${A:+set}", {"A": ""}, ""),
        ("${A+set}", {"A": ""}, "set"),
        ("${A:-${B:-deep}}", {}, "deep"),
        ("no vars", {}, "no vars"),
    ],
)
def test_interpolation_follows_the_compose_specification(text, env, expected):
    assert compose.interpolate(text, env) == expected


def test_interpolation_errors():
    with pytest.raises(compose.InterpolationError, match="A: needed"):
        compose.interpolate("${A:?needed}", {"A": ""})
    assert compose.interpolate("${A?x}", {"A": ""}) == ""
    with pytest.raises(compose.InterpolationError):
        compose.interpolate("${A", {})


def test_entrypoint_fills_t0_and_drops_empty_options():
    argv = [
        "hil",
        "device",
        "--set",
        "rate=500",
        "--set",
        "seed=",
        "--set",
        "",
        "--set",
        "a=1 b=2",
        "--duration",
        "",
        "--meta",
        "duration_s=",
        "--t0-ns",
        "{t0_ns}",
        "--no-rt",
        "-v",
    ]
    assert compose.expand_args(argv, t0=lambda: 123) == [
        "hil",
        "device",
        "--set",
        "rate=500",
        "--set",
        "a=1",
        "--set",
        "b=2",
        "--t0-ns",
        "123",
        "--no-rt",
        "-v",
    ]
    calls = []
    assert compose.expand_args(["hil", "router"], t0=lambda: calls.append(1)) == ["hil", "router"]
    assert not calls  # the t0 file is read only by commands that need it


def test_t0_file_round_trip(tmp_path):
    path = tmp_path / "t0_ns"
    assert not compose.t0_current(path)
    compose.write_t0(path, 10, 2**62)
    assert compose.read_t0(path, wait=0) == 10
    assert compose.t0_current(path)
    compose.write_t0(path, 10, 20)  # a run that ended long ago
    assert not compose.t0_current(path)


# --- the files ------------------------------------------------------------------------------------


def test_compose_files_validate_against_the_compose_spec(tmp_path):
    pytest.importorskip("check_jsonschema", reason="check-jsonschema (test extra) is not installed")
    files = [COMPOSE, VCAN]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "check_jsonschema",
            "--builtin-schema",
            "vendor.compose-spec",
            *map(str, files),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # and after substitution (what docker compose validates): defaults, every variable set
    env = {
        "HIL_SCENARIO": "scenarios/paper_case1.yaml",
        "HIL_DURATION": "5",
        "HIL_RATE": "",
        "HIL_FORWARD": "lan",
        "HIL_BACKWARD": "lan",
        "HIL_SEED": "3",
        "HIL_SET": "x=1 y=2",
        "HIL_STARTUP": "4",
        "HIL_RECORDING": "a.mcap",
        "HIL_UID": "1001",
        "HIL_GID": "1001",
    }
    docs = []
    for i, e in enumerate((DEFAULTS, env)):
        for f in files:
            out = tmp_path / f"{i}-{f.name}"
            out.write_text(yaml.safe_dump(compose.load_compose(f, e)))
            docs.append(str(out))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "check_jsonschema",
            "--builtin-schema",
            "vendor.compose-spec",
            *docs,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _expanded(cmd: list[str]) -> list[str]:
    return compose.expand_args(cmd, t0=lambda: 1_700_000_000_000_000_000)


def _parser(sub: str):
    if sub in ("master", "slave"):
        from hil.node import build_parser

        return build_parser(sub)
    module = {"record": "record"}.get(sub, sub)  # hil live: hil.cli.live
    return importlib.import_module(f"hil.cli.{module}").build()


def _flags(argv: list[str]) -> set[str]:
    return {a for a in argv if a.startswith("-") and not re.fullmatch(r"-\d.*", a)}


def test_profiles_select_services_as_docker_compose_does():
    base = {"services": {"a": {}, "b": {"profiles": ["live"]}, "c": {"profiles": ["x", "y"]}}}
    assert set(compose.with_profiles(base)["services"]) == {"a"}
    assert set(compose.with_profiles(base, ["live"])["services"]) == {"a", "b"}
    assert set(compose.with_profiles(base, ["y"])["services"]) == {"a", "c"}
    assert set(compose.with_profiles(base, ["*"])["services"]) == {"a", "b", "c"}
    # the live view is off by default, and the runner leaves it out unless asked
    assert set(project(COMPOSE)["services"]) == {*PROCESSES, "conductor"}
    whole = compose.load_compose(COMPOSE, DEFAULTS)
    for profiles, expected in (((), set()), (["live"], {"live"})):
        runner = compose.ComposeRunner(whole, project_dir=ROOT, state_dir=Path("/nonexistent"), profiles=profiles)
        assert set(runner.services) == {*PROCESSES, "conductor", *expected}


def test_every_service_runs_the_process_cli():
    services = project(COMPOSE, env={"HIL_DURATION": "40"}, profiles=tuple(PROFILED))["services"]
    assert set(PROCESSES) <= set(services)
    assert set(services) - set(PROCESSES) == {"conductor", *PROFILED}
    # compose's processes are clients of the router, as hil run's with --sessions client (its
    # default peers listen on ports of their own, which the compose network does not plan)
    launcher = subprocess.run(
        [sys.executable, "-m", "hil", "run", "scenarios/paper_case2.yaml", "--print-commands",
         "--sessions", "client", "--live"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert launcher.returncode == 0, launcher.stderr
    run_lines = [shlex.split(line) for line in launcher.stdout.splitlines() if line.startswith("hil ")]
    by_sub: dict[str, list[list[str]]] = {}
    for words in run_lines:
        by_sub.setdefault(words[1], []).append(words)
    assert sorted(w[1] for w in run_lines) == sorted([*PROCESSES.values(), *PROFILED.values()])
    for name, sub in {**PROCESSES, **PROFILED}.items():
        cmd = services[name]["command"]
        assert cmd[:2] == ["hil", sub], (name, cmd)
        argv = _expanded(cmd)
        _parser(sub).parse_args(argv[2:])  # SystemExit (a bad option) fails the test
        # the options hil run passes this process (values differ: endpoints, paths, t0)
        launched = (
            by_sub[sub][0]
            if sub != "device"
            else next(w for w in by_sub[sub] if w[w.index("--role") + 1] == name.split("-")[1])
        )
        # the relay under compose takes t0 from the conductor's run/start instead of --t0-ns
        # (it must be live before the conductor fixes t0)
        optional = {"--set"} | ({"--t0-ns"} if sub == "relay" else set())
        assert _flags(launched) - optional <= _flags(argv), (name, _flags(launched) - _flags(argv))
    conductor = _expanded(services["conductor"]["command"])
    assert conductor[:4] == ["python", "-m", "hil.compose", "conductor"]
    # the live view listens on the container's every address, published on the host's loopback only
    live = services["live"]
    assert _parser("live").parse_args(_expanded(live["command"])[2:]).host == "0.0.0.0"
    assert live["ports"] == ["127.0.0.1:8765:8765"] and live["profiles"] == ["live"]

    # the devices agree on the site buses with the nodes; the recorder opens no bus (the nodes
    # send their buses' frames in their observer batches)
    def opt(name, flag):
        argv = services[name]["command"]
        return argv[argv.index(flag) + 1]

    assert opt("device-master", "--can") == opt("master", "--can")
    assert opt("device-slave", "--can") == opt("slave", "--can")
    assert "--can-master" not in services["recorder"]["command"]
    assert opt("device-master", "--can") != opt("device-slave", "--can")
    assert {services[n]["environment"]["HIL_ALLOW_MULTICAST"] for n in services} == {"1"}


def test_variables_choose_scenario_profiles_duration_and_rate():
    env = {
        "HIL_SCENARIO": "scenarios/paper_case1.yaml",
        "HIL_DURATION": "5",
        "HIL_RATE": "1000",
        "HIL_FORWARD": "lan",
        "HIL_BACKWARD": "lan",
        "HIL_SET": "seed=7 master.controller.kp=2",
    }
    services = project(COMPOSE, env=env)["services"]
    relay = _expanded(services["relay"]["command"])
    args = _parser("relay").parse_args(relay[2:])
    assert args.scenario == "scenarios/paper_case1.yaml"
    assert args.overrides == [
        "rate=1000",
        "network.forward=lan",
        "network.backward=lan",
        "seed=7",
        "master.controller.kp=2",
    ]
    conductor = _expanded(services["conductor"]["command"])
    assert conductor[conductor.index("--duration") + 1] == "5"
    # defaults: the scenario's own profiles, duration and seed; the paper's 1 kHz
    services = project(COMPOSE)["services"]
    args = _parser("relay").parse_args(_expanded(services["relay"]["command"])[2:])
    assert args.scenario == "scenarios/paper_case2.yaml" and args.overrides == ["rate=1000"]
    assert "--duration" not in _expanded(services["conductor"]["command"])
    rec = _expanded(services["recorder"]["command"])
    assert rec[rec.index("-o") + 1] == "/runs/run.mcap"
    assert "./runs:/runs" in services["recorder"]["volumes"]


def dependency_levels(deps: dict[str, set[str]]) -> tuple[list[list[str]], list[list[str]]]:
    """(start levels, stop levels) of a ``depends_on`` graph, as Compose runs it: a service starts
    once everything it depends on has, and stops once everything depending on it has stopped."""
    start: list[list[str]] = []
    done: set[str] = set()
    while len(done) < len(deps):
        level = sorted(n for n in deps if n not in done and deps[n] <= done)
        assert level, f"a dependency cycle among {sorted(set(deps) - done)}"
        start.append(level)
        done |= set(level)
    stop: list[list[str]] = []
    remaining = set(deps)
    while remaining:
        level = sorted(n for n in remaining if not any(n in deps[m] for m in remaining if m != n))
        stop.append(level)
        remaining -= set(level)
    return start, stop


def compose_dependencies(*files: Path) -> dict[str, set[str]]:
    return compose_dependencies_of(project(*files))


def compose_dependencies_of(proj: dict) -> dict[str, set[str]]:
    return {n: set(s.get("depends_on", {})) for n, s in proj["services"].items()}


def test_dependency_levels_of_a_small_graph():
    deps = {"a": set(), "b": {"a"}, "c": {"a"}, "d": {"b", "c"}}
    assert dependency_levels(deps) == ([["a"], ["b", "c"], ["d"]], [["d"], ["b", "c"], ["a"]])


def test_start_and_stop_order_follow_hil_run():
    """The compose file's depends_on orders the processes as ``hil run`` does (launcher.STOP_ORDER:
    it stops them in that order, and they depend on each other in its reverse)."""
    from hil import launcher

    deps = compose_dependencies(COMPOSE)
    # the conductor does hil run's t0 and end; the live view is off by default (below)
    assert set(deps) == set(launcher.STOP_ORDER) - set(PROFILED) | {"conductor"}
    start, stop = dependency_levels(deps)
    start_level = {n: i for i, level in enumerate(start) for n in level}
    stop_level = {n: i for i, level in enumerate(stop) for n in level}
    stops = [stop_level[n] for n in launcher.STOP_ORDER if n in stop_level]
    assert stops == sorted(stops), stop
    # started in the reverse of that order (hil run launches its nodes before their devices, to
    # wait in their handshake while the devices start: the devices still come last in use)
    starts = [start_level[n] for n in reversed(launcher.STOP_ORDER) if n in start_level]
    assert starts == sorted(starts), start
    assert start[0] == ["router"] and stop[-1] == ["router"]
    first, devices = launcher.START_STAGES
    # hil run fixes t0 when it launches the devices, after the rest is up: the conductor's job
    for name in devices:
        assert start_level["conductor"] < start_level[name], start
    for name in set(first) - {"master", "slave", *PROFILED}:
        assert start_level[name] < start_level["conductor"], start
    # the live view waits for the router only, and nothing waits for it: an observer nobody needs
    # (compose stops it with the nodes, hil run with the recorder; either way nobody waits for it)
    with_live = compose_dependencies_of(project(COMPOSE, profiles=tuple(PROFILED)))
    assert with_live["live"] == {"router"}
    assert not any("live" in d for d in with_live.values())
    services = project(COMPOSE, profiles=tuple(PROFILED))["services"]
    assert {s["stop_signal"] for s in services.values()} == {"SIGINT"}
    for name, svc in services.items():
        assert svc["healthcheck"]["test"][:4] == ["CMD", "python", "-m", "hil.compose"], name


def test_health_checks_work_on_docker_engines_older_than_25():
    # Compose refuses healthcheck.start_interval on Engine < 25; no file may use it
    tls = ROOT / "deploy" / "compose" / "tls.yml"
    for files in ((COMPOSE,), (COMPOSE, VCAN), (COMPOSE, tls)):
        for name, svc in project(*files, profiles=tuple(PROFILED))["services"].items():
            assert "start_interval" not in svc.get("healthcheck", {}), (files, name)
    for f in (COMPOSE, VCAN, tls):  # not in an anchor either
        assert not re.search(r"^\s*start_interval\s*:", f.read_text(), re.M), f
    services = project(COMPOSE, profiles=tuple(PROFILED))["services"]
    waited = {
        dep
        for svc in services.values()
        for dep, cond in (svc.get("depends_on") or {}).items()
        if cond.get("condition") == "service_healthy"
    }
    assert waited == {"router", "recorder", "relay", "conductor"}
    startup = float(re.search(r"\$\{HIL_STARTUP:-(\d+)\}", COMPOSE.read_text()).group(1))
    for name, svc in services.items():
        hc = svc["healthcheck"]
        interval = compose.parse_duration(hc["interval"], 0.0)
        assert compose.parse_duration(hc["start_period"], 0.0) >= 60, name  # image start, pulls
        if name in waited:
            # without start_interval, Docker's first check comes `interval` after the start:
            # four waits in a row (router, recorder/relay, conductor, then the devices) must
            # leave the devices and nodes time to come up before t0 = conductor start + startup
            assert interval <= 3, name
            assert interval < startup / 2, name
        else:
            assert interval >= 30, name  # nobody waits for it: a Python process costs CPU


def test_vcan_override_changes_only_network_and_buses():
    base = project(COMPOSE, profiles=tuple(PROFILED))["services"]
    merged = project(COMPOSE, VCAN, profiles=tuple(PROFILED))["services"]
    swap = {
        "udp_multicast:239.74.0.1:43101": "socketcan:vcan0",
        "udp_multicast:239.74.0.2:43102": "socketcan:vcan1",
        "tcp/0.0.0.0:7447": "tcp/127.0.0.1:7447",
        "0.0.0.0": "127.0.0.1",  # the live view: the host's loopback, not every interface
    }
    for name, svc in merged.items():
        assert svc["network_mode"] == "host" and svc["extra_hosts"] == ["router:127.0.0.1"], name
        assert svc["command"] == [swap.get(a, a) for a in base[name]["command"]], name
        assert not any(a.startswith("udp_multicast") for a in svc["command"]), name
    assert (
        merged["master"]["command"][merged["master"]["command"].index("--can") + 1]
        == "socketcan:vcan0"
    )


def test_dockerfile_builds_the_package_for_an_unprivileged_user():
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\s*$", text, re.M)
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    image = compose.dockerfile_defaults(ROOT / "Dockerfile")
    assert image["entrypoint"] == ["python", "-m", "hil.compose", "exec", "--"]
    assert image["workdir"] == "/app"
    ignored = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    for src in re.findall(r"^COPY (.+) \S+$", text, re.M):
        for item in src.split():
            assert (ROOT / item).exists(), item
            assert not any(
                item == pat or item.startswith(pat.rstrip("/") + "/") for pat in ignored
            ), item
    # no link into site-packages and no copies of the shipped files: they are package data
    assert "ln -s" not in text and "site-packages" not in text
    assert not re.search(r"^COPY .*\b(scenarios|netem_profiles|devices)\b", text, re.M)
    from hil.netem import profile

    assert profile.PROFILE_DIR.is_relative_to(ROOT / "hil" / "data")


def _instructions(text: str) -> list[tuple[str, str]]:
    joined = re.sub(r"\\\n", " ", text)
    out = []
    for line in joined.splitlines():
        word, _, rest = line.strip().partition(" ")
        if word and not word.startswith("#"):
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_installs_the_dependencies_in_a_layer_of_their_own(tmp_path):
    steps = _instructions((ROOT / "Dockerfile").read_text())
    copies = [(i, rest) for i, (word, rest) in enumerate(steps) if word in ("COPY", "ADD")]
    runs = [(i, rest) for i, (word, rest) in enumerate(steps) if word == "RUN"]
    deps = next(i for i, rest in runs if "pip install -r" in rest)
    package = next(i for i, rest in runs if re.search(r"pip install --no-deps --no-build-isolation", rest))
    code = next(i for i, rest in copies if rest.split()[0] == "hil")
    # only pyproject.toml is copied before the dependency layer: an edit of hil/ keeps it cached
    assert [rest.split()[:-1] for i, rest in copies if i < deps] == [["pyproject.toml"]]
    assert deps < code < package
    assert "--no-deps" not in steps[deps][1]
    # the layer installs exactly pyproject's [project] dependencies: run its list-making code
    run = steps[deps][1]
    snippet = re.search(r"python -c '([^']+)'\s+(\S+) > (\S+)", run)
    assert snippet and snippet.group(2) == "/src/pyproject.toml", run
    listed = subprocess.run(
        [sys.executable, "-c", snippet.group(1), str(ROOT / "pyproject.toml")],
        capture_output=True, text=True, check=True,
    ).stdout.split("\n")
    import tomllib

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert [line for line in listed if line] == declared
    assert f"pip install -r {snippet.group(3)}" in run
    # and the build backend the package step needs without build isolation
    build = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    for req in build:
        name = re.split(r"[<>=!~ ]", req)[0]
        assert re.search(rf"[\s\"']{re.escape(name)}(\b|[<>=])", run), (req, run)


# --- the stack, run from the compose file -------------------------------------------------------


@pytest.mark.netns
@pytest.mark.skipif(
    not netns.available()[0], reason=f"no private network namespace: {netns.available()[1]}"
)
def test_compose_stack_runs_and_records(tmp_path):
    from hil.analysis.recorded import summary_from_recording
    from hil.launcher import host_rate
    from hil.recording import open_recording

    runs, state = tmp_path / "runs", tmp_path / "state"
    duration = 8
    # the compose wiring and recording, not the 1 kHz budget (tests/test_e2e.py and bench_run.py
    # hold that): 500 Hz keeps headroom on a slow hour, when at 1 kHz the recorder falls behind
    rate = host_rate(500.0, None, quiet=True)
    cmd = netns.wrap(
        [
            sys.executable,
            "-m",
            "hil.compose",
            "up",
            str(COMPOSE),
            "--env",
            f"HIL_DURATION={duration}",
            "--env",
            "HIL_STARTUP=10",  # the health checks' 3 s interval paces the start (no start_interval)
            "--env",
            "HIL_RECORDING=compose.mcap",
            "--env",
            f"HIL_RATE={rate:g}",
            "--bind",
            f"/runs={runs}",
            "--state-dir",
            str(state),
            "--exit-code-from",
            "conductor",
            "--json",
        ]
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    logs = "\n".join(
        f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted((state / "logs").glob("*.log"))
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + logs
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["exit_codes"] == {name: 0 for name in [*PROCESSES, "conductor"]}, logs
    deps = compose_dependencies(COMPOSE)
    order = result["start_order"]
    assert sorted(order) == sorted(deps)
    for name in order:  # each after what it depends on
        assert all(order.index(d) < order.index(name) for d in deps[name]), (name, order)
    assert result["stop_order"] == dependency_levels(deps)[1]
    conductor_log = (state / "logs" / "conductor.log").read_text()
    assert "published run/start" in conductor_log and "scenario over" in conductor_log
    assert not (
        state / "volumes" / "hil-run" / "t0_ns"
    ).exists()  # the conductor removes its t0 file

    rec = runs / "compose.mcap"
    with open_recording(rec) as r:
        assert not r.truncated
        assert set(r.topics()) >= EXPECTED, EXPECTED - set(r.topics())
        counts = json.loads(r.metadata()["hil.recorder"]["channels"])
        for topic in NO_GAPS:
            assert counts[topic]["seq_gaps"] == 0, (topic, counts[topic])
        assert r.count("master/telemetry") > 0.7 * rate * duration
    summary = summary_from_recording(rec)
    # the controller is stable; a host that could not hold the rig's budget makes the run
    # invalid (the rig check of the recording), never unstable
    assert_not_unstable(summary, invalid_ok=True)
    if summary["verdict"] != "invalid":
        assert summary["force_ratio"] == pytest.approx(0.336, rel=0.15)
    else:
        print("rig invalid (accepted here):", summary["rig"]["reasons"])
    if importlib.util.find_spec("hil.cli.analyze") is not None:  # hil analyze accepts it too
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "hil",
                "analyze",
                str(rec),
                "--json",
                "--no-figures",
                "--out",
                str(tmp_path / "report"),
            ],
            capture_output=True,
            text=True,
            timeout=180,
            cwd=tmp_path,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        assert json.loads(out.stdout)["verdict"] in NOT_UNSTABLE
