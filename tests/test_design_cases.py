"""Issue 14: larger design spaces (any parameter free), both dampers, load cases, a designer's report.

Independent reference: the closed-form linear viscous response of tests/test_design.py. With the
cases m2 e x {0.5, 1, 1.5} (e scaled, so the mass M_t is the same in every case and the response is
exactly proportional to the unbalance) the worst case is the heaviest one at every design, so the
worst-case optimum is the heaviest case's own optimum: there the clearance is active (1.5 x the
nominal optimum's 47.6 mm breaks 60 mm), and the optimum is the damping c_L whose heavy-case
resonance amplitude equals the clearance.
"""
import copy
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from wm_casadi.cli import main
from wm_casadi.config import from_dict
from wm_casadi.design import DesignProblem, load_design_config, optimize, parse_design
from wm_casadi.errors import ConfigError
from test_design import _closed_form_max, _closed_form_max_x

ROOT = Path(__file__).resolve().parents[1]
LIN = ROOT / "configs" / "opt_2d_linear_viscous.toml"
LOADS = ROOT / "configs" / "opt_2d_linear_viscous_loads.toml"


def _c_limit(L, m2e):
    """The damping whose resonance amplitude max|x| (= max|y| at 45 deg) equals the clearance L."""
    return brentq(lambda c: _closed_form_max_x(c, m2e=m2e) - L, 146.0, 1000.0, xtol=1e-10)


@pytest.fixture(scope="module")
def load_case_run(tmp_path_factory):
    # the shipped config: nominal [params] (m2 = 6, e = 0.1) and e x {0.5, 1, 1.5}
    s = parse_design(load_design_config(LOADS))
    assert load_design_config(LOADS).params["m2"] == 6.0 and load_design_config(LOADS).params["e"] == 0.1
    assert s.cases == [{"name": n, "params": {"e": e}} for n, e in (("light", 0.05), ("nominal", 0.1), ("heavy", 0.15))]
    out = tmp_path_factory.mktemp("cases") / "out"
    rc = main(["optimize", str(LOADS), "--out", str(out)])
    return rc, out, json.loads((out / "design.json").read_text())


def test_worst_case_optimum_equals_heaviest_case_optimum(load_case_run):
    rc, _, doc = load_case_run
    assert rc == 0 and doc["success"], doc["message"]
    c_L = _c_limit(0.06, 0.9)
    F_ref = _closed_form_max(c_L, m2e=0.9)
    assert doc["design"]["k"] == pytest.approx(6000.0, rel=1e-6)
    assert doc["design"]["c"] == pytest.approx(c_L, rel=2e-3)
    assert doc["max_total_force_N"] == pytest.approx(F_ref, rel=2e-3)
    # the same as optimising the heavy case alone (single operating condition)
    heavy = optimize(DesignProblem(load_design_config(LIN, ["params.e=0.15"])))
    assert heavy.success
    assert doc["max_total_force_N"] == pytest.approx(heavy.verified.max_total_force_N, rel=2e-3)
    assert doc["design"]["c"] == pytest.approx(heavy.design["c"], rel=2e-3)
    # which case and which constraints are active
    assert doc["active"]["objective_case"] == "heavy"
    assert sorted(doc["active"]["limits_at_bound"]) == ["x", "y"]
    assert doc["active"]["bounds"] == ["k at its lower bound"]
    assert any("[heavy] max_x" in c for c in doc["active"]["constraints"])


def test_limit_multipliers_are_the_closed_form_sensitivity(load_case_run):
    """d(optimal worst-case F_total)/d(clearance), both clearances moved together (x and y are
    symmetric at 45 deg, so only their sum is determined), against central differences of the
    closed-form optimum F(c_L(L))."""
    _, _, doc = load_case_run
    h = 1e-4
    fd = (_closed_form_max(_c_limit(0.06 + h, 0.9), m2e=0.9) - _closed_form_max(_c_limit(0.06 - h, 0.9), m2e=0.9)) / (2 * h)
    lim = doc["sensitivities"]["limits_N_per_unit"]
    total = lim["x"]["N_per_unit"] + lim["y"]["N_per_unit"]
    assert lim["x"]["unit"] == "N/m"
    assert fd < 0 and total == pytest.approx(fd, rel=1e-2)
    # raising k's lower bound costs force: the closed-form slope at fixed c_L ... and the optimum re-chosen
    kb = doc["sensitivities"]["bounds_N_per_unit"]["k"]
    assert kb["at"] == "lower" and kb["N_per_unit"] > 0


def test_design_json_has_every_case_verified_and_plotted(load_case_run):
    _, out, doc = load_case_run
    names = [c["name"] for c in doc["cases"]]
    assert names == ["light", "nominal", "heavy"]
    F = {}
    for c in doc["cases"]:
        for which in ("start", "optimum"):
            v = c[which]
            assert v["case"] == c["name"] and v["branch_complete"] and v["continuation_evaluations"] > 0
        F[c["name"]] = c["optimum"]["max_total_force_N"]
        assert (out / f"design_{c['name']}.png").stat().st_size > 0
    assert (out / "design_cases.png").exists()
    # response proportional to the unbalance: 1 : 2 : 3
    assert F["light"] * 3 == pytest.approx(F["heavy"], rel=1e-6)
    assert F["nominal"] * 1.5 == pytest.approx(F["heavy"], rel=1e-6)
    assert [c["worst_case"] for c in doc["cases"]] == [False, False, True]
    assert doc["cases"][2]["objective_weight"] == pytest.approx(1.0, abs=1e-3)
    # the converged verification and the start also judge the worst case
    assert doc["start"]["worst_case"] == "heavy" and len(doc["start"]["cases"]) == 3


def _parse(base, **patch):
    doc = copy.deepcopy(base.raw)
    for k, v in patch.items():
        if k in ("model", "params"):
            doc[k].update(v)
        else:
            doc["design"][k] = v
    return parse_design(from_dict(doc))


def test_free_angles_and_both_dampers_validation():
    base = load_design_config(ROOT / "configs" / "opt_2d_friction_gravity.toml")
    # angles free: within the model's (0, 90) deg
    s = _parse(base, free={"k": [6000.0, 20000.0], "theta_k": [20.0, 70.0], "theta_c": [20.0, 70.0]})
    assert s.free["theta_k"] == (20.0, 70.0)
    with pytest.raises(ConfigError, match=r"design.free.theta_c = 90: must be in \(0, 90\) deg"):
        _parse(base, free={"theta_c": [20.0, 90.0]})
    # a viscous c is ignored by the Jenkins damper: named, and the option that would use it
    with pytest.raises(ConfigError, match=r"design.free.c: ignored with model.damper = 'jenkins'.*'both'"):
        _parse(base, free={"c": [0.0, 300.0]})
    both = _parse(base, model={"damper": "both"}, params={"c": 50.0},
                  free={"k": [6000.0, 20000.0], "c": [0.0, 300.0], "kd": [1000.0, 200000.0], "muN": [10.0, 300.0],
                        "theta_k": [30.0, 60.0], "theta_c": [30.0, 60.0]})
    assert set(both.free) == {"k", "c", "kd", "muN", "theta_k", "theta_c"} and both.free["c"][0] == 0.0
    with pytest.raises(ConfigError, match=r"design.free.c = \[-1, 300\]|design.free.c = -1: must be in \[0, inf\)"):
        _parse(base, model={"damper": "both"}, free={"c": [-1.0, 300.0]})
    # a parameter that does not enter the equations, and one that is not a parameter
    with pytest.raises(ConfigError, match="design.free.g: ignored with model.gravity = false"):
        parse_design(load_design_config(LIN, ["design.free.g=[9.0, 10.0]"]))
    with pytest.raises(ConfigError, match="design.free.J1: does not enter the equations"):
        parse_design(load_design_config(LIN, ["design.free.J1=[1.0, 2.0]"]))
    with pytest.raises(ConfigError, match="design.free.zeta: unknown parameter.*allowed.*theta_k"):
        _parse(base, free={"zeta": [1.0, 2.0]})
    # a box corner that is not a valid model: the spring cannot carry its preload at the flattest angle
    with pytest.raises(ConfigError, match=r"design.free: corner .*theta_k = 1 .*not a valid model: params.k"):
        _parse(base, free={"k": [6000.0, 20000.0], "theta_k": [1.0, 60.0]})


def test_load_case_validation():
    base = load_design_config(LIN)
    ok = _parse(base, cases=[{"name": "light", "m2": 3.0}, {"e": 0.15}])
    assert ok.cases == [{"name": "light", "params": {"m2": 3.0}}, {"name": "case2", "params": {"e": 0.15}}]
    bad = [
        ([{"name": "a", "c": 100.0}], r"design.cases\[0\].c: is a free design parameter"),
        ([{"name": "a", "m2": -1.0}], r"design.cases\[0\].m2 = -1: must be in \(0, inf\) kg"),
        ([{"name": "a", "zz": 1.0}], r"design.cases\[0\].zz: unknown parameter"),
        ([{"name": "a"}], r"design.cases\[0\]: sets no parameter"),
        ([{"name": "a", "e": 0.1}, {"name": "a", "e": 0.2}], r"design.cases\[1\].name = 'a': used by an earlier case"),
        ({"name": "a"}, "design.cases: must be a list"),
    ]
    for cases, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            _parse(base, cases=cases)
    with pytest.raises(ConfigError, match="load cases need design.formulation = 'reduced'"):
        _parse(base, cases=[{"e": 0.1}], formulation="simultaneous")
    with pytest.raises(ConfigError, match="design.polish = 0: design.formulation = 'search'"):
        _parse(base, formulation="search")


def test_search_formulation_on_the_worst_case():
    """design.formulation = "search": the bounded Nelder-Mead on the verified worst-case objective
    alone (no NLP, no multipliers); every candidate verified in all three cases."""
    prob = DesignProblem(load_design_config(LOADS, ["design.formulation='search'", "design.polish=16",
                                                    "design.free.k=[6000.0, 6000.0]"]))
    r = optimize(prob)
    assert r.formulation == "search" and not r.solves
    assert r.evaluations["polish_verifications"] <= 17
    assert r.verified.feasible and len(r.verified.cases) == 3 and r.verified.case == "heavy"
    F_ref = _closed_form_max(_c_limit(0.06, 0.9), m2e=0.9)
    assert F_ref * (1 - 1e-3) <= r.verified.max_total_force_N <= F_ref * 1.03
    assert r.verified.max_total_force_N < r.start.max_total_force_N
    d = r.to_dict()
    assert d["formulation"] == "search" and d["ipopt"]["solves"] == 0


def test_six_parameter_box_contains_the_three_parameter_problem():
    """opt_2d_both_gravity (k, c, kd, muN, theta_k, theta_c; damper = "both") contains the friction
    problem of opt_2d_friction_gravity (c = 0, 45 deg angles) at the same H and N: its start is that
    problem's optimum, which verifies to the same number in both models, so the six-parameter
    optimum (the best verified design, start included) cannot be worse."""
    six = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_both_gravity.toml"))
    three = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction_gravity.toml"))
    s = six.settings
    assert set(s.free) == {"k", "c", "kd", "muN", "theta_k", "theta_c"}
    assert s.free["c"][0] == 0.0 and all(s.free[a][0] < 45.0 < s.free[a][1] for a in ("theta_k", "theta_c"))
    for n, (lo, hi) in three.settings.free.items():
        assert s.free[n][0] <= lo and hi <= s.free[n][1]
    assert six.hb.settings == three.hb.settings
    start = s.start
    assert start["c"] == 0.0 and start["theta_k"] == start["theta_c"] == 45.0
    a = six.verify(start)
    b = three.verify({n: start[n] for n in three.free})
    assert a.complete and b.complete
    assert a.max_total_force_N == pytest.approx(b.max_total_force_N, rel=1e-9)


def test_kkt_multipliers_of_a_design_found_without_nlp(load_case_run):
    """The multipliers fitted to the KKT conditions at a verified optimum (what the search
    formulation reports) against the closed-form sensitivity to the clearance and IPOPT's own
    bound multiplier at the same design."""
    from wm_casadi.design.search import kkt_multipliers

    _, _, doc = load_case_run
    prob = DesignProblem(load_design_config(LOADS))
    ver = prob.verify(doc["design"])
    kkt = kkt_multipliers(prob, ver, prob.settings.limits)
    assert kkt["kkt_residual"] < 1e-3
    h = 1e-4
    fd = (_closed_form_max(_c_limit(0.06 + h, 0.9), m2e=0.9) - _closed_form_max(_c_limit(0.06 - h, 0.9), m2e=0.9)) / (2 * h)
    lim = [t for t in kkt["tracked"] if t["column"] in ("max_x", "max_y")]
    assert {t["case"] for t in kkt["tracked"]} == {"heavy"}
    assert sum(t["multiplier"] for t in lim) == pytest.approx(fd, rel=1e-2)
    assert sum(t["multiplier"] for t in kkt["tracked"] if t["column"] == "F_total") == pytest.approx(1.0, rel=1e-9)
    ipopt_k = doc["sensitivities"]["bounds_N_per_unit"]["k"]["N_per_unit"]
    assert kkt["bound_sensitivity"]["k"] == pytest.approx(ipopt_k, rel=2e-2)
    assert kkt["bound_sensitivity"]["c"] == 0.0


def test_active_constraints_come_from_the_solve_that_produced_the_design():
    """The returned design came from an earlier solve than the last one (a later solve verified
    worse): its active constraints, NLP value and bound sensitivities are reported, and
    ``constraints_from_solve`` says which; a design that no solve ended at says None."""
    from wm_casadi.design.optimization import DesignResult

    def solve(k, status, active):
        return {"status": status, "iterations": 10, "time_s": 1.0, "t": 300.0 + k, "evaluations": 5,
                "design": {"k": 6000.0 + k, "muN": 100.0}, "active": [active],
                "bound_sensitivity": {"k": float(k), "muN": 0.0}, "tracked": []}

    solves = [solve(0, "Solve_Succeeded", "F_total at 145.0 rpm"),
              solve(1, "Maximum_Iterations_Exceeded", "F_total at 186.4 rpm")]
    res = DesignResult.__new__(DesignResult)
    res.design, res.solves, res.kkt = {"k": 6000.0, "muN": 100.0}, solves, None
    assert res.source() == (0, solves[0])
    res.design = {"k": 6000.5, "muN": 100.0}
    assert res.source() == (None, solves[1])
    res.design = {"k": 6001.0, "muN": 100.0}
    assert res.source()[0] == 1



def test_the_neighbour_check_finds_the_jump_down_next_to_the_attached_peak_optimum():
    """opt_2d_friction_loads at H = 3: the optimum of the heavy case's attached peak (k 6000,
    muN 198.98, kd 200 000, 601.48 N at 161 rpm) has a jump down next to it: past muN ~201.9 that
    peak detaches and the max is the one at ~200 rpm (a scan by full continuations of the three
    cases: muN 201 -> 601.76 N, 202 -> 575.90 N, 204 -> 579.33 N, 206 -> 582.78 N). The neighbour
    check (+-2 % of the box per parameter) says so: muN + 5.8 N verifies lower, every other move
    higher (k and kd sit at their bounds: one move each)."""
    from wm_casadi.design.edges import locate_jump
    from wm_casadi.design.verification import neighbour_check

    prob = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction_loads.toml"))
    v = prob.verify({"k": 6000.0, "muN": 198.98, "kd": 200000.0})
    assert v.max_total_force_N == pytest.approx(601.48, abs=0.05) and abs(v.max_total_force_rpm - 161.2) < 1.0
    vers = []
    nb = neighbour_check(prob, v, prob.settings.limits, 0.02, keep=vers)
    assert [(r["parameter"], r["direction"]) for r in nb["neighbours"]] == [("k", 1), ("muN", 1), ("muN", -1),
                                                                             ("kd", -1)]
    assert not nb["local_optimum"] and [r["parameter"] for r in nb["better"]] == ["muN"]
    up = nb["better"][0]
    assert up["direction"] == 1 and up["design"]["muN"] == pytest.approx(198.98 + 0.02 * 290.0)
    # between the scan's 579.33 (muN 204) and 582.78 N (206)
    assert 579.3 < up["max_total_force_N"] < 582.8
    assert all(r["change_N"] > 0 for r in nb["neighbours"] if r is not up)
    # the worse ones are worse in the heavy case alone (the other cases not continued), the better
    # one is verified in all three
    assert up["cases_verified"] == ["light", "nominal", "heavy"] and len(vers[1].cases) == 3
    assert all(r["cases_verified"] == ["heavy"] and r["feasible"] is None for r in nb["neighbours"] if r is not up)
    # where a restart starts (restart_from_neighbours): just past the jump down, bracketed to 1e-3
    # of the box between the optimum and that neighbour; the scan puts it between muN 201.884
    # (602.06 N) and 202 (575.90 N). The jump is the heavy case's: the midpoints continue it alone,
    # the two ends are then verified in every case
    e0 = prob.evaluations
    found, n = locate_jump(prob, prob.settings.limits, prob.to_u(v.design), v, prob.to_u(up["design"]),
                           vers[1], 1e-3, 0.02)
    e_one = prob.evaluations - e0
    assert found is not None and n == 5 + 2
    # the same bracket as the bisection that continues every case at every midpoint, for less
    from wm_casadi.design.edges import _bisect
    prob._verified.clear()
    prob._verified_case.clear()
    e0 = prob.evaluations
    every, _ = _bisect(prob, prob.settings.limits, prob.to_u(v.design), v, prob.to_u(up["design"]), vers[1],
                       1e-3, None)
    e_all = prob.evaluations - e0
    assert np.array_equal(every[0], found[0]) and np.array_equal(every[2], found[2])
    assert every[1].max_total_force_N == found[1].max_total_force_N
    assert every[3].max_total_force_N == found[3].max_total_force_N
    assert e_one < 0.75 * e_all
    _, kept, _, past = found
    assert 201.87 < kept.design["muN"] < past.design["muN"] < 202.2
    assert kept.max_total_force_N == pytest.approx(602.06, abs=0.3) and abs(kept.max_total_force_rpm - 161.8) < 1.0
    assert past.complete and not past.gap_near_max and 575.8 < past.max_total_force_N < 576.3


def test_a_backward_trace_does_not_run_back_along_itself_at_a_kink_fold():
    """opt_2d_friction_loads, heavy case at k 6000, muN 204.78, kd 200 000 (the neighbour above):
    the gap of the branch at 15.785 rad/s is bridged by a backward trace that passes kink folds
    at 14.4164 and 15.237 rad/s. Its kink steps once took the main branch's points for the way
    the trace came (a backward trace keeps its own): a step turned by 179.997 degrees, straight
    back along the trace, which then went to and fro between the two folds along itself and out
    through the point after the gap along the main branch (its stretch 'peaked' at the branch's
    580.6 N max, 200 rpm). Now it meets the point before the gap: the stretch lies within
    13.9-15.8 rad/s, peaks at ~455 N, and no point returns onto an earlier one."""
    from wm_casadi.continuation import bridge_gap

    prob = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction_loads.toml"))
    v = prob.verify({"k": 6000.0, "muN": 204.78, "kd": 200000.0}, case=prob.case_index("heavy"))
    fr = v.response
    gaps = [g for g in fr.gaps if abs(g.omega_from - 15.785) < 0.01]
    assert len(gaps) == 1 and gaps[0].closed
    b = bridge_gap(fr, gaps[0])
    assert b is not None and b.message.startswith("bridged the gap")
    assert 13.9 < b.omega.min() and b.omega.max() < 15.8
    Y = np.column_stack([b.x, b.omega / fr.settings.omega_max])
    closest = min(float(np.min(np.linalg.norm(Y[:k - 3] - Y[k], axis=1))) for k in range(4, len(Y)))
    assert closest > 1e-4
    assert "peaks at 455" in v.message or "peaks at 454" in v.message


def test_restart_from_a_better_neighbour_reaches_the_closed_form_optimum():
    """restart_from_neighbours: a 'result' stuck at c = 300 (k 6000) of the linear viscous drum is
    not a local optimum (F_total rises with c beyond c* = 145.4): the neighbour check finds
    c - 2 % of the box lower, the NLP started from there with its trust region at that step reaches
    the closed-form optimum, and the next check confirms it. The returned result adds up the runs."""
    from scipy.optimize import minimize_scalar

    from wm_casadi.design.optimization import DesignResult, restart_from_neighbours

    prob = DesignProblem(load_design_config(LIN))
    e0 = prob.evaluations
    v = prob.verify({"k": 6000.0, "c": 300.0})
    stuck = DesignResult(False, "stuck", dict(v.design), v, v, [], {"nlp": 0, "continuation": prob.evaluations - e0,
                                                                    "total": prob.evaluations - e0},
                         0.0, dict(prob.settings.limits), "reduced")
    res, nb, restarts = restart_from_neighbours(prob, stuck)
    assert len(restarts) == 1 and restarts[0]["improved"]
    first = restarts[0]["from"]
    assert (first["parameter"], first["direction"]) == ("c", -1)
    assert first["design"]["c"] == pytest.approx(300.0 - 0.02 * 990.0)
    c_star = minimize_scalar(_closed_form_max, bounds=(100.0, 200.0), method="bounded",
                             options={"xatol": 1e-8}).x
    assert res.design["c"] == pytest.approx(c_star, rel=2e-3)
    assert res.verified.max_total_force_N == pytest.approx(_closed_form_max(c_star), rel=2e-3)
    # the check after the restart: every neighbour worse (k sits at its lower bound: one move)
    assert nb["local_optimum"] and len(nb["neighbours"]) == 3
    assert res.solves and res.evaluations["neighbour_check"] == restarts[0]["neighbour_check_evaluations"] > 0
    assert res.evaluations["total"] == (stuck.evaluations["total"] + restarts[0]["model_evaluations"]
                                        + res.evaluations["neighbour_check"])
    assert "started again from the neighbour c -" in res.message


def test_a_restart_whose_gain_does_not_survive_convergence_is_flagged(tmp_path, monkeypatch):
    """run_design judges the design a restart replaced at the converged discretisation too, and
    warns when it is better there. Wired with a stand-in restart that 'replaced' the closed-form
    optimum of the linear viscous drum (c* = 145.4, F_total = the closed form) by c = 300: the
    converged value of the replaced design is the closed form, below the kept one's."""
    import wm_casadi.design.runner as runner
    from wm_casadi.design.optimization import DesignResult
    from wm_casadi.design.runner import run_design

    def fake(prob, res, log=None):
        v = prob.verify({"k": 6000.0, "c": 300.0})
        bad = DesignResult(True, "stand-in", dict(v.design), v, res.start, res.solves, res.evaluations,
                           res.wall_time, res.limits, res.formulation)
        return bad, None, [{"improved": True, "previous": {"design": dict(res.design),
                                                           "max_total_force_N": res.verified.max_total_force_N}}]

    monkeypatch.setattr(runner, "restart_from_neighbours", fake)
    doc = run_design(load_design_config(LIN), tmp_path / "out", plots=False)
    conv = doc["converged_verification"]
    assert doc["design"]["c"] == 300.0
    assert conv["before_restart_1"]["max_total_force_N"] == pytest.approx(_closed_form_max(145.40), rel=2e-3)
    assert conv["optimum"]["max_total_force_N"] == pytest.approx(_closed_form_max(300.0), rel=2e-3)
    assert "before_restart_1" in doc["converged_warning"] and "design at a higher H" in doc["converged_warning"]
    assert json.loads((tmp_path / "out" / "design.json").read_text())["converged_warning"] == doc["converged_warning"]
    # the design to take at the converged discretisation: the replaced one, with its converged value
    best = doc["converged_best"]
    assert best["from"] == "before_restart_1" and best["design"]["c"] == pytest.approx(145.40, rel=2e-3)
    assert best["max_total_force_N"] == conv["before_restart_1"]["max_total_force_N"]
    assert (best["harmonics"], best["points"]) == (conv["before_restart_1"]["harmonics"],
                                                   conv["before_restart_1"]["points"])


@pytest.mark.parametrize("case", [3, -1, 1.0, True])
def test_verify_of_one_case_names_the_allowed_indices(case):
    prob = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction_loads.toml"))
    with pytest.raises(ValueError, match=r"verify: case = .*: must be an index 0\.\.2 of the 3 \[\[design.cases\]\]"):
        prob.verify({"k": 6000.0, "muN": 200.0, "kd": 200000.0}, case=case)
