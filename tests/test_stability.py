"""Hill's method against independent references: Liouville's trace formula and the fold
structure of the Duffing branch, the damped eigenvalues of linear drum models, and
Floquet multipliers from time-domain monodromy matrices (see also test_verify.py)."""
import math

import numpy as np
import pytest

from wm_casadi import ContinuationSettings, HarmonicBalance, HBSettings, build_model, frequency_response
from wm_casadi.continuation import solve_fixed
from wm_casadi.linearize import linearize
from wm_casadi.stability import (HillStability, StabilitySettings, branch_stability, hill_matrices,
                                 hill_stability)
from wm_casadi.verify import match_multipliers

DUFFING = dict(m=1.0, k=1.0, c=0.05, k3=0.1, F=0.18)


@pytest.fixture(scope="module")
def duffing():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=5, points=32))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0))
    assert fr.success, fr.message
    return fr, branch_stability(fr)


def test_duffing_unstable_exactly_between_the_folds(duffing):
    fr, bs = duffing
    assert len(fr.folds) == 2
    i1, i2 = fr.folds[0].index, fr.folds[1].index
    # points past the first fold up to the second fold lie on the middle (saddle) branch
    expected = np.ones(len(fr), int)
    expected[i1:i2] = 0
    np.testing.assert_array_equal(bs.stable, expected)
    # saddle: exactly one real multiplier outside the unit circle
    assert np.all(bs.n_unstable[i1:i2] == 1)
    mid = bs.multipliers[i1:i2]
    assert np.all(np.abs(mid.imag) < 1e-9) and np.all(np.max(mid.real, axis=1) > 1.0)


def test_duffing_bifurcations_are_the_two_folds(duffing):
    fr, bs = duffing
    kinds = [b.kind for b in bs.bifurcations]
    assert kinds == ["fold", "fold"]
    for b, f in zip(bs.bifurcations, fr.folds):
        assert b.detected_by == "stability"
        assert b.omega == pytest.approx(f.omega, abs=2e-4)
        assert abs(b.multiplier - 1.0) < 2e-3
        # the located point solves the HB equations at the fold: dR/dX is singular there
        D0, _, _ = hill_matrices(fr.hb, b.x, b.omega, fr.p)
        sv = np.linalg.svd(D0, compute_uv=False)
        assert sv[-1] / sv[0] < 1e-3


def test_duffing_liouville_trace(duffing):
    # one DOF: lambda1 + lambda2 = -c/m exactly (trace of the linearised state matrix)
    fr, bs = duffing
    s = bs.exponents.sum(axis=1)
    np.testing.assert_allclose(s.real, -DUFFING["c"] / DUFFING["m"], atol=1e-9)
    np.testing.assert_allclose(np.mod(s.imag + 0.5 * fr.omega[:, None].ravel(), fr.omega) - 0.5 * fr.omega,
                               0.0, atol=1e-9)


def test_selection_criteria_agree_on_duffing(duffing):
    fr, bs = duffing
    # the |Im| criterion is known to fail where Omega is far below the natural frequency:
    # the copy with the smallest |Im| is then one at the truncation edge (poorly resolved)
    h = HillStability(fr.hb, StabilitySettings(selection="imag"))
    for i in np.nonzero(fr.omega >= 0.6)[0][::9]:
        r = h.analyse(fr.x[i], fr.omega[i], fr.p)
        # different copies of the same exponent: equal to the truncation error at H = 5
        assert match_multipliers(r.multipliers, bs.multipliers[i]) < 1e-5
        assert r.stable == bool(bs.stable[i])


@pytest.mark.parametrize("gravity", [False, True])
def test_linear_drum_exponents_are_damped_eigenvalues(gravity):
    _, model = build_model("2d-linear", {"k": 4000.0, "c": 200.0}, {"damper": "viscous", "gravity": gravity})
    hb = HarmonicBalance(model, HBSettings(harmonics=2, points=16))
    lin = linearize(model)
    n = model.n_dof
    A = np.block([[np.zeros((n, n)), np.eye(n)],
                  [-np.linalg.solve(lin.M, lin.K), -np.linalg.solve(lin.M, lin.C)]])
    ref = np.linalg.eigvals(A)
    if not gravity:
        # independent closed form (thesis eq. 3.10): M_t x'' + 2c cos^2 x' + 2k cos^2 x = ...
        Mt, c, k, ct = 46.0, 200.0, 4000.0, 0.5
        lam = complex(-c * ct / Mt, math.sqrt(2 * k * ct / Mt - (c * ct / Mt) ** 2))
        assert match_multipliers(ref, [lam, lam.conjugate()] * 2) < 1e-10
    worst = 0.0
    hill = HillStability(hb)
    for om in np.linspace(1.0, 150.0, 25):
        x = solve_fixed(hb, om).x
        r = hill.analyse(x, om)
        assert r.stable
        worst = max(worst, match_multipliers(r.exponents, ref) / abs(ref).max())
    assert worst < 1e-10, worst


def test_parametric_instability_of_the_drum_is_bracketed_by_ns_and_pd():
    # The 2D drum with gravity has a parametric instability of its lightly damped modes near
    # 240-310 rpm (confirmed by the time-domain monodromy in test_verify.py): a complex pair
    # leaves the unit circle (Neimark-Sacker), meets the negative real axis outside it, and
    # the two real multipliers cross -1 (period doubling) inward and, later, the outer one.
    _, model = build_model("2d", {}, {"damper": "viscous", "gravity": True})
    hb = HarmonicBalance(model, HBSettings(harmonics=2, points=32))
    fr = frequency_response(hb, ContinuationSettings(omega_min=20.0, omega_max=35.0, step_max=0.05))
    assert fr.success, fr.message
    bs = branch_stability(fr)
    b = bs.bifurcations
    assert [x.kind for x in b] == ["neimark-sacker", "period-doubling", "period-doubling"]
    assert [(x.n_unstable_before, x.n_unstable_after) for x in b] == [(0, 2), (2, 1), (1, 0)]
    for x in b:
        assert abs(abs(x.multiplier) - 1.0) < 2e-3
    assert abs(np.angle(b[0].multiplier)) < np.pi - 0.3          # complex pair
    assert abs(b[1].multiplier + 1.0) < 2e-3 and abs(b[2].multiplier + 1.0) < 2e-3
    unstable = fr.omega[bs.stable == 0]
    assert b[0].omega < unstable.min() and unstable.max() < b[2].omega
    # located points are HB solutions between their neighbours on the refined branch
    # (the bracket ends of every located change are inserted into it)
    rf = bs.response
    assert len(rf) == len(fr) + int(np.sum(bs.inserted))
    for x in b:
        assert rf.omega[x.index - 1] <= x.omega <= rf.omega[x.index]
        assert rf.omega[x.index] - rf.omega[x.index - 1] < 1e-3
        assert np.linalg.norm(hb.residual(x.x, x.omega)) < 1e-8


def test_hill_result_fields_and_growth():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=3, points=16))
    x = solve_fixed(hb, 0.5).x
    r = hill_stability(hb, x, 0.5)
    T = 2 * math.pi / 0.5
    assert r.success and r.stable and len(r.exponents) == 2
    assert r.growth == pytest.approx(-0.025 * T, rel=1e-9)
    np.testing.assert_allclose(r.multipliers, np.exp(r.exponents * T))
    assert r.n_neutral == 0


def _hill_matrices_by_whole_graph_ad(hb, x, omega, p):
    """Reference: (Delta0, Delta1, Delta2) by AD of the whole HB residual with the extra inputs
    Y, Z (qd += Y E0, qdd += 2 Omega Y E1 + Z E0) at Y = Z = 0, sampled Jenkins march (the
    construction the chain-rule assembly replaced; MX, not expanded: a reference only)."""
    import casadi as ca
    from wm_casadi.hb import basis
    from wm_casadi.jenkins import jenkins_march_function
    m, N = hb.model, hb.N
    X, Y, Z = (ca.MX.sym(s, hb.n_x) for s in "XYZ")
    om, ps = ca.MX.sym("om"), ca.MX.sym("p", hb.n_p)
    E0, E1, E2 = (ca.DM(E) for E in basis(hb.H, hb.tau))
    Xm, Ym, Zm = (hb.coefficient_matrix(v) for v in (X, Y, Z))
    Q = ca.mtimes(Xm, E0)
    Qd = om * ca.mtimes(Xm, E1) + ca.mtimes(Ym, E0)
    Qdd = om ** 2 * ca.mtimes(Xm, E2) + 2 * om * ca.mtimes(Ym, E1) + ca.mtimes(Zm, E0)
    if m.n_hyst:
        S, KD, MU = hb._hyst.map(N)(Q, ps)
        march = jenkins_march_function(N)
        FH = ca.vertcat(*[ca.transpose(march(ca.transpose(S[i, :]), KD[i, 0], MU[i, 0])) for i in range(m.n_hyst)])
    else:
        FH = ca.DM.zeros(0, N)
    Rs, _ = hb._sample.map(N)(Q, Qd, Qdd, ca.DM(hb.tau).T, om, ps, FH)
    R = ca.vec(ca.mtimes(Rs, ca.DM(hb.projection()))) / ca.DM(hb.r_scale)
    f = ca.Function("ref", [X, om, ps, Y, Z], [ca.jacobian(R, v) for v in (X, Y, Z)])
    z = np.zeros(hb.n_x)
    return [np.asarray(ca.densify(d)) for d in f(x, omega, p, z, z)]


@pytest.mark.parametrize("kind, opts, hbs", [
    ("oscillator", {}, dict(harmonics=5, points=32)),                       # Duffing, AD Jacobian mode
    ("2d", {"damper": "viscous", "gravity": True}, dict(harmonics=2, points=16)),   # dr/dqd depends on q
    ("2d", {"damper": "jenkins", "gravity": True}, dict(harmonics=3, points=32)),
    ("2d", {"damper": "jenkins", "gravity": True}, dict(harmonics=3, points=32, jenkins="located")),
])
def test_hill_matrices_equal_whole_graph_ad(kind, opts, hbs):
    # the chain-rule assembly (per-sample Jacobians, the HB Jacobian as Delta0) gives the
    # matrices of the AD of the whole graph, at an arbitrary (non-solution) point
    _, model = build_model(kind, DUFFING if kind == "oscillator" else {}, opts)
    hb = HarmonicBalance(model, HBSettings(**hbs))
    x = np.random.default_rng(3).normal(size=hb.n_x) * 0.5
    p = model.param_values
    got = hill_matrices(hb, x, 7.3, p)
    ref = _hill_matrices_by_whole_graph_ad(hb, x, 7.3, p)
    for g, r in zip(got, ref):
        assert g.shape == r.shape
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-12 * np.abs(r).max())
    assert np.abs(ref[1]).max() > 0 and np.abs(ref[2]).max() > 0
