"""The report of ``hil analyze``: its order, provenance, vector figures, the renamed ratios, the
passivity tolerance, the verdict box and the condition plots (issue 12, item 3)."""

from __future__ import annotations

import json
import math
import platform
import re
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import yaml

import hil
from hil.analysis.metrics import analyze
from hil.analysis.passivity import REL_TOL, headline, passivity_observer
from hil.analysis.report import verdict_blocks, write_report
from hil.analysis.summary import upgrade_summary
from hil.cli.analyze import main
from hil.simulation import run_simulation
from tests.analysis_synth import ROOT, scenario, write_recording

DURATION = 20.0  # the step at 1 s settles (2 %) by 8.6 s: the steady-state window (t > 16.2 s) is settled
K_P = 0.2  # scenarios/paper_case2.yaml
SLAVE_LOOP_DC = 20 / 26.886  # x_s / (K_p x_m) at DC, derived by hand in tests/test_analysis_golden.py


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    path = d / "c2.mcap"
    run_simulation(scenario([f"duration={DURATION:g}s"]), output=path)
    an = analyze(path)
    files = write_report(an, d / "out")
    return an, files


def test_html_leads_with_the_verdict_then_tracking_conditions_provenance(report):
    _, files = report
    html = files.html.read_text()
    marks = [
        'class="verdict ok"',
        "Verdict: STABLE",
        "position_tracking.png",
        "force_tracking.png",
        "stability_conditions.png",
        "<h2>Provenance</h2>",
        "<h2>Key metrics</h2>",
        "<h2>Network and delay estimation</h2>",
    ]
    where = [html.find(m) for m in marks]
    assert -1 not in where, dict(zip(marks, where, strict=True))
    assert where == sorted(where), dict(zip(marks, where, strict=True))
    assert html.count('src="data:image/png;base64,') == len(files.figures)  # each figure once
    assert "Other figures" not in html  # every figure of a plain run sits beside its table
    # each tracking figure sits in one box with its own table, and the conditions with theirs
    for figure, table in (
        ("position_tracking.png", "position tracking: x_s / (K_p x_m(t - T_ms))"),
        ("force_tracking.png", "force tracking: F_r / F_h"),
        ("stability_conditions.png", "<th>condition</th>"),
    ):
        boxes = [chunk for chunk in html.split('<div class="pair')[1:] if figure in chunk]
        assert len(boxes) == 1 and table in boxes[0], figure


def test_provenance_names_what_produced_the_recording(report):
    an, files = report
    p = json.loads(files.metrics.read_text())["provenance"]
    forward = yaml.safe_load((ROOT / "netem_profiles" / "paper_case2_forward.yaml").read_text())
    backward = yaml.safe_load((ROOT / "netem_profiles" / "paper_case2_backward.yaml").read_text())
    scen = yaml.safe_load((ROOT / "scenarios" / "paper_case2.yaml").read_text())
    assert p["scenario"] == "paper_case2"
    assert p["overrides"] == [f"duration={DURATION:g}s"] and p["analysis_overrides"] == []
    assert p["seeds"] == {"scenario": scen["seed"], "forward_profile": forward["seed"],
                          "backward_profile": backward["seed"]}
    assert p["hil_version"] == hil.__version__ == p["analysed_with"]
    assert p["command"] == " ".join(sys.argv)  # the simulator ran in this process
    assert p["host"] == platform.node()
    assert p["rate_hz"] == 1000.0 and p["duration_s"] == DURATION
    md = files.markdown.read_text()
    provenance = md[md.index("## Provenance"):md.index("## Details")]
    for text in (f"duration={DURATION:g}s", f"forward profile {forward['seed']}", platform.node(), "1000 Hz"):
        assert text in provenance, text


@pytest.mark.parametrize("fmt", ["svg", "pdf"])
def test_every_figure_is_also_written_as_a_vector_file(tmp_path, fmt):
    t = np.arange(0.0, 3.0, 1e-3)
    f_h = np.where(t >= 0.5, 1.0, 0.0)
    path = write_recording(tmp_path / "short.mcap", scen=scenario(["duration=3s"]), t=t,
                           master={"f_h": f_h, "f_r": 0.3 * f_h, "u_m": 0.3 * f_h})
    files = write_report(analyze(path, stability=False), tmp_path / "out", formats=(fmt,))
    data = json.loads(files.metrics.read_text())
    assert "force_tracking.png" in data["figures"]  # no slave telemetry here: no position figure
    for png in files.figures:
        vec = png.with_suffix(f".{fmt}")
        if fmt == "svg":
            assert ET.parse(vec).getroot().tag.endswith("svg"), vec
        else:
            assert vec.read_bytes()[:5] == b"%PDF-", vec
        assert {png.name, vec.name} <= set(data["figure_files"])
        assert not png.with_suffix(".pdf" if fmt == "svg" else ".svg").exists()


def test_png_only_by_default(report):
    _, files = report
    assert files.figures and not list(files.directory.glob("*.svg")) and not list(files.directory.glob("*.pdf"))


def test_the_two_position_ratios_have_distinct_names(report):
    an, files = report
    m = json.loads(files.metrics.read_text())
    assert "position_ratio" not in m["summary"]
    tr = m["transparency"]
    assert tr["position_tracking_ratio"] == tr["position"]["steady_state_ratio"]
    assert tr["position_tracking_ratio"] == pytest.approx(SLAVE_LOOP_DC, abs=1e-3)
    # x_s / x_m at rest: the tracking ratio times K_p (the delay shift is moot once x_m is constant)
    assert m["summary"]["position_ratio_unscaled"] == pytest.approx(K_P * SLAVE_LOOP_DC, abs=2e-4)
    md = files.markdown.read_text()
    assert "position_ratio_unscaled" in md and "x_s / (K_p x_m(t - T_ms))" in md


def test_old_summaries_are_read_with_the_new_name():
    assert upgrade_summary({"verdict": "stable", "position_ratio": 0.149}) == {
        "verdict": "stable", "position_ratio_unscaled": 0.149}
    both = {"position_ratio": 1.0, "position_ratio_unscaled": 0.5}
    assert upgrade_summary(both) == {"position_ratio_unscaled": 0.5}
    assert both == {"position_ratio": 1.0, "position_ratio_unscaled": 0.5}  # not changed


def test_markdown_table_headers_escape_the_pipe(report):
    _, files = report
    md = files.markdown.read_text()
    header = next(line for line in md.splitlines() if line.startswith("| estimator |"))
    assert "p99 \\|error\\|" in header and "max \\|error\\|" in header
    # GitHub splits a row at every unescaped |: the header has as many cells as its separator row
    lines = md.splitlines()
    sep = lines[lines.index(header) + 1]
    assert len(re.split(r"(?<!\\)\|", header)) == len(sep.split("|"))


def _constant_flow_channel(fraction: float):
    """Constant master velocity A and contact force F; the channel's F_r falls short of K_f F by
    b A, so it generates b A^2 per second while (K_f F - b A) A flows in: b A / (K_f F - b A) of it."""
    k_p, k_f, a, f = 0.2, 4.0, 0.5, 1.0
    b = fraction * k_f * f / (a * (1 + fraction))  # solves b A / (K_f F - b A) = fraction
    t = np.arange(0.0, 10.0, 1e-3)
    ones = np.ones_like(t)
    p = passivity_observer(t, (k_f * f - b * a) * ones, a * ones, f * ones, k_p * a * ones, k_p=k_p, k_f=k_f)
    return p, b * a * a * 10.0, (k_f * f - b * a) * a * 10.0


def test_a_numerical_residue_is_within_the_passivity_tolerance():
    p, generated, flowed = _constant_flow_channel(0.001)
    d = {"available": True, **p.to_dict()}
    assert d["generated_energy_j"] == pytest.approx(generated, rel=1e-6)
    assert d["abs_power_in_integral_j"] == pytest.approx(flowed, rel=1e-6)
    assert d["generated_fraction"] == pytest.approx(0.001, rel=1e-6)
    assert d["passive"] and d["tolerance_fraction"] == REL_TOL == 0.01
    assert headline(d) == (f"generated {generated:.3g} J, 0.1 % of the {flowed:.3g} J that passed the master "
                           "port (tolerance 1 %): passive (within the tolerance)")


def test_energy_beyond_the_tolerance_is_not_passive():
    p, generated, flowed = _constant_flow_channel(0.05)
    d = {"available": True, **p.to_dict()}
    assert not d["passive"]
    assert headline(d).endswith(f"5 % of the {flowed:.3g} J that passed the master port (tolerance 1 %): not passive")


def test_the_headline_scale_is_the_energy_through_the_master_port_either_way():
    """The master port gives out 0.5 W for 10 s (F_r v_m < 0, as in an unstable run) and the slave
    port nothing: the net "in" is -5 J, the channel generated 5 J, all of the 5 J that passed."""
    t = np.arange(0.0, 10.0, 1e-3)
    ones = np.ones_like(t)
    p = passivity_observer(t, -1.0 * ones, 0.5 * ones, 0.0 * ones, 0.1 * ones, k_p=0.2, k_f=4.0)
    d = {"available": True, **p.to_dict()}
    assert d["energy_in_j"] == pytest.approx(-5.0, rel=1e-9) and d["abs_power_in_integral_j"] == pytest.approx(5.0)
    assert headline(d) == "generated 5 J, 100 % of the 5 J that passed the master port (tolerance 1 %): not passive"


def test_case2_headline_states_the_generated_energy(report):
    an, _ = report
    pas = an.metrics["stability"]["passivity"]
    # docs/analysis.md: case II generates ~0.013 J, about 15 % of what flows in: not passive
    assert 0.10 < pas["generated_fraction"] < 0.20 and not pas["passive"]
    assert headline(pas).endswith("(tolerance 1 %): not passive")


def test_the_verdict_box_renders_any_verdict_the_logic_gives():
    blocks = verdict_blocks({"available": True, "verdict": "inconclusive", "reason": "too short",
                             "growth_rate": 0.01, "confidence": "low", "decided_after_s": 60.0, "signals": []})
    assert blocks[0][:2] == ("verdict", "warn")
    inner = blocks[0][2]
    assert inner[0] == ("p", "**Verdict: INCONCLUSIVE**: too short")
    rows = dict(map(tuple, inner[1][2]))
    assert rows["confidence"] == "low" and rows["decided after s"] == "60"
    assert rows["envelope growth rate (worst signal)"] == "0.01 1/s"
    assert verdict_blocks({"available": True, "verdict": "unstable", "reason": "r"})[0][1] == "bad"
    assert verdict_blocks({"available": True, "verdict": "odd", "reason": "r"})[0][2][0][1].startswith(
        "**Verdict: ODD**")


def test_condition_plot_shows_the_band_that_matters_up_to_nyquist(report):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.stability.plotting import draw_conditions, nyquist_w

    an, _ = report
    conds = [c for c in an.stability.conditions if c.scaling == "scenario"]
    fig, ax = plt.subplots()
    draw_conditions(ax, conds, w_end=nyquist_w(1000.0))
    lo, hi = ax.get_ylim()
    assert ax.get_xlim()[1] == pytest.approx(math.pi * 1000.0)  # the loop's Nyquist frequency
    peak = conds[0].peak_db
    assert -8.5 < peak < -7.5  # issue 12: case II's |N/D| peaks near -8 dB against -6 dB
    assert lo == pytest.approx(peak - 24.0) and hi == pytest.approx(0.0 + 4.0)  # not down to -160 dB
    for c in conds:  # thresholds inside the frame, not on it
        assert lo + 1 < c.threshold_db < hi - 1
    marker = [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert len(marker) == 1 and marker[0].get_ydata()[0] == pytest.approx(peak)
    assert f"peak {peak:.2f} dB" in marker[0].get_label()
    assert not marker[0].get_clip_on()  # a DC peak on the frame's edge stays whole
    # the gap to the nearest threshold ((28), -6.02 dB) as one segment at the peak, no arrowheads
    # (on a 1-2 dB gap they overlapped into a blot)
    nearest = min(c.threshold_db for c in conds if abs(c.threshold_db - peak) < 3)
    gaps = [ln for ln in ax.lines if len(ln.get_xdata()) == 2 and ln.get_xdata()[0] == ln.get_xdata()[1]]
    assert len(gaps) == 1
    assert list(gaps[0].get_xdata()) == [conds[0].peak_w] * 2
    assert list(gaps[0].get_ydata()) == pytest.approx([peak, nearest], abs=1e-12)
    assert nearest == pytest.approx(-6.02, abs=0.01)
    assert not [t for t in ax.texts if getattr(t, "arrow_patch", None) is not None]
    plt.close(fig)


def test_the_phase_panel_reads_the_delay_margin_of_direct():
    from hil.stability import analyze_stability
    from hil.stability.plotting import crossover

    rep = analyze_stability(scenario(["master.controller.type=direct", "master.controller.kp=5"]))
    c = rep.condition("small_gain")
    assert c.phase_deg is not None and not c.passed
    w_c, phase = crossover(c)
    # the delay margin PM / w_c from the plotted phase against hil.stability's own sweep
    assert w_c == pytest.approx(rep.delay_margin_w, rel=1e-3)
    assert math.radians(180.0 + phase) / w_c == pytest.approx(rep.delay_margin, rel=1e-2)
    assert analyze_stability(scenario()).condition("28").phase_deg is None  # |N/D| < 1/2 needs no phase


def test_cli_format_option(report, tmp_path, capsys):
    an, files = report
    rec = an.run.path
    assert main([str(rec), "--out", str(tmp_path / "bad"), "--format", "png,gif", "--no-stability"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --format png,gif:") and "gif" in err and "Traceback" not in err


def test_figures_not_placed_beside_a_table_come_last_under_their_heading(tmp_path):
    from hil.analysis.render import to_html, to_markdown

    a, b = tmp_path / "a.png", tmp_path / "b.png"
    a.write_bytes(b"A")
    b.write_bytes(b"B")
    wide = ("table", [f"c{i}" for i in range(6)], [[str(i) for i in range(6)]])
    blocks = [("figure", "a.png", [("table", ["h|1"], [["1"]])]), ("figure", "a.png", [wide]),
              ("figures", "Other figures")]
    html = to_html(blocks, [a, b], title="t")
    assert html.count("data:image/png;base64,QQ==") == 2  # b"A", beside each table
    assert html.index("<h2>Other figures</h2>") < html.index("data:image/png;base64,Qg==")  # b"B" last
    assert '<div class="pair below">' in html  # six columns do not fit beside a figure
    assert "Other figures" not in to_html(blocks, [a], title="t")
    md = to_markdown(blocks, [a])
    assert "| h\\|1 |" in md and "Other figures" not in md and md.index("| h\\|1 |") < md.index("](a.png)")


# --- what a reader stumbled on ------------------------------------------------------------------


def _drawn(monkeypatch, draw, an, tmp_path):
    """The figure ``draw`` makes, kept open instead of saved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.analysis import figures

    kept = []
    monkeypatch.setattr(figures, "_save", lambda fig, plt_, path: kept.append(fig) or path)
    draw(an, tmp_path, plt)
    assert len(kept) == 1
    return kept[0]


def test_the_estimate_in_use_is_drawn_on_top(report, monkeypatch, tmp_path):
    """Case II in the simulator: the oracle equals the truth; drawn after the echo estimate the
    controller uses, it hid it. The one in use is on top in both panels, and says so."""
    from hil.analysis.figures import estimators_figure

    an, _ = report
    fig = _drawn(monkeypatch, estimators_figure, an, tmp_path)
    for ax in fig.axes:
        lines = {ln.get_label(): ln for ln in ax.lines}
        assert {"echo (used)", "oracle"} <= set(lines) and "echo" not in lines
        top = lines.pop("echo (used)").get_zorder()
        assert all(top > ln.get_zorder() for ln in lines.values())


def test_the_envelope_legend_names_the_test_that_decided(report, monkeypatch, tmp_path):
    """A chatter or a limit cycle is unstable at a growth rate near 0: the legend says which test
    decided, as the verdict box does."""
    from hil.analysis.figures import envelope_figure

    an, _ = report
    fig = _drawn(monkeypatch, envelope_figure, an, tmp_path)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert [s.test for s in an.verdict.signals] == ["settled", "settled"]
    assert len(labels) == 2 and all(lb.endswith("(STABLE: settled)") for lb in labels), labels


def test_the_estimator_table_has_one_row_per_estimator_with_values():
    from hil.analysis.network import estimator_rows

    def e(bias, count=100):
        return {"count": count, "coverage": count / 100, "bias_s": bias, "rms_s": 0.002, "p99_abs_s": 0.005,
                "max_abs_s": 0.01}

    nan = float("nan")
    est = {"used": "echo", "estimators": {"used": e(0.001), "echo": e(0.001), "fir": e(0.014),
                                          "oracle": {**e(nan, 0), "coverage": 0.0}}}
    assert [r[0] for r in estimator_rows(est)] == ["echo (used)", "fir"]  # no copy, no empty oracle (HIL)
    assert estimator_rows(est)[0][1:] == ["1 ms", "2 ms", "5 ms", "10 ms", "1"]
    est["estimators"]["used"] = e(0.003)  # the controller used something else: both shown
    assert [r[0] for r in estimator_rows(est)] == ["used", "echo (used)", "fir"]


def test_step_rows_print_a_residue_as_0_and_an_unsettled_ratio_as_such(report):
    from hil.analysis.formatting import num, percent
    from hil.analysis.transparency import ratio_text, step_text

    assert (percent(2.74e-07), percent(226.04), percent(0.05), percent(None)) == ("0 %", "226 %", "0.05 %", "n/a")
    an, files = report
    pos = an.metrics["transparency"]["position"]
    assert 0 < pos["overshoot_pct"] < 0.01  # still creeping to its final value: a residue
    assert step_text(pos).endswith(" / 0 %") and ratio_text(pos) == num(pos["steady_state_ratio"])  # settled
    html = files.html.read_text()
    assert "e-07 %" not in html and "e-06 %" not in html
    # an oscillating run (the limit cycle of a direct controller) has no steady state to take a ratio of
    swinging = {"steady_state_ratio": 0.8007, "steps": [{"settling_time_s": None}]}
    assert ratio_text(swinging) == "0.8007 (not settled)"
    assert ratio_text({**swinging, "steps": [{"settling_time_s": float("nan")}]}) == "0.8007 (not settled)"


def test_the_condition_table_states_levels_as_the_plot_does(report):
    _, files = report
    md = files.markdown.read_text()
    rows = [line for line in md.splitlines() if line.startswith("| (35) |") or line.startswith("| (28) |")]
    assert len(rows) == 4
    assert all("| -6.02 dB |" in r for r in rows if r.startswith("| (28)")), rows
    assert all("| 0.00 dB |" in r for r in rows if r.startswith("| (35)")), rows


def test_a_hil_run_names_the_command_it_recorded_as_the_recorder_s():
    from hil.analysis.origin import report_blocks

    def label(source, command):
        rows = report_blocks({"provenance": {"source": source, "command": command}})[1][2]
        return next(r[0] for r in rows if r[0].startswith("command"))

    rec = "/x/.venv/bin/hil record -o runs/a/run.mcap --scenario s.yaml --set rate=500"
    assert label("hil run", rec).startswith("command (the recorder's, started by hil run")
    assert label("hil record", rec) == "command"  # a recorder started by hand: the user's command
    assert label("sim", ".venv/bin/hil sim s.yaml -o r.mcap") == "command"
