"""2D drum models: linear response, static balance, geometric stiffness, limits, input errors."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import fsolve

from wm_casadi.errors import ConfigError
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.linearize import linearize, static_equilibrium
from wm_casadi.models import build_model
from wm_casadi.models.drum2d import Drum2D, Drum2DLinear, Stage
from wm_casadi.notation import to_text

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def newton(hb, omega, x0=None, tol=1e-12, max_iter=30):
    """Plain Newton on the scaled HB equations at fixed speed (rad/s)."""
    x = hb.zero() if x0 is None else np.array(x0, float)
    for _ in range(max_iter):
        R, J, _ = hb.jacobian(x, omega)
        if np.max(np.abs(R)) < tol:
            return x
        x = x - np.linalg.solve(J.copy(), R.copy())
    raise AssertionError(f"HB Newton did not converge at Omega = {omega}: |R| = {np.max(np.abs(R)):.3g}")


def coeff(hb, x, dof, label):
    return hb.unscale(x)[hb.index(dof, label)]


def static_forces(model, q):
    """Static residual (N, N m) at rest: Omega = 0, no velocities, Jenkins forces zero."""
    f = model.sample_function()
    r, _ = f(q, np.zeros(model.n_dof), np.zeros(model.n_dof), 0.0, 0.0, model.param_values,
             np.zeros(model.n_hyst))
    return np.asarray(r).ravel()


# ------------------------------------------------------------- linear response
@pytest.mark.parametrize("H", [1, 3])
def test_linear_model_matches_closed_form_response(H):
    rng = np.random.default_rng(20190 + H)
    for _ in range(3):
        k, c = rng.uniform(1500, 9000), rng.uniform(40, 400)
        thk, thc = rng.uniform(15, 75), rng.uniform(15, 75)
        params = dict(k=k, c=c, theta_k=thk, theta_c=thc)
        _, m = build_model("2d-linear", params, {"gravity": False, "damper": "viscous"})
        assert m.dofs == ("x", "y")
        hb = HarmonicBalance(m, HBSettings(harmonics=H, points=8 * H + 8))
        Mt, F0 = 46.0, 6.0 * 0.1
        kx, ky = 2 * k * math.cos(math.radians(thk)) ** 2, 2 * k * math.sin(math.radians(thk)) ** 2
        cx, cy = 2 * c * math.cos(math.radians(thc)) ** 2, 2 * c * math.sin(math.radians(thc)) ** 2
        for om in (3.0, 9.0, 14.0, 60.0, 150.0):
            x = newton(hb, om)
            F = F0 * om ** 2
            # x: F sin(Omega t) = Im(F e^{i Omega t}); y: F cos(Omega t) = Re(F e^{i Omega t})
            X = F / (kx - Mt * om ** 2 + 1j * cx * om)
            Y = F / (ky - Mt * om ** 2 + 1j * cy * om)
            ref = np.zeros((2, 2 * H + 1))
            ref[0, 1], ref[0, 2] = X.real, X.imag
            ref[1, 2], ref[1, 1] = Y.real, -Y.imag
            got = hb.coefficient_matrix(x)
            scale = np.max(np.abs(ref))
            assert np.max(np.abs(got - ref)) <= 1e-8 * scale, (params, om)


def test_symmetric_45_degrees_gives_equal_x_and_y_amplitudes():
    _, m = build_model("2d-linear", {"theta_k": 45.0, "theta_c": 45.0},
                       {"gravity": False, "damper": "viscous"})
    hb = HarmonicBalance(m, HBSettings(harmonics=1, points=16))
    for om in (4.0, 9.3, 20.0, 120.0):
        x = newton(hb, om)
        ax = math.hypot(coeff(hb, x, 0, "s1"), coeff(hb, x, 0, "c1"))
        ay = math.hypot(coeff(hb, x, 1, "s1"), coeff(hb, x, 1, "c1"))
        assert ax > 1e-4
        assert abs(ax - ay) <= 1e-12 * ax
    # and not for other angles (the test can fail)
    _, m = build_model("2d-linear", {"theta_k": 30.0, "theta_c": 45.0}, {"gravity": False})
    hb = HarmonicBalance(m, HBSettings(harmonics=1, points=16))
    x = newton(hb, 4.0)
    ax = math.hypot(coeff(hb, x, 0, "s1"), coeff(hb, x, 0, "c1"))
    ay = math.hypot(coeff(hb, x, 1, "s1"), coeff(hb, x, 1, "c1"))
    assert abs(ax - ay) > 0.1 * ax


# ---------------------------------------------------------- static / preload
@pytest.mark.parametrize("kind", ["2d", "2d-linear"])
def test_gravity_static_equilibrium_is_drawn_configuration(kind):
    rng = np.random.default_rng(7)
    for _ in range(4):
        params = dict(theta_k=rng.uniform(20, 70), theta_c=rng.uniform(20, 70),
                      m1=rng.uniform(20, 60), k=rng.uniform(3000, 9000), R=rng.uniform(0.2, 0.4),
                      L=rng.uniform(0.3, 0.6))
        _, m = build_model(kind, params, {"gravity": True, "damper": "both"})
        eq = static_equilibrium(m, q0=[0.01, -0.02, 0.05])  # start away from the answer
        assert eq.converged
        assert np.max(np.abs(eq.q)) < 1e-9
        assert np.max(np.abs(static_forces(m, np.zeros(3)))) < 1e-9
        # the springs carry the weight: the cabinet feels it
        Mt = params["m1"] + 6.0
        np.testing.assert_allclose(eq.cabinet_force, [0.0, -Mt * 9.81], atol=1e-8)
        T = Mt * 9.81 / (2 * math.sin(math.radians(params["theta_k"])))
        assert m.info["spring_preload_N"] == pytest.approx(T, rel=1e-14)
        assert m.info["spring_free_length_m"] == pytest.approx(params["L"] - T / params["k"], rel=1e-14)


def test_linearized_stiffness_has_preload_geometric_stiffness():
    params = dict(theta_k=35.0, theta_c=55.0, k=5000.0, R=0.28, L=0.45, m1=42.0)
    _, m = build_model("2d", params, {"gravity": True, "damper": "viscous"})
    lin = linearize(m)
    # independent reference 1: central finite differences of the static forces
    h = 1e-6
    K_fd = np.zeros((3, 3))
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        K_fd[:, j] = -(static_forces(m, dq) - static_forces(m, -dq)) / (2 * h)
    np.testing.assert_allclose(lin.K, K_fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(K_fd)))
    # independent reference 2: sum_i k n n^T + (T/L)(I - n n^T) over the springs
    Mt, g, L, R = 48.0, 9.81, params["L"], params["R"]
    tk = math.radians(params["theta_k"])
    T = Mt * g / (2 * math.sin(tk))
    Kt = np.zeros((2, 2))
    for phi in (tk, math.pi - tk):
        n = np.array([math.cos(phi), math.sin(phi)])
        Kt += params["k"] * np.outer(n, n) + T / L * (np.eye(2) - np.outer(n, n))
    np.testing.assert_allclose(lin.K[:2, :2], Kt, rtol=1e-10, atol=1e-9)
    # and the preload couples x with theta: lever arm R t_i of each tension
    assert lin.K[0, 2] == pytest.approx(-Mt * g * R / L, rel=1e-10)
    assert lin.K[2, 2] == pytest.approx(2 * T * R * (R + L) / L, rel=1e-10)
    assert abs(lin.K[1, 2]) < 1e-9
    # without gravity the geometric terms vanish
    _, m0 = build_model("2d", params, {"gravity": False, "damper": "viscous"})
    K0 = linearize(m0).K
    Kk = sum(params["k"] * np.outer(n, n) for n in
             (np.array([math.cos(p), math.sin(p)]) for p in (tk, math.pi - tk)))
    np.testing.assert_allclose(K0[:2, :2], Kk, rtol=1e-10, atol=1e-9)
    assert np.max(np.abs(K0[:, 2])) < 1e-9


@pytest.mark.parametrize("gravity", [True, False])
@pytest.mark.parametrize("damper", ["viscous", "jenkins", "both"])
def test_linear_model_is_the_linearisation_of_the_exact_model(gravity, damper):
    params = dict(theta_k=40.0, theta_c=60.0, k=5500.0, c=150.0, kd=7000.0)
    _, mn = build_model("2d", params, {"gravity": gravity, "damper": damper})
    _, ml = build_model("2d-linear", params, {"gravity": gravity, "damper": damper})
    a, b = linearize(mn), linearize(ml)
    n = ml.n_dof
    assert n == (3 if gravity else 2)
    for A, B in ((a.M, b.M), (a.C, b.C), (a.K, b.K), (a.K_stuck, b.K_stuck)):
        np.testing.assert_allclose(A[:n, :n], B, rtol=1e-10, atol=1e-9 * max(1.0, np.max(np.abs(B))))
    assert ml.n_hyst == mn.n_hyst == (0 if damper == "viscous" else 2)


def test_small_unbalance_exact_model_tends_to_linear_model():
    H = 3
    errs = {}
    for e in (1e-3, 1e-4):
        _, mn = build_model("2d", {"e": e}, {"gravity": True, "damper": "viscous"})
        _, ml = build_model("2d-linear", {"e": e}, {"gravity": True, "damper": "viscous"})
        hn = HarmonicBalance(mn, HBSettings(harmonics=H, points=32))
        hl = HarmonicBalance(ml, HBSettings(harmonics=H, points=32))
        errs[e] = []
        for om in (9.6, 12.0, 30.0):
            xl = newton(hl, om)
            xn = newton(hn, om, xl)
            Xl, Xn = hl.unscale(xl), hn.unscale(xn)
            errs[e].append(np.max(np.abs(Xn - Xl)) / np.max(np.abs(Xl)))
    # the nonlinear terms are second order: the relative difference falls with the amplitude
    for big, small in zip(errs[1e-3], errs[1e-4]):
        assert small < 1e-3
        assert 7.0 < big / small < 13.0


# ---------------------------------------------------------------- mechanism
def test_gravity_free_suspension_is_a_mechanism():
    _, m = build_model("2d", {}, {"gravity": False, "damper": "viscous"})
    R, L = 0.3, 0.5
    phis = (math.pi / 4, 3 * math.pi / 4)

    def spring_elongations(xy, th):
        out = []
        for ph in phis:
            P = np.asarray(xy) + R * np.array([math.cos(ph + th), math.sin(ph + th)])
            Q = (R + L) * np.array([math.cos(ph), math.sin(ph)])
            out.append(np.linalg.norm(Q - P) - L)
        return out

    for th in (0.05, 0.2):
        xy = fsolve(lambda v: spring_elongations(v, th), [0.0, 0.0], xtol=1e-14)
        assert np.max(np.abs(spring_elongations(xy, th))) < 1e-13
        # the path curves: the drum centre rises ~ theta^2 while rocking
        assert 0.2 * th ** 2 < xy[1] < 0.5 * th ** 2
        # zero static force and moment along it, however far it goes
        assert np.max(np.abs(static_forces(m, np.r_[xy, th]))) < 1e-9
    # the preload makes the same configuration carry a restoring moment
    _, mg = build_model("2d", {}, {"gravity": True, "damper": "viscous"})
    xy = fsolve(lambda v: spring_elongations(v, 0.2), [0.0, 0.0], xtol=1e-14)
    rg = static_forces(mg, np.r_[xy, 0.2])
    assert rg[2] < -10.0  # N m, restoring


# ------------------------------------------------------------------- forces
def test_cabinet_force_is_reaction_of_element_forces():
    _, m = build_model("2d", {}, {"gravity": True, "damper": "both"})
    rng = np.random.default_rng(3)
    q, qd, qdd = rng.normal(0, 0.02, 3), rng.normal(0, 0.3, 3), rng.normal(0, 5, 3)
    fh = rng.normal(0, 50, 2)
    tau, om = 0.7, 40.0
    r, F = m.sample_function()(q, qd, qdd, tau, om, m.param_values, fh)
    r, F = np.asarray(r).ravel(), np.asarray(F).ravel()
    Mt = 46.0
    Fu = 0.6 * om ** 2 * np.array([math.sin(tau - q[2]), math.cos(tau - q[2])])
    elements = r[:2] + Mt * qdd[:2] - Fu + np.array([0.0, Mt * 9.81])
    np.testing.assert_allclose(F, -elements, rtol=1e-12, atol=1e-9)


def test_damper_options_set_jenkins_elements():
    for damper, nh, has_c in (("viscous", 0, True), ("jenkins", 2, False), ("both", 2, True)):
        _, m = build_model("2d", {}, {"gravity": False, "damper": damper})
        assert m.n_hyst == nh
        lin = linearize(m)
        assert (lin.C[0, 0] > 0) == has_c
        if nh:
            s, kd, mu = m.hysteresis_function()(np.zeros(3), m.param_values)
            assert np.max(np.abs(np.asarray(s))) < 1e-12
            np.testing.assert_allclose(np.asarray(kd).ravel(), [4000.0, 4000.0])
            np.testing.assert_allclose(np.asarray(mu).ravel(), [100.0, 100.0])
            # the elongation of damper d4 (at -theta_c) grows when the drum moves away from it
            s1, _, _ = m.hysteresis_function()(np.array([-0.01, 0.01, 0.0]), m.param_values)
            assert float(s1[1]) > 0


@pytest.mark.parametrize("kind", ["2d", "2d-linear"])
@pytest.mark.parametrize("gravity", [True, False])
def test_readable_equations_expand_to_the_residual(kind, gravity):
    cls = Drum2D if kind == "2d" else Drum2DLinear
    d = cls({}, {"gravity": gravity, "damper": "both"})
    m = d.build()
    st = Stage(True)
    P = {n: m.p[i] for i, n in enumerate(m.param_names)}
    parts = d._assemble(m.dofs, m.q, m.qd, m.qdd, m.tau, m.omega, P, st)
    full = ca.substitute(st.expand(parts["residual"]), parts["fh"], m.fh)
    f1 = ca.Function("a", m.sample_inputs(), [full])
    f2 = ca.Function("b", m.sample_inputs(), [m.residual])
    rng = np.random.default_rng(1)
    n = m.n_dof
    for _ in range(3):
        args = [rng.normal(0, 0.05, n), rng.normal(0, 0.5, n), rng.normal(0, 5, n), 1.3, 30.0,
                m.param_values, rng.normal(0, 20, 2)]
        np.testing.assert_allclose(np.asarray(f1(*args)), np.asarray(f2(*args)), rtol=1e-12, atol=1e-9)
    # equations are symbolic in the parameters, not numbers
    text = " ".join(to_text(e[2]) for e in m.readable["equations"])
    assert "4000" not in text and "f_k1" in text


# ------------------------------------------------------------------- inputs
@pytest.mark.parametrize("params,options,key", [
    ({"theta_k": 0.0}, {}, "params.theta_k"),
    ({"theta_k": 90.0}, {}, "params.theta_k"),
    ({"theta_c": 90.0}, {}, "params.theta_c"),
    ({"L": 0.0}, {}, "params.L"),
    ({"L": -0.1}, {}, "params.L"),
    ({"k": -1.0}, {"gravity": False}, "params.k"),
    ({"m1": 0.0}, {}, "params.m1"),
    ({"muN": -5.0}, {}, "params.muN"),
    ({"k": 0.0}, {"gravity": True}, "params.k"),
    ({"k": 500.0}, {"gravity": True}, "params.k"),  # below T/L: negative free length
    ({}, {"damper": "coulomb"}, "model.damper"),
    ({}, {"gravity": "yes"}, "model.gravity"),
    ({"kk": 1.0}, {}, "params.kk"),
])
@pytest.mark.parametrize("kind", ["2d", "2d-linear"])
def test_bad_input_raises_config_error_naming_key(kind, params, options, key):
    with pytest.raises(ConfigError) as err:
        build_model(kind, params, options)
    assert key in str(err.value)


def test_k_zero_without_gravity_is_allowed():
    _, m = build_model("2d", {"k": 0.0}, {"gravity": False, "damper": "viscous"})
    assert np.all(np.isfinite(m.force_scale)) and np.all(m.force_scale > 0)


# ------------------------------------------------------------------ configs
CONFIG_NAMES = ["2d_viscous", "2d_friction", "2d_linear_viscous", "2d_linear_friction",
                "2d_viscous_thesis", "2d_friction_thesis"]


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_configs_build_and_evaluate(name):
    cfg = tomllib.loads((CONFIGS / f"{name}.toml").read_text())
    opts = {k: v for k, v in cfg["model"].items() if k != "kind"}
    _, m = build_model(cfg["model"]["kind"], cfg.get("params", {}), opts)
    hbs = HBSettings(**cfg["hb"])
    assert cfg["continuation"]["omega_min"] == 1.0 and cfg["continuation"]["omega_max"] == 150.0
    if "thesis" in name:
        assert cfg["model"]["gravity"] is False
    if "friction" in name:
        assert m.n_hyst == 2 and hbs.harmonics >= 3
    hb = HarmonicBalance(m, hbs)
    R = hb.residual(hb.zero(), 10.0)
    assert np.all(np.isfinite(R)) and np.max(np.abs(R)) > 0
