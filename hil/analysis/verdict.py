"""Stability verdict from time series: growing envelope or sustained self-excited oscillation.

One sample crossing a threshold proves nothing (a stable loop can have a large transient, an
unstable one can be saturated by a torque limit into a bounded limit cycle). The verdict looks at
the part of each signal the input does not explain, window by window:

1. the analysis span (from ``start`` to the end) is cut into windows of length ``window``
   (long enough to hold a few periods of a delay-induced oscillation, whose period is a few
   round trips);
2. in each window the *forced* part is removed by least squares: a constant and a linear trend
   (which also absorbs a slow settling tail), plus, for a sinusoidal input, sine and cosine at
   the input frequency and its first harmonics; the RMS of what remains is the window's
   *oscillation amplitude* ``A_k``;
3. **growing envelope**: a straight-line fit of ``log A_k`` over the windows has a slope above
   ``min_growth`` (1/s), the last amplitude is at least twice the first, and the oscillation is
   not negligible (``A_last`` above ``floor`` of the signal's RMS);
4. **sustained oscillation**: over the last third of the windows the amplitude stays above
   ``sustained_ratio`` of the signal's RMS, does not decay (the last window keeps at least
   ``1 - max_decay`` of the first of them), and is *narrowband*: at least ``min_band_fraction``
   of the residual's power (Welch) lies within a factor 1.5 of its dominant frequency. That is a
   limit cycle, typically bounded by the torque limit; broadband residual is noise (for
   instance a jittery delay estimate), which a stable loop may well carry. When the last third
   holds fewer than four periods or three windows the reason says so: a short run cannot tell a
   limit cycle from a slowly settling transient;
5. **chatter**: over the last third the signal hits both its limits (``|y| >= 0.98 limit``)
   again and again (at least ``min_chatter`` alternations, and, for a periodic input of
   frequency ``f``, more than ``4 f`` alternations per second, since an input that drives the
   torque into its limits makes at most two per period): the torque bangs between the limits;
6. non-finite values or a divergence stop of the simulator are unstable outright.

A signal is unstable when any test fires; the run is unstable when any examined signal is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SignalVerdict:
    name: str
    stable: bool
    reason: str
    growth_rate: float
    oscillation_ratio: float
    amplitudes: list[float] = field(default_factory=list)


@dataclass
class Verdict:
    """Outcome of :func:`judge`."""

    verdict: str
    reason: str
    growth_rate: float
    oscillation_ratio: float
    window_s: float
    signals: list[SignalVerdict]

    @property
    def stable(self) -> bool:
        return self.verdict == "stable"


def _oscillation_amplitudes(t: np.ndarray, y: np.ndarray, edges: np.ndarray, freq: float | None,
                            harmonics: int) -> tuple[np.ndarray, np.ndarray]:
    amps, centres = [], []
    bounds = np.searchsorted(t, edges)  # t is sorted: each window is a slice
    for a, b, i, j in zip(edges[:-1], edges[1:], bounds[:-1], bounds[1:], strict=True):
        if j - i < 8:
            continue
        tt, yy = t[i:j], y[i:j]
        basis = _basis(tt, freq, harmonics)
        coef, *_ = np.linalg.lstsq(basis, yy, rcond=None)
        resid = yy - basis @ coef
        amps.append(float(np.sqrt(np.mean(resid * resid))))
        centres.append(0.5 * (a + b))
    return np.asarray(centres), np.asarray(amps)


def _basis(t: np.ndarray, freq: float | None, harmonics: int) -> np.ndarray:
    tt = t - t.mean()
    cols = [np.ones_like(tt), tt]
    if freq is not None and freq > 0:
        for h in range(1, harmonics + 1):
            w = 2 * math.pi * freq * h
            cols += [np.sin(w * t), np.cos(w * t)]
    return np.column_stack(cols)


def band_fraction(t: np.ndarray, y: np.ndarray, freq: float | None = None, harmonics: int = 3) -> tuple[float, float]:
    """Dominant frequency (Hz) of ``y``'s unexplained part and the fraction of its power near it."""
    from scipy.signal import welch

    if t.size < 64:
        return math.nan, 0.0
    basis = _basis(t, freq, harmonics)
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    resid = y - basis @ coef
    fs = 1.0 / float(np.median(np.diff(t)))
    f, p = welch(resid, fs=fs, nperseg=min(resid.size, 16384))
    total = float(p[1:].sum())
    if total <= 0:
        return math.nan, 0.0
    i = int(np.argmax(p[1:])) + 1
    near = (f >= f[i] / 1.5) & (f <= f[i] * 1.5)
    return float(f[i]), float(p[near].sum()) / total


def _chatter(y: np.ndarray, limit: float) -> int:
    """Alternations between the two limits (|y| >= 0.98 limit) in ``y``."""
    hi = y >= 0.98 * limit
    lo = y <= -0.98 * limit
    side = np.where(hi, 1, np.where(lo, -1, 0))
    side = side[side != 0]
    return int(np.count_nonzero(np.diff(side) != 0)) if side.size > 1 else 0


def judge_signal(name: str, t: np.ndarray, y: np.ndarray, *, start: float, window: float,
                 input_frequency: float | None = None, harmonics: int = 3, min_growth: float = 0.02,
                 floor: float = 1e-3, sustained_ratio: float = 0.1, max_decay: float = 0.3,
                 min_band_fraction: float = 0.5, limit: float | None = None,
                 min_chatter: int = 10, forcing_frequency: float | None = None) -> SignalVerdict:
    """Verdict for one signal (see the module notes for the tests and their parameters)."""
    if not np.all(np.isfinite(y)):
        return SignalVerdict(name, False, f"{name} is not finite", math.inf, math.inf)
    sel = t >= start
    ts, ys = t[sel], y[sel]
    if ts.size < 16 or ts[-1] - ts[0] < 2 * window:
        return SignalVerdict(name, True, f"{name}: run too short for an envelope test", 0.0, 0.0)
    n_win = int((ts[-1] - ts[0]) // window)
    edges = ts[0] + window * np.arange(n_win + 1)
    centres, amps = _oscillation_amplitudes(ts, ys, edges, input_frequency, harmonics)
    scale = float(np.sqrt(np.mean(ys * ys)))
    if scale == 0.0 or amps.size < 2:
        return SignalVerdict(name, True, f"{name} is constant", 0.0, 0.0, amps.tolist())
    ratio = amps / scale
    tiny = max(scale * 1e-9, 1e-12)
    logs = np.log(np.maximum(amps, tiny))
    growth = float(np.polyfit(centres, logs, 1)[0]) if amps.size >= 3 else 0.0
    last_third = ratio[-max(2, amps.size // 3):]
    osc = float(np.median(last_third))
    if growth > min_growth and amps[-1] >= 2 * amps[0] and ratio[-1] > floor:
        return SignalVerdict(name, False, f"{name}: oscillation envelope grows at {growth:.3g} 1/s "
                             f"(x{amps[-1] / max(amps[0], tiny):.3g} over the run)", growth, osc, amps.tolist())
    tail = ts >= centres[-len(last_third)] - window / 2
    if limit is not None and math.isfinite(limit):
        flips = _chatter(ys[tail], limit)
        span = float(ts[tail][-1] - ts[tail][0]) if tail.any() else 0.0
        f_force = forcing_frequency if forcing_frequency is not None else input_frequency
        forced = f_force is not None and span > 0 and flips / span <= 4 * f_force
        if flips >= min_chatter and not forced:
            return SignalVerdict(name, False, f"{name}: chatters between its limits +-{limit:g} "
                                 f"({flips} alternations in the last third)", growth, osc, amps.tolist())
    if osc > sustained_ratio and last_third[-1] >= (1 - max_decay) * last_third[0]:
        f_peak, frac = band_fraction(ts[tail], ys[tail], input_frequency, harmonics)
        if frac >= min_band_fraction:
            span = float(ts[tail][-1] - ts[tail][0])
            periods = span * f_peak if math.isfinite(f_peak) else 0.0
            short = (f"; seen over only {span:.3g} s ({periods:.2g} periods, {len(last_third)} windows): a "
                     "longer run tells a limit cycle from a slow transient"
                     if periods < 4 or len(last_third) < 3 else "")
            return SignalVerdict(name, False, f"{name}: sustained oscillation at {f_peak:.3g} Hz, "
                                 f"{100 * osc:.3g} % of its RMS, that does not decay (limit cycle){short}",
                                 growth, osc, amps.tolist())
        return SignalVerdict(name, True, f"{name}: residual of {100 * osc:.3g} % of its RMS is broadband "
                             f"(only {100 * frac:.3g} % of its power near {f_peak:.3g} Hz): noise, not an "
                             "oscillation", growth, osc, amps.tolist())
    return SignalVerdict(name, True, f"{name}: oscillation decays or stays small "
                         f"(growth {growth:.3g} 1/s, {100 * osc:.3g} % of RMS)", growth, osc, amps.tolist())


def analysis_window(round_trip: float) -> float:
    """Window long enough for a few periods of a delay-induced oscillation (period ~ 2-4 T)."""
    return max(2.0, 4.0 * round_trip)


def judge(t: np.ndarray, signals: dict[str, np.ndarray], *, start: float, round_trip: float,
          input_frequency: float | None = None, diverged_at: float | None = None,
          limits: dict[str, float] | None = None, forcing_frequency: float | None = None, **kwargs) -> Verdict:
    """Verdict of a run from its signals (typically ``u_m`` and ``F_r``); ``limits`` by signal name."""
    window = analysis_window(round_trip)
    if diverged_at is not None:
        return Verdict("unstable", f"the state diverged at t = {diverged_at:.3f} s", math.inf, math.inf, window, [])
    limits = limits or {}
    results = [judge_signal(name, t, y, start=start, window=window, input_frequency=input_frequency,
                            limit=limits.get(name), forcing_frequency=forcing_frequency, **kwargs)
               for name, y in signals.items()]
    bad = [r for r in results if not r.stable]
    pick = bad[0] if bad else max(results, key=lambda r: r.growth_rate) if results else None
    growth = max((r.growth_rate for r in results), default=0.0)
    osc = max((r.oscillation_ratio for r in results), default=0.0)
    return Verdict("unstable" if bad else "stable", pick.reason if pick else "no signals", growth, osc, window,
                   results)
