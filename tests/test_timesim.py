"""Time integration with exact stick/slip against closed forms and energy balances."""
import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.jenkins import jenkins_force
from wm_casadi.model import SymbolicModel
from wm_casadi.models import build_model
from wm_casadi.timesim import (SimState, TimeIntegrator, initial_state_from_hb, simulate,
                               steady_state)


def matrix_model(M, K, C, F, elements=()):
    """n-DOF model M q'' + C q' + K q + sum_i a_i f_i = F cos(tau), s_i = a_i . q.

    ``elements``: sequence of (a_i, kd_i, muN_i). Built directly on the model contract,
    independent of the package's model library.
    """
    M, K, C, F = (np.asarray(a, float) for a in (M, K, C, F))
    n = M.shape[0]
    q, qd, qdd = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("qdd", n)
    tau, om, p = ca.SX.sym("tau"), ca.SX.sym("Omega"), ca.SX.sym("p", 0)
    nh = len(elements)
    fh = ca.SX.sym("fh", nh)
    A = np.array([e[0] for e in elements], float).reshape(nh, n)
    gen = ca.mtimes(ca.DM(A.T), fh) if nh else ca.SX.zeros(n)
    r = ca.DM(F) * ca.cos(tau) - ca.mtimes(ca.DM(M), qdd) - ca.mtimes(ca.DM(C), qd) \
        - ca.mtimes(ca.DM(K), q) - gen
    s_h = ca.mtimes(ca.DM(A), q) if nh else ca.SX(0, 1)
    kd = ca.vertcat(*[ca.SX(e[1]) for e in elements]) if nh else ca.SX(0, 1)
    mu = ca.vertcat(*[ca.SX(e[2]) for e in elements]) if nh else ca.SX(0, 1)
    return SymbolicModel(name="matrix", dofs=tuple(f"q{i}" for i in range(n)),
                         dof_units=("m",) * n, q=q, qd=qd, qdd=qdd, tau=tau, omega=om, p=p,
                         param_names=(), param_values=np.zeros(0), residual=r, fh=fh,
                         s_h=s_h, kd=kd, muN=mu, dof_scale=np.ones(n), force_scale=np.ones(n))


# ------------------------------------------------------------------ linear closed forms
@pytest.mark.parametrize("omega", [0.8, 1.0])
def test_linear_oscillator_steady_state_closed_form(omega):
    m_, c, k, F = 1.0, 0.05, 1.0, 0.18
    _, model = build_model("oscillator", {"k3": 0.0, "F": F, "c": c})
    ss = steady_state(model, omega, tol=1e-8, n_samples=512)
    assert ss.success, ss.message
    X = F / (k - m_ * omega ** 2 + 1j * c * omega)
    z = X * np.exp(1j * ss.tau)
    A = abs(X)
    np.testing.assert_allclose(ss.q[0], z.real, rtol=0, atol=1e-7 * A)
    np.testing.assert_allclose(ss.qd[0], (1j * omega * z).real, rtol=0, atol=1e-7 * A * omega)
    assert ss.amplitude[0] == pytest.approx(A, rel=1e-6)
    assert ss.contraction == pytest.approx(math.exp(-c / (2 * m_) * 2 * math.pi / omega), rel=0.05)


def test_two_dof_mass_coupled_steady_state_closed_form():
    M = [[2.0, 0.5], [0.5, 1.0]]
    K = [[3.0, -1.0], [-1.0, 2.0]]
    C = 0.05 * np.array(K) + 0.02 * np.array(M)
    F = [1.0, 0.0]
    model = matrix_model(M, K, C, F)
    omega = 1.3
    ss = steady_state(model, omega, tol=1e-8, n_samples=256)
    assert ss.success, ss.message
    X = np.linalg.solve(np.array(K) - omega ** 2 * np.array(M) + 1j * omega * C, F)
    qex = (X[:, None] * np.exp(1j * ss.tau)[None, :]).real
    np.testing.assert_allclose(ss.q, qex, rtol=0, atol=1e-7 * np.abs(X).max())


# ------------------------------------------------------------------ stick/slip events
def exact_free_jenkins(m, k, kd, muN, q0, v0, max_events=200):
    """Closed-form free vibration of m q'' + k q + f_J = 0 (piecewise harmonic).

    Stuck: omega_s^2 = (k + kd)/m about kd w/(k + kd); slipping in sigma:
    omega_0^2 = k/m about -sigma muN/k, until the velocity changes sign. Returns the
    transitions [(t, kind, s)] and the time the element sticks for good.
    """
    ws, w0 = math.sqrt((k + kd) / m), math.sqrt(k / m)
    t, q, v, w, mode = 0.0, q0, v0, q0, 0  # f = kd (q - w) = 0 at the start
    events = []
    while len(events) < max_events:
        if mode == 0:
            qe = kd * w / (k + kd)
            A, B = q - qe, v / ws
            R, phi = math.hypot(A, B), math.atan2(B, A)
            roots = []
            for sig in (1, -1):
                c = w + sig * muN / kd - qe
                if abs(c) < R * (1 - 1e-9):  # a tangential touch is not a transition
                    a = math.acos(c / R)
                    for th in (phi + a, phi - a):
                        th %= 2 * math.pi
                        if th > 1e-9:
                            roots.append((th / ws, sig))
            if not roots:
                return events, t
            dt, sig = min(roots)
            th = ws * dt
            q, v = qe + A * math.cos(th) + B * math.sin(th), ws * (-A * math.sin(th) + B * math.cos(th))
            mode = sig
            events.append((t + dt, "slip+" if sig > 0 else "slip-", q))
        else:
            sig = mode
            A, B = q + sig * muN / k, v / w0
            th = math.atan2(B, A) % math.pi
            dt = th / w0
            q, v = -sig * muN / k + A * math.cos(th) + B * math.sin(th), 0.0
            w = q - sig * muN / kd
            mode = 0
            events.append((t + dt, "stick", q))
        t += dt
    raise AssertionError("no final stick")


def test_free_jenkins_oscillator_events_and_energy():
    m_, k, kd, muN, v0 = 1.0, 1.0, 4.0, 0.5, 3.0
    _, model = build_model("oscillator", {"m": m_, "k": k, "c": 0.0, "kd": kd, "muN": muN, "F": 0.0})
    ex, t_stuck = exact_free_jenkins(m_, k, kd, muN, 0.0, v0)
    assert len(ex) >= 6
    t_end = t_stuck + 0.5 * math.pi / math.sqrt((k + kd) / m_)  # stop before the tangency
    res = simulate(model, 1.0, (0.0, t_end), y0=([0.0], [v0], [0.0]), rtol=1e-11)
    assert res.success, res.message
    got = [(e.t, e.kind, e.s) for e in res.events]
    assert [g[1] for g in got] == [e[1] for e in ex]
    np.testing.assert_allclose([g[0] for g in got], [e[0] for e in ex], rtol=0, atol=1e-8)
    np.testing.assert_allclose([g[2] for g in got], [e[2] for e in ex], rtol=0, atol=1e-8)
    # energy: kinetic + springs (incl. the Jenkins spring) loses muN |ds| in every slip
    E = lambda q, v, f: 0.5 * m_ * v ** 2 + 0.5 * k * q ** 2 + f ** 2 / (2 * kd)  # noqa: E731
    slips = [(a, b) for a, b in zip(res.events[:-1], res.events[1:]) if b.kind == "stick"]
    dissipated = sum(muN * abs(b.s - a.s) for a, b in slips)
    st = res.state
    E_end = E(st.q[0], st.qd[0], st.f_h[0])
    E0 = E(0.0, v0, 0.0)
    assert dissipated > 0.9 * E0  # most of the energy went into friction
    assert E_end == pytest.approx(E0 - dissipated, rel=0, abs=1e-9 * E0)
    assert np.abs(res.f_h).max() <= muN * (1 + 1e-12)
    # the force is +-muN exactly while slipping
    sl = res.mode[0] != 0
    np.testing.assert_allclose(res.f_h[0, sl], muN * res.mode[0, sl], rtol=0, atol=1e-14)


def test_two_dof_two_elements_energy_balance():
    M = [[2.0, 0.5], [0.5, 1.0]]
    K = [[3.0, -1.0], [-1.0, 2.0]]
    els = [([1.0, 0.0], 5.0, 0.3), ([-1.0, 1.0], 3.0, 0.2)]
    model = matrix_model(M, K, np.zeros((2, 2)), [0.0, 0.0], els)
    q0, v0 = np.array([0.2, -0.1]), np.array([1.0, -2.0])
    res = simulate(model, 1.0, (0.0, 30.0), y0=(q0, v0, [0.0, 0.0]), rtol=1e-11)
    assert res.success, res.message
    Mm, Km = np.array(M), np.array(K)
    kd = np.array([5.0, 3.0])
    mu = np.array([0.3, 0.2])

    def energy(q, v, f):
        return 0.5 * v @ Mm @ v + 0.5 * q @ Km @ q + np.sum(f ** 2 / (2 * kd))

    # initial Jenkins forces are zero: the slider positions start at s(0)
    dissipated = 0.0
    for i in range(2):
        ev = [e for e in res.events if e.element == i]
        assert sum(e.kind != "stick" for e in ev) >= 2
        for a, b in zip(ev[:-1], ev[1:]):
            if b.kind == "stick":
                assert a.kind != "stick"
                dissipated += mu[i] * abs(b.s - a.s)
        if ev and ev[-1].kind != "stick":  # still slipping at the end
            dissipated += mu[i] * abs(res.s_h[i, -1] - ev[-1].s)
    st = res.state
    E0 = energy(q0, v0, np.zeros(2))
    assert dissipated > 0.05 * E0
    assert energy(st.q, st.qd, st.f_h) == pytest.approx(E0 - dissipated, rel=0, abs=1e-9 * E0)


def test_forced_steady_force_equals_return_map_of_simulated_elongation():
    _, model = build_model("oscillator", {"k": 1.0, "c": 0.02, "kd": 1.0, "muN": 0.1, "F": 0.3})
    ss = steady_state(model, 1.2, tol=1e-8, n_samples=2048)
    assert ss.success, ss.message
    f_map = jenkins_force(ss.s_h[0], 1.0, 0.1)
    # the return map on samples differs only by the missed extrema: kd |s''| dtau^2 / 8
    dtau = 2 * np.pi / 2048
    s2 = np.abs(np.roll(ss.s_h[0], 1) - 2 * ss.s_h[0] + np.roll(ss.s_h[0], -1)).max() / dtau ** 2
    assert np.abs(f_map - ss.f_h[0]).max() < 1.0 * s2 * dtau ** 2 / 8 + 1e-9
    kinds = [e.kind for e in ss.events]
    assert sorted(kinds) == ["slip+", "slip-", "stick", "stick"]


def test_restart_from_state_continues_the_same_trajectory():
    _, model = build_model("oscillator", {"k": 1.0, "c": 0.02, "kd": 1.0, "muN": 0.1, "F": 0.3})
    integ = TimeIntegrator(model)
    full = simulate(model, 0.9, (0.0, 40.0), integrator=integ, t_eval=[40.0])
    a = simulate(model, 0.9, (0.0, 17.3), integrator=integ)
    b = simulate(model, 0.9, (17.3, 40.0), y0=a.state, integrator=integ, t_eval=[40.0])
    assert a.state.tau == pytest.approx(0.9 * 17.3)
    np.testing.assert_allclose(b.q[:, -1], full.q[:, -1], rtol=0, atol=1e-8)
    np.testing.assert_allclose(b.f_h[:, -1], full.f_h[:, -1], rtol=0, atol=1e-8)
    assert len(a.events) + len(b.events) == len(full.events)


# ------------------------------------------------------------------ speed as a function of time
def test_run_up_phase_and_response_against_direct_integration():
    m_, c, k, F = 1.0, 0.05, 1.0, 0.18
    _, model = build_model("oscillator", {"k3": 0.0, "F": F, "c": c})
    om = lambda t: 0.5 + 0.02 * t  # noqa: E731
    te = np.linspace(0.0, 40.0, 81)
    res = simulate(model, om, (0.0, 40.0), t_eval=te, rtol=1e-11)
    assert res.success
    np.testing.assert_allclose(res.tau, 0.5 * te + 0.01 * te ** 2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.omega, om(te))
    ref = solve_ivp(lambda t, y: [y[1], (F * np.cos(0.5 * t + 0.01 * t * t) - c * y[1] - k * y[0]) / m_],
                    (0.0, 40.0), [0.0, 0.0], t_eval=te, rtol=1e-12, atol=1e-14, method="DOP853")
    np.testing.assert_allclose(res.q[0], ref.y[0], rtol=0, atol=1e-8)
    # a constant callable reproduces the constant-speed run
    r1 = simulate(model, lambda t: 0.7, (0.0, 20.0), t_eval=te[te <= 20])
    r2 = simulate(model, 0.7, (0.0, 20.0), t_eval=te[te <= 20])
    np.testing.assert_allclose(r1.q, r2.q, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ HB start
def test_initial_state_from_hb():
    _, model = build_model("oscillator", {"k": 1.0, "c": 0.02, "kd": 1.0, "muN": 0.1, "F": 0.3})
    hb = HarmonicBalance(model, HBSettings(harmonics=3, points=64))
    rng = np.random.default_rng(2)
    x = rng.normal(size=hb.n_x)
    x[hb.index(0, "c1")] = 4.0
    st = initial_state_from_hb(hb, x, 1.3, n_fine=512)
    Xm = hb.unscale(x)
    coef = {lab: Xm[hb.index(0, lab)] for lab in hb.labels}
    assert st.q[0] == pytest.approx(coef["0"] + coef["c1"] + coef["c2"] + coef["c3"], rel=1e-14)
    assert st.qd[0] == pytest.approx(1.3 * (coef["s1"] + 2 * coef["s2"] + 3 * coef["s3"]), rel=1e-14)
    tau = 2 * np.pi * np.arange(512) / 512
    s = coef["0"] + sum(coef[f"s{h}"] * np.sin(h * tau) + coef[f"c{h}"] * np.cos(h * tau) for h in (1, 2, 3))
    assert st.f_h[0] == pytest.approx(jenkins_force(s, 1.0, 0.1)[0], abs=1e-12)
    assert isinstance(st, SimState) and st.t == 0.0 and st.tau == 0.0


def test_bad_arguments_raise():
    _, model = build_model("oscillator", {"k3": 0.0})
    with pytest.raises(ValueError):
        simulate(model, 1.0)
    with pytest.raises(ValueError):
        simulate(model, 1.0, (1.0, 0.5))
    with pytest.raises(ValueError):
        simulate(model, lambda t: 1.0, n_periods=3)
    with pytest.raises(ValueError):
        simulate(model, 1.0, n_periods=1, y0=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        steady_state(model, 1.0, np.zeros(3))  # HB vector without its hb
