"""Tests of the 6-DOF drum model (MODEL.md section 2) and its rotation kinematics.

Checks that can fail for a wrong model: orthonormality of C and finite
differences of omega and alpha; conservation of energy in undamped free
vibration (catches wrong moment arms, inertia transformation J = C J^d C^T,
preload or gasket moment) and of angular momentum in torque-free rotation
(catches a wrong gyroscopic term omega x J omega, which does no work and is
invisible to the energy balance); the exact reduction to the 2D model for
e1 = 0 on harmonic-balance solutions; the static equilibrium with gravity;
and the gasket's forces.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wm_casadi.errors import ConfigError
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.model import SymbolicModel
from wm_casadi.models.drum3d import Drum3D
from wm_casadi.rotation import kinematics_function, rodrigues, rotation_matrix

KIN = kinematics_function()
RNG = np.random.default_rng(20190731)


def kin(th, thd, thdd=(0.0, 0.0, 0.0)):
    C, w, a = KIN(th, thd, thdd)
    return np.array(C), np.array(w).ravel(), np.array(a).ravel()


def skew_np(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


# ------------------------------------------------------------------ kinematics
def test_rotation_orthonormal_and_order():
    for _ in range(20):
        th = RNG.uniform(-math.pi, math.pi, 3)
        C, _, _ = kin(th, np.zeros(3))
        assert np.allclose(C @ C.T, np.eye(3), atol=1e-14)
        assert abs(np.linalg.det(C) - 1.0) < 1e-14
    # factor order: C = R(u3, t3) R(u2, t2) R(u1, t1), elementary matrices written out here
    t1, t2, t3 = 0.3, -0.7, 1.1
    c, s = np.cos, np.sin
    R1 = np.array([[1, 0, 0], [0, c(t1), -s(t1)], [0, s(t1), c(t1)]])
    R2 = np.array([[c(t2), 0, s(t2)], [0, 1, 0], [-s(t2), 0, c(t2)]])
    R3 = np.array([[c(t3), -s(t3), 0], [s(t3), c(t3), 0], [0, 0, 1]])
    C, _, _ = kin([t1, t2, t3], np.zeros(3))
    assert np.allclose(C, R3 @ R2 @ R1, atol=1e-15)
    n = RNG.normal(size=3)
    n /= np.linalg.norm(n)
    Rn = np.array(ca.DM(ca.evalf(rodrigues(ca.DM(n), 0.4))))
    # rotating the axis leaves it fixed; rotation by phi turns a normal vector by phi
    assert np.allclose(Rn @ n, n, atol=1e-15)
    v = np.cross(n, [1.0, 0.0, 0.0])
    v /= np.linalg.norm(v)
    assert abs(np.dot(Rn @ v, v) - math.cos(0.4)) < 1e-14


def test_angular_velocity_and_acceleration_match_finite_differences():
    h = 1e-5
    for _ in range(10):
        th0 = RNG.uniform(-1.2, 1.2, 3)
        thd0 = RNG.normal(size=3)
        thdd0 = RNG.normal(size=3)
        traj = lambda t: (th0 + thd0 * t + 0.5 * thdd0 * t * t, thd0 + thdd0 * t)  # noqa: E731
        C, w, a = kin(th0, thd0, thdd0)
        Cp, wp, _ = kin(*traj(h))
        Cm, wm, _ = kin(*traj(-h))
        W_fd = (Cp - Cm) / (2 * h) @ C.T
        assert np.max(np.abs(W_fd - skew_np(w))) < 1e-8
        assert np.max(np.abs((wp - wm) / (2 * h) - a)) < 1e-8
        # independent closed form of IFB 1-2-3 (thesis eq. 4.16-4.18):
        # omega = th3' u3 + th2' R3 u2 + th1' R3 R2 u1
        R3 = np.array(ca.evalf(rotation_matrix(ca.DM([0, 0, th0[2]]))))
        R32 = np.array(ca.evalf(rotation_matrix(ca.DM([0, th0[1], th0[2]]))))
        w_ref = thd0[2] * np.array([0, 0, 1.0]) + thd0[1] * R3[:, 1] + thd0[0] * R32[:, 0]
        assert np.allclose(w, w_ref, atol=1e-14)


# ------------------------------------------------------------ params/options
def test_param_ranges_and_defaults():
    d = Drum3D()
    assert d.values["k"] == 2000.0 and d.values["c"] == 100.0 and d.values["muN"] == 50.0
    assert d.values["Lg"] == d.values["Lr"] == 0.3
    assert Drum3D({"Lr": 0.25}).values["Lg"] == 0.25
    assert Drum3D({"Lr": 0.25, "Lg": 0.4}).values["Lg"] == 0.4
    for key, bad in [("m1", 0.0), ("R", -0.1), ("k", -1.0), ("theta_k", 90.0),
                     ("theta_c", 0.0), ("kg2", -5.0), ("J2", 0.0)]:
        with pytest.raises(ConfigError, match=rf"params\.{key}.*must be in"):
            Drum3D({key: bad})
    with pytest.raises(ConfigError, match="params.k"):
        Drum3D({"k": 100.0})  # too soft to carry the weight with a positive free length
    Drum3D({"k": 100.0}, {"gravity": False})
    with pytest.raises(ConfigError, match="model.damper"):
        Drum3D(options={"damper": "coulomb"})
    with pytest.raises(ConfigError, match="params.J3"):
        Drum3D({"J3": 1.0})
    m = Drum3D().build()
    assert m.dofs == ("x", "y", "z", "theta1", "theta2", "theta3")
    assert m.dof_units == ("m", "m", "m", "rad", "rad", "rad")
    assert m.force_components == ("F_x", "F_y", "F_z")
    assert Drum3D.default_omega == (1.0, 150.0)


# ------------------------------------------------------------------- statics
@pytest.mark.parametrize("damper", ["viscous", "jenkins", "both"])
def test_gravity_static_equilibrium_is_rest(damper):
    params = {"theta_k": 30.0, "theta_c": 60.0, "kg1": 500.0, "kg2": 800.0, "kg3": 900.0, "e1": 0.05}
    d = Drum3D(params, {"damper": damper, "gravity": True})
    m = d.build()
    z6 = np.zeros(6)
    r, F = m.sample_function()(z6, z6, z6, 0.7, 0.0, m.param_values, np.zeros(m.n_hyst))
    assert np.max(np.abs(np.array(r))) < 1e-9
    Mt_g = (d.values["m1"] + d.values["m2"]) * d.values["g"]
    # the cabinet carries the whole weight, downwards
    assert np.allclose(np.array(F).ravel(), [0.0, 0.0, -Mt_g], atol=1e-9)
    if m.n_hyst:
        # Jenkins inputs are the damper elongations: zero at rest
        s, _, _ = m.hysteresis_function()(z6, m.param_values)
        assert m.n_hyst == 4 and np.max(np.abs(np.array(s))) < 1e-14
    # and a displaced drum is pushed back (not an equilibrium)
    r1, _ = m.sample_function()([0, 0.01, -0.01, 0, 0, 0], z6, z6, 0.0, 0.0, m.param_values,
                                np.zeros(m.n_hyst))
    assert np.array(r1)[1] < 0 and np.array(r1)[2] > 0


# -------------------------------------------------------------------- energy
def _energy_function(d: Drum3D, gravity: bool):
    """Total mechanical energy from the MODEL.md formulas, independent of the model code."""
    v = d.values
    Mt = v["m1"] + v["m2"]
    Jd = np.diag([v["J1"] + v["m2"] * v["e_d"] ** 2, v["J2"] + v["m2"] * v["e1"] ** 2,
                  v["J2"] + v["m2"] * v["e1"] ** 2])
    tk = math.radians(v["theta_k"])
    R, L, Lr = v["R"], v["L"], v["Lr"]
    T = Mt * v["g"] / (4 * math.sin(tk)) if gravity else 0.0
    L0 = L - T / v["k"]
    springs = [(sx * Lr, sy * math.cos(tk), math.sin(tk)) for sx in (1, -1) for sy in (-1, 1)]
    sG = np.array([v["Lg"], 0.0, 0.0])
    kg = np.array([v["kg1"], v["kg2"], v["kg3"]])

    def energy(q, qd):
        C, w, _ = kin(q[3:], qd[3:])
        E = 0.5 * Mt * qd[:3] @ qd[:3] + 0.5 * w @ (C @ Jd @ C.T) @ w
        for ax, cy, sz in springs:
            s_d = np.array([ax, R * cy, R * sz])
            Q = np.array([ax, (R + L) * cy, (R + L) * sz])
            ell = np.linalg.norm(Q - q[:3] - C @ s_d)
            E += 0.5 * v["k"] * (ell - L0) ** 2
        uG = q[:3] + C @ sG - sG
        E += 0.5 * kg @ uG ** 2
        if gravity:
            E += Mt * v["g"] * q[2]
        return E

    return energy


@pytest.mark.parametrize("gravity,gasket", [(False, False), (True, True)])
def test_energy_conservation_free_vibration(gravity, gasket):
    params = {"c": 0.0, "e1": 0.12, "e_d": 0.08}
    if gasket:
        params.update(kg1=1500.0, kg2=700.0, kg3=300.0, Lg=0.35)
    d = Drum3D(params, {"damper": "viscous", "gravity": gravity})
    m = d.build()
    assert m.n_hyst == 0
    # Omega = 0: no unbalance load, but m2, e1, e_d still enter the inertia
    f = ca.Function("dyn", m.sample_inputs(), [m.mass_matrix(), m.residual])
    z6, pv, nofh = np.zeros(6), m.param_values, np.zeros(0)

    def rhs(t, y):
        # r = r(qdd = 0) - M qdd is affine in qdd
        M, r0 = f(y[:6], y[6:], z6, 0.0, 0.0, pv, nofh)
        return np.concatenate([y[6:], np.linalg.solve(np.array(M), np.array(r0).ravel())])

    q0 = np.array([0.01, -0.02, 0.015, 0.08, -0.05, 0.06])
    qd0 = np.array([0.05, 0.1, -0.08, 0.6, -0.3, 0.4])
    sol = solve_ivp(rhs, (0.0, 3.0), np.concatenate([q0, qd0]), method="DOP853",
                    rtol=1e-11, atol=1e-13, dense_output=False, t_eval=np.linspace(0, 3.0, 61))
    assert sol.success
    energy = _energy_function(d, gravity)
    E = np.array([energy(y[:6], y[6:]) for y in sol.y.T])
    kinetic0 = energy(q0, qd0) - energy(q0, np.zeros(6))
    drift = np.max(np.abs(E - E[0])) / kinetic0
    print(f"gravity={gravity} gasket={gasket}: relative energy drift {drift:.2e}, "
          f"max |theta| = {np.max(np.abs(sol.y[3:6])):.3f} rad")
    # finite rotations were exercised, not just the linearised motion
    assert np.max(np.abs(sol.y[3:6])) > 0.1
    assert drift < 1e-7, f"relative energy drift {drift:.2e}"


def test_torque_free_rotation_conserves_angular_momentum():
    """With no element forces (k = c = 0, no gravity) J omega must stay constant in F0.

    The energy test cannot see the gyroscopic term (omega . (omega x J omega) = 0
    does no work); the conservation of d(J omega)/dt = J alpha + omega x J omega
    does, and so does the free translation at constant velocity.
    """
    d = Drum3D({"k": 0.0, "c": 0.0, "e1": 0.15, "e_d": 0.1, "J2": 3.0}, {"gravity": False})
    m = d.build()
    f = ca.Function("dyn", m.sample_inputs(), [m.mass_matrix(), m.residual])
    z6, pv = np.zeros(6), m.param_values
    v = d.values
    Jd = np.diag([v["J1"] + v["m2"] * v["e_d"] ** 2, v["J2"] + v["m2"] * v["e1"] ** 2,
                  v["J2"] + v["m2"] * v["e1"] ** 2])

    def rhs(t, y):
        M, r0 = f(y[:6], y[6:], z6, 0.0, 0.0, pv, np.zeros(0))
        return np.concatenate([y[6:], np.linalg.solve(np.array(M), np.array(r0).ravel())])

    def momentum(y):
        C, w, _ = kin(y[3:6], y[9:12])
        return C @ Jd @ C.T @ w

    y0 = np.concatenate([[0.0, 0.01, -0.02, 0.2, -0.1, 0.3], [0.02, -0.01, 0.03, 1.5, 0.4, -0.6]])
    sol = solve_ivp(rhs, (0.0, 2.0), y0, method="DOP853", rtol=1e-11, atol=1e-13,
                    t_eval=np.linspace(0.0, 2.0, 41))
    assert sol.success and np.max(np.abs(sol.y[4])) < 1.3  # away from the IFB singularity
    h = np.array([momentum(y) for y in sol.y.T])
    dev = np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0])
    print(f"torque-free: relative angular-momentum deviation {dev:.2e}")
    # the rates themselves changed (a real precession, not a trivial spin about a principal axis)
    assert np.max(np.abs(sol.y[9:12] - sol.y[9:12, :1])) > 0.1
    assert dev < 1e-8
    assert np.allclose(sol.y[6:9], y0[6:9, None], atol=1e-12)


# ---------------------------------------------------- 2D reduction (e1 = 0)
def reference_2d(damper: str, gravity: bool, **values) -> SymbolicModel:
    """The 2D model written directly from MODEL.md section 1 (turned unbalance)."""
    vals = dict(m1=40.0, m2=6.0, e=0.1, J1=1.25, R=0.3, L=0.5, theta_k=45.0, theta_c=45.0,
                k=4000.0, c=200.0, kd=4000.0, muN=100.0, g=9.81)
    vals.update(values)
    names = tuple(vals)
    p = ca.SX.sym("p", len(names))
    P = {n: p[i] for i, n in enumerate(names)}
    q, qd, qdd = ca.SX.sym("q", 3), ca.SX.sym("qd", 3), ca.SX.sym("qdd", 3)
    tau, om = ca.SX.sym("tau"), ca.SX.sym("Omega")
    Mt = P["m1"] + P["m2"]
    gg = P["g"] if gravity else 0.0
    tk, tc = P["theta_k"] * math.pi / 180, P["theta_c"] * math.pi / 180
    T = Mt * gg / (2 * ca.sin(tk))
    jen, vis = damper in ("jenkins", "both"), damper in ("viscous", "both")
    fh = ca.SX.sym("fh", 2 if jen else 0)
    Fs, Ms, sh = ca.SX.zeros(2), 0, []
    for kind, phi in [("s", tk), ("s", math.pi - tk), ("d", math.pi + tc), ("d", -tc)]:
        e_ = ca.vertcat(ca.cos(phi + q[2]), ca.sin(phi + q[2]))
        t_ = ca.vertcat(-ca.sin(phi + q[2]), ca.cos(phi + q[2]))
        Pp = q[:2] + P["R"] * e_
        Pv = qd[:2] + P["R"] * qd[2] * t_
        d = (P["R"] + P["L"]) * ca.vertcat(ca.cos(phi), ca.sin(phi)) - Pp
        ell = ca.norm_2(d)
        n, s = d / ell, ell - P["L"]
        if kind == "s":
            f = P["k"] * s + T
        else:
            f = (P["c"] * -ca.dot(Pv, n) if vis else 0) + (fh[len(sh)] if jen else 0)
            if jen:
                sh.append(s)
        F = f * n
        Fs += F
        Ms += P["R"] * (e_[0] * F[1] - e_[1] * F[0])
    Fu = P["m2"] * P["e"] * om ** 2 * ca.vertcat(ca.sin(tau - q[2]), ca.cos(tau - q[2]))
    r = ca.vertcat(Fs[0] + Fu[0] - Mt * qdd[0], Fs[1] + Fu[1] - Mt * gg - Mt * qdd[1],
                   Ms - (P["J1"] + P["m2"] * P["e"] ** 2) * qdd[2])
    if jen:
        shv, kdv, muv = ca.vertcat(*sh), ca.repmat(P["kd"], 2, 1), ca.repmat(P["muN"], 2, 1)
    else:
        shv = kdv = muv = ca.SX(0, 1)
    return SymbolicModel(
        name="ref2d", dofs=("x", "y", "theta"), dof_units=("m", "m", "rad"), q=q, qd=qd, qdd=qdd,
        tau=tau, omega=om, p=p, param_names=names, param_values=np.array(list(vals.values())),
        residual=r, fh=fh, s_h=shv, kd=kdv, muN=muv, force_components=("F_x", "F_y"),
        cabinet_force=-Fs, dof_scale=np.full(3, 0.01), force_scale=np.array([80.0, 80.0, 8.0]))


def drum2d_model(damper, gravity, **values):
    mod = pytest.importorskip("wm_casadi.models.drum2d")
    return mod.Drum2D(values, {"damper": damper, "gravity": gravity}).build()


class Reduced:
    """In-plane HB unknowns of a model in 2D coordinates with one common scaling.

    Selects, for every harmonic column, the DOFs ``dmap = [(dof, dof_2d, sign)]``
    so that q_2d = sign * q_model, and rescales unknowns (0.01 per unit) and
    residuals (100 per unit) identically for both models: Newton with
    least-squares steps is then equivariant under the mirror map, and both
    models must follow the very same iterates. Unknowns outside the selection
    are held at zero; their residuals are reported as ``rest``.
    """

    S0, R0 = 0.01, 100.0

    def __init__(self, hb: HarmonicBalance, dmap):
        nd, nh = hb.n_dof, hb.n_harm
        rows = sorted((c * 3 + d2, c * nd + d, s) for c in range(nh) for d, d2, s in dmap)
        self.hb = hb
        self.idx = np.array([r[1] for r in rows])
        self.sign = np.array([r[2] for r in rows], float)

    def to_x(self, z):
        hb = self.hb
        x = np.zeros(hb.n_x)
        x[self.idx] = self.sign * z * self.S0 / hb.x_scale[self.idx]
        return x

    def __call__(self, z, omega):
        hb, i, sg = self.hb, self.idx, self.sign
        R, J, _ = hb.jacobian(self.to_x(z), omega)
        Rp = R * hb.r_scale / self.R0
        Rz = sg * Rp[i]
        Jz = (sg * hb.r_scale[i] / self.R0)[:, None] * J[np.ix_(i, i)] * (sg * self.S0 / hb.x_scale[i])
        return Rz, Jz, np.delete(Rp, i)


def newton(fun, z, omega, tol=1e-10, maxit=60):
    """Least-squares Newton with backtracking on ||R||; returns (z, ||R||, ||R_rest||)."""
    for _ in range(maxit):
        R, J, rest = fun(z, omega)
        nr = float(np.linalg.norm(R))
        if nr < tol:
            return z, nr, float(np.linalg.norm(rest)) if rest.size else 0.0
        dz = np.linalg.lstsq(J, -R, rcond=None)[0]
        t = 1.0
        while t > 1e-6 and np.linalg.norm(fun(z + t * dz, omega)[0]) >= (1 - 1e-4 * t) * nr:
            t *= 0.5
        z = z + t * dz
    raise AssertionError(f"HB Newton did not converge at Omega = {omega}: |R| = {nr:.3e}")


def amplitude(a):
    """A(a) = max |a - mean| per row (MODEL.md section 6)."""
    return np.max(np.abs(a - a.mean(axis=1, keepdims=True)), axis=1)


MIRROR_3D = [(1, 0, -1), (2, 1, +1), (3, 2, -1)]  # (y, z, theta1) -> (-x, y, -theta)
IDENT_2D = [(0, 0, 1), (1, 1, 1), (2, 2, 1)]


@pytest.mark.parametrize("source", ["reference", "drum2d"])
@pytest.mark.parametrize("damper,gravity,speeds", [
    ("viscous", True, (1.0, 3.0, 5.0, 7.0, 8.0, 9.0, 10.0, 11.0, 13.0)),
    ("viscous", False, (1.0, 3.0, 5.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0)),
    ("both", True, (1.0, 4.0, 7.0, 9.0, 10.0)),
])
def test_e1_zero_reduces_to_2d_with_doubled_elements(source, damper, gravity, speeds):
    k, c, kd, muN = 2000.0, 100.0, 2000.0, 50.0
    two = dict(k=2 * k, c=2 * c, kd=2 * kd, muN=2 * muN)
    m2d = reference_2d(damper, gravity, **two) if source == "reference" else \
        drum2d_model(damper, gravity, **two)
    m3d = Drum3D({"e1": 0.0, "k": k, "c": c, "kd": kd, "muN": muN},
                 {"damper": damper, "gravity": gravity}).build()
    st = HBSettings(harmonics=3, points=32)
    hb2, hb3 = HarmonicBalance(m2d, st), HarmonicBalance(m3d, st)
    f2, f3 = Reduced(hb2, IDENT_2D), Reduced(hb3, MIRROR_3D)
    z2 = np.zeros(3 * hb2.n_harm)
    z3 = z2.copy()
    worst = 0.0
    for om in speeds:
        z2, n2, _ = newton(f2, z2, om)
        z3, n3, rest = newton(f3, z3, om)
        # the out-of-plane equations (x, theta2, theta3) hold with those DOFs at rest
        assert rest < 1e-10
        s2, s3 = hb2.sample(f2.to_x(z2), om), hb3.sample(f3.to_x(z3), om)
        A2, A3 = amplitude(s2["q"]), amplitude(s3["q"])
        F2 = math.sqrt(np.sum(amplitude(s2["F"]) ** 2))
        F3 = math.sqrt(np.sum(amplitude(s3["F"]) ** 2))
        assert np.max(np.abs(A3[[0, 4, 5]])) < 1e-12
        rel = max(np.max(np.abs(A3[[1, 2, 3]] - A2)) / np.max(A2), abs(F3 - F2) / F2,
                  np.max(np.abs(z3 - z2)) / np.max(np.abs(z2)))
        worst = max(worst, rel)
        assert rel < 1e-6, f"Omega = {om}: relative 2D/3D mismatch {rel:.2e}"
        # the cabinet force is the mirrored 2D one component by component
        assert np.allclose(s3["F"][1], -s2["F"][0], atol=1e-8 * F2)
        assert np.allclose(s3["F"][2], s2["F"][1], atol=1e-8 * F2)
    # the speeds passed the resonance (about 9.3 rad/s): forces grew well beyond the unbalance scale
    assert F2 > 100.0


# ------------------------------------------------------------------- gasket
def test_gasket_force_and_zero_gasket():
    base = Drum3D({"kg1": 0.0, "kg2": 0.0, "kg3": 0.0}, {"damper": "both"}).build()
    moved = Drum3D({"kg1": 0.0, "kg2": 0.0, "kg3": 0.0, "Lg": -0.7}, {"damper": "both"}).build()
    kg = np.array([1200.0, 3400.0, 5600.0])
    stiff = Drum3D({"kg1": kg[0], "kg2": kg[1], "kg3": kg[2], "Lg": 0.4}, {"damper": "both"}).build()
    fb, fm, fs = base.sample_function(), moved.sample_function(), stiff.sample_function()
    for _ in range(5):
        q, qd, qdd = RNG.normal(scale=0.05, size=(3, 6))
        fh = RNG.normal(scale=20.0, size=4)
        tau, om = RNG.uniform(0, 2 * math.pi), 40.0
        rb, Fb = (np.array(a).ravel() for a in fb(q, qd, qdd, tau, om, base.param_values, fh))
        rm, Fm = (np.array(a).ravel() for a in fm(q, qd, qdd, tau, om, moved.param_values, fh))
        rs, Fs = (np.array(a).ravel() for a in fs(q, qd, qdd, tau, om, stiff.param_values, fh))
        # kg = 0: nothing depends on where the (absent) gasket sits
        assert np.array_equal(rb, rm) and np.array_equal(Fb, Fm)
        C, _, _ = kin(q[3:], qd[3:])
        sG = np.array([0.4, 0.0, 0.0])
        Fg = -kg * (q[:3] + C @ sG - sG)
        Mg = np.cross(C @ sG, Fg)
        assert np.allclose(rs - rb, np.concatenate([Fg, Mg]), rtol=1e-12, atol=1e-10)
        assert np.allclose(Fs - Fb, -Fg, rtol=1e-12, atol=1e-10)


def _hb_solve(hb, speeds, p=None):
    x = hb.zero()
    for om in speeds:
        for _ in range(60):
            R, J, _ = hb.jacobian(x, om, p)
            nr = np.linalg.norm(R)
            if nr < 1e-10:
                break
            x = x + np.linalg.lstsq(J, -R, rcond=None)[0]
        else:
            raise AssertionError(f"HB Newton did not converge at Omega = {om}: |R| = {nr:.3e}")
    return x


def test_stiff_gasket_reduces_motion_near_resonance():
    """Near the translational resonance (about 9.3 rad/s) a stiff gasket holds the drum.

    The gasket sits on the drum axis, so it resists roll only through the roll's
    coupling with the translations; it turns the drum's front into a pivot, so
    pitch and yaw are not asserted (they grow: the pivot mode about G is softer).
    """
    st = HBSettings(harmonics=1, points=16)
    speeds = np.arange(1.0, 10.01, 0.5)
    amps = {}
    for kgv in (0.0, 2.0e4):
        m = Drum3D({"e1": 0.1, "kg1": kgv, "kg2": kgv, "kg3": kgv}, {"gravity": True}).build()
        hb = HarmonicBalance(m, st)
        x = _hb_solve(hb, speeds)
        amps[kgv] = amplitude(hb.sample(x, speeds[-1], n_fine=128)["q"])
    free, held = amps[0.0], amps[2.0e4]
    fmt = {"float_kind": lambda a: f"{a:.2e}"}
    print("amplitudes at 10 rad/s (x, y, z, th1, th2, th3): free",
          np.array2string(free, formatter=fmt), "gasket", np.array2string(held, formatter=fmt))
    # e1 != 0 excites the out-of-plane motion (axial x, pitch/yaw) that e1 = 0 leaves at rest
    assert free[0] > 1e-4 and min(free[4], free[5]) > 1e-3
    assert held[3] < 0.2 * free[3], "roll"
    assert held[1] < 0.2 * free[1] and held[2] < 0.2 * free[2], "translation"
    assert held[0] < free[0], "axial"
