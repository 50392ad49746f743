"""Checks of the 2D drum model against the thesis and against time integration.

* The linearised viscous model (gravity off, k = 6000 N/m, c = 145.2 N s/m) must give
  the thesis's eq. 5.1 result (MODEL.md section 6): max F_total 419.2 N at 111.3 rpm
  and again at 150 rad/s.
* Harmonic-balance solutions of the nonlinear model must be periodic solutions of
  the same symbolic EOM integrated in time (:mod:`wm_casadi.timesim`, exact Jenkins
  stick/slip): started on the HB solution, the integration must stay on it (mean and
  amplitude of every DOF). With gravity off the HB means are the mechanism drift of
  MODEL.md section 1 (mean rocking angles of tenths of a radian); the integration
  started there must keep them. Where the gravity-free HB solution is unstable or
  does not exist, the test asserts that instead (the integration leaves it).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.config import load_config
from wm_casadi.continuation import ContinuationSettings, frequency_response, solve_fixed
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.models import build_model
from wm_casadi.run import run
from wm_casadi.timesim import initial_state_from_hb, simulate, steady_state

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RPM = 30.0 / math.pi
R_DRUM = 0.3  # m, Table 3.1 attachment radius (default)


def test_thesis_eq51_linear_viscous_design():
    cfg = load_config(CONFIGS / "2d_linear_viscous.toml",
                      ["model.gravity=false", "params.k=6000", "params.c=145.2"])
    res = run(cfg, progress=False, stability=False)
    t = res.table
    assert res.success
    ft, rpm = np.asarray(t["F_total"]), np.asarray(t["rpm"])
    # global maximum: 419-420 N (thesis 419.2 N)
    assert 418.8 <= ft.max() <= 420.2
    # the resonance peak near 111 rpm ...
    lo = (rpm > 80) & (rpm < 140)
    i = np.flatnonzero(lo)[np.argmax(ft[lo])]
    assert 418.8 <= ft[i] <= 420.2
    assert 109.0 <= rpm[i] <= 113.5
    # ... and the end of the range: the force rises again to the same level at 150 rad/s
    assert abs(t["omega"][-1] - 150.0) < 1e-9
    assert 418.8 <= ft[-1] <= 420.2
    # in between it is clearly lower (two separate maxima, not a plateau)
    mid = (rpm > 300) & (rpm < 900)
    assert ft[mid].max() < 0.8 * ft[i]


def _hb_stats(hb, x, omega):
    q = np.asarray(hb.sample(x, omega, None, n_fine=1024)["q"])
    mean = q.mean(axis=1)
    return mean, np.max(np.abs(q - mean[:, None]), axis=1)


def _compare(model, hb, x, omega, periods, tol):
    """Integrate from the HB solution; return (hb mean, hb amp, ts mean, ts amp) after checking."""
    m_hb, a_hb = _hb_stats(hb, x, omega)
    ss = steady_state(model, omega, (hb, x), n_periods=periods, min_periods=periods, tol=1e-12,
                      n_samples=512, rtol=1e-9)
    # scale per DOF: its amplitude, but at least the translational amplitude (for the
    # angle: divided by R, the rocking that moves an attachment point as far), since a
    # DOF that barely moves (theta below resonance) is a neutral direction of the
    # gravity-free suspension and creeps slowly (~1e-7 rad per period) in time
    a_xy = np.max(a_hb[:2])
    floor = np.array([a_xy if u == "m" else a_xy / R_DRUM for u in model.dof_units])
    scale = np.maximum(a_hb, floor)
    np.testing.assert_array_less(np.abs(ss.amplitude - a_hb) / scale, tol)
    np.testing.assert_array_less(np.abs(ss.mean - m_hb) / np.maximum(scale, np.abs(m_hb)), tol)
    return m_hb, a_hb, ss.mean, ss.amplitude


def _pad(hb_from, x, hb_to):
    """HB unknowns of ``hb_from`` written in the (larger) harmonic layout of ``hb_to``."""
    out = np.zeros(hb_to.n_x)
    out[:len(x)] = x  # harmonic-major layout: the low harmonics come first
    return out


# Gravity on: the physical model, no mechanism; every solution is found from the
# linear start by a fixed-speed Newton solve. Speeds: below resonance, the
# amplitude peak, and 150 rad/s.
@pytest.mark.parametrize("damper, H, N, speeds, tol", [
    ("viscous", 5, 64, (5.0, 10.47, 150.0), 1e-3),
    # friction: HB truncation (non-smooth forces) limits the agreement to ~1 %
    ("jenkins", 5, 128, (7.0, 11.53, 150.0), 1.5e-2),
])
def test_gravity_on_hb_matches_time_integration(damper, H, N, speeds, tol):
    _, model = build_model("2d", {}, {"damper": damper, "gravity": True})
    hb = HarmonicBalance(model, HBSettings(harmonics=H, points=N))
    for om in speeds:
        r = solve_fixed(hb, om)
        assert r.success, (om, r.message)
        _compare(model, hb, r.x, om, periods=20, tol=tol)


def test_gravity_off_viscous_drift_and_its_limits():
    """Gravity-free viscous model: the drifted HB solutions are reproduced where they are stable."""
    _, model = build_model("2d", {}, {"damper": "viscous", "gravity": False})
    hb = HarmonicBalance(model, HBSettings(harmonics=5, points=64))
    fr = frequency_response(hb, ContinuationSettings(omega_min=1.0, omega_max=26.0))
    assert fr.success
    # stable drifted solutions (Hill-stable points of the branch): mean rocking angle
    # 0.08 rad at 15.3 rad/s and 0.3 rad at 26 rad/s; the integration keeps both
    for om, theta_min in ((15.3, 0.06), (26.0, 0.25)):
        i = int(np.argmin(np.abs(fr.omega - om)))
        m_hb, _, m_ts, _ = _compare(model, hb, fr.x[i], fr.omega[i], periods=30, tol=2e-3)
        assert m_hb[2] > theta_min and m_ts[2] > theta_min  # the drift is real in both
    # resonance (9.3 rad/s): the branch's solution there is unstable (Hill); started
    # on it the integration leaves it within 30 periods (mean angle grows several-fold)
    i = int(np.argmin(np.abs(fr.omega - 9.3)))
    assert fr.omega[i] < 10.0
    m_hb, _ = _hb_stats(hb, fr.x[i], fr.omega[i])
    ss = steady_state(model, fr.omega[i], (hb, fr.x[i]), n_periods=30, min_periods=30, tol=1e-12,
                      n_samples=256, rtol=1e-9)
    assert abs(ss.mean[2]) > 3 * abs(m_hb[2])
    # 150 rad/s: no periodic solution near the centred one (the continued branch turns
    # back at 27.6 rad/s). HB with the mean balanced does not converge from the
    # mean-free solution, and the integration started on that orbit drifts steadily
    # along the zero-stiffness path (mean angle > 0.3 rad within 100 periods).
    om = 150.0
    hb0 = HarmonicBalance(model, HBSettings(harmonics=3, points=64, mean=False))
    r0 = solve_fixed(hb0, om)
    assert r0.success
    hb3 = HarmonicBalance(model, HBSettings(harmonics=3, points=64))
    x = np.concatenate([np.zeros(model.n_dof), r0.x])
    assert not solve_fixed(hb3, om, x, max_iters=30).success
    res = simulate(model, om, n_periods=100, y0=initial_state_from_hb(hb3, x, om), samples_per_period=32)
    first, last = res.q[2, :32].mean(), res.q[2, -32:].mean()
    assert abs(first) < 0.01 and last > 0.3


def test_gravity_off_jenkins_drift_reproduced():
    """Gravity-free Jenkins model: the drift is reproduced by time integration off resonance.

    Along the branch (H = 3) the mean rocking angle grows to 0.1 rad at the resonance
    and, past it, swings to -0.4 rad with the centre raised 6 cm at 23 rad/s; started
    on those HB solutions the integration keeps them (mean and amplitude). Around the
    F_total peak (10.78-12.6 rad/s) the drifted HB solutions are not reproduced: the
    integration leaves them within 20 periods (they are unstable in time; Hill's method
    with the AFT Jacobian of the Jenkins forces calls part of them stable, which is the
    approximation its docs warn about), so there the test asserts the departure.
    """
    _, model = build_model("2d", {}, {"damper": "jenkins", "gravity": False})
    hb = HarmonicBalance(model, HBSettings(harmonics=3, points=128))
    fr = frequency_response(hb, ContinuationSettings(omega_min=1.0, omega_max=23.0))
    assert fr.success

    def point(om, after=0):
        idx = np.flatnonzero(np.arange(len(fr.omega)) >= after)
        return int(idx[np.argmin(np.abs(fr.omega[idx] - om))])

    # below resonance (stuck dampers, no drift) and on the resonance flank (0.02 rad)
    for om in (7.0, 10.72):
        i = point(om)
        _compare(model, hb, fr.x[i], fr.omega[i], periods=20, tol=2e-2)
    i_peak = int(np.argmax([_hb_stats(hb, x, o)[1][1] for x, o in zip(fr.x, fr.omega)]))
    # past resonance: the drift (mean theta 0.11 rad at 14.4 rad/s, -0.42 rad at 22.8 rad/s)
    for om, th in ((14.4, 0.09), (22.8, -0.35)):
        i = point(om, after=i_peak)
        m_hb, _, m_ts, _ = _compare(model, hb, fr.x[i], fr.omega[i], periods=20, tol=2e-2)
        assert np.sign(m_hb[2]) == np.sign(th) and abs(m_hb[2]) > abs(th) and abs(m_ts[2]) > abs(th)
    # at the F_total peak of the branch the integration leaves the HB solution
    def f_total(x, o):
        F = np.asarray(hb.sample(x, o, None, n_fine=256)["F"])
        return float(np.sqrt(np.sum(np.max(np.abs(F - F.mean(axis=1, keepdims=True)), axis=1) ** 2)))

    i = int(np.argmax([f_total(x, o) for x, o in zip(fr.x, fr.omega)]))
    assert 10.7 < fr.omega[i] < 12.0
    m_hb, a_hb = _hb_stats(hb, fr.x[i], fr.omega[i])
    ss = steady_state(model, fr.omega[i], (hb, fr.x[i]), n_periods=20, min_periods=20, tol=1e-12,
                      n_samples=256, rtol=1e-9)
    assert abs(ss.mean[2] - m_hb[2]) > 0.05 or np.max(np.abs(ss.amplitude - a_hb) / a_hb) > 0.2
    # 150 rad/s: the dampers never slip; the centred solution from the linear start
    r = solve_fixed(hb, 150.0)
    assert r.success
    _compare(model, hb, r.x, 150.0, periods=20, tol=2e-2)
