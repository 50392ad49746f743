"""Continuation against closed forms: the single-harmonic Duffing curve (thesis eq. 2.10)."""
import numpy as np
import pytest

from wm_casadi import ContinuationSettings, HarmonicBalance, HBSettings, build_model, frequency_response
from wm_casadi.continuation import newton

DUFFING = dict(m=1.0, k=1.0, c=0.05, k3=0.1, F=0.18)


def duffing_h1_amplitudes(omega, m, k, c, k3, F):
    """Real positive roots A of [(k - m w^2) A + 3/4 k3 A^3]^2 + (c w A)^2 = F^2."""
    a = k - m * omega ** 2
    b = 0.75 * k3
    # in z = A^2: b^2 z^3 + 2ab z^2 + (a^2 + c^2 w^2) z - F^2 = 0
    roots = np.roots([b * b, 2 * a * b, a * a + (c * omega) ** 2, -F * F])
    z = roots[(abs(roots.imag) < 1e-9 * max(1, abs(roots).max())) & (roots.real > 0)].real
    return np.sqrt(np.sort(z))


@pytest.fixture(scope="module")
def duffing_h1():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    return frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0))


def test_duffing_h1_equals_closed_form_along_whole_branch(duffing_h1):
    fr = duffing_h1
    assert fr.success, fr.message
    worst = 0.0
    n_multi = 0
    for i, om in enumerate(fr.omega):
        C = fr.coefficients(i)
        A = np.hypot(C[0, 1], C[0, 2])
        ref = duffing_h1_amplitudes(om, **DUFFING)
        n_multi += len(ref) == 3
        worst = max(worst, np.min(np.abs(ref - A)) / A)
        assert abs(C[0, 0]) < 1e-12  # odd nonlinearity: no mean
    assert worst < 1e-6, worst
    # the branch passes through the three-solution region, i.e. both folds
    assert n_multi > 10
    assert len(fr.folds) == 2
    assert [f.kind for f in fr.folds] == ["turn back", "turn forward"]


def test_fold_speeds_match_closed_form(duffing_h1):
    # folds of the closed-form curve: where the number of real roots changes
    om = np.linspace(1.0, 1.4, 40001)
    n = np.array([len(duffing_h1_amplitudes(w, **DUFFING)) for w in om])
    edges = om[np.nonzero(np.diff(n))[0]]
    lo, hi = edges.min(), edges.max()
    got = sorted(f.omega for f in duffing_h1.folds)
    assert got[0] == pytest.approx(lo, abs=2e-3)
    assert got[1] == pytest.approx(hi, abs=2e-3)


def test_branch_points_keep_residual_and_iterations(duffing_h1):
    fr = duffing_h1
    assert len(fr.residual) == len(fr.omega) == len(fr.newton_iters)
    assert np.all(fr.residual < 1e-8)
    assert np.all(fr.newton_iters >= 0)
    assert fr.omega[0] == pytest.approx(0.1) and fr.omega[-1] == pytest.approx(3.0)


def test_arclength_sphere_method_gives_same_curve():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0, method="arclength"))
    assert fr.success and len(fr.folds) == 2
    for i in range(0, len(fr), 7):
        A = np.hypot(*fr.coefficients(i)[0, 1:3])
        assert np.min(abs(duffing_h1_amplitudes(fr.omega[i], **DUFFING) - A)) / A < 1e-6


def test_failure_returns_partial_branch_and_names_the_speed():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    # one Newton iteration allowed per step: the corrector cannot converge
    s = ContinuationSettings(omega_min=0.1, omega_max=3.0, max_iters=2, tol=1e-14, step=0.2, step_min=0.1)
    fr = frequency_response(hb, s)
    assert not fr.success
    assert "rad/s" in fr.message and "rpm" in fr.message
    assert len(fr) >= 1  # what was computed is kept


def test_newton_levenberg_marquardt_on_singular_system():
    # G(y) = (y0^2, y1 - 1): singular Jacobian at the root y0 = 0
    def fun(y):
        return np.array([y[0] ** 2, y[1] - 1.0]), np.array([[2 * y[0], 0.0], [0.0, 1.0]])

    r = newton(fun, np.array([1.0, 0.0]), tol=1e-10, max_iters=100)
    assert r.success and abs(r.x[1] - 1.0) < 1e-9 and abs(r.x[0]) < 1e-4


def test_restart_is_backfilled_so_the_speed_range_is_covered():
    """configs/2d_friction_thesis.toml leaves its branch at 31.81 rad/s and restarts at 31.87: the
    restarted branch is followed backwards below 31.81 (issue 18, item 5), and without the
    backfill the range between is not covered."""
    from pathlib import Path

    from wm_casadi.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "2d_friction_thesis.toml",
                      ["continuation.omega_max=33"])
    _, model = cfg.build()
    hb = HarmonicBalance(model, cfg.hb)
    fr = frequency_response(hb, cfg.continuation)
    assert fr.success and len(fr.gaps) == 1
    g = fr.gaps[0]
    assert g.backfilled and g.omega_to > g.omega_from
    new = fr.omega[fr.segment == 1]
    assert new[0] < g.omega_from and np.any(np.isclose(new, g.omega_to))
    # every residual is converged on the backfilled piece too
    assert np.all(fr.residual[fr.segment == 1] < 1e-8)
    import dataclasses

    off = frequency_response(hb, dataclasses.replace(cfg.continuation, backfill=0))
    assert not off.gaps[0].backfilled
    assert off.omega[off.segment == 1][0] == pytest.approx(g.omega_to)
    assert len(fr) > len(off)
