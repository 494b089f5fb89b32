"""Transparency metrics on responses with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.analysis.metrics import analyze
from hil.analysis.transparency import sine_fit, step_response, tracking_metrics
from tests.analysis_synth import constant_events, scenario, write_recording

DT = 1e-3
TAU = 0.5  # s
T_STEP = 1.0


def first_order(t, tau=TAU, t0=T_STEP):
    return np.where(t >= t0, 1.0 - np.exp(-(t - t0) / tau), 0.0)


def test_first_order_step_through_the_pipeline(tmp_path):
    # F_h: unit step at 1 s; F_r: 1 - exp(-(t - 1)/tau). Closed form: rise 10-90 % = tau ln 9
    # = 2.197 tau, 2 % settling = tau ln 50 = 3.912 tau, no overshoot, steady-state ratio 1.
    scen = scenario(["duration=20s"])
    t = np.arange(0, 20.0, DT)
    f_h = np.where(t >= T_STEP, 1.0, 0.0)
    f_r = first_order(t)
    # position: x_m a first-order response too, x_s = K_p x_m delayed by exactly the forward delay
    k_p, t_ms = 0.2, 0.12
    x_m = first_order(t, tau=2 * TAU)
    x_s = k_p * first_order(t - t_ms, tau=2 * TAU)
    n = t.size
    events = constant_events("m2s", n, t_ms) + constant_events("s2m", n, 0.18)
    path = write_recording(
        tmp_path / "step.mcap",
        scen=scen,
        t=t,
        master={"f_h": f_h, "f_r": f_r, "x_m": x_m},
        slave={"x_s": x_s},
        events=events,
    )
    tr = analyze(path, stability=False).metrics["transparency"]
    f = tr["force"]
    # crossings are interpolated linearly between 1 ms samples: error << 1 ms
    assert f["rise_time_s"] == pytest.approx(math.log(9) * TAU, abs=1e-4)
    assert f["settling_time_s"] == pytest.approx(math.log(50) * TAU, abs=1e-4)
    assert f["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
    assert f["steady_state_ratio"] == pytest.approx(1.0, abs=1e-9)  # exp(-15.2/0.5) ~ 6e-14
    p = tr["position"]
    assert tr["reference_delay_s"] == pytest.approx(t_ms, abs=1e-12)
    # x_s is exactly the shifted, scaled reference: no tracking error at all
    assert p["rms_error"] < 1e-12 and p["max_error"] < 1e-12
    assert p["steady_state_ratio"] == pytest.approx(1.0, abs=1e-9)
    # the step metrics of x_s are measured from the operator's step: the first-order times of
    # the 2 tau lag plus the 120 ms shift
    assert p["rise_time_s"] == pytest.approx(math.log(9) * 2 * TAU, abs=1e-4)
    assert p["settling_time_s"] == pytest.approx(math.log(50) * 2 * TAU + t_ms, abs=1e-4)


def test_overshoot_of_a_second_order_step():
    # zeta = 0.5: overshoot exp(-pi zeta / sqrt(1 - zeta^2)) = 16.30 %
    t = np.arange(0, 30, DT)
    wn, zeta = 2.0, 0.5
    wd = wn * math.sqrt(1 - zeta**2)
    tt = np.maximum(t - T_STEP, 0.0)
    y = np.where(
        t >= T_STEP,
        1 - np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * tt)),
        0.0,
    )
    out = step_response(t, y, T_STEP, t[-1] + 1)
    want = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert out["overshoot_pct"] == pytest.approx(want, abs=0.01)
    # the 2 % envelope exp(-zeta wn t)/sqrt(1 - zeta^2) = 0.02 bounds the settling time
    bound = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    assert 0.7 * bound < out["settling_time_s"] <= bound + 1e-3


def test_sine_amplitude_ratio_and_phase_lag():
    f, lag = 0.2, math.radians(40.0)
    t = np.arange(0, 60, DT)
    r = np.where(t >= 1, np.sin(2 * np.pi * f * (t - 1)), 0.0)
    y = np.where(t >= 1, 0.5 * np.sin(2 * np.pi * f * (t - 1) - lag), 0.0) + 0.3  # plus an offset
    m = tracking_metrics(t, y, r, kind="sine", changes=[1.0], frequency=f)
    assert m["sine"]["amplitude_ratio"] == pytest.approx(0.5, abs=1e-9)
    assert m["sine"]["phase_lag_deg"] == pytest.approx(40.0, abs=1e-6)
    # with a model lag of 400 deg the branch nearest it is reported
    m = tracking_metrics(t, y, r, kind="sine", changes=[1.0], frequency=f, theory_lag_deg=395.0)
    assert m["sine"]["phase_lag_deg"] == pytest.approx(400.0, abs=1e-6)


def test_sine_fit_recovers_a_phasor():
    t = np.arange(0, 10, DT)
    y = 2.0 * np.sin(2 * np.pi * 1.5 * t + 0.3) + 0.1 * t
    ph, res = sine_fit(t, y, 1.5)
    assert abs(ph) == pytest.approx(2.0, abs=1e-9)
    assert math.atan2(ph.imag, ph.real) == pytest.approx(0.3, abs=1e-9)
    assert res < 1e-9


def test_error_metrics_and_nrmse():
    t = np.arange(0, 10, DT)
    r = np.where(t >= 1, 2.0, 0.0)
    y = r + np.where(t >= 1, 0.1, 0.0)  # a constant 0.1 offset after the step
    m = tracking_metrics(t, y, r, kind="step", changes=[1.0], frequency=None)
    assert m["rms_error"] == pytest.approx(0.1, abs=1e-12)
    assert m["nrmse"] == pytest.approx(0.05, abs=1e-12)  # 0.1 over the step height 2
    assert m["max_error"] == pytest.approx(0.1, abs=1e-12)
    assert m["steady_state_ratio"] == pytest.approx(1.05, abs=1e-12)
