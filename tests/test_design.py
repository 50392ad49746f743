"""Design optimisation (issue 5): IPOPT min-max F_total against an independent closed-form scan."""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from wm_casadi.cli import main
from wm_casadi.design import (DesignProblem, _smooth_march_function, load_design_config, optimize, parse_design,
                              perturbations)
from wm_casadi.errors import ConfigError
from wm_casadi.jenkins import jenkins_force

ROOT = Path(__file__).resolve().parents[1]
LIN = ROOT / "configs" / "opt_2d_linear_viscous.toml"


def _closed_form_max(c, k=6000.0, m_t=46.0, m2e=0.6, theta=np.pi / 4):
    """max over 1..150 rad/s of F_total of M x'' + 2c cos^2 x' + 2k cos^2 x = m2 e W^2 sin Wt (and sin^2 for y)."""
    def ftot(om):
        s = 0.0
        for w in (np.cos(theta) ** 2, np.sin(theta) ** 2):
            kx, cx = 2 * k * w, 2 * c * w
            X = m2e * om ** 2 / np.sqrt((kx - m_t * om ** 2) ** 2 + (cx * om) ** 2)
            s = s + (X * np.hypot(kx, cx * om)) ** 2  # transmitted amplitude |k x + c x'|
        return np.sqrt(s)

    om = np.linspace(1.0, 150.0, 60001)
    v = ftot(om)
    i = int(np.argmax(v[:-1]))
    r = minimize_scalar(lambda w: -ftot(w), bounds=(om[max(i - 1, 0)], om[i + 1]), method="bounded",
                        options={"xatol": 1e-10})
    return max(-r.fun, v[-1])


@pytest.fixture(scope="module")
def linear_result():
    prob = DesignProblem(load_design_config(LIN))
    return prob, optimize(prob)


def test_linear_viscous_matches_closed_form_scan(linear_result):
    prob, res = linear_result
    cs = np.linspace(100.0, 200.0, 201)
    vals = [_closed_form_max(c) for c in cs]
    j = int(np.argmin(vals))
    ref = minimize_scalar(_closed_form_max, bounds=(cs[j - 1], cs[j + 1]), method="bounded",
                          options={"xatol": 1e-6})
    assert res.success, res.message
    assert res.design["k"] == pytest.approx(6000.0, rel=1e-6)  # k at its lower bound
    assert res.design["c"] == pytest.approx(ref.x, rel=2e-3)
    assert res.verified.max_total_force_N == pytest.approx(ref.fun, rel=2e-3)
    # and the thesis's figures (c = 145.2, 419.2 N) to the same tolerance
    assert res.design["c"] == pytest.approx(145.2, rel=2e-3)
    assert res.verified.max_total_force_N == pytest.approx(419.2, rel=2e-3)
    assert res.verified.feasible and res.verified.complete


def test_kkt_sanity_perturbations_do_not_improve(linear_result):
    prob, res = linear_result
    best = res.verified.max_total_force_N
    d0 = res.design
    for dk, dc in ((0.0, 0.01), (0.0, -0.01), (0.02, 0.0), (0.02, 0.01), (0.02, -0.01)):
        d = {"k": min(d0["k"] * (1 + dk), 20000.0), "c": d0["c"] * (1 + dc)}
        v = prob.verify(d)
        assert v.max_total_force_N >= best * (1 - 1e-6), (d, v.max_total_force_N, best)


def test_smoothed_jenkins_map_tends_to_exact():
    tau = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    s = 0.1 * np.sin(tau) + 0.2 * np.cos(tau) + 0.3 * np.sin(2 * tau) + 0.4 * np.cos(2 * tau)
    exact = jenkins_force(s, 500.0, 100.0)
    f = _smooth_march_function(64, None)
    errs = [float(np.max(np.abs(np.asarray(f(s, 500.0, 100.0, eps)).ravel() - exact))) for eps in (0.1, 0.01, 1e-4)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-2 and errs[0] > 0.1


def _doc_with(tmp_path, extra: str, name="c.toml"):
    text = LIN.read_text() + extra
    p = tmp_path / name
    p.write_text(text)
    return p


def test_unknown_design_key(tmp_path):
    cfg = load_design_config(_doc_with(tmp_path, "\n[design.ipopt]\nx = 1\n"))
    with pytest.raises(ConfigError, match="design.ipopt: unknown key"):
        parse_design(cfg)


def test_design_validation_messages(tmp_path):
    base = load_design_config(LIN)
    cases = [
        ({"free": {"c": [500.0, 100.0]}}, "lower > upper"),
        # any parameter that enters the equations may be free (issue 14); J1 does not in this model
        ({"free": {"J1": [1.0, 2.0]}}, "design.free.J1: does not enter the equations"),
        ({"limits": {"z": 0.1}}, "design.limits.z"),
        ({"limits": {"x": -1.0}}, "design.limits.x"),
        ({"start": {"c": 5000.0}}, "design.start.c"),
        ({"surrogate": "max"}, "design.surrogate"),
    ]
    import copy

    from wm_casadi.config import from_dict

    for patch, msg in cases:
        doc = copy.deepcopy(base.raw)
        for k, v in patch.items():
            doc["design"][k] = v
        with pytest.raises(ConfigError, match=msg):
            parse_design(from_dict(doc))


def test_cli_bad_bounds_exit_2_nothing_written(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(LIN.read_text().replace("c = [10.0, 1000.0]", "c = [1000.0, 10.0]"))
    out = tmp_path / "out"
    assert main(["optimize", str(p), "--out", str(out), "--no-plots"]) == 2
    assert "infeasible bounds" in capsys.readouterr().err
    assert not out.exists()


def test_cli_impossible_limit_nonzero_exit_best_design_written(tmp_path, capsys):
    # at high speed max|x| -> m2 e / M_t = 0.013 m whatever the suspension: 5 mm is impossible
    p = tmp_path / "tight.toml"
    p.write_text(LIN.read_text().replace("x = 0.06", "x = 0.005"))
    out = tmp_path / "out"
    rc = main(["optimize", str(p), "--out", str(out), "--no-plots"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "optimize:" in err
    doc = json.loads((out / "design.json").read_text())
    assert doc["success"] is False and doc["feasible"] is False
    assert set(doc["design"]) == {"k", "c"} and np.isfinite(doc["max_total_force_N"])


def test_cli_mechanism_skips_nlp_and_says_so(tmp_path, capsys):
    # exact-geometry 2D model without gravity: a mechanism, the start cannot be verified over the range
    out = tmp_path / "out"
    rc = main(["optimize", str(ROOT / "configs" / "opt_2d_viscous.toml"), "--out", str(out), "--no-plots"])
    assert rc == 1
    cap = capsys.readouterr()
    assert "IPOPT not run (NLP skipped)" in cap.out and "None" not in cap.out
    assert "mechanism" in cap.err
    doc = json.loads((out / "design.json").read_text())
    assert doc["ipopt"] == {"status": "not run", "iterations": 0, "time_s": 0, "solves": 0}
    assert doc["verified_over_whole_range"] is False and "NOT VERIFIED" in doc["warning"]


def test_baseline_member_point_cap():
    # muN = 20 N is under-damped: the Coulomb resonance is unbounded and its branch runs into any cap
    cfg = load_design_config(ROOT / "configs" / "opt_2d_friction.toml", ["design.baseline_max_points=40"])
    prob = DesignProblem(cfg)
    assert prob.settings.baseline_max_points == 40
    v = prob.verify({"k": 6000.0, "muN": 20.0, "kd": 50000.0}, max_points=40)
    assert len(v.response.omega) <= 40
    assert not v.complete and not v.feasible and "max_points = 40" in v.message
    with pytest.raises(ConfigError, match="design.baseline_max_points"):
        parse_design(load_design_config(ROOT / "configs" / "opt_2d_friction.toml",
                                        ["design.baseline_max_points=-1"]))


def test_baseline_wall_budget_stops_after_a_generation_and_reports_progress():
    from wm_casadi.design import baseline

    prob = DesignProblem(load_design_config(LIN))
    seen = []
    b = baseline(prob, maxiter=50, popsize=3, max_wall_s=0.0, progress=seen.append)
    # a zero budget: the first generation's end is already past it
    assert len(b.trace) == 1 and seen == b.trace
    assert "wall-time budget" in b.message and "after 1 generations" in b.message
    # the initial population and one generation, nothing after the stop
    assert b.continuations == b.trace[0]["continuations"] > 0
    assert b.evaluations == b.trace[0]["model_evaluations"]


def test_refine_peaks_between_coarse_continuation_points():
    """A coarse branch misses the resonance peak; the bounded search recovers the closed-form max."""
    import dataclasses

    from wm_casadi.continuation import frequency_response
    from wm_casadi.postprocess import refine_peaks, response_table

    prob = DesignProblem(load_design_config(LIN))
    fr = frequency_response(prob.hb, prob.cont, p=prob.p_of({"k": 6000.0, "c": 60.0}))
    # a coarse branch: the points nearest to 40 uniform speeds (about 3.8 rad/s apart)
    keep = np.unique(np.clip(np.searchsorted(fr.omega, np.linspace(1.0, 150.0, 40)), 0, len(fr) - 1))
    coarse = dataclasses.replace(fr, omega=fr.omega[keep], x=fr.x[keep], residual=fr.residual[keep],
                                 newton_iters=fr.newton_iters[keep], segment=None)
    tab = response_table(coarse, prob.fine)
    ref = _closed_form_max(60.0)
    raw = float(np.max(tab["F_total"]))
    assert raw < ref * (1 - 1e-3)  # the coarse branch really misses the peak
    rp = refine_peaks(coarse, tab, "F_total", prob.fine)
    assert rp and rp[0].value == pytest.approx(ref, rel=1e-5)
    assert rp[0].value > raw and rp[0].evaluations > 0


def test_nlp_in_a_cheaper_discretisation_than_the_verification():
    """NLP at H = 1 / 16 points, verification at H = 3 / 32: a linear model has no higher harmonics,
    so the optimum is the closed-form one and the warm start truncates the richer branch correctly."""
    cfg = load_design_config(LIN, ["hb.harmonics=3", "hb.points=32", "design.nlp_harmonics=1",
                                   "design.nlp_points=16"])
    prob = DesignProblem(cfg)
    assert prob.hb.H == 3 and prob.hb_nlp.H == 1 and prob.hb_nlp.N == 16
    res = optimize(prob)
    assert res.success, res.message
    assert res.design["c"] == pytest.approx(145.394, rel=2e-3)
    assert res.verified.max_total_force_N == pytest.approx(_closed_form_max(res.design["c"]), rel=1e-4)


def test_polish_improves_the_verified_objective_towards_the_closed_form_optimum():
    from wm_casadi.design import polish

    prob = DesignProblem(load_design_config(LIN))
    start = prob.verify({"k": 7000.0, "c": 180.0})
    found, n = polish(prob, start, prob.settings.limits, 30)
    assert n == len(found) and 0 < n <= 31  # scipy may overrun maxfev by one simplex step
    best = min((v for v in found if v.feasible), key=lambda v: v.max_total_force_N)
    ref = _closed_form_max(145.396)
    assert best.max_total_force_N < start.max_total_force_N
    assert best.max_total_force_N == pytest.approx(ref, rel=1e-2)
    # every number it reports is a verified one: the closed form at the same design agrees
    cf = _closed_form_max(best.design["c"], k=best.design["k"])
    assert best.max_total_force_N == pytest.approx(cf, rel=1e-4)


def test_nested_overrides_reach_design_tables():
    cfg = load_design_config(LIN, ["design.limits.x=0.03", "design.free.c=[20.0, 400.0]"])
    s = parse_design(cfg)
    assert s.limits["x"] == 0.03 and s.free["c"] == (20.0, 400.0)
    with pytest.raises(ConfigError, match="design.limits.z: unknown DOF"):
        parse_design(load_design_config(LIN, ["design.limits.z=0.03"]))
    with pytest.raises(ConfigError, match="is not a table"):
        load_design_config(LIN, ["design.omega_min.x=1"])


def test_section_point_stays_on_the_upper_fold_branch():
    """Duffing at H = 1 against its closed form (thesis eq. 2.10): the largest forcing F whose
    amplitude stays within A_lim. Inside the fold a fixed-speed point, warm-started on the upper
    solution, is free to move to the lower one (and claims the largest F); a section point through
    the upper branch near the peak stays on it, its amplitude the closed form's upper root."""
    import casadi as ca

    from test_continuation import DUFFING, duffing_h1_amplitudes
    from wm_casadi import ContinuationSettings, HarmonicBalance, HBSettings, build_model, frequency_response
    from wm_casadi.continuation import solve_fixed
    from wm_casadi.design import branch_sections

    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0))
    amp = np.array([np.hypot(*fr.coefficients(i)[0, 1:3]) for i in range(len(fr))])
    secs, drop, _ = branch_sections(fr, {"amp_q": amp}, count=5, window=0.05)
    assert secs and all(abs(np.linalg.norm(c.n) - 1.0) < 1e-12 for c in secs)
    i = int(np.argmax(amp))
    peak = next(c for c in secs if np.array_equal(c.z[:-1], fr.x[i]))  # the peak point is always one
    hi_f = max(f.omega for f in fr.folds)
    assert len(drop) == 1 and drop[0][0] < fr.omega[i] < hi_f < drop[0][1]  # the peak and the fold near it

    iF, A_lim, F_hi = model.param_names.index("F"), 1.5, 0.3

    def solve(omega=None, sec=None):
        X, w, F = ca.MX.sym("X", hb.n_x), ca.MX.sym("w"), ca.MX.sym("F")
        p = ca.vertcat(*[F if k == iF else v for k, v in enumerate(model.param_values)])
        om = omega if sec is None else w * sec.omega_scale
        xs = X * ca.DM(hb.x_scale)
        g = [hb.f_residual(X, om, p), xs[1] ** 2 + xs[2] ** 2]
        lbg, ubg = [0.0] * hb.n_x + [0.0], [0.0] * hb.n_x + [A_lim ** 2]
        v, lbx, ubx = [X, F], [-np.inf] * hb.n_x + [0.05], [np.inf] * hb.n_x + [F_hi]
        if sec is None:
            j = next(j for j in range(len(fr) - 1) if fr.omega[j] <= omega <= fr.omega[j + 1])
            x0 = list(solve_fixed(hb, omega, fr.x[j]).x) + [DUFFING["F"]]  # the upper solution
        else:
            g.append(ca.dot(ca.DM(sec.n), ca.vertcat(X, w) - ca.DM(sec.z)))
            lbg.append(0.0), ubg.append(0.0)
            v.insert(1, w)
            lbx.insert(hb.n_x, 0.0), ubx.insert(hb.n_x, 3.0 / sec.omega_scale)
            x0 = list(sec.y0) + [DUFFING["F"]]
        S = ca.nlpsol("s", "ipopt", {"x": ca.vertcat(*v), "f": -F, "g": ca.vertcat(*g)},
                      {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
        r = S(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        y = np.asarray(r["x"]).ravel()
        om = omega if sec is None else y[hb.n_x] * sec.omega_scale
        A = float(np.hypot(*(y[1:3] * hb.x_scale[1:3])))
        return S.stats()["success"], float(y[-1]), om, A, duffing_h1_amplitudes(om, **{**DUFFING, "F": y[-1]})

    om_f = 0.5 * (fr.omega[i] + hi_f)  # inside the fold, close to its upper end
    ok, F_fix, _, A_fix, roots = solve(omega=om_f)
    assert ok and len(roots) == 3 and roots[2] > 3 * roots[0]
    assert A_fix == pytest.approx(roots[0], rel=1e-6) and F_fix == pytest.approx(F_hi, rel=1e-6)

    ok, F_sec, om_sec, A_sec, roots = solve(sec=peak)
    assert ok and A_sec == pytest.approx(A_lim, rel=1e-6)
    assert len(roots) == 3 and roots[2] > 2 * roots[0] and roots[2] > 1.05 * roots[1]  # still in the fold
    assert A_sec == pytest.approx(roots[2], rel=1e-6)  # on the upper solution
    assert F_sec < 0.5 * F_fix


def test_warm_started_stage_restarts_at_the_previous_primal_dual_point():
    """A later smoothing stage on the same grid starts from the previous solve's primal-dual point.

    Solving the same NLP again from its own solution: warm-started it stops at once with the
    same t; from the same primal point with the default barrier it takes more iterations.
    """
    prob = DesignProblem(load_design_config(LIN))
    ver = prob.verify(prob.settings.start)
    grid = prob.initial_grid(ver)
    X, _ = prob.warm_start(ver.response, grid, ver.design)
    F = ver.max_total_force_N
    a = prob.solve_nlp(grid, X, ver.design, t_scale=F)
    warm = prob.solve_nlp(grid, a["X"], a["design"], t_scale=F, warm=a["warm"])
    cold = prob.solve_nlp(grid, a["X"], a["design"], t_scale=F)
    assert a["success"] and warm["success"] and cold["success"]
    assert a["iterations"] > 5
    assert warm["iterations"] <= 3 < cold["iterations"]
    assert abs(warm["t"] - a["t"]) < 1e-6 * a["t"]
    # a warm start from a different grid (its sizes do not match) is ignored, not misused
    other = prob.solve_nlp(grid[:-1], a["X"][:, :-1], a["design"], t_scale=F, warm=a["warm"])
    assert other["success"] and other["iterations"] > 3


@pytest.fixture(scope="module")
def friction_result():
    prob = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction.toml"))
    return prob, optimize(prob)


def test_friction_optimum_beats_thesis_design_and_is_locally_optimal(friction_result):
    """2D dry friction (thesis 5.1, linearised model): verified optimum against the thesis design.

    The thesis design is evaluated in the same model by the same exact-element continuation; moves
    of 1 % and 3 % of the box along every free parameter (inward at a bound) must not improve the
    verified objective of the reported design (the exact friction objective is rippled, so this is
    the KKT sanity the optimum can claim).
    """
    prob, r = friction_result
    assert r.success and r.verified.feasible and r.verified.complete
    thesis = prob.verify(prob.settings.thesis)
    assert thesis.feasible
    F = r.verified.max_total_force_N
    assert F < thesis.max_total_force_N * 0.95, (F, thesis.max_total_force_N)
    moves = perturbations(prob, r.design, (0.01, 0.03))
    assert len(moves) >= 6
    for v in moves:
        assert not (v.feasible and v.max_total_force_N < F * (1 - 1e-4)), (v.design, v.max_total_force_N, F)


def _closed_form_max_x(c, k=6000.0, m_t=46.0, m2e=0.6):
    """max over 1..150 rad/s of the x amplitude of the linear model of _closed_form_max (45 deg elements)."""
    om = np.linspace(1.0, 150.0, 200001)
    X = m2e * om ** 2 / np.sqrt((k - m_t * om ** 2) ** 2 + (c * om) ** 2)
    i = int(np.argmax(X))
    f = lambda w: -m2e * w ** 2 / np.sqrt((k - m_t * w ** 2) ** 2 + (c * w) ** 2)  # noqa: E731
    r = minimize_scalar(f, bounds=(om[max(i - 1, 0)], om[min(i + 1, len(om) - 1)]), method="bounded",
                        options={"xatol": 1e-10})
    return max(-r.fun, X.max())


def test_pareto_front_matches_closed_form_epsilon_constraint():
    """epsilon-constraint sweep on the linear viscous problem against the closed form.

    Below the unconstrained optimum's 47.6 mm the clearance is active: the optimum is the
    damping c_L whose resonance amplitude equals the clearance (amplitude falls with c, and
    F_total rises with c beyond c* = 145.4), at k = 6000.
    """
    from scipy.optimize import brentq

    from wm_casadi.design import pareto

    prob = DesignProblem(load_design_config(LIN))
    front = pareto(prob, [0.03, 0.04])
    assert [p["clearance_m"] for p in front] == [0.04, 0.03]
    for p in front:
        L = p["clearance_m"]
        c_L = brentq(lambda c: _closed_form_max_x(c) - L, 146.0, 1000.0, xtol=1e-10)
        assert p["feasible"] and p["success"], p["message"]
        assert abs(p["design"]["k"] - 6000.0) < 1e-3 * 6000.0
        assert abs(p["design"]["c"] / c_L - 1) < 2e-3, (p["design"], c_L)
        assert abs(p["max_total_force_N"] / _closed_form_max(c_L) - 1) < 2e-3
        assert p["max_displacement"]["x"] <= L * (1 + 1e-3)
    # the tighter clearance costs force
    assert front[1]["max_total_force_N"] > front[0]["max_total_force_N"] > 419.0


def test_friction_ipopt_alone_reaches_the_scanned_optimum(friction_result):
    """Issue 12 item 4: with design.polish = 0 IPOPT (reduced space) ends within 0.5 % of the best
    verified design found independently: k and kd sit at their bounds (checked by the KKT moves
    above), so a bounded Brent search over muN of the full-continuation objective is the reference."""
    prob, r = friction_result
    assert prob.settings.polish == 0 and prob.settings.formulation == "reduced"
    last = r.solves[-1]
    assert last["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"), last["status"]
    assert r.design["k"] == pytest.approx(6000.0, rel=1e-6)
    assert r.design["kd"] == pytest.approx(200000.0, rel=1e-6)

    def obj(mu):
        return prob.verify({"k": 6000.0, "muN": float(mu), "kd": 200000.0}).max_total_force_N

    ref = minimize_scalar(obj, bounds=(60.0, 110.0), method="bounded", options={"xatol": 0.05})
    F = r.verified.max_total_force_N
    assert F <= ref.fun * 1.005, (F, ref.fun, ref.x)
    # the NLP's objective is the verified one at its solution
    assert last["t"] == pytest.approx(F, rel=1e-3)


def test_cli_prints_the_converged_value_of_the_optimum(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["optimize", str(LIN), "--out", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    conv = json.loads((out / "design.json").read_text())["converged_verification"]["optimum"]
    line = [ln for ln in text.splitlines() if ln.strip().startswith("converged:")]
    assert line == [f"  converged: {conv['max_total_force_N']:.6g} N at H = {conv['harmonics']} / N = {conv['points']}"]


def test_a_design_verified_again_is_taken_from_the_memo_with_the_same_bits(monkeypatch):
    """DesignProblem.verify answers a repeat (the same design and limits to the bit, the same
    discretisation and point cap) without a continuation; anything else is continued again."""
    from wm_casadi.design import problem as problem_mod

    cfg = load_design_config(ROOT / "configs" / "opt_2d_friction.toml")
    prob = DesignProblem(cfg)
    d = {"k": 6000.0, "muN": 150.0, "kd": 150000.0}
    v1 = prob.verify(d)
    e1 = prob.evaluations
    assert e1 > 0 and prob.verify_repeats == 0
    assert prob.verify(dict(reversed(list(d.items())))) is v1       # key order does not matter
    assert prob.evaluations == e1 and prob.verify_repeats == 1
    # one ulp in one parameter, other limits, a point cap: new continuations
    nudged = dict(d, muN=float(np.nextafter(150.0, 200.0)))
    v2 = prob.verify(nudged)
    e2 = prob.evaluations
    assert v2 is not v1 and e2 > e1
    prob.verify(d, limits={k: 2 * v for k, v in prob.settings.limits.items()})
    assert prob.evaluations > e2
    e3 = prob.evaluations
    assert prob.verify(d, max_points=40) is not v1 and prob.evaluations > e3
    # what the memo returns is what a fresh continuation gives
    fresh = DesignProblem(cfg).verify(d)
    assert fresh.max_total_force_N == v1.max_total_force_N and fresh.max_displacement == v1.max_displacement
    # bounded: the oldest entries go
    monkeypatch.setattr(problem_mod, "VERIFY_MEMO", 2)
    prob.verify(dict(d, k=5000.0))
    assert len(prob._verified) == 2
    e4 = prob.evaluations
    assert prob.verify(d) is not v1 and prob.evaluations > e4
