"""Harmonic balance: AD Jacobians against finite differences, layout, and HB against
time integration of the same equations (wm_casadi.timesim)."""
import numpy as np
import pytest

from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.models import build_model
from wm_casadi.timesim import steady_state

DUFFING = {"k3": 0.1, "F": 0.18, "c": 0.05}  # m = k = 1
JENKINS = {"m": 1.0, "k": 1.0, "c": 0.02, "kd": 1.0, "muN": 0.1, "F": 0.3}


def newton(hb, x, omega, tol=1e-11, maxit=50):
    """Damped Newton on R(x, omega) = 0 at fixed omega (the test's own solver)."""
    for _ in range(maxit):
        R, J, _ = hb.jacobian(x, omega)
        R, J = R.copy(), J.copy()
        nr = np.linalg.norm(R)
        if nr < tol:
            return x
        dx = np.linalg.solve(J, -R)
        lam = 1.0
        while True:
            xn = x + lam * dx
            if np.linalg.norm(hb.residual(xn, omega)) < (1 - 0.25 * lam) * nr or lam < 1e-3:
                break
            lam /= 2
        x = xn
    raise AssertionError(f"HB Newton did not converge at omega = {omega}: |R| = {nr:.3e}")


def first_harmonic_start(hb, omega, A_c, A_s):
    x = hb.zero()
    x[hb.index(0, "c1")] = A_c / hb.x_scale[hb.index(0, "c1")]
    x[hb.index(0, "s1")] = A_s / hb.x_scale[hb.index(0, "s1")]
    return x


def duffing_h1(omega, branch):
    """Single-harmonic Duffing solution q = Xc cos + Xs sin (branch: 'low' / 'high')."""
    k3, F, c = DUFFING["k3"], DUFFING["F"], DUFFING["c"]
    a, b = 0.75 * k3, 1 - omega ** 2
    u = np.roots([a * a, 2 * a * b, b * b + (c * omega) ** 2, -F * F])
    u = np.sort(u[np.abs(u.imag) < 1e-9].real)
    u = u[u > 0]
    A2 = u[-1] if branch == "high" else u[0]
    kk = b + a * A2
    D = kk ** 2 + (c * omega) ** 2
    return F * kk / D, F * c * omega / D


def amplitude(q):
    return np.max(np.abs(q - q.mean()))


# ------------------------------------------------------------------ Jacobians
def _fd_check(hb, x, omega, h=1e-6, rel=1e-6):
    p = hb.model.param_values
    R, J, Jo = [a.copy() for a in hb.jacobian(x, omega)]
    np.testing.assert_allclose(R, hb.residual(x, omega), rtol=0, atol=1e-13 * max(1, np.abs(R).max()))
    Jfd = np.zeros_like(J)
    for i in range(hb.n_x):
        e = np.zeros(hb.n_x)
        e[i] = h
        Jfd[:, i] = (hb.residual(x + e, omega) - hb.residual(x - e, omega)) / (2 * h)
    scale = np.abs(J).max()
    assert scale > 0
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=rel * scale)
    Jo_fd = (hb.residual(x, omega + h) - hb.residual(x, omega - h)) / (2 * h)
    np.testing.assert_allclose(Jo, Jo_fd, rtol=0, atol=rel * max(np.abs(Jo).max(), 1e-12) * 10)
    Jp = hb.jacobian_p(x, omega)
    Jp_fd = np.zeros_like(Jp)
    for i in range(hb.n_p):
        hp = h * max(abs(p[i]), 1.0)
        pp, pm = p.copy(), p.copy()
        pp[i] += hp
        pm[i] -= hp
        Jp_fd[:, i] = (hb.residual(x, omega, pp) - hb.residual(x, omega, pm)) / (2 * hp)
    np.testing.assert_allclose(Jp, Jp_fd, rtol=0, atol=rel * np.abs(Jp).max())
    return J, Jfd


def test_duffing_jacobians_equal_finite_differences():
    _, m = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(m, HBSettings(harmonics=3))
    rng = np.random.default_rng(3)
    x = rng.normal(size=hb.n_x) * 5  # O(1) m amplitudes: the cubic term matters
    _fd_check(hb, x, 1.3)


def test_jenkins_jacobians_equal_finite_differences_while_slipping():
    _, m = build_model("oscillator", JENKINS)
    hb = HarmonicBalance(m, HBSettings(harmonics=3, points=64))
    rng = np.random.default_rng(5)
    x = rng.normal(size=hb.n_x) * 0.3
    x[hb.index(0, "c1")] = 3.0  # 0.45 m >> muN/kd = 0.1 m: the element slips
    f = hb.sample(x, 1.1, n_fine=hb.N)["f_h"][0]
    assert np.any(np.isclose(np.abs(f), 0.1, rtol=1e-12)) and np.any(np.abs(f) < 0.099)
    J1, Jfd1 = _fd_check(hb, x, 1.1, h=1e-6)
    # the march is piecewise linear: a smaller step gives the same slopes unless a kink
    # lies within the step (which would make the comparison meaningless)
    _, Jfd2 = _fd_check(hb, x, 1.1, h=2.5e-7)
    np.testing.assert_allclose(Jfd1, Jfd2, rtol=0, atol=1e-6 * np.abs(J1).max())
    # the friction element contributes (a stuck-only element would give a constant J)
    hb0 = HarmonicBalance(build_model("oscillator", dict(JENKINS, muN=100.0))[1],
                          HBSettings(harmonics=3, points=64))
    assert np.abs(hb0.jacobian(x, 1.1)[1] - J1).max() > 1e-2 * np.abs(J1).max()


def test_mean_false_layout():
    _, m = build_model("oscillator", JENKINS)
    full = HarmonicBalance(m, HBSettings(harmonics=3, points=64))
    nomean = HarmonicBalance(m, HBSettings(harmonics=3, points=64, mean=False))
    assert nomean.n_x == full.n_x - m.n_dof == 6
    assert nomean.labels == ["s1", "c1", "s2", "c2", "s3", "c3"]
    assert nomean.index(0, "s1") == 0 and full.index(0, "s1") == 1
    rng = np.random.default_rng(11)
    x0 = rng.normal(size=nomean.n_x)
    x0[nomean.index(0, "c1")] = 3.0
    xf = np.concatenate([[0.0], x0])
    Xm = nomean.coefficient_matrix(x0)
    assert Xm.shape == (1, 7) and Xm[0, 0] == 0.0
    np.testing.assert_allclose(Xm, full.coefficient_matrix(xf))
    # same equations without the mean row; Jacobian is the matching sub-block
    np.testing.assert_allclose(nomean.residual(x0, 0.9), full.residual(xf, 0.9)[1:], atol=1e-13)
    R0, J0, Jo0 = [a.copy() for a in nomean.jacobian(x0, 0.9)]
    R1, J1, Jo1 = [a.copy() for a in full.jacobian(xf, 0.9)]
    np.testing.assert_allclose(J0, J1[1:, 1:], atol=1e-12)
    np.testing.assert_allclose(Jo0, Jo1[1:], atol=1e-12)
    np.testing.assert_allclose(nomean.sample(x0, 0.9)["q"], full.sample(xf, 0.9)["q"], atol=1e-13)


# ------------------------------------------------------------------ HB vs time integration
@pytest.fixture(scope="module")
def duffing():
    _, m = build_model("oscillator", DUFFING)
    return m, HarmonicBalance(m, HBSettings(harmonics=7))


# (omega, H = 1 branch to start Newton from, start the time integration from rest?)
DUFFING_CASES = [(0.5, "low", True), (1.0, "low", False), (1.2, "high", False),
                 (1.2, "low", False), (2.0, "low", True)]


@pytest.mark.parametrize("omega,branch,from_rest", DUFFING_CASES)
def test_duffing_hb_matches_time_integration(duffing, omega, branch, from_rest):
    """Measured relative amplitude differences (H = 7): 6e-9 (0.5, from rest), 9e-10 (1.0),
    4e-8 (1.2 upper branch, A = 2.55 m), 7e-12 (1.2 lower, A = 0.42 m), 5e-11 (2.0, from
    rest); asserted 1e-6."""
    m, hb = duffing
    x = newton(hb, first_harmonic_start(hb, omega, *duffing_h1(omega, branch)), omega)
    q_hb = hb.sample(x, omega, n_fine=1024)["q"][0]
    A_hb = amplitude(q_hb)
    if from_rest:
        ss = steady_state(m, omega, tol=1e-8, n_periods=1500)
    else:
        ss = steady_state(m, omega, (hb, x), tol=1e-8)
    assert ss.success, ss.message
    assert ss.amplitude[0] == pytest.approx(A_hb, rel=1e-6)
    # the whole period, phase included (same uniform phase grid)
    assert np.abs(ss.q[0] - q_hb).max() < 1e-6 * A_hb


def test_duffing_coexisting_branches_are_distinct(duffing):
    m, hb = duffing
    amps = []
    for branch in ("low", "high"):
        x = newton(hb, first_harmonic_start(hb, 1.2, *duffing_h1(1.2, branch)), 1.2)
        amps.append(amplitude(hb.sample(x, 1.2, n_fine=256)["q"][0]))
    assert amps[1] > 5 * amps[0]  # about 2.5 m against 0.42 m


@pytest.fixture(scope="module")
def jenkins_hb():
    _, m = build_model("oscillator", JENKINS)
    return m, HarmonicBalance(m, HBSettings(harmonics=11, points=256))


@pytest.mark.parametrize("omega,from_rest", [(0.6, False), (1.2, False), (2.0, True)])
def test_jenkins_oscillator_hb_matches_time_integration(jenkins_hb, omega, from_rest):
    """Mass-spring-Jenkins oscillator, H = 11, N = 256. Measured relative amplitude
    differences HB vs time integration: 7.7e-6 (0.6), 2.5e-5 (1.2), 3.3e-7 (2.0);
    whole-period max |q_HB - q_TI| / A: 1.4e-4, 4.6e-5, 1.4e-5; friction force
    max |f_HB - f_TI| / muN: 4.5e-4, 2.1e-4, 1.8e-5 (the same from rest at 0.6 and 1.2)."""
    m, hb = jenkins_hb
    k_stuck = JENKINS["k"] + JENKINS["kd"]
    X = JENKINS["F"] / (k_stuck - omega ** 2 + 1j * JENKINS["c"] * omega)  # stuck linear
    x = newton(hb, first_harmonic_start(hb, omega, X.real, -X.imag), omega)
    smp = hb.sample(x, omega, n_fine=1024)
    q_hb, f_hb = smp["q"][0], smp["f_h"][0]
    A_hb = amplitude(q_hb)
    assert A_hb > 0.1  # the element slips (muN/kd = 0.1 m)
    if from_rest:
        ss = steady_state(m, omega, tol=1e-8)
    else:
        ss = steady_state(m, omega, (hb, x), tol=1e-8)
    assert ss.success, ss.message
    assert ss.amplitude[0] == pytest.approx(A_hb, rel=1e-4)
    assert np.abs(ss.q[0] - q_hb).max() < 1e-3 * A_hb
    # friction force waveform (re-marched HB force vs event-based integration)
    assert np.abs(ss.f_h[0] - f_hb).max() < 2e-3 * JENKINS["muN"]
    assert sum(e.kind != "stick" for e in ss.events) == 2  # one slip each way per period
