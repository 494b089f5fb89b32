"""The stability verdict on synthetic signals with known behaviour."""

from __future__ import annotations

import numpy as np

from hil.analysis.verdict import band_fraction, judge

T = np.arange(0, 60, 1e-3)
RNG = np.random.default_rng(1)


def verdict(y, **kw):
    return judge(T, {"y": y}, start=1.0, round_trip=0.5, **kw)


def test_decaying_oscillation_is_stable():
    y = 1 - np.exp(-0.3 * T) * np.cos(2 * T)
    v = verdict(y)
    assert v.verdict == "stable" and v.growth_rate < -0.2


def test_growing_oscillation_is_unstable_with_its_rate():
    y = 1e-3 * np.exp(0.1 * T) * np.sin(2 * T)
    v = verdict(y)
    assert v.verdict == "unstable" and "grows" in v.reason
    assert abs(v.growth_rate - 0.1) < 0.02


def test_saturated_limit_cycle_is_unstable():
    y = np.clip(5 * np.sin(1.5 * T), -2, 2)  # bounded, never grows, never decays
    v = verdict(y)
    assert v.verdict == "unstable" and "limit cycle" in v.reason
    assert "longer run" not in v.reason  # 60 s: a last third of 9 windows, 4.6 periods at 0.24 Hz


def test_a_short_run_says_its_limit_cycle_evidence_is_short():
    short = T < 10  # 10 s: 4 windows of 2 s after start, the last third is 2 of them
    y = 0.3 * np.sin(2 * np.pi * 0.9 * T[short]) + 1.0
    v = judge(T[short], {"y": y}, start=1.0, round_trip=0.5)
    assert v.verdict == "unstable" and "limit cycle" in v.reason
    assert "2 windows" in v.reason and "longer run" in v.reason


def test_forced_sine_response_is_stable():
    y = 0.8 * np.sin(2 * np.pi * 0.2 * T - 0.7) + 0.05 * np.sin(2 * np.pi * 0.6 * T)  # with a 3rd harmonic
    assert verdict(y, input_frequency=0.2).verdict == "stable"


def test_broadband_noise_is_not_an_oscillation():
    y = 1.0 + 0.3 * RNG.standard_normal(T.size)
    v = verdict(y)
    assert v.verdict == "stable" and "broadband" in v.reason
    f, frac = band_fraction(T[T > 40], np.sin(3 * T[T > 40]))
    assert abs(f - 3 / (2 * np.pi)) < 0.05 and frac > 0.9


def test_chatter_between_limits_is_unstable():
    y = np.where(RNG.random(T.size) > 0.5, 18.0, -18.0)
    assert verdict(y, limits={"y": 18.0}).verdict == "unstable"
    assert "chatters" in verdict(y, limits={"y": 18.0}).reason


def test_divergence_and_non_finite():
    assert judge(T, {"y": np.ones_like(T)}, start=1, round_trip=0.5, diverged_at=3.0).verdict == "unstable"
    y = np.ones_like(T)
    y[-1] = np.nan
    assert verdict(y).verdict == "unstable"


def test_one_large_sample_is_not_instability():
    y = np.exp(-T)
    y[30000] = 100.0
    assert verdict(y).verdict == "stable"
