"""The report of ``hil analyze``: ``metrics.json``, ``report.md``, a self-contained ``report.html``.

The report leads with the verdict (its evidence and confidence, as the verdict logic gives them,
rendered by :func:`verdict_blocks` alone) and what limits the analysis (truncation, missing
channels); then the two tracking figures and the stability conditions, each figure beside its
own table; the provenance (what produced the recording); then the details: key metrics,
passivity and frequency response, network and delay estimation, timing and CAN, each with its
figures. ``report.html`` embeds every image as a base64 ``data:`` URI and uses no external
resource, so it can be mailed or archived alone.

The report is built as blocks (:func:`build`) that :mod:`hil.analysis.render` renders
(the kinds of block are listed there).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.analysis import network, origin, passivity, scheme, timing, transparency
from hil.analysis.formatting import ms, num
from hil.analysis.render import to_html, to_markdown

__all__ = ["VERDICT_LOOK", "ReportFiles", "build", "ms", "num", "verdict_blocks", "write_report"]

log = logging.getLogger(__name__)

@dataclass
class ReportFiles:
    """Paths written by :func:`write_report`."""

    directory: Path
    metrics: Path
    markdown: Path
    html: Path
    figures: list[Path]


def write_report(
    an: Any,
    directory: str | Path,
    *,
    figures: bool = True,
    stability_plots: bool = False,
    formats: tuple[str, ...] | list[str] = (),
) -> ReportFiles:
    """Write ``metrics.json``, the figures, ``report.md`` and ``report.html`` into ``directory``.

    Parameters
    ----------
    an : Analysis
        What :func:`hil.analysis.metrics.analyze` returned.
    directory : str or Path
        The report directory (created if needed).
    figures : bool
        Draw the figures (the report has none without).
    stability_plots : bool
        Add :meth:`hil.stability.StabilityReport.plot`'s per-condition plots and
        ``nyquist.png`` (what ``hil stability --plot`` writes) to the combined
        ``stability_conditions.png``.
    formats : sequence of str
        Also write each figure as ``svg`` and/or ``pdf`` beside its PNG (``hil analyze
        --format``); ``metrics.json``'s ``figure_files`` lists every file.

    Returns
    -------
    ReportFiles
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    paths = an.plot(d, stability_plots=stability_plots, formats=tuple(formats)) if figures else []
    an.metrics.setdefault("elapsed_s", {})["figures"] = time.perf_counter() - started
    an.metrics["figures"] = [p.name for p in paths]
    extra = [f for f in dict.fromkeys(formats) if f != "png"]
    an.metrics["figure_files"] = [q.name for p in paths for q in (p, *(p.with_suffix(f".{f}") for f in extra))
                                  if q.is_file()]
    data = an.to_dict()
    metrics = d / "metrics.json"
    metrics.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    blocks = build(data)
    md = d / "report.md"
    md.write_text(to_markdown(blocks, paths))
    page = d / "report.html"
    page.write_text(to_html(blocks, paths, title=blocks[0][1] if blocks else "hil analyze"))
    return ReportFiles(d, metrics, md, page, paths)


# --- content -----------------------------------------------------------------------------------


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def build(m: dict[str, Any]) -> list[tuple]:
    """The report as blocks (the module notes list the kinds), in the report's order."""
    rec = m["recording"]
    scen = m.get("scenario") or {}
    name = scen.get("name") or Path(rec["path"]).stem
    b: list[tuple] = [("h", f"hil analyze: {name} ({rec['source']})")]
    b += verdict_blocks(m.get("stability") or {}, model=_exact_check(m))
    if rec["notes"]:
        b += [("h2", "What limits this analysis"), ("ul", rec["notes"])]
    b += transparency.report_blocks(m)
    b += _conditions(m)
    b += origin.report_blocks(m)
    b.append(("h2", "Details"))
    b.append(("p", _recording_line(rec)))
    if scen:
        b.append(("p", _scenario_line(scen)))
    b += _key_metrics(m)
    b += _evidence(m)
    b += scheme.report_blocks(m)
    b += network.report_blocks(m)
    b += timing.report_blocks(m)
    b.append(("figures", "Other figures"))
    return b


#: How each verdict value looks: its headline and the CSS class of its box. A value not listed
#: (a verdict logic newer than this table) is shown upper-cased in the neutral box.
VERDICT_LOOK: dict[str, tuple[str, str]] = {
    "stable": ("STABLE", "ok"),
    "unstable": ("UNSTABLE", "bad"),
    "inconclusive": ("INCONCLUSIVE", "warn"),
    "invalid": ("INVALID RUN", "bad"),
}

# evidence fields of the verdict and how they read; any other scalar field the verdict carries
# (a confidence, an uncertainty, the duration that would decide) is listed after them as it is
_EVIDENCE = {
    "confidence": ("confidence", ""),
    "growth_rate": ("envelope growth rate (worst signal)", "1/s"),
    "oscillation_ratio": ("oscillation ratio (residual RMS / signal RMS)", ""),
    "window_s": ("window length", "s"),
    "start_s": ("start of the judged span (scenario time)", "s"),
}
_NOT_EVIDENCE = {"available", "verdict", "reason", "signals", "passivity", "frequency_response", "conditions"}


def verdict_blocks(st: dict[str, Any], *, model: str | None = None) -> list[tuple]:
    """The verdict's box, fed by the verdict's fields only (``metrics["stability"]``).

    Parameters
    ----------
    st : dict
        The verdict's fields: ``verdict``, ``reason``, the evidence (``growth_rate``,
        ``oscillation_ratio``, ``window_s``, ``start_s``, and whatever else it carries, e.g.
        a ``confidence``) and ``signals`` (per signal: ``name``, ``stable`` or ``verdict``,
        ``growth_rate``, ``oscillation_ratio``, ``reason``).
    model : str, optional
        The linear model's exact verdict, shown as a cross-check (not part of the verdict).

    Returns
    -------
    list of tuple
        Report blocks.
    """
    value = st.get("verdict")
    head, css = VERDICT_LOOK.get(value, (str(value).upper() if value else "NO VERDICT", "warn"))
    reason = st.get("reason") or ("no master telemetry to judge" if not st.get("available") else "")
    rows = [[label, num(st[key], unit=unit)] for key, (label, unit) in _EVIDENCE.items() if key in st]
    rows += [[key.replace("_", " "), num(val)] for key, val in st.items()
             if key not in _EVIDENCE and key not in _NOT_EVIDENCE and isinstance(val, int | float | str)]
    if "confidence" not in st and st.get("available"):
        rows.append(["confidence", "not stated by the verdict logic: see the evidence per signal"])
    if model:
        rows.append(["cross-check: the linear model's exact test", model])
    inner: list[tuple] = [("p", f"**Verdict: {head}**" + (f": {reason}" if reason else "")
                           + _decides(st.get("duration_to_decide_s"), value))]
    if rows:
        inner.append(("table", ["evidence", "value"], rows))
    out: list[tuple] = [("verdict", css, inner)]
    signals = st.get("signals") or []
    if signals:
        srows = [[s["name"], _signal_verdict(s), _interval(s), num(s.get("oscillation_ratio")),
                  s.get("reason", "")] for s in signals]
        table = ("table", ["signal", "verdict", "growth (1/s) [95 % interval]", "oscillation ratio", "reason"], srows)
        out.append(("figure", "envelope.png", [table], "wide"))  # the reasons are long: the table below
    return out


def _signal_verdict(s: dict[str, Any]) -> str:
    if "verdict" in s:
        return VERDICT_LOOK.get(s["verdict"], (str(s["verdict"]).upper(), ""))[0].lower()
    return "stable" if s.get("stable") else "UNSTABLE"


def _exact_check(m: dict[str, Any]) -> str | None:
    """The exact test of the scenario's linear loop, and whether it agrees with the verdict."""
    cond = _get(m, "stability", "conditions") or {}
    ex = cond.get("exact")
    if not ex:
        return None
    model = "stable" if ex["stable"] else "unstable"
    verdict = m.get("verdict")
    agree = ("agrees" if verdict == model else "disagrees") if verdict in ("stable", "unstable") else "for comparison"
    return (f"{model} at T = {ms(cond['round_trip_s'])}, T~ = {ms(cond['delay_estimate_s'])} "
            f"({ex['rhp_roots']} roots in Re s > 0): {agree}")


def _recording_line(rec: dict[str, Any]) -> str:
    return (
        f"Recording `{rec['path']}`: {num(rec['duration_s'], 5, unit='s')} of master telemetry, "
        f"{rec['master_ticks']} ticks, {rec['bytes']} bytes"
        + (f", **truncated: {rec['lost_bytes']} bytes lost**" if rec["truncated"] else "")
        + (
            f", **{rec['damaged_chunks']} damaged chunk(s) skipped: {rec['lost_messages']} messages lost**"
            if rec.get("damaged_chunks")
            else ""
        )
        + "."
    )


def _scenario_line(scen: dict[str, Any]) -> str:
    inp = scen["input"]
    return (
        f"Scenario `{scen['name']}`: {scen['controller']} with the {scen['estimator']} estimator, "
        f"{num(scen['rate_hz'])} Hz, K_p = {num(scen['k_p'])}, K_f = {num(scen['k_f'])}, {inp['type']} input"
        + (f" at {num(inp['frequency_hz'])} Hz" if inp.get("frequency_hz") else "")
        + (f", analysed with the overrides {', '.join(scen['overrides'])}" if scen.get("overrides") else "")
        + "."
    )


def _key_metrics(m: dict[str, Any]) -> list[tuple]:
    tr = m.get("transparency") or {}
    pos, force = tr.get("position") or {}, tr.get("force") or {}
    net = m.get("network") or {}
    est = m.get("delay_estimation") or {}
    pas = _get(m, "stability", "passivity") or {}
    rows = [
        [
            "force tracking ratio F_r / F_h (steady state or amplitude)",
            transparency.ratio_text(force),
            num(force.get("theory_ratio", _get(force, "sine", "theory_amplitude_ratio"))),
        ],
        [
            "position tracking ratio x_s / (K_p x_m(t - T_ms))",
            transparency.ratio_text(pos),
            num(pos.get("theory_ratio", _get(pos, "sine", "theory_amplitude_ratio"))),
        ],
        [
            "force RMS error / NRMSE",
            f"{num(force.get('rms_error'))} / {num(force.get('nrmse'))}",
            "",
        ],
        [
            "position RMS error / NRMSE",
            f"{num(pos.get('rms_error'))} / {num(pos.get('nrmse'))}",
            "",
        ],
    ]
    for label, d in (("force", force), ("position", pos)):
        if "rise_time_s" in d:
            rows.append(
                [
                    f"{label} rise / settling (2 %) / overshoot",
                    transparency.step_text(d),
                    "",
                ]
            )
        if "sine" in d:
            s = d["sine"]
            rows.append(
                [
                    f"{label} phase lag at {num(s['frequency_hz'])} Hz",
                    num(s["phase_lag_deg"], unit="deg"),
                    num(s.get("theory_phase_lag_deg"), unit="deg"),
                ]
            )
    rt = net.get("round_trip_s") or {}
    rows.append(
        [
            "round trip T (truth): mean / std / p99",
            f"{ms(rt.get('mean'))} / {ms(rt.get('std'))} / {ms(rt.get('p99'))}",
            ms(_get(m, "scenario", "profile_round_trip_s")),
        ]
    )
    used = est.get("used")
    e = _get(est, "estimators", used) if used else None
    if e:
        rows.append(
            [
                f"estimator in use ({used}): bias / RMS / p99 |error|",
                f"{ms(e['bias_s'])} / {ms(e['rms_s'])} / {ms(e['p99_abs_s'])}",
                "",
            ]
        )
    unscaled = _get(m, "summary", "position_ratio_unscaled")
    if unscaled is not None:
        rows.insert(2, ["x_s / x_m, unscaled (summary: position_ratio_unscaled)", num(unscaled), ""])
    if pas.get("available"):
        rows.append(["channel passivity", passivity.headline(pas), ""])
    for d in ("m2s", "s2m"):
        if d in net:
            n = net[d]
            rows.append(
                [
                    f"{d}: packets / dropped / reordered / duplicated",
                    f"{n['packets']} / {n['dropped']} / {n['reordered']} / {n['duplicated']}",
                    "",
                ]
            )
    return [("h2", "Key metrics"), ("table", ["metric", "measured", "model"], rows)]


def _decides(needed: Any, verdict: Any) -> str:
    """`` A run of about N s would decide.`` for an inconclusive verdict."""
    if verdict != "inconclusive" or needed is None:
        return ""
    if not math.isfinite(float(needed)):
        return " No longer run decides it at this scatter."
    return f" A run of about {num(needed)} s would decide."


def _interval(s: dict[str, Any]) -> str:
    """``-0.13 [-0.14, -0.12]``: the rate and its 95 % interval."""
    iv = s.get("growth_rate_interval")
    if not iv or iv[0] is None or iv[1] is None or not all(math.isfinite(x) for x in iv):
        return num(s.get("growth_rate"))
    return f"{num(s['growth_rate'])} [{num(iv[0])}, {num(iv[1])}]"


def _evidence(m: dict[str, Any]) -> list[tuple]:
    """Stability evidence beyond the verdict: the passivity observer and the frequency response."""
    st = m.get("stability") or {}
    out: list[tuple] = [("h2", "Passivity and frequency response")]
    if not st.get("available"):
        return [*out, ("p", "No master telemetry.")]
    pas = st.get("passivity") or {}
    if pas.get("available"):
        text = (
            f"Passivity observer ({pas['ports']}): the channel **{passivity.headline(pas)}**. Minimum energy "
            f"{num(pas['min_energy_j'])} J at t = {num(pas['min_energy_at_s'])} s, final "
            f"{num(pas['final_energy_j'])} J (in {num(pas['energy_in_j'])} J, out {num(pas['energy_out_j'])} J). "
            "Passivity is sufficient for stability, not necessary: a delayed channel is generally not passive."
        )
        out.append(("figure", "passivity.png", [("p", text)]))
    fr = st.get("frequency_response") or {}
    if fr.get("applicable") and "points" in fr:
        me, pe = fr.get("magnitude_error_db") or {}, fr.get("phase_error_deg") or {}
        text = (
            f"Frequency response F_h -> F_r: {fr['valid_points']} points with coherence >= "
            f"{fr['min_coherence']} in {num(fr['band_hz'][0])}-{num(fr['band_hz'][1])} Hz; against the model: "
            f"median |error| {num(me.get('median_abs'))} dB, {num(pe.get('median_abs'))} deg "
            f"(max {num(me.get('max_abs'))} dB, {num(pe.get('max_abs'))} deg)."
        )
        out.append(("figure", "frf.png", [("p", text)]))
    elif fr.get("applicable"):
        text = (
            f"Frequency response at {num(fr['f_hz'])} Hz (sine fit): |F_r/F_h| = {num(fr['magnitude'])}, "
            f"phase {num(fr['phase_deg'])} deg; model {num(fr.get('theory_magnitude'))}, "
            f"{num(fr.get('theory_phase_deg'))} deg."
        )
        out.append(("figure", "frf.png", [("p", text)]))
    else:
        out.append(("p", f"Frequency response: {fr.get('reason', 'n/a')}."))
    return out


def _delay_margin(dm: Any) -> str:
    if dm is None:
        return "no delay margin of direct for this scheme"
    if dm == "inf" or (isinstance(dm, float) and math.isinf(dm)):
        return "direct with this C_m would be stable for every constant delay (infinite delay margin)"
    return f"direct with this C_m would have a delay margin of {ms(dm)}"


def _db(x: Any) -> str:
    """A level in dB to 0.01 dB, as the condition plot labels it (``0.00 dB``, ``-6.02 dB``)."""
    return f"{x:.2f} dB" if isinstance(x, int | float) and math.isfinite(x) else num(x)


def _conditions(m: dict[str, Any]) -> list[tuple]:
    """The scenario's frequency-domain conditions and exact stability, the figure beside the table."""
    out: list[tuple] = [("h2", "Stability conditions")]
    cond = _get(m, "stability", "conditions")
    if cond is None:
        return [*out, ("p", "Not computed (no scenario, or --no-stability).")]
    if cond.get("applicable") is False:
        return [*out, ("p", f"Frequency-domain conditions and exact stability: not applicable ({cond['reason']}).")]
    rows = [
        [
            f"({c['name']})" if c["name"].isdigit() else c["name"].replace("_", " "),
            c["scaling"],
            c["quantity"],
            _db(c["peak_db"]),
            "DC" if not c["peak_w_rad_s"] else num(c["peak_w_rad_s"], 3, unit="rad/s"),
            _db(c["threshold_db"]),
            "pass" if c["passed"] else "FAIL",
        ]
        for c in cond["conditions"]
    ]
    ex = cond["exact"]
    text = (
        f"Exact stability of the linear loop at T = {ms(cond['round_trip_s'])}, T~ = "
        f"{ms(cond['delay_estimate_s'])}: **{'stable' if ex['stable'] else 'UNSTABLE'}** ({ex['rhp_roots']} roots "
        f"in Re s > 0; rightmost root {num(ex['rightmost_root']['real'])} +- "
        f"{num(abs(ex['rightmost_root']['imag']))}j); {_delay_margin(cond.get('delay_margin_s'))}."
    )
    table = ("table", ["condition", "scaling", "quantity", "peak", "at", "threshold", "result"], rows)
    out.append(
        (
            "p",
            "The paper's sufficient conditions for the scenario (hil stability; a pass guarantees stability "
            "for the linear loop, a fail guarantees nothing):",
        )
    )
    out.append(("figure", "stability_conditions.png", [table, ("p", text)], "wide"))
    return out
