"""The figures of ``hil analyze`` (PNG, headless; names in docs/analysis.md).

The paper's set: ``delay_trace.png`` (its Figures 12 and 16), ``stability_conditions.png`` (the
condition plots with their thresholds, Figures 13, 17 and 21, from the data of
:func:`hil.stability.analyze_stability`, drawn by :mod:`hil.stability.plotting`;
``stability_plots=True`` adds the per-condition files ``condition_<name>_<scaling>.png`` and
``nyquist.png`` of :meth:`~hil.stability.StabilityReport.plot`), ``position_tracking.png``
(Figures 14, 18, 22: ``K_p x_m`` and ``x_s``) and ``force_tracking.png`` (Figures 15, 19, 23:
``F_h`` and ``F_r``); beyond it: ``delay_histogram.png``, ``estimators.png``, ``envelope.png``,
``passivity.png``, ``frf.png`` (chirp, trace or sine inputs), ``loop_jitter.png`` (HIL runs)
and ``scheme_signals.png`` (a scheme's own telemetry values, when it records any).

matplotlib is imported inside :func:`make_figures` only, with the Agg backend. Long time series
are drawn from a min/max decimation (every spike stays visible). Every figure is a PNG (the report
embeds it); ``formats`` adds the same figure as SVG and/or PDF beside it, for papers.
"""

from __future__ import annotations

import logging
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MAX_POINTS = 4000  # buckets of a decimated time series
DPI = 150
#: Formats a figure can be written in besides the PNG (``hil analyze --format``).
VECTOR_FORMATS = ("svg", "pdf")
_formats: tuple[str, ...] = ()  # the extra formats of the current make_figures call


def decimate(t: np.ndarray, y: np.ndarray, buckets: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation of ``y(t)`` into ``buckets`` (unchanged when short enough)."""
    n = t.size
    if n <= 2 * buckets:
        return t, y
    size = -(-n // buckets)  # every sample in a bucket: the last one is partly NaN padding
    count = -(-n // size)
    yb = np.concatenate([np.asarray(y, dtype=float), np.full(count * size - n, np.nan)]).reshape(count, size)
    tb = t[::size][:count]
    with warnings.catch_warnings():  # all-NaN buckets (an estimator before its first estimate) stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanmin(yb, axis=1), np.nanmax(yb, axis=1)
    return np.repeat(tb, 2), np.column_stack([lo, hi]).reshape(-1)


# drawn by this process / by a forked child in parallel mode (about the same work each)
FIGURES = ("delay_trace", "position_tracking_figure", "force_tracking_figure", "passivity_figure", "frf_figure",
           "jitter_figure", "scheme_figure")
CHILD_FIGURES = ("stability_conditions", "delay_histogram", "estimators_figure", "envelope_figure")


def make_figures(
    an: Any,
    directory: Path,
    *,
    stability_plots: bool = False,
    parallel: bool | None = None,
    formats: tuple[str, ...] | list[str] = (),
) -> list[Path]:
    """Write every applicable figure of an :class:`~hil.analysis.metrics.Analysis`.

    Parameters
    ----------
    an : Analysis
        The analysis.
    directory : Path
        Where the files go (created if needed).
    stability_plots : bool
        Also write :meth:`hil.stability.StabilityReport.plot`'s files (one per condition and
        scaling, and ``nyquist.png``; PNG only).
    parallel : bool, optional
        Draw part of the figures in a forked child process (default: on a machine with two
        cores or more); what the child fails to draw is drawn here.
    formats : sequence of str
        Extra formats (:data:`VECTOR_FORMATS`) each figure is also written in, beside its PNG.

    Returns
    -------
    list of Path
        The PNG files, in the report's order.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    global _formats
    bad = sorted(set(formats) - set(VECTOR_FORMATS) - {"png"})
    if bad:
        raise ValueError(f"figure formats: expected png, {', '.join(VECTOR_FORMATS)}; got {', '.join(bad)}")
    directory.mkdir(parents=True, exist_ok=True)
    if parallel is None:
        parallel = (os.cpu_count() or 1) > 1
    _formats = tuple(f for f in dict.fromkeys(formats) if f != "png")
    try:
        child = _fork(lambda: _draw(an, directory, plt, CHILD_FIGURES)) if parallel else None
        out = _draw(an, directory, plt, FIGURES)
        got = child.result() if child is not None else None
        out += [Path(p) for p in got] if isinstance(got, list) else _draw(an, directory, plt, CHILD_FIGURES)
    finally:
        _formats = ()
    if stability_plots and an.stability is not None:
        out += an.stability.plot(directory)
    order = {name: i for i, name in enumerate(ORDER)}
    return sorted(out, key=lambda p: order.get(p.name, len(order)))


ORDER = (
    "position_tracking.png",
    "force_tracking.png",
    "stability_conditions.png",
    "envelope.png",
    "delay_trace.png",
    "delay_histogram.png",
    "estimators.png",
    "passivity.png",
    "frf.png",
    "loop_jitter.png",
    "scheme_signals.png",
)


def _draw(an: Any, directory: Path, plt: Any, names: tuple[str, ...]) -> list[Any]:
    out = []
    for name in names:
        try:
            path = globals()[name](an, directory, plt)
        except Exception as exc:  # a figure must never cost the report
            log.warning("figure %s failed: %s", name, exc)
            plt.close("all")
            continue
        if path is not None:
            out.append(path)
    return out


class _Child:
    def __init__(self, proc: Any, conn: Any) -> None:
        self.proc, self.conn = proc, conn

    def result(self) -> Any:
        try:
            kind, payload = self.conn.recv()
        except (EOFError, OSError) as exc:
            kind, payload = "error", repr(exc)
        finally:
            self.conn.close()
            self.proc.join(timeout=10)
        if kind != "ok":
            log.debug("figure process failed: %s", payload)
            return None
        return payload


def _fork(job: Any) -> _Child | None:
    """Run ``job()`` in a forked process; its (small, picklable) result comes back by pipe."""
    import multiprocessing

    try:
        ctx = multiprocessing.get_context("fork")
    except ValueError:
        return None
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(job, send), daemon=True)
    try:
        proc.start()
    except OSError:
        return None
    send.close()
    return _Child(proc, recv)


def _child_main(job: Any, conn: Any) -> None:
    try:
        conn.send(("ok", [str(p) for p in job()]))
    except BaseException as exc:  # noqa: BLE001 - the parent draws the figures itself
        conn.send(("error", repr(exc)))
    finally:
        conn.close()


def _save(fig: Any, plt: Any, path: Path) -> Path:
    """Write ``fig`` as ``path`` (PNG) and in the extra formats of this call; close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    for fmt in _formats:
        fig.savefig(path.with_suffix(f".{fmt}"))
    plt.close(fig)
    return path


def _legend(ax: Any, **kwargs: Any) -> None:
    """``ax.legend`` when something is labelled (a very short run may plot nothing)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _title(an: Any) -> str:
    scen = an.run.scenario
    name = scen.name if scen is not None else Path(an.run.path).stem
    return f"{name} ({an.run.source or 'recording'})"


def stability_conditions(an: Any, directory: Path, plt: Any) -> Path | None:
    """The paper's condition plots (Figs. 13, 17, 21), one panel per scaling (the scenario's
    ``K_p K_f`` and unit), drawn by :func:`hil.stability.plotting.draw_conditions`: the
    magnitude in the range around the thresholds, the peak marked, the axis ending at the
    loop's Nyquist frequency, and a phase panel where the condition carries a phase."""
    from hil.stability.plotting import add_hz_axis, draw_conditions, nyquist_w

    rep = an.stability
    if rep is None or not rep.conditions:
        return None
    scalings = list(dict.fromkeys(c.scaling for c in rep.conditions))
    phase = any(c.phase_deg is not None for c in rep.conditions)
    rows = 2 if phase else 1
    fig, axes = plt.subplots(rows, len(scalings), figsize=(5.6 * len(scalings), 4.2 + 2.4 * (rows - 1)),
                             squeeze=False, sharex="col", height_ratios=(3, 2) if phase else None)
    w_end = nyquist_w(getattr(rep, "rate_hz", None) or (an.signals.rate_hz if an.signals is not None else None))
    for col, scaling in enumerate(scalings):
        ax = axes[0][col]
        conds = [c for c in rep.conditions if c.scaling == scaling]
        draw_conditions(ax, conds, w_end=w_end, phase_ax=axes[1][col] if phase else None)
        add_hz_axis(ax)
        ax.set_title(f"{scaling} scaling" + (" (K_p = K_f = 1)" if scaling == "unit" else ""), fontsize=10)
        axes[-1][col].set_xlabel("frequency (rad/s)")
        _legend(ax, loc="best", fontsize=8)
    ends = f"; the axis ends at the Nyquist frequency {w_end:.4g} rad/s" if w_end else ""
    fig.suptitle(f"{_title(an)}: stability conditions ({rep.controller}){ends}", fontsize=10)
    return _save(fig, plt, directory / "stability_conditions.png")


def delay_trace(an: Any, directory: Path, plt: Any) -> Path | None:
    """Round trip ``T = T_ms + T_sm`` over time (truth), with both one-way delays."""
    if an.dirs is None:
        return None
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, color in (("m2s", "C0"), ("s2m", "C1")):
        d = an.dirs[name]
        ok = d.delivered & (d.copy == 0)
        t, y = decimate(d.t_in[ok], d.delay[ok] * 1e3)
        ax.plot(
            t,
            y,
            color=color,
            lw=0.6,
            label=f"{name} one-way" + (" (T_ms)" if name == "m2s" else " (T_sm)"),
        )
    if an.truth is not None and an.signals is not None:
        t, y = decimate(an.signals.t, an.truth * 1e3)
        ax.plot(t, y, color="k", lw=0.8, label="round trip T of the data the master holds")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("delay (ms)")
    ax.set_title(f"{_title(an)}: time delay in the communication channel", fontsize=10)
    ax.grid(True, alpha=0.3)
    _legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, fontsize=8)  # off the curves
    return _save(fig, plt, directory / "delay_trace.png")


def _input_kind(an: Any) -> str:
    scen = an.metrics.get("scenario") or {}
    return (scen.get("input") or {}).get("type", "input")


def _tracking_figure(an: Any, directory: Path, plt: Any, name: str, what: str, ylabel: str,
                     curves: list[tuple[np.ndarray, dict]]) -> Path:
    """One time plot of ``curves`` (``(y, plot keywords)`` against the signals' time) in the
    layout both tracking figures share."""
    t = an.signals.t
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for y, kw in curves:
        ax.plot(*decimate(t, y), **kw)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{_title(an)}: {what}, {_input_kind(an)} input", fontsize=10)
    ax.grid(True, alpha=0.3)
    _legend(ax, loc="best", fontsize=8)
    return _save(fig, plt, directory / name)


def position_tracking_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """Position tracking (the paper's Figs. 14, 18, 22): ``K_p x_m``, its delayed copy, ``x_s``."""
    sig = an.signals
    if sig is None or "x_s" not in sig.slave or not math.isfinite(an.k_p):
        return None
    t = sig.t
    curves = [(an.k_p * sig.master["x_m"], {"lw": 1.0, "color": "C0", "label": "K_p x_m (master, scaled)"})]
    if math.isfinite(an.t_ms) and an.t_ms > 0:
        ref = an.k_p * np.interp(t - an.t_ms, t, sig.master["x_m"])
        label = f"K_p x_m(t - {an.t_ms * 1e3:.0f} ms): the reference"
        curves.append((ref, {"lw": 0.9, "ls": "--", "color": "0.45", "label": label}))
    curves.append((sig.slave["x_s"], {"lw": 1.0, "color": "C1", "label": "x_s (slave)"}))
    return _tracking_figure(an, directory, plt, "position_tracking.png", "position tracking", "position (rad)",
                            curves)


def force_tracking_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """Force tracking (the paper's Figs. 15, 19, 23): the operator's ``F_h`` and the reflected ``F_r``."""
    sig = an.signals
    if sig is None:
        return None
    curves = [(sig.master["f_h"], {"lw": 1.0, "color": "C0", "label": "F_h (operator)"}),
              (sig.master["f_r"], {"lw": 1.0, "color": "C1", "label": "F_r (reflected to the master)"})]
    return _tracking_figure(an, directory, plt, "force_tracking.png", "force tracking", "force (N m)", curves)


def delay_histogram(an: Any, directory: Path, plt: Any) -> Path | None:
    """Recorded one-way delays against an independent draw of each direction's profile."""
    if an.dirs is None:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, name in zip(axes, ("m2s", "s2m"), strict=True):
        d = an.dirs[name]
        rec = d.delay[d.delivered] * 1e3
        prof = an.profile_samples.get(name)
        both = rec if prof is None else np.concatenate([rec, prof * 1e3])
        if both.size == 0:
            continue
        lo, hi = np.percentile(both, [0, 100])
        bins = np.linspace(lo, hi if hi > lo else lo + 1e-3, 80)
        ax.hist(rec, bins=bins, density=True, alpha=0.6, label="recorded")
        if prof is not None:
            ax.hist(
                prof * 1e3,
                bins=bins,
                density=True,
                histtype="step",
                color="k",
                label="profile (NetemSampler)",
            )
        ax.set_title(f"{name} delay")
        ax.set_xlabel("delay (ms)")
        _legend(ax, loc="upper left", fontsize=7)  # the distributions are humps: the corners are free
    axes[0].set_ylabel("density (1/ms)")
    return _save(fig, plt, directory / "delay_histogram.png")


def estimators_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """Every recorded delay estimate against the true round trip, and their errors."""
    if an.truth is None or an.signals is None:
        return None
    sig = an.signals
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    # the truth wide and light underneath: an estimate equal to it (oracle, a good echo) stays visible
    a1.plot(*decimate(sig.t, an.truth * 1e3), color="0.7", lw=3.0, label="truth (relay)", zorder=1)
    used = (an.metrics.get("delay_estimation") or {}).get("used")
    for i, name in enumerate(("echo", "fir", "fixed", "oracle")):
        est = sig.master.get(f"delay_{name}")
        if est is None or not np.isfinite(est).any():
            continue
        # the estimate the controller uses on top: the simulator's oracle, drawn after it,
        # would hide it under a copy of the truth
        z = 10 if name == used else 2 + i
        label = f"{name} (used)" if name == used else name
        a1.plot(*decimate(sig.t, est * 1e3), lw=0.7, color=f"C{i}", label=label, zorder=z)
        a2.plot(*decimate(sig.t, (est - an.truth) * 1e3), lw=0.7, color=f"C{i}", label=label, zorder=z)
    a1.set_title(f"{_title(an)}: delay estimators (the controller uses {used})")
    a1.set_ylabel("round trip (ms)")
    a2.set_ylabel("estimate - truth (ms)")
    a2.set_xlabel("time (s)")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
        _legend(a, loc="best", fontsize=8)
    return _save(fig, plt, directory / "estimators.png")


def fit_half_width(s: Any) -> float:
    """Half width of a signal verdict's growth-rate interval (NaN without one)."""
    return s.fit.half_width if s.fit is not None and np.isfinite(s.fit.stderr) else float("nan")


def envelope_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """The verdict's evidence: oscillation amplitude per window, with the fitted growth rate."""
    v = an.verdict
    st = an.metrics.get("stability") or {}
    if v is None or not v.signals:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    start = st.get("start_s", 0.0)
    for s in v.signals:
        if not s.amplitudes:
            continue
        amps = np.maximum(np.asarray(s.amplitudes), 1e-300)
        centres = (np.asarray(s.centres) if len(s.centres) == amps.size
                   else start + v.window_s * (np.arange(amps.size) + 0.5))
        (line,) = ax.semilogy(
            centres,
            amps,
            "o-",
            ms=3,
            lw=0.8,
            # with the test that decided: a chatter or a limit cycle is unstable at a growth of ~0
            label=f"{s.name}: growth {s.growth_rate:.3g} +- {fit_half_width(s):.2g} 1/s ({s.verdict.upper()}"
                  + (f": {s.test.replace('_', ' ')})" if s.test else ")"),
        )
        if s.fit is not None and s.fit.windows >= 2:  # the fitted line over the fitted windows
            c = centres[-s.fit.windows:]
            logs = np.log(amps[-s.fit.windows:])
            mid = float(np.mean(c))
            ax.semilogy(c, np.exp(np.mean(logs) + s.growth_rate * (c - mid)), "--", color=line.get_color(), lw=1.2)
    ax.set_xlabel("window centre (s)")
    ax.set_ylabel("residual RMS per window")
    ax.set_title(f"{_title(an)}: verdict {v.verdict} ({v.window_s:.3g} s windows; dashed: the fitted line)")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax, loc="best", fontsize=8)
    return _save(fig, plt, directory / "envelope.png")


def passivity_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """Observed channel energy ``E(t)`` with its two terms."""
    p = an.passivity
    if p is None or p.t.size == 0:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.plot(*decimate(p.t, p.energy_in), lw=0.8, label="in at the master port (F_r v_m)")
    ax.plot(*decimate(p.t, p.energy_out), lw=0.8, label=f"out at the slave port x K_f/K_p ({p.scale:g})")
    ax.plot(*decimate(p.t, p.energy), color="k", lw=1.0, label="E = in - out")
    ax.axhline(0, color="0.4", lw=0.6, ls="--")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("energy (J)")
    from hil.analysis.passivity import headline

    if p.generated > 0:
        i = int(np.argmin(p.energy))
        ax.plot([p.t[i]], [p.energy[i]], "o", color="C3", ms=5, label=f"min E = {p.min_energy:.3g} J")
    ax.set_title(f"{_title(an)}: passivity observer of the channel\n{headline({'available': True, **p.to_dict()})}",
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    _legend(ax, loc="best", fontsize=8)
    return _save(fig, plt, directory / "passivity.png")


def frf_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """Measured ``F_r / F_h`` against the model ``M(j w)``, with the coherence."""
    fr = (an.metrics.get("stability") or {}).get("frequency_response") or {}
    if not fr.get("applicable"):
        return None
    scen = an.run.scenario
    if an.frf is not None:
        fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    else:  # a sine fit has no coherence: no third panel (a drawn "1" would be made up)
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        a3 = None
    if an.frf is not None:
        r = an.frf
        v = r.valid
        a1.semilogx(r.f[v], 20 * np.log10(np.abs(r.h[v])), ".", ms=3, label="measured (H1)")
        a2.semilogx(
            r.f[v],
            np.degrees(np.unwrap(np.angle(r.h[v]))) if v.any() else [],
            ".",
            ms=3,
            label="measured",
        )
        a3.semilogx(r.f[1:], r.coherence[1:], lw=0.8)
        a3.axhline(0.8, ls="--", color="0.5", lw=0.8)
        f_lo, f_hi = max(r.band_hz[0], r.f[1]), max(r.band_hz[1], r.f[1] * 10)
    else:
        f0 = fr["f_hz"]
        a1.semilogx([f0], [20 * math.log10(fr["magnitude"])], "o", color="C3", label="measured (sine fit)")
        a2.semilogx([f0], [fr["phase_deg"]], "o", color="C3", label="measured")
        f_lo, f_hi = f0 / 10, f0 * 10
    from hil.analysis.frf import closed_loop_response, loop_model

    model = loop_model(scen) if scen is not None else None  # no model: no curve, not another scheme's
    if model is not None:
        f = np.logspace(math.log10(f_lo), math.log10(f_hi), 400)
        m = closed_loop_response(scen, 2 * np.pi * f, fr["round_trip_s"], fr["estimate_s"], model=model)
        a1.semilogx(f, 20 * np.log10(np.abs(m)), "k", lw=0.9, label="model M(jw)")
        a2.semilogx(f, np.degrees(np.unwrap(np.angle(m))), "k", lw=0.9, label="model")
    a1.set_ylabel("|F_r/F_h| (dB)")
    a2.set_ylabel("phase (deg)")
    if a3 is not None:
        a3.set_ylabel("coherence")
    (a3 or a2).set_xlabel("frequency (Hz)")
    a1.set_title(f"{_title(an)}: frequency response F_h -> F_r (T = {fr['round_trip_s'] * 1e3:.1f} ms)", fontsize=10)
    for a in (a1, a2, a3):
        if a is not None:
            a.grid(True, which="both", alpha=0.3)
    (a3 or a2).set_xlim(f_lo / 1.5, f_hi * 1.5)  # shared x: the input's band, not up to Nyquist
    _legend(a1, loc="best", fontsize=8)
    return _save(fig, plt, directory / "frf.png")


def scheme_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """The scheme's own telemetry values, one panel each (:mod:`hil.analysis.scheme`)."""
    from hil.analysis import scheme

    return scheme.figure(an, directory / "scheme_signals.png", plt, decimate)


def jitter_figure(an: Any, directory: Path, plt: Any) -> Path | None:
    """Histogram of the per-tick loop-period error of the master and the slave (HIL runs)."""
    if an.run.is_sim or not an.jitter:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    allv = np.concatenate([e for e in an.jitter.values() if e.size])
    if allv.size == 0:
        plt.close(fig)
        return None
    lo, hi = np.percentile(allv * 1e3, [0, 100])
    bins = np.linspace(lo, hi if hi > lo else lo + 1e-3, 120)
    for name, err in an.jitter.items():
        ax.hist(err * 1e3, bins=bins, histtype="step", lw=1.0, label=f"{name} ({err.size} periods)")
    ax.set_yscale("log")
    ax.set_xlabel("period - nominal (ms)")
    ax.set_ylabel("ticks")
    ax.set_title(f"{_title(an)}: loop jitter from the telemetry stamps")
    ax.grid(True, alpha=0.3)
    _legend(ax, loc="best", fontsize=8)
    return _save(fig, plt, directory / "loop_jitter.png")
