"""eom report: printed matrices, natural frequencies, zero-stiffness modes; generic linearize."""
from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest

from wm_casadi.eom import eom_report, format_eom
from wm_casadi.linearize import linearize, modes, static_equilibrium
from wm_casadi.models import build_model
from wm_casadi.models.drum2d import Drum2D


def eigen_from_printed(report, key="K"):
    """Eigenvalues of M^-1 K from the report's own (JSON) matrices, by a different route."""
    M = np.array(report["linearization"]["M"])
    K = np.array(report["linearization"][key])
    return np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real)


@pytest.mark.parametrize("kind", ["2d", "2d-linear"])
@pytest.mark.parametrize("gravity", [True, False])
def test_frequencies_are_eigenvalues_of_printed_matrices(kind, gravity):
    d, m = build_model(kind, {"theta_k": 38.0, "k": 5000.0}, {"gravity": gravity, "damper": "both"})
    rep = json.loads(json.dumps(eom_report(m, d)))  # what `--format json` would carry
    for key, mk in (("K", "springs"), ("K_stuck", "jenkins_stuck")):
        lam = eigen_from_printed(rep, key)
        rows = rep["modes"][mk]["modes"]
        om = np.array([r["omega_rad_s"] for r in rows])
        ref = np.sqrt(np.clip(lam, 0.0, None))
        np.testing.assert_allclose(np.sort(om), ref, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose([r["rpm"] for r in rows], om * 30 / math.pi, rtol=1e-14)
        # each printed shape solves K phi = lambda M phi
        M = np.array(rep["linearization"]["M"])
        K = np.array(rep["linearization"][key])
        for r in rows:
            phi = np.array([r["shape"][q] for q in rep["dofs"]])
            res = K @ phi - r["eigenvalue_1_s2"] * (M @ phi)
            assert np.linalg.norm(res) <= 1e-8 * np.linalg.norm(K) * np.linalg.norm(phi)


def test_gravity_free_drum_lists_a_rocking_zero_stiffness_mode():
    d, m = build_model("2d", {}, {"gravity": False, "damper": "jenkins"})
    rep = eom_report(m, d)
    zero = rep["zero_stiffness_modes"]
    # springs only and with stuck Jenkins elements: no element has a lever arm at rest
    assert {z["stiffness"] for z in zero} == {"springs", "jenkins_stuck"}
    for z in zero:
        assert z["name"] == "theta"
        assert abs(z["shape"]["theta"]) == pytest.approx(1.0)
        assert abs(z["shape"]["x"]) < 1e-9 and abs(z["shape"]["y"]) < 1e-9
    K = np.array(rep["linearization"]["K"])
    assert np.max(np.abs(K[:, 2])) < 1e-9 * np.max(np.abs(K))
    # the other two modes: the translations at sqrt(2 k cos^2 45 / M_t)
    stiff = [r for r in rep["modes"]["springs"]["modes"] if r["status"] == "stiff"]
    np.testing.assert_allclose([r["omega_rad_s"] for r in stiff], [math.sqrt(4000.0 / 46.0)] * 2, rtol=1e-12)
    assert "mechanism" in " ".join(rep["notes"])
    assert "zero-stiffness modes: theta" in format_eom(rep)


def test_gravity_on_every_mode_is_stiff_and_theta_couples_with_x():
    d, m = build_model("2d", {}, {"gravity": True, "damper": "viscous"})
    rep = eom_report(m, d)
    assert rep["zero_stiffness_modes"] == []
    rows = rep["modes"]["springs"]["modes"]
    assert all(r["status"] == "stiff" for r in rows)
    # two modes mix x and theta, y stays alone (the preload's lever arm acts along x)
    names = sorted(r["name"] for r in rows)
    assert names == ["theta+x", "x+theta", "y"]
    Mt, g, R, L = 46.0, 9.81, 0.3, 0.5
    T = Mt * g / (2 * math.sin(math.pi / 4))
    assert rep["info"]["spring_preload_N"] == pytest.approx(T)
    assert max(abs(v) for v in rep["static_equilibrium"]["q"].values()) < 1e-9
    K = np.array(rep["linearization"]["K"])
    assert K[0, 2] == pytest.approx(-Mt * g * R / L, rel=1e-10)
    # y: 2 k sin^2 45 + 2 (T/L) cos^2 45
    (y_mode,) = [r for r in rows if r["name"] == "y"]
    assert y_mode["omega_rad_s"] == pytest.approx(
        math.sqrt((4000.0 + T / L) / Mt), rel=1e-10)
    assert "none (every mode is stiff)" in format_eom(rep)


def test_equations_are_symbolic_and_text_renders():
    d = Drum2D({}, {"gravity": True, "damper": "both"})
    rep = eom_report(d)  # a definition is built on the fly
    text = format_eom(rep)
    eqs = {e["dof"]: e for e in rep["equations"]}
    assert set(eqs) == {"x", "y", "theta"}
    assert eqs["x"]["lhs"] == "M_t*x_ddot" and eqs["theta"]["lhs"] == "J*theta_ddot"
    assert eqs["y"]["rhs"].endswith("+ F_u_y - M_t*g")
    defs = dict(rep["definitions"])
    assert defs["T"] == "M_t*g/(2*sin(phi_k1))"
    assert defs["J"] == "J1 + m2*e²"
    assert defs["f_d3"] == "c*sdot_d3 + f_J_d3"
    assert defs["l_k1"] == "sqrt(d_k1_x² + d_k1_y²)"
    assert "4000" not in " ".join(e["rhs"] for e in rep["equations"])
    # infix as a reader writes it: no CasADi temporaries or sq()
    assert "@" not in text and "sq(" not in text and "(((" not in text
    for word in ("equations of motion", "static equilibrium", "K_stuck", "rpm", "parameters"):
        assert word in text
    assert [h["elongation"] for h in rep["hysteretic_elements"]] == ["s_d3", "s_d4"]


def test_text_definitions_evaluate_to_the_residual():
    """The text format is near-Python: evaluated in order it reproduces the CasADi residual."""
    d, m = build_model("2d", {"theta_k": 38.0}, {"gravity": True, "damper": "both"})
    rep = eom_report(m, d)
    rng = np.random.default_rng(7)
    ins = m.sample_inputs()
    vals = [rng.uniform(-0.3, 0.3, size=x.shape) for x in ins]
    vals[4] = np.array([[90.0]])
    vals[5] = m.param_values
    vals[6] = rng.uniform(-80.0, 80.0, size=ins[6].shape)
    env = {"sqrt": math.sqrt, "sin": math.sin, "cos": math.cos, "pi": math.pi}
    for x, v in zip(ins, vals):
        xv, vv = ca.vec(x), np.asarray(v, float).ravel()
        env.update({xv[i].name(): float(vv[i]) for i in range(xv.numel())})

    def ev(s):
        return eval(s.replace("²", "**2"), {"__builtins__": {}}, env)  # noqa: S307 - our own output

    for name, text in rep["definitions"]:
        val = ev(text)
        if isinstance(val, tuple):  # a vector printed as (x, y)
            env.update({f"{name}_x": val[0], f"{name}_y": val[1]})
        else:
            env[name] = val
    got = [ev(e["rhs"]) - ev(e["lhs"]) for e in rep["equations"]]
    ref = np.array(ca.Function("r", ins, [m.residual])(*vals)).ravel()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(ref))))


def test_oscillator_generic_report():
    d, m = build_model("oscillator", {"m": 2.0, "k": 8.0, "kd": 10.0, "muN": 1.0, "F": 3.0}, {})
    rep = eom_report(m)  # no readable form: CasADi expression per DOF
    rhs = rep["equations"][0]["rhs"]
    assert "F*cos(tau)" in rhs and "q_ddot" not in rhs
    # the periodic forcing is not a static load
    assert rep["static_equilibrium"]["q"]["q"] == pytest.approx(0.0, abs=1e-14)
    om = [r["omega_rad_s"] for r in rep["modes"]["springs"]["modes"]]
    oms = [r["omega_rad_s"] for r in rep["modes"]["jenkins_stuck"]["modes"]]
    assert om == pytest.approx([2.0]) and oms == pytest.approx([3.0])
    assert rep["params"][0]["unit"] == "kg"


def test_static_equilibrium_newton_finds_a_displaced_equilibrium():
    # cubic spring with the weight-like load absent: use the oscillator with a static offset via q0
    d, m = build_model("oscillator", {"k": 2.0, "k3": 5.0}, {})
    eq = static_equilibrium(m, q0=[0.8])
    assert eq.converged and abs(eq.q[0]) < 1e-10 and eq.iterations > 1
    lin = linearize(m, q0=[0.5])
    assert lin.K[0, 0] == pytest.approx(2.0 + 3 * 5.0 * 0.25, rel=1e-12)


def test_modes_names_zero_and_negative():
    M = np.diag([2.0, 1.0, 3.0])
    K = np.array([[4.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -6.0]])
    md = modes(M, K, ("a", "b", "c"))
    assert md.status == ["negative", "zero", "stiff"]
    assert [z.name for z in md.zero_modes] == ["b"]
    assert md.omega[2] == pytest.approx(math.sqrt(2.0))
    assert md.rpm[2] == pytest.approx(math.sqrt(2.0) * 30 / math.pi)
