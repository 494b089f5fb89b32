"""``hil netem show|sample|list``: output, JSON, and error reporting (exit 2, no traceback)."""

from __future__ import annotations

import json
import shlex

import pytest

from hil.cli import main as hil_main
from hil.cli.netem import main
from hil.netem import PROFILE_DIR


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_show_text(capsys):
    rc, out, err = run(capsys, "show", "lan")
    assert rc == 0 and not err
    assert f"profile    lan  ({PROFILE_DIR / 'lan.yaml'})" in out
    assert "delay      mean 100 us, jitter 20 us, distribution normal, correlation 0 %" in out
    assert "tc: tc qdisc add dev eth0 root netem delay 100us 20us distribution normal seed 3" in out
    assert "netem cannot express:" in out and "direction:" in out


def test_show_schedule_and_loss_details(capsys):
    rc, out, _ = run(capsys, "show", str(PROFILE_DIR / "mobile_bursty.yaml"), "--dev", "wwan0")
    assert rc == 0
    assert "stationary loss 2.293 %" in out and "mean bad-state sojourn 50 packets" in out
    assert "tc qdisc add dev wwan0 root netem" in out
    rc, out, _ = run(capsys, "show", "outage_2s")
    assert "schedule[0] from 5 s" in out and "loss       random 100 %" in out
    assert "schedule[1] from 7 s" in out


def test_show_json(capsys):
    rc, out, _ = run(capsys, "show", "paper_case2_forward", "--json", "--dev", "veth0")
    assert rc == 0
    data = json.loads(out)
    assert data["file"] == str(PROFILE_DIR / "paper_case2_forward.yaml")
    assert data["profile"]["delay"]["mean"] == pytest.approx(0.12)
    assert data["profile"]["correlation_model"] == "ar1"
    assert data["tc"] == ("tc qdisc add dev veth0 root netem delay 120ms 15ms distribution normal "
                          "rate 100mbit seed 1201")
    assert any(u.startswith("correlation_model ar1") for u in data["unsupported"])
    assert isinstance(data["caveats"], list)


def test_no_seed_prints_a_line_older_iproute2_accepts(capsys):
    # iproute2 before 6.6 (Debian 12's 6.1) stops at `seed`: --no-seed leaves exactly it out
    rc, out, err = run(capsys, "show", "paper_case2_forward", "--no-seed")
    assert rc == 0 and not err
    tc = [line for line in out.splitlines() if line.startswith("tc: ")]
    assert tc == ["tc: tc qdisc add dev eth0 root netem delay 120ms 15ms distribution normal "
                  "rate 100mbit"]
    rc, out, _ = run(capsys, "show", "paper_case2_forward", "--no-seed", "--json", "--dev", "veth0")
    assert json.loads(out)["tc"] == ("tc qdisc add dev veth0 root netem delay 120ms 15ms "
                                     "distribution normal rate 100mbit")
    # without --no-seed the line keeps the seed, and the notes say which tc takes it
    rc, out, _ = run(capsys, "show", "paper_case2_forward")
    assert "rate 100mbit seed 1201\n" in out
    seed_note = next(line for line in out.splitlines() if line.startswith("  - seed:"))
    assert "iproute2 6.6.0" in seed_note and "--no-seed" in seed_note
    # the rest of the output does not change
    rc, with_seed, _ = run(capsys, "show", "lan", "--dev", "lo")
    rc, without, _ = run(capsys, "show", "lan", "--dev", "lo", "--no-seed")
    assert with_seed.replace(" seed 3\n", "\n", 1) == without


@pytest.mark.parametrize("dev", ["a b", "eth0; rm -rf x", "$(id)", "eth0'", "", ".", "..", "sixteen_chars_ok"])
def test_a_dev_the_tc_line_cannot_carry_is_bad_input(capsys, dev):
    # the tc line is pasted into a shell: a device name with a blank, a quote or a `;` would run
    # something else, one of 16 characters is not an interface name
    for argv in (["show", "lan", "--dev", dev], ["show", "lan", "--dev", dev, "--json"]):
        rc, out, err = run(capsys, *argv)
        assert rc == 2 and out == ""
        assert err.splitlines() == [f"error: --dev: expected an interface name of at most 15 letters, digits, "
                                    f"'_', '-' or '.', found {dev!r}"]


@pytest.mark.parametrize("dev", ["eth0", "enp0s31f6", "eth0.100", "br-1a2b3c4d5e6f", "wlan_0"])
def test_the_tc_line_pastes_into_a_shell_as_it_is(capsys, dev):
    rc, out, _ = run(capsys, "show", "paper_case2_forward", "--dev", dev, "--json")
    assert rc == 0
    tc = json.loads(out)["tc"]
    assert shlex.split(tc) == tc.split() == ["tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "120ms",
                                             "15ms", "distribution", "normal", "rate", "100mbit", "seed", "1201"]


def test_vcan_setup_checks_its_names_with_the_same_rule(capsys):
    assert hil_main(["vcan-setup", "--channels", "vcan0", "can 1"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "error: --channels: expected an interface name of at most 15 letters, digits, '_', '-' or '.', "
        "found 'can 1'"]
    assert hil_main(["vcan-setup", "--channels", "vcan7"]) == 0
    out = capsys.readouterr().out
    assert "ip link add dev vcan7 type vcan" in out and "vcan0" not in out


def test_a_profile_without_seed_has_no_seed_anywhere(capsys, tmp_path):
    path = tmp_path / "unseeded.yaml"
    path.write_text("delay: {mean: 10ms}\n")
    rc, out, _ = run(capsys, "show", str(path))
    assert rc == 0
    assert "tc: tc qdisc add dev eth0 root netem delay 10ms\n" in out
    assert "seed       derived from name" in out and "  - seed:" not in out


def test_no_seed_help_names_the_iproute2_version(capsys):
    rc, out, _ = run(capsys, "show", "--help")
    assert rc == 0
    text = " ".join(out.split())
    assert "--no-seed" in text and "only iproute2 6.6.0 and newer take `seed`" in text


def test_dispatch_through_hil(capsys):
    assert hil_main(["netem", "show", "zero"]) == 0
    assert "tc qdisc add dev eth0 root netem seed 1" in capsys.readouterr().out


def test_sample_json_fixed(capsys):
    rc, out, _ = run(capsys, "sample", "fixed_50ms", "-n", "5000", "--json")
    assert rc == 0
    st = json.loads(out)
    assert st["packets"] == 5000 and st["delivered"] == 5000 and st["rate_hz"] == 1000
    assert st["delay_mean_ms"] == 50.0 and st["delay_std_ms"] == 0.0
    assert st["delay_p99_ms"] == 50.0
    assert st["loss_percent"] == 0.0 and st["duplicate_percent"] == 0.0
    assert st["reorder_percent"] == 0.0


def test_sample_outage(capsys):
    # 10 s at 1 kHz; the outage drops 5.000-6.999 s: 2000 packets in one burst
    rc, out, _ = run(capsys, "sample", "outage_2s", "-n", "10000", "--json")
    st = json.loads(out)
    assert rc == 0 and st["loss_percent"] == 20.0 and st["mean_loss_burst"] == 2000.0


def test_sample_rate_option_and_text(capsys):
    # at 100 Hz the same 10 s are 1000 packets, 200 of them in the outage
    rc, out, _ = run(capsys, "sample", "outage_2s", "-n", "1000", "--rate", "100")
    assert rc == 0
    assert "loss        20.0000 % of packets, mean burst 200.000 packets" in out
    assert "delay       mean 20.0000 ms, std 0.0000 ms" in out


def test_sample_jitter_reorders(capsys, tmp_path):
    path = tmp_path / "j.yaml"
    path.write_text("delay: {mean: 50ms, jitter: 10ms}\nduplicate: {percent: 10%}\n")
    rc, out, _ = run(capsys, "sample", str(path), "-n", "20000", "--json", "--seed", "3")
    st = json.loads(out)
    assert rc == 0 and st["seed"] == 3
    assert st["reorder_percent"] > 50
    assert st["duplicate_percent"] == pytest.approx(10, abs=5 * (0.09 / 20000) ** 0.5 * 100)


def test_list(capsys):
    rc, out, _ = run(capsys, "list")
    assert rc == 0
    names = [line.split()[0] for line in out.splitlines()]
    assert "lan" in names and "paper_case1_forward" in names
    rc, out, _ = run(capsys, "list", "--json")
    assert {r["name"] for r in json.loads(out)} >= {"zero", "spike"}


@pytest.mark.parametrize(("text", "expected"), [
    ("delay: {mean: -1ms}\n", "delay.mean: expected a finite, non-negative duration, found '-1ms'"),
    ("delay: 1ms\nloss: {model: markov}\n", "loss.model: expected one of random"),
    ("delay: 1ms\nlimitt: 5\n", "limitt: unknown field"),
    ("delay: {mean: 1ms\n", "invalid YAML"),
])
def test_bad_profile_is_an_error_not_a_traceback(capsys, tmp_path, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    for action in ("show", "sample"):
        rc, out, err = run(capsys, action, str(path))
        assert rc == 2 and not out
        assert err.startswith(f"error: {path}: ")
        assert expected in err
        assert "Traceback" not in err


def test_usage_errors(capsys):
    rc, _, err = run(capsys, "show", "no_such_profile_anywhere")
    assert rc == 2 and err.startswith("error: profile: expected a profile file or a profile name, "
                                      "found 'no_such_profile_anywhere' (tried ")
    rc, _, err = run(capsys, "sample", "lan", "-n", "0")
    assert rc == 2 and "error: --packets: expected a positive number of packets, found 0" in err
    rc, _, err = run(capsys, "sample", "lan", "--rate", "-5")
    assert rc == 2 and "--rate" in err
    rc, _, err = run(capsys, "frobnicate")
    assert rc == 2 and "invalid choice" in err
    rc, _, _ = run(capsys)
    assert rc == 2
    assert run(capsys, "show", "lan", "--debug")[0] == 0
