"""The generic chain model kind: equals the textbook oscillators, the linear FRF, validated config."""
from __future__ import annotations

import numpy as np
import pytest

from wm_casadi import HarmonicBalance, HBSettings, build_model
from wm_casadi.config import apply_overrides, from_dict, load_config
from wm_casadi.continuation import ContinuationSettings, frequency_response
from wm_casadi.eom import eom_report, format_eom
from wm_casadi.errors import ConfigError

DUFFING = dict(m=1.0, c=0.05, k=1.0, k3=0.1, F=0.18)          # configs/duffing.toml
JENKINS = dict(m=1.0, c=0.02, k=1.0, kd=1.0, muN=0.1, F=0.3)  # configs/jenkins_oscillator.toml


def one_dof_chain(p):
    """The oscillator's parameters as a 1-mass chain tied to ground by k, c and elements."""
    elements = []
    if p.get("k3"):
        elements.append({"type": "cubic", "dofs": [1], "k3": p["k3"]})
    if p.get("kd"):
        elements.append({"type": "jenkins", "dofs": [1], "kd": p["kd"], "muN": p["muN"]})
    return build_model("chain", {k: p[k] for k in ("m", "c", "k", "F")},
                       {"masses": 1, "ground": "first", "forced": [1], "elements": elements})


def peak(hb, fr, dof=0):
    """Largest first-harmonic amplitude of one DOF over a branch, m."""
    X = np.array([hb.coefficient_matrix(x) for x in fr.x])
    return float(np.max(np.hypot(X[:, dof, 1], X[:, dof, 2])))


@pytest.mark.parametrize("params,H,N", [(DUFFING, 7, 64), (JENKINS, 5, 64)], ids=["duffing", "jenkins"])
def test_one_mass_chain_equals_oscillator(params, H, N):
    _, osc = build_model("oscillator", params)
    _, chain = one_dof_chain(params)
    s = HBSettings(harmonics=H, points=N)
    a, b = HarmonicBalance(osc, s), HarmonicBalance(chain, s)
    rng = np.random.default_rng(1)
    for _ in range(4):
        X = rng.normal(size=a.n_x) * 0.5          # physical coefficients, m (stick and slip)
        om = rng.uniform(0.3, 2.5)
        Ra = a.residual(a.scale(X), om) * a.r_scale
        Rb = b.residual(b.scale(X), om) * b.r_scale
        np.testing.assert_allclose(Rb, Ra, rtol=0, atol=1e-13)
    # the whole branch: same peak (the point sets differ because the chain scales differently)
    cs = ContinuationSettings(omega_min=0.1, omega_max=3.0)
    fa, fb = frequency_response(a, cs), frequency_response(b, cs)
    assert fa.success and fb.success
    assert len(fa.folds) == len(fb.folds)
    assert peak(b, fb) == pytest.approx(peak(a, fa), rel=2e-3)


def hand_matrices(n, m, k, c, kg, cg, extra):
    """M, K, C of a fixed-fixed chain with grounded springs and extra links, built independently."""
    M = m * np.eye(n)
    K = np.zeros((n, n))
    C = np.zeros((n, n))
    nodes = [(i, i + 1, k, c) for i in range(-1, n)]        # -1 and n are the walls
    nodes += [(i, -1, kg, cg) for i in range(n)]
    nodes += extra
    for i, j, kk, cc in nodes:
        for A, v in ((K, kk), (C, cc)):
            inside = [a for a in (i, j) if 0 <= a < n]
            for a in inside:
                A[a, a] += v
            if len(inside) == 2:
                A[i, j] -= v
                A[j, i] -= v
    return M, K, C


def test_linear_chain_equals_closed_form_frf():
    n, m, k, c, kg, cg = 4, 1.5, 2.0, 0.05, 0.3, 0.01
    elements = [{"type": "spring", "dofs": [1, 3], "k": 0.7}, {"type": "damper", "dofs": [4, 2], "c": 0.03}]
    _, model = build_model("chain", dict(m=m, k=k, c=c, k_ground=kg, c_ground=cg, F=0.2),
                           {"masses": n, "ground": "both", "forced": [2, 4], "elements": elements})
    M, K, C = hand_matrices(n, m, k, c, kg, cg, [(0, 2, 0.7, 0.0), (3, 1, 0.0, 0.03)])
    f = np.array([0.0, 0.2, 0.0, 0.2])
    hb = HarmonicBalance(model, HBSettings(harmonics=2, points=16))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.2, omega_max=3.0))
    assert fr.success and len(fr) > 50
    err = 0.0
    for x, om in zip(fr.x, fr.omega):
        Z = np.linalg.solve(K - om ** 2 * M + 1j * om * C, f)   # q = Re(Z e^{i Omega t})
        X = hb.coefficient_matrix(x)
        ref = np.zeros_like(X)
        ref[:, 1], ref[:, 2] = -Z.imag, Z.real                  # sin and cos coefficients
        err = max(err, np.abs(X - ref).max() / np.abs(Z).max())
    assert err < 1e-8


def test_eom_names_and_matrices():
    elements = [{"type": "cubic", "dofs": [1, 2], "k3": 0.4},
                {"type": "jenkins", "dofs": [3], "kd": 0.5, "muN": 0.05},
                {"type": "spring", "dofs": [3, 1], "k": 0.25}]
    d, model = build_model("chain", dict(k=2.0, c=0.1), {"masses": 3, "forced": [3], "elements": elements})
    rep = eom_report(model, d)
    assert rep["dofs"] == ["x1", "x2", "x3"]
    names = [p["name"] for p in rep["params"]]
    assert names == ["m", "k", "c", "k_ground", "c_ground", "F", "k3_1", "kd_2", "muN_2", "k_3"]
    units = {p["name"]: p["unit"] for p in rep["params"]}
    assert units["k3_1"] == "N/m^3" and units["muN_2"] == "N"
    eqs = {e["dof"]: e["rhs"] for e in rep["equations"]}
    assert "F*cos(tau)" in eqs["x3"] and "cos(tau)" not in eqs["x1"]
    # the cubic element's force k3 (x1 - x2)^3 pulls x1 back and x2 forward
    assert "- k3_1*(x1 - x2)³" in eqs["x1"] and "+ k3_1*(x1 - x2)³" in eqs["x2"]
    assert "f_J2" in eqs["x3"]
    assert rep["hysteretic_elements"][0]["force"] == "f_J2"
    M, K, C = hand_matrices(3, 1.0, 2.0, 0.1, 0.0, 0.0, [(2, 0, 0.25, 0.0)])
    # ground = "first": the right wall link of hand_matrices is absent
    K[2, 2] -= 2.0
    C[2, 2] -= 0.1
    np.testing.assert_allclose(rep["linearization"]["M"], M, atol=1e-14)
    np.testing.assert_allclose(rep["linearization"]["K"], K, atol=1e-12)
    np.testing.assert_allclose(rep["linearization"]["C"], C, atol=1e-12)
    Ks = K.copy()
    Ks[2, 2] += 0.5
    np.testing.assert_allclose(rep["linearization"]["K_stuck"], Ks, atol=1e-12)
    text = format_eom(rep)
    assert "k3_1 = 0.4 N/m^3" in text and "k3_1*(x1 - x2)³" in text


def test_shipped_configs_and_param_override(tmp_path):
    for name, n_h in (("chain8_duffing", 0), ("chain8_jenkins", 4)):
        cfg = load_config(f"configs/{name}.toml")
        d, m = cfg.build()
        assert m.n_dof == 8 and m.n_hyst == n_h
        assert cfg.resolved()["elements"] == d.opts["elements"]
    cfg = load_config("configs/chain8_jenkins.toml", ["params.kd_2=0.7"])
    _, m = cfg.build()
    assert m.param_values[m.param_index("kd_2")] == 0.7
    assert m.param_values[m.param_index("kd_1")] == 0.2


BASE = {"model": {"kind": "chain", "masses": 3}}
BAD = [
    ({"model": {"masses": 0}}, "model.masses = 0: must be an integer in [1, 2000]"),
    ({"model": {"masses": 2.5}}, "model.masses = 2.5"),
    ({"model": {"ground": "left"}}, "model.ground = 'left': must be one of 'first', 'last', 'both', 'none'"),
    ({"model": {"forced": [4]}}, "model.forced = [4]: DOF 4 out of range; must be in 1..3"),
    ({"model": {"forced": 2}}, "model.forced = 2: must be a list"),
    ({"model": {"damper": "x"}}, "model.damper: unknown model option for kind 'chain'"),
    ({"elements": [{"type": "gap", "dofs": [1]}]}, "elements[1].type = 'gap': must be one of"),
    ({"elements": [{"type": "cubic", "dofs": [1, 1], "k3": 1.0}]}, "elements[1].dofs = [1, 1]: DOF numbers must be distinct"),
    ({"elements": [{"type": "cubic", "dofs": [1, 2, 3], "k3": 1.0}]}, "elements[1].dofs = [1, 2, 3]: must be a list of 1 or 2"),
    ({"elements": [{"type": "cubic", "k3": 1.0}]}, "elements[1].dofs: missing"),
    ({"elements": [{"type": "jenkins", "dofs": [2], "kd": 1.0}]}, "elements[1].muN: missing"),
    ({"elements": [{"type": "jenkins", "dofs": [2], "kd": -1.0, "muN": 0.1}]}, "elements[1].kd = -1: must be in (0, inf) N/m"),
    ({"elements": [{"type": "cubic", "dofs": [2], "k3": 1.0, "c": 2.0}]}, "elements[1].c: unknown key for a cubic element"),
    ({"elements": {"type": "cubic"}}, "elements: must be a list of tables"),
    ({"params": {"kd_1": 1.0}}, "params.kd_1: unknown parameter for model kind 'chain'"),
    ({"model": {"ground": "none"}}, "model.ground = 'none': the chain is not held"),
]


@pytest.mark.parametrize("change,message", BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_config_errors_name_key_and_range(change, message):
    doc = {"model": dict(BASE["model"])}
    for sec, val in change.items():
        if isinstance(val, dict) and sec in doc:
            doc[sec].update(val)
        else:
            doc[sec] = val
    with pytest.raises(ConfigError) as exc:
        from_dict(doc)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_elements_only_for_chain_and_not_overridable():
    with pytest.raises(ConfigError, match="elements: only for model.kind = 'chain'"):
        from_dict({"model": {"kind": "oscillator"}, "elements": []})
    with pytest.raises(ConfigError, match="params.kd_2=0.5"):
        apply_overrides({}, ["elements.kd=1.0"])


def test_chain_branch_stability_unstable_between_the_folds():
    """Hill's method on a 2-mass Duffing chain: the middle branch between the two folds is unstable."""
    from wm_casadi.stability import branch_stability

    elements = [{"type": "cubic", "dofs": [2], "k3": 0.5}]
    _, model = build_model("chain", dict(k=1.0, c=0.05, F=0.05), {"masses": 2, "forced": [2], "elements": elements})
    hb = HarmonicBalance(model, HBSettings(harmonics=3, points=16))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.2, omega_max=2.0))
    assert fr.success and len(fr.folds) == 2
    bs = branch_stability(fr)
    i1, i2 = fr.folds[0].index, fr.folds[1].index
    expected = np.ones(len(fr), int)
    expected[i1:i2] = 0
    np.testing.assert_array_equal(bs.stable, expected)


def test_sweep_varies_chain_element_parameters(tmp_path):
    """Sweeps know the chain's per-instance element parameters and take their base values from [[elements]]."""
    from pathlib import Path

    from wm_casadi.sweep import load_sweep

    base = (Path(__file__).resolve().parents[1] / "configs" / "chain8_jenkins.toml").as_posix()
    grid = tmp_path / "g.toml"
    grid.write_text(f'[sweep]\nbase = "{base}"\n\n[grid]\n"params.kd_2" = [0.1, 0.3]\n')
    sw = load_sweep(grid)
    assert sorted(c.values["params.kd_2"] for c in sw.cases) == [0.1, 0.3]
    mc = tmp_path / "m.toml"
    mc.write_text(f'[sweep]\nbase = "{base}"\n\n[monte_carlo]\nn = 400\nseed = 3\n\n[monte_carlo.vary]\n'
                  '"params.muN_3" = { dist = "relative-normal", percent = 10 }\n')
    draws = np.array([c.values["params.muN_3"] for c in load_sweep(mc).cases])
    assert abs(draws.mean() - 0.002) < 0.002 * 0.03          # centred on the element's muN = 0.002
    assert 0.07 < draws.std() / 0.002 < 0.13
    bad = tmp_path / "b.toml"
    bad.write_text(f'[sweep]\nbase = "{base}"\n\n[grid]\n"params.kd_9" = [0.1]\n')
    with pytest.raises(ConfigError, match="grid.params.kd_9: unknown key .* muN_4"):
        load_sweep(bad)


CHAIN_OPT = """
[model]
kind = "chain"
masses = 2
forced = [2]

[params]
k = 1.0
c = 0.05
F = 0.01

[hb]
harmonics = 1
points = 8

[continuation]
omega_min = 0.1
omega_max = 2.5

[design]
omega_min = 0.1
omega_max = 2.5
grid_points = 8

[design.free]
c = [0.01, 1.0]
"""


def test_design_of_a_linear_chain_matches_the_closed_form_ground_force(tmp_path):
    """`optimize` on a chain: min over c of the peak ground force, against the closed-form FRF."""
    import json

    from wm_casadi.cli import main

    p = tmp_path / "opt.toml"
    p.write_text(CHAIN_OPT)
    assert main(["optimize", str(p), "--out", str(tmp_path / "out"), "--no-plots"]) == 0
    res = json.loads((tmp_path / "out" / "design.json").read_text())
    w = np.linspace(0.1, 2.5, 20001)

    def peak_ground_force(c):
        # ground - m1 - m2, forced at m2; the ground feels k x1 + c x1'
        M, K, C = np.eye(2), np.array([[2.0, -1.0], [-1.0, 1.0]]), c * np.array([[2.0, -1.0], [-1.0, 1.0]])
        X1 = [np.linalg.solve(K - wi ** 2 * M + 1j * wi * C, [0.0, 0.01])[0] for wi in w]
        return float(np.max(np.abs((1.0 + 1j * w * c) * np.array(X1))))

    cs = np.linspace(0.01, 1.0, 12)
    best = cs[np.argmin([peak_ground_force(c) for c in cs])]
    assert res["design"]["c"] == pytest.approx(best, abs=0.05)
    assert res["max_total_force_N"] == pytest.approx(peak_ground_force(res["design"]["c"]), rel=2e-3)
