"""The small-angle 3D model (kind "3d-linear", gravity off).

Checked against independent references: the AD linearisation of the exact
3D model about its rest (M, C, K, K_stuck and the load at q = 0), and, with
e1 = 0, the linearised 2D model with doubled elements (MODEL.md section 2's
reduction, mirror u2 = -x) on Jenkins harmonic-balance solutions.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from wm_casadi.continuation import solve_fixed
from wm_casadi.errors import ConfigError
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.linearize import linearize
from wm_casadi.models import build_model

PLANE = [1, 2, 4, 5]  # y, z, theta2, theta3 of the exact 3D model
OUT = [0, 3]  # x, theta1

PARAMS = dict(k=3000.0, c=120.0, kd=50000.0, muN=58.2, e1=0.13, e_d=0.09, theta_k=40.0, theta_c=55.0,
              kg1=100.0, kg2=500.0, kg3=700.0, Lg=0.35)


@pytest.mark.parametrize("damper", ["viscous", "jenkins", "both"])
def test_matrices_equal_linearised_exact_model(damper):
    _, lin = build_model("3d-linear", PARAMS, {"damper": damper})
    _, ex = build_model("3d", PARAMS, {"damper": damper, "gravity": False})
    assert lin.dofs == ("y", "z", "theta2", "theta3")
    L, E = linearize(lin), linearize(ex)
    assert np.max(np.abs(E.q0)) < 1e-12
    for name in ("M", "C", "K", "K_stuck"):
        A, B = getattr(L, name), getattr(E, name)
        scale = max(np.max(np.abs(B)), 1.0)
        assert np.max(np.abs(A - B[np.ix_(PLANE, PLANE)])) < 1e-12 * scale, name
        # the dropped DOFs do not couple at first order: dropping them is exact
        assert np.max(np.abs(B[np.ix_(PLANE, OUT)])) < 1e-12 * scale, name
        assert np.max(np.abs(B[np.ix_(OUT, PLANE)])) < 1e-12 * scale, name
    assert np.max(np.abs(L.K)) > 1000.0  # not trivially zero


def test_load_at_rest_equals_exact_model():
    """Unbalance force and moment with the drum at rest (C = I): the exact model's rows."""
    _, lin = build_model("3d-linear", PARAMS, {"damper": "viscous"})
    _, ex = build_model("3d", PARAMS, {"damper": "viscous", "gravity": False})
    import casadi as ca

    def rows(m):
        f = ca.Function("r", [m.tau, m.omega, m.p], [ca.substitute(m.residual, ca.vertcat(m.q, m.qd, m.qdd),
                                                                   ca.DM.zeros(3 * m.n_dof))])
        return lambda t, w: np.asarray(f(t, w, m.param_values)).ravel()

    rl, re = rows(lin), rows(ex)
    for t in np.linspace(0, 2 * math.pi, 7):
        a, b = rl(t, 90.0), re(t, 90.0)
        assert np.allclose(a, b[PLANE], atol=1e-9 * np.max(np.abs(b)))
        assert np.max(np.abs(b[OUT])) < 1e-9 * np.max(np.abs(b))
    # the axial offset e1 loads pitch and yaw: M2 = -e1 F_z, M3 = e1 F_y
    a = rl(0.3, 90.0)
    assert abs(a[2] + PARAMS["e1"] * a[1]) < 1e-9 * abs(a[1])
    assert abs(a[3] - PARAMS["e1"] * a[0]) < 1e-9 * abs(a[0])


def test_e1_zero_reduces_to_2d_linear_with_doubled_elements():
    k, kd, muN = 3000.0, 40000.0, 40.0
    _, m3 = build_model("3d-linear", dict(k=k, kd=kd, muN=muN, e1=0.0), {"damper": "jenkins"})
    _, m2 = build_model("2d-linear", dict(k=2 * k, kd=2 * kd, muN=2 * muN), {"damper": "jenkins", "gravity": False})
    st = HBSettings(harmonics=3, points=64)
    hb3, hb2 = HarmonicBalance(m3, st), HarmonicBalance(m2, st)
    x3, x2 = hb3.zero(), hb2.zero()
    checked = 0
    # through the stick/slip zone (Newton from the previous speed fails at 12-14 rad/s in both models)
    speeds = [3.0, 6.0, 8.0, 10.0, 11.0, 11.5, 12.5, 14.5, 15.0, 16.0, 18.0, 20.0, 30.0, 60.0, 150.0]
    for om in speeds:
        r3, r2 = solve_fixed(hb3, om, x3), solve_fixed(hb2, om, x2)
        assert r3.success and r2.success, om
        x3, x2 = r3.x, r2.x
        s3, s2 = hb3.sample(x3, om), hb2.sample(x2, om)
        # mirror: y_3d = -x_2d, z_3d = y_2d; pitch and yaw stay at rest
        scale = np.max(np.abs(s2["q"]))
        assert np.max(np.abs(s3["q"][0] + s2["q"][0])) < 1e-7 * scale
        assert np.max(np.abs(s3["q"][1] - s2["q"][1])) < 1e-7 * scale
        assert np.max(np.abs(s3["q"][2:])) < 1e-9
        Fs = np.max(np.abs(s2["F"]))
        assert np.max(np.abs(s3["F"][0])) < 1e-9 * Fs
        assert np.max(np.abs(s3["F"][1] + s2["F"][0])) < 1e-7 * Fs
        assert np.max(np.abs(s3["F"][2] - s2["F"][1])) < 1e-7 * Fs
        checked += 1
    # the march crossed the slipping resonance (sqrt(4 k cos^2 45 / M_t) = 11.4 rad/s)
    assert checked == len(speeds) and Fs > 100.0


def test_gravity_rejected_with_the_allowed_value():
    with pytest.raises(ConfigError, match="model.gravity = true.*allowed: false"):
        build_model("3d-linear", {}, {"gravity": True})
