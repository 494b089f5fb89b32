"""Drawing of a condition ``sup_w |H(j w)| < threshold`` on matplotlib axes passed in.

Shared by ``hil stability --plot`` (:meth:`hil.stability.StabilityReport.plot`) and ``hil
analyze``'s ``stability_conditions`` figure, so both show the same thing: the magnitude in the
range that matters (from 24 dB below the smallest of the peak and the thresholds to a little
above the largest: 4 dB, or a tenth of the range when that is more), every threshold drawn
inside the frame and labelled, the peak marked with a segment to the nearest threshold and its
distance to it, and the frequency axis ending at the loop's Nyquist frequency ``pi f_s`` (the
continuous-time analysis means nothing beyond it). Conditions that carry a phase
(``ConditionResult.phase_deg``: the small-gain figure, where a failed bound leaves the phase at the
crossover to decide) get a phase panel.

This module imports nothing: the caller owns matplotlib.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: dB shown above the largest of the peak and the thresholds, and below the smallest.
HEADROOM_DB = 4.0
FLOOR_DB = 24.0


def condition_label(name: str) -> str:
    """``"(28)"`` for a numbered condition of the paper, ``"small gain"`` for ``small_gain``."""
    return f"({name})" if name.isdigit() else name.replace("_", " ")


def nyquist_w(rate_hz: float | None) -> float | None:
    """The loop's Nyquist frequency ``pi f_s`` (rad/s), ``None`` without a rate."""
    return math.pi * rate_hz if rate_hz and math.isfinite(rate_hz) and rate_hz > 0 else None


def _db(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return 20 * np.log10(np.asarray(x, dtype=float))


def draw_conditions(ax: Any, conds: Sequence[Any], *, w_end: float | None, phase_ax: Any = None) -> None:
    """Draw conditions that share one ``|H|`` curve (e.g. (28) and (35)) on ``ax``.

    Parameters
    ----------
    ax : matplotlib Axes
        The magnitude axes.
    conds : sequence of ConditionResult
        Conditions of one scaling; those with the same ``quantity`` share the curve.
    w_end : float or None
        Right end of the frequency axis (rad/s): the loop's Nyquist frequency
        (:func:`nyquist_w`); ``None`` keeps the grid's end.
    phase_ax : matplotlib Axes, optional
        Where the phase of a condition with ``phase_deg`` goes.
    """
    w_lo = min(float(c.w[c.w > 0][0]) for c in conds)
    w_hi = w_end if w_end is not None else max(float(c.w[-1]) for c in conds)
    levels: list[float] = []
    drawn: dict[str, Any] = {}
    for c in conds:
        if c.quantity not in drawn:
            keep = (c.w > 0) & (c.w <= w_hi * 1.0001)
            drawn[c.quantity] = c
            ax.semilogx(c.w[keep], _db(c.magnitude[keep]), color="C0", lw=1.4, label=c.quantity, zorder=3)
            if math.isfinite(c.peak_db):
                levels.append(c.peak_db)
        thr = c.threshold_db
        levels.append(thr)
        colour = "C2" if c.passed else "C3"
        ax.axhline(thr, ls="--", lw=1.0, color=colour, zorder=2)
        ax.annotate(f"{condition_label(c.name)} threshold {thr:.2f} dB: {'pass' if c.passed else 'FAIL'}",
                    xy=(0.99, thr), xycoords=("axes fraction", "data"), ha="right", va="bottom",
                    fontsize=8, color=colour)
    bottom = min(levels) - FLOOR_DB
    # room above the top threshold for its label, also when the peak is far below it
    top = max(levels) + max(HEADROOM_DB, 0.1 * (max(levels) - bottom))
    for c in drawn.values():
        if not (math.isfinite(c.peak_db) and c.peak_db > bottom):
            continue
        w_pk = c.peak_w if c.peak_w > 0 else w_lo  # a DC peak is drawn at the left edge
        others = [d for d in conds if d.quantity == c.quantity]
        nearest = min(others, key=lambda d: abs(d.threshold_db - c.peak_db))
        gap = nearest.threshold_db - c.peak_db
        where = "DC" if c.peak_w == 0 else f"{c.peak_w:.3g} rad/s ({c.peak_hz:.3g} Hz)"
        # labelled in the legend (lower left, which the flat low-frequency part of |H| leaves free)
        # not clipped: a DC peak sits on the left edge of the frame
        ax.plot([w_pk], [c.peak_db], "o", color="C1", ms=6, zorder=4, clip_on=False,
                label=f"peak {c.peak_db:.2f} dB at {where}:\n{abs(gap):.2f} dB "
                      f"{'below' if gap > 0 else 'above'} the {condition_label(nearest.name)} threshold")
        # the gap as a plain segment: arrowheads on a gap of 1-2 dB overlap into a blot
        ax.plot([w_pk, w_pk], [c.peak_db, nearest.threshold_db], "-", color="C1", lw=1.2, zorder=3.5,
                solid_capstyle="butt")
    ax.set_ylim(bottom, top)
    ax.set_xlim(w_lo, w_hi)
    ax.set_ylabel("magnitude (dB)")
    ax.grid(True, which="both", alpha=0.3)
    if phase_ax is not None:
        for c in conds:
            ph = getattr(c, "phase_deg", None)
            if ph is None or c.quantity not in drawn or drawn[c.quantity] is not c:
                continue
            keep = (c.w > 0) & (c.w <= w_hi * 1.0001)
            phase_ax.semilogx(c.w[keep], np.asarray(ph)[keep], color="C0", lw=1.2)
            cross = crossover(c)
            if cross is not None:
                w_c, ph_c = cross
                margin = 180.0 + ph_c
                phase_ax.axvline(w_c, color="0.5", lw=0.8, ls=":")
                phase_ax.plot([w_c], [ph_c], "o", color="C1", ms=5)
                text = f"|H| = 1 at {w_c:.3g} rad/s: phase {ph_c:.1f} deg,\nphase margin {margin:.1f} deg"
                if w_c > 0 and margin > 0:
                    text += f": delay margin {1e3 * math.radians(margin) / w_c:.4g} ms"
                # lower left: the phase of a low-pass loop starts near 0 and falls to the right
                phase_ax.annotate(text, xy=(0.02, 0.05), xycoords="axes fraction", fontsize=8, color="C1",
                                  ha="left", va="bottom")
        phase_ax.axhline(-180.0, ls="--", lw=1.0, color="C3")
        phase_ax.set_xlim(w_lo, w_hi)
        phase_ax.set_ylabel("phase (deg)")
        phase_ax.grid(True, which="both", alpha=0.3)


def crossover(c: Any) -> tuple[float, float] | None:
    """First frequency where ``|H|`` falls through 1, and the phase there (deg); ``None`` if none."""
    ph = getattr(c, "phase_deg", None)
    if ph is None:
        return None
    mag = np.asarray(c.magnitude, dtype=float)
    idx = np.flatnonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))
    if idx.size == 0:
        return None
    i = int(idx[0])
    lw0, lw1 = math.log(c.w[i]) if c.w[i] > 0 else math.log(c.w[i + 1]) - 1e-9, math.log(c.w[i + 1])
    f = (0.0 - 20 * math.log10(mag[i])) / (20 * math.log10(mag[i + 1]) - 20 * math.log10(mag[i]))
    w_c = math.exp(lw0 + f * (lw1 - lw0))
    return w_c, float(ph[i] + f * (ph[i + 1] - ph[i]))


def add_hz_axis(ax: Any) -> None:
    """A secondary frequency axis in Hz on top of a rad/s axis."""
    sec = ax.secondary_xaxis("top", functions=(lambda w: w / (2 * math.pi), lambda f: f * 2 * math.pi))
    sec.set_xlabel("frequency (Hz)", fontsize=8)
    sec.tick_params(labelsize=7)
