"""Transparency: how well the slave follows the master and the master feels the environment.

Two tracking pairs ``(y, r)`` are evaluated on the master's ticks:

position
    ``y = x_s`` against ``r = K_p x_m(t - T_ms)``, ``T_ms`` the mean applied forward delay from
    the relay's ground truth (the slave cannot do better than the delayed, scaled master);
force
    ``y = F_r`` against ``r = F_h`` (ideal force reflection: the operator feels what they push,
    ``K_f`` is already inside ``F_r``).

For each pair (all in the pair's units; "span" is from the first input change to the end):

``steady_state_ratio``
    Step inputs: ``mean(y) / mean(r)`` over the last 20 % of the time after the last step (the
    window of :func:`hil.analysis.summary.steady_state_window`); sine inputs: the amplitude
    ratio; NaN otherwise.
``rms_error``, ``nrmse``, ``max_error``
    RMS of ``y - r`` over the span, that divided by the range ``max(r) - min(r)`` of the
    reference over the whole run (a step's height), and the largest ``|y - r|`` over the span.
``steps`` (step inputs)
    For every step of the operator force at ``t_i`` (until the next one or the end):
    initial value ``y_0`` (median of ``y`` over the 50 ms before ``t_i``), final value ``y_f``
    (mean over the last 20 % of the interval), ``rise_time_s`` (10 % to 90 % of ``y_f - y_0``,
    crossings linearly interpolated), ``settling_time_s`` (from ``t_i`` until ``y`` stays within
    2 % of ``|y_f - y_0|`` around ``y_f``; NaN when it never does within the interval) and
    ``overshoot_pct`` (the largest excursion beyond ``y_f`` in the step's direction, in % of
    ``|y_f - y_0|``, 0 when none).
``sine`` (sine inputs)
    Least-squares fit of ``c + d t + a sin(w t) + b cos(w t)`` at the input frequency to ``y``
    and ``r`` over the last half of the time after the input starts (whole periods):
    ``amplitude_ratio`` ``|Y| / |R|`` and ``phase_lag_deg`` ``arg R - arg Y`` (positive: ``y``
    lags), on the branch nearest the model's lag when there is a model, else in (-180, 180].

Top level: ``position_tracking_ratio`` and ``force_tracking_ratio`` are the pairs'
``steady_state_ratio``: ``x_s / (K_p x_m(t - T_ms))`` and ``F_r / F_h`` (not the summary's
unscaled ``position_ratio_unscaled``, ``x_s / x_m``).

The model's values (``theory_*``) come from :mod:`hil.analysis.frf`: at ``w = 0`` for steps
(``M(0)`` for the force; ``X_s/X_m(0) / K_p`` for the position), at the input frequency for
sines.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.analysis.formatting import ms, num, percent


def _crossing(t: np.ndarray, y: np.ndarray, level: float, rising: bool, start: int = 0) -> tuple[float, int]:
    """First time at or after index ``start`` where ``y`` reaches ``level`` (interpolated)."""
    above = y[start:] >= level if rising else y[start:] <= level
    idx = np.flatnonzero(above)
    if idx.size == 0:
        return math.nan, -1
    k = start + int(idx[0])
    if k == 0:
        return float(t[k]), k
    y0, y1 = y[k - 1], y[k]
    frac = (level - y0) / (y1 - y0) if y1 != y0 else 1.0
    return float(t[k - 1] + min(max(frac, 0.0), 1.0) * (t[k] - t[k - 1])), k


def step_response(t: np.ndarray, y: np.ndarray, t_step: float, t_end: float) -> dict[str, float]:
    """Rise time, settling time and overshoot of ``y`` after a step at ``t_step`` (module notes)."""
    nan = math.nan
    out = {
        "t_step_s": float(t_step),
        "initial": nan,
        "final": nan,
        "rise_time_s": nan,
        "settling_time_s": nan,
        "overshoot_pct": nan,
    }
    before = (t >= t_step - 0.05) & (t < t_step)
    inside = (t >= t_step) & (t < t_end)
    if not inside.any():
        return out
    ti, yi = t[inside], y[inside]
    y0 = float(np.median(y[before])) if before.any() else float(yi[0])
    tail = ti >= ti[-1] - 0.2 * (ti[-1] - t_step)
    yf = float(np.mean(yi[tail]))
    out["initial"], out["final"] = y0, yf
    delta = yf - y0
    if not abs(delta) > 1e-12 * max(1.0, abs(y0), abs(yf)):
        return out
    rising = delta > 0
    t10, k10 = _crossing(ti, yi, y0 + 0.1 * delta, rising)
    if k10 >= 0:
        t90, _ = _crossing(ti, yi, y0 + 0.9 * delta, rising, k10)
        out["rise_time_s"] = t90 - t10
    band = 0.02 * abs(delta)
    outside = np.flatnonzero(np.abs(yi - yf) > band)
    if outside.size == 0:
        out["settling_time_s"] = 0.0
    elif outside[-1] < yi.size - 1:
        k = int(outside[-1])
        edge = yf + band if yi[k] > yf else yf - band
        y_a, y_b = yi[k], yi[k + 1]
        frac = (edge - y_a) / (y_b - y_a) if y_b != y_a else 1.0
        out["settling_time_s"] = float(ti[k] + min(max(frac, 0.0), 1.0) * (ti[k + 1] - ti[k]) - t_step)
    excursion = (yi - yf) * (1.0 if rising else -1.0)
    out["overshoot_pct"] = float(max(0.0, excursion.max()) / abs(delta) * 100.0)
    return out


def sine_fit(t: np.ndarray, y: np.ndarray, freq: float) -> tuple[complex, float]:
    """Phasor ``a + j b`` of ``y ~ c + d t + a sin(w t) + b cos(w t)`` and the residual RMS.

    ``|a + j b|`` is the amplitude and ``atan2(b, a)`` the phase of ``A sin(w t + phi)``.
    """
    w = 2 * math.pi * freq
    tt = t - t.mean()
    basis = np.column_stack([np.ones_like(t), tt, np.sin(w * t), np.cos(w * t)])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    resid = y - basis @ coef
    return complex(coef[2], coef[3]), float(np.sqrt(np.mean(resid * resid)))


def sine_window(t: np.ndarray, start: float, freq: float) -> np.ndarray:
    """Mask of the last half of the time after ``start``, a whole number of periods (>= 1)."""
    if t.size == 0:
        return np.zeros(0, dtype=bool)
    span = t[-1] - start
    periods = max(1, int(math.floor(0.5 * span * freq)))
    length = min(periods / freq, span)
    return t >= t[-1] - length


def wrap_deg(x: float) -> float:
    """``x`` in (-180, 180]."""
    y = (x + 180.0) % 360.0 - 180.0
    return 180.0 if y == -180.0 else y


def tracking_metrics(
    t: np.ndarray,
    y: np.ndarray,
    r: np.ndarray,
    *,
    kind: str,
    changes: list[float],
    frequency: float | None,
    t_end: float | None = None,
    theory_dc: float | None = None,
    theory_at_f: complex | None = None,
    theory_lag_deg: float | None = None,
) -> dict[str, Any]:
    """Metrics of one tracking pair (see the module notes).

    Parameters
    ----------
    t, y, r
        Time (s), response and reference on the same samples.
    kind
        The operator input type (``step``, ``steps``, ``sine``, ``chirp``, ``trace``).
    changes
        Input change times (s): step times, or the start of a sine/chirp.
    frequency
        The sine's frequency (Hz), for ``kind == "sine"``.
    theory_dc, theory_at_f, theory_lag_deg
        Model values to report beside the measurement: the ratio at ``w = 0``, the complex
        response at the sine frequency, and its continuous (unwrapped) lag in degrees.
    """
    nan = math.nan
    out: dict[str, Any] = {
        "steady_state_ratio": nan,
        "rms_error": nan,
        "nrmse": nan,
        "max_error": nan,
    }
    if t.size == 0:
        return out
    first = min(changes) if changes else float(t[0])
    span = t >= first
    if span.any():
        e = (y - r)[span]
        out["rms_error"] = float(np.sqrt(np.mean(e * e)))
        rng = float(np.ptp(r))
        out["nrmse"] = out["rms_error"] / rng if rng > 0 else nan
        out["max_error"] = float(np.max(np.abs(e)))
    if kind in ("step", "steps"):
        from hil.analysis.summary import steady_state_window

        mask = steady_state_window(t, max(changes) if changes else first)
        den = float(np.mean(r[mask])) if mask.any() else nan
        out["steady_state_ratio"] = float(np.mean(y[mask])) / den if mask.any() and abs(den) > 1e-12 else nan
        end = float(t[-1]) + 1e-12 if t_end is None else t_end
        bounds = [*sorted(changes), end]
        out["steps"] = [step_response(t, y, a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        if out["steps"]:
            out.update({k: out["steps"][-1][k] for k in ("rise_time_s", "settling_time_s", "overshoot_pct")})
        if theory_dc is not None:
            out["theory_ratio"] = float(theory_dc)
    elif kind == "sine" and frequency:
        win = sine_window(t, first, frequency)
        if np.count_nonzero(win) >= 8:
            py, res_y = sine_fit(t[win], y[win], frequency)
            pr, _ = sine_fit(t[win], r[win], frequency)
            ratio = abs(py) / abs(pr) if abs(pr) > 0 else nan
            lag = math.degrees(math.atan2(pr.imag, pr.real) - math.atan2(py.imag, py.real))
            lag = wrap_deg(lag)
            if theory_lag_deg is not None and math.isfinite(theory_lag_deg):
                lag = theory_lag_deg + wrap_deg(lag - theory_lag_deg)
            out["steady_state_ratio"] = ratio
            out["sine"] = {
                "frequency_hz": float(frequency),
                "amplitude_ratio": ratio,
                "phase_lag_deg": lag,
                "fit_window_s": [float(t[win][0]), float(t[win][-1])],
                "residual_rms": res_y,
            }
            if theory_at_f is not None:
                out["sine"]["theory_amplitude_ratio"] = float(abs(theory_at_f))
                out["sine"]["theory_phase_lag_deg"] = float(theory_lag_deg) if theory_lag_deg is not None else nan
    return out


def section(
    an: Any,
    sig: Any,
    info: dict[str, Any],
    k_p: float,
    t_ms: float,
    round_trip: float,
    estimate: float,
) -> dict[str, Any]:
    """The ``transparency`` metrics of an analysis (position and force pairs, with the model)."""
    from hil.analysis import frf as frf_mod

    scen = an.run.scenario
    t = sig.t
    shift = t_ms if math.isfinite(t_ms) else 0.0
    out: dict[str, Any] = {"available": True, "reference_delay_s": shift, "k_p": k_p}
    kind, changes, freq = info["type"], info["changes"], info["frequency"]
    th_f: dict[str, Any] = {}
    th_p: dict[str, Any] = {}
    model = frf_mod.loop_model(scen) if scen is not None else None
    if scen is not None and model is None:
        out["theory"] = f"not applicable: the scheme {scen.scheme_name} has no loop model"
    if model is not None:
        m_fn = lambda w: frf_mod.closed_loop_response(scen, w, round_trip, estimate, model=model)  # noqa: E731
        th_f["theory_dc"] = float(np.real(m_fn(np.array([0.0]))[0]))
        has_p = model.position_tracking(np.array([0.0])) is not None
        p_fn = lambda w: frf_mod.position_response(scen, w, model=model) / k_p  # noqa: E731
        if has_p:
            th_p["theory_dc"] = float(np.real(p_fn(np.array([0.0]))[0]))
        if kind == "sine" and freq:
            w = 2 * math.pi * freq
            th_f["theory_at_f"] = complex(m_fn(np.array([w]))[0])
            th_f["theory_lag_deg"] = -math.degrees(frf_mod.unwrapped_phase(m_fn, w))
            if has_p:
                th_p["theory_at_f"] = complex(p_fn(np.array([w]))[0])
                th_p["theory_lag_deg"] = -math.degrees(frf_mod.unwrapped_phase(p_fn, w))
    if "x_s" in sig.slave and math.isfinite(k_p):
        r_p = k_p * np.interp(t - shift, t, sig.master["x_m"])
        out["position"] = tracking_metrics(t, sig.slave["x_s"], r_p, kind=kind, changes=changes, frequency=freq, **th_p)
    else:
        out["position"] = {"available": False}
    out["force"] = tracking_metrics(
        t, sig.master["f_r"], sig.master["f_h"], kind=kind, changes=changes, frequency=freq, **th_f
    )
    # the headline ratios under names no summary key shares (the summary's x_s / x_m is
    # position_ratio_unscaled)
    out["position_tracking_ratio"] = out["position"].get("steady_state_ratio", math.nan)
    out["force_tracking_ratio"] = out["force"].get("steady_state_ratio", math.nan)
    return out


def ratio_text(d: dict[str, Any]) -> str:
    """The steady-state ratio of one tracking pair, ``(not settled)`` after it when the last
    step's response never stayed in its 2 % band (an oscillating run has no steady state)."""
    text = num(d.get("steady_state_ratio"))
    steps = d.get("steps") or []
    settled = steps[-1].get("settling_time_s") if steps else None
    if steps and text != "n/a" and (settled is None or math.isnan(settled)):  # NaN, or null from JSON
        text += " (not settled)"
    return text


def step_text(s: dict[str, Any]) -> str:
    """``rise / settling / overshoot`` of one step response (an overshoot below 0.01 % is 0)."""
    return (f"{num(s['rise_time_s'], unit='s')} / {num(s['settling_time_s'], unit='s')} / "
            f"{percent(s['overshoot_pct'])}")


def tracking_rows(d: dict[str, Any]) -> list[list[str]]:
    """Table rows ``[quantity, measured, model]`` of one tracking pair's metrics."""
    rows = [
        ["tracking ratio (steady state)", ratio_text(d), num(d.get("theory_ratio"))],
        ["RMS error", num(d.get("rms_error")), ""],
        ["NRMSE", num(d.get("nrmse")), ""],
        ["max error", num(d.get("max_error")), ""],
    ]
    for s in d.get("steps", []):
        rows.append(
            [
                f"step at {num(s['t_step_s'])} s: rise / settling / overshoot",
                step_text(s),
                "",
            ]
        )
    if "sine" in d:
        s = d["sine"]
        rows.append(
            [
                "sine amplitude ratio",
                num(s["amplitude_ratio"]),
                num(s.get("theory_amplitude_ratio")),
            ]
        )
        rows.append(
            [
                "sine phase lag",
                num(s["phase_lag_deg"], unit="deg"),
                num(s.get("theory_phase_lag_deg"), unit="deg"),
            ]
        )
    return rows


def report_blocks(m: dict[str, Any]) -> list[tuple]:
    """The report's tracking section: each pair's figure beside its table."""
    tr = m.get("transparency") or {}
    if not tr.get("available"):
        return [("h2", "Tracking"), ("p", "No master telemetry.")]
    out: list[tuple] = [
        ("h2", "Tracking"),
        (
            "p",
            "Position: x_s against the reference K_p x_m(t - T_ms), T_ms = "
            f"{ms(tr['reference_delay_s'])} (mean applied forward delay), K_p = {num(tr.get('k_p'))}; "
            "force: F_r against F_h. Model values from the scheme's loop model.",
        ),
    ]
    unscaled = (m.get("summary") or {}).get("position_ratio_unscaled")
    for label, figure, head in (
        ("position", "position_tracking.png", "position tracking: x_s / (K_p x_m(t - T_ms))"),
        ("force", "force_tracking.png", "force tracking: F_r / F_h"),
    ):
        d = tr.get(label) or {}
        if d.get("available") is False:
            out.append(("p", f"{label} tracking: not available"))
            continue
        rows = tracking_rows(d)
        if label == "position" and unscaled is not None:
            rows.append(["x_s / x_m, unscaled (the summary's position_ratio_unscaled)", num(unscaled), ""])
        out.append(("figure", figure, [("table", [head, "measured", "model"], rows)]))
    return out


def scalings(run: Any, sig: Any, t_ms: float) -> tuple[float, float, str]:
    """``K_p, K_f`` from the scenario, else estimated by least squares from the telemetry."""
    scen = run.scenario
    if scen is not None:
        return float(scen.spec.scaling.position), float(scen.spec.scaling.force), "scenario"
    k_p = k_f = math.nan
    if "x_d" in sig.slave:
        ref = np.interp(sig.t - (t_ms if math.isfinite(t_ms) else 0.0), sig.t, sig.master["x_m"])
        den = float(ref @ ref)
        k_p = float(sig.slave["x_d"] @ ref) / den if den > 0 else math.nan
    if "f_e" in sig.slave:
        fe = sig.slave["f_e"] * sig.master.get("fade", 1.0)
        den = float(fe @ fe)
        k_f = float(sig.master["f_r"] @ fe) / den if den > 0 else math.nan
    run.notes.append(f"no scenario: scalings estimated from the telemetry (K_p ~ {k_p:.4g}, K_f ~ {k_f:.4g})")
    return k_p, k_f, "estimated"
