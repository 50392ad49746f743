"""Reduced-space design NLP (issue 12): implicit-function gradients, smooth peaks, IPOPT alone.

Independent references: the closed-form linear optimum (tests/test_design.py), central
finite differences of the verified objective, and the verification by a full continuation.
"""
import copy
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from wm_casadi.design import DesignProblem, load_design_config, optimize, solve_reduced
from wm_casadi.peaks import PeakTracker, peaks_from_branch
from test_design import _closed_form_max  # the closed-form linear viscous max over speed

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "configs"


def test_reduced_linear_viscous_equals_closed_form_optimum():
    prob = DesignProblem(load_design_config(CFG / "opt_2d_linear_viscous.toml"))
    start = {"k": 8000.0, "c": 300.0}
    res = solve_reduced(prob, start)
    ref = minimize_scalar(_closed_form_max, bounds=(120.0, 170.0), method="bounded", options={"xatol": 1e-7})
    assert res.success, res.message
    assert res.status == "Solve_Succeeded"
    assert res.design["k"] == pytest.approx(6000.0, rel=1e-6)
    assert res.design["c"] == pytest.approx(ref.x, rel=2e-3)
    assert res.verification.max_total_force_N == pytest.approx(ref.fun, rel=2e-3)
    # the NLP's objective is the verified one, not a surrogate of it
    assert res.objective_N == pytest.approx(res.verification.max_total_force_N, rel=1e-3)


def _objective_and_gradient(prob, design, tracker):
    """The tracked objective (largest F_total peak of the verified branch) and d/d(free params)."""
    ver = prob.verify(design)
    tab = ver.table
    peaks = peaks_from_branch(ver.response, tab, "F_total", 0.9 * float(np.max(tab["F_total"])),
                              prob.settings.omega_max)
    p = prob.p_of(design)
    for pk in peaks:
        assert tracker.locate(pk, p)
    top = max(peaks, key=lambda pk: pk.value)
    return ver, top, tracker.gradient(top, p)[prob.idx]


def _central_difference(tr, top, p, i, h):
    """(value(p_i + h) - value(p_i - h)) / 2h of the peak ``top`` re-located at both designs."""
    vals = []
    for sgn in (1, -1):
        pp = p.copy()
        pp[i] += sgn * h
        pk = copy.deepcopy(top)
        assert tr.locate(pk, pp)
        vals.append(pk.value)
    return (vals[0] - vals[1]) / (2 * h)


@pytest.mark.parametrize("config,sets,design,rel_step", [
    ("opt_2d_linear_viscous.toml", [], {"k": 7000.0, "c": 220.0}, 1e-5),
    ("opt_2d_friction.toml", ["hb.points=64", "hb.jenkins='located'", "output.fine_points=512"],
     {"k": 6500.0, "muN": 100.0, "kd": 150000.0}, 1e-6),
    ("opt_2d_friction_gravity.toml", ["hb.harmonics=1", "hb.points=32", "hb.jenkins='located'",
                                      "output.fine_points=256"],
     {"k": 6000.0, "muN": 116.4, "kd": 100000.0}, 1e-6),
])
def test_implicit_function_gradient_equals_central_differences(config, sets, design, rel_step):
    prob = DesignProblem(load_design_config(CFG / config, sets))
    tr = PeakTracker(prob.hb, prob.fine)
    ver, top, g = _objective_and_gradient(prob, design, tr)
    # the tracked peak is the verified maximum (located between the continuation's points)
    assert top.value == pytest.approx(ver.max_total_force_N, rel=1e-4)
    p = prob.p_of(design)
    for j, (name, i) in enumerate(zip(prob.free, prob.idx)):
        fd = _central_difference(tr, top, p, i, rel_step * abs(p[i]))
        # relative to the gradient's size: a parameter the peak hardly depends on is compared absolutely
        assert g[j] == pytest.approx(fd, rel=1e-4, abs=1e-4 * np.max(np.abs(g * np.abs(p[prob.idx])))
                                     / abs(p[i])), name


@pytest.mark.parametrize("config,sets", [
    ("opt_2d_friction_gravity.toml", ["hb.harmonics=1", "hb.points=32", "hb.jenkins='located'",
                                      "output.fine_points=256"]),
    ("opt_2d_linear_viscous.toml", []),
])
def test_forward_slope_of_an_output_equals_its_reverse_gradient_and_finite_differences(config, sets):
    """The slope along a branch section (forward mode, the peak search's hot path) equals the
    reverse-mode gradient dotted with the direction, and central differences of the measured
    value along it (F_total and a displacement, at three branch points)."""
    prob = DesignProblem(load_design_config(CFG / config, sets))
    design = dict(prob.settings.start)
    ver = prob.verify(design)
    fr, p = ver.response, prob.p_of(design)
    out = PeakTracker(prob.hb, prob.fine).out
    rng = np.random.default_rng(1)
    for i in (len(fr) // 5, len(fr) // 2, 4 * len(fr) // 5):
        x, om = np.array(fr.x[i]), float(fr.omega[i])
        dx, dom = 1e-2 * rng.standard_normal(prob.hb.n_x) * np.maximum(np.abs(x), 1e-3), 0.3
        for col in ("F_total", "max_" + prob.hb.model.dofs[0]):
            m = out(x, om, p, col, True)
            val, slope = out.directional(x, om, p, col, dx, dom)
            assert val == m.value
            assert slope == pytest.approx(float(m.grad_x @ dx + m.grad_omega * dom), rel=1e-10, abs=1e-12 * abs(val))
            h = 1e-6
            fd = (out(x + h * dx, om + h * dom, p, col, False).value
                  - out(x - h * dx, om - h * dom, p, col, False).value) / (2 * h)
            assert slope == pytest.approx(fd, rel=1e-4, abs=1e-5 * abs(val)), (col, om)


def _scan(sets, n):
    """max F_total of the peak at the 2D friction optimum for muN over +-5 %, n steps (H = 1)."""
    prob = DesignProblem(load_design_config(CFG / "opt_2d_friction.toml",
                                            ["hb.harmonics=1", "hb.points=64", "output.fine_points=256"] + sets))
    design = {"k": 6000.0, "muN": 83.29, "kd": 200000.0}
    ver = prob.verify(design)
    pk = peaks_from_branch(ver.response, ver.table, "F_total", 0.97 * ver.max_total_force_N)[0]
    tr = PeakTracker(prob.hb, prob.fine)
    p = prob.p_of(design)
    i = prob.model.param_index("muN")
    mus = design["muN"] * np.linspace(0.95, 1.05, n)
    vals = []
    for mu in mus:
        pp = p.copy()
        pp[i] = mu
        assert tr.locate(pk, pp)
        vals.append(pk.value)
    vals = np.array(vals)
    fit = np.polyval(np.polyfit(mus, vals, 4), mus)
    return float(np.max(np.abs(vals - fit)) / np.max(vals))


def test_located_transitions_remove_the_ripple_of_the_friction_objective():
    # 200 steps of muN over +-5 % of the 2D friction optimum (H = 1, N = 64): with located
    # stick/slip transitions the peak follows a quartic to 1e-4 of its value
    assert _scan(["hb.jenkins='located'"], 200) < 1e-4


def test_sampled_transitions_break_the_envelope_gradient():
    """Why the design uses located transitions: with them on the samples the branch's maximum
    sits on a kink that jumps from sample to sample, so over a design step of 1e-4 the
    envelope-theorem gradient misses the finite difference by ~2 % (located: ~1e-6)."""
    errs = {}
    for jenkins in ("sampled", "located"):
        prob = DesignProblem(load_design_config(CFG / "opt_2d_friction.toml",
                                                ["hb.points=64", f"hb.jenkins='{jenkins}'", "output.fine_points=512"]))
        tr = PeakTracker(prob.hb, prob.fine)
        design = {"k": 6500.0, "muN": 100.0, "kd": 150000.0}
        _, top, g = _objective_and_gradient(prob, design, tr)
        p = prob.p_of(design)
        i = prob.model.param_index("muN")
        fd = _central_difference(tr, top, p, i, 1e-4 * p[i])
        errs[jenkins] = abs(g[prob.free.index("muN")] - fd) / abs(fd)
    assert errs["located"] < 1e-5
    assert errs["sampled"] > 1e-3


def test_a_located_peak_of_a_folded_friction_response_is_found_again_from_itself():
    """On the folded stick/slip zigzag of the 2D gravity start design (14.8-15.3 rad/s) the
    section cut at the branch point lies far back along the curved branch: from the located
    maximum Newton fails a step further along it. The search re-cuts the section there and
    finds the same maximum (before, the second search failed, and IPOPT's first trial point
    lost the peak)."""
    prob = DesignProblem(load_design_config(CFG / "opt_2d_friction_gravity.toml",
                                            ["hb.points=128", "hb.jenkins='located'"]))
    design = dict(prob.settings.start)
    ver = prob.verify(design)
    found = peaks_from_branch(ver.response, ver.table, "F_total", 0.55 * ver.max_total_force_N,
                              prob.settings.omega_max, max_count=6)
    pk = min((q for q in found if not q.end), key=lambda q: abs(q.omega - 15.18))
    assert abs(pk.omega - 15.18) < 0.05
    tr = PeakTracker(prob.hb, prob.fine)
    p = prob.p_of(design)
    assert tr.locate(pk, p)
    first = pk.value
    again = copy.deepcopy(pk)
    assert tr.locate(again, p)
    walked = copy.deepcopy(pk)
    # a walk to the same design, with the continuity check on: the same maximum again
    assert tr.follow(walked, p, p, jump_rel=0.02)
    assert again.value >= first - 1e-9 * first
    assert walked.value == pytest.approx(again.value, rel=1e-8)
    assert again.omega == pytest.approx(walked.omega, rel=1e-8)
    # not a neighbouring maximum of the zigzag: a local maximum along the branch, i.e. slope ~ 0
    assert abs(again.omega - pk.omega) < 0.1


def test_ipopt_alone_on_the_2d_gravity_problem_at_h1_reaches_the_scanned_optimum():
    """opt_2d_friction_gravity at H = 1, N = 32 (located): the verified max is continuous in the
    design there (at H = 3 a stick/slip tongue detaches and the max jumps, BENCHMARKS.md), and the
    reduced NLP alone must end at the optimum that an independent bounded Brent scan of the
    verified objective over muN finds (k and kd at their bounds, where the NLP puts them): a V
    whose two sides are the tongue peak at 16.3 rad/s and the broad peak at 18.4 rad/s."""
    sets = ["hb.harmonics=1", "hb.points=32", "hb.jenkins='located'", "output.fine_points=256"]
    prob = DesignProblem(load_design_config(CFG / "opt_2d_friction_gravity.toml", sets))
    res = solve_reduced(prob, dict(prob.settings.start))
    assert res.success, res.message
    assert res.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert res.objective_N == pytest.approx(res.verification.max_total_force_N, rel=1e-3)
    assert res.design["k"] == pytest.approx(6000.0, rel=1e-6)
    assert res.design["kd"] == pytest.approx(200000.0, rel=1e-6)
    # both sides of the V are active: the NLP ends on a kink of the max, not on a smooth minimum
    active = [t for t in res.solves[-1]["tracked"] if t["active"] and t["column"] == "F_total"]
    assert len({round(t["omega"], 1) for t in active}) >= 2

    def verified(mu):
        return prob.verify({"k": 6000.0, "muN": mu, "kd": 200000.0}).max_total_force_N

    ref = minimize_scalar(verified, bounds=(122.0, 133.0), method="bounded", options={"xatol": 0.01})
    assert res.verification.max_total_force_N <= ref.fun * (1 + 5e-3)
    assert res.verification.max_total_force_N >= ref.fun * (1 - 1e-3)
    assert res.design["muN"] == pytest.approx(ref.x, abs=0.3)


class _PlainTracker(PeakTracker):
    """The tracker without its three shortcuts: every tangent and gradient evaluates its Jacobian
    again, a search runs to its end whatever the jump test will say of it, and no evaluation is
    taken from the memo of repeated inputs."""

    MEMO = 0

    def _jac_at(self, pk, y, p):
        return self._jac_y(y, p)[1]

    def locate(self, pk, p, recentre=6, max_trials=40, reject=None):
        return super().locate(pk, p, recentre, max_trials, None)


@pytest.mark.parametrize("factor", [0.8, 1.3])
def test_the_walks_shortcuts_change_nothing_but_the_cost(factor):
    """A walk of every tracked peak of the 2D gravity start design to muN x factor, with the jump
    test on (1.3: one peak is lost on the way, its searches rejected): the Jacobian reused from the
    last section solve, the search given up at its first rejected value and the evaluations
    repeated at the same inputs taken from the memo give the same walk, to the bit (success,
    value, solution, gradient), for fewer HB evaluations."""
    prob = DesignProblem(load_design_config(CFG / "opt_2d_friction_gravity.toml",
                                            ["hb.harmonics=1", "hb.points=32", "hb.jenkins='located'",
                                             "output.fine_points=256"]))
    design = dict(prob.settings.start)
    ver = prob.verify(design)
    found = [q for q in peaks_from_branch(ver.response, ver.table, "F_total", 0.5 * ver.max_total_force_N,
                                          prob.settings.omega_max, max_count=6) if not q.end]
    assert len(found) >= 3
    p0 = prob.p_of(design)
    p1 = p0.copy()
    p1[prob.idx[prob.free.index("muN")]] *= factor
    runs = []
    for cls in (_PlainTracker, PeakTracker):
        tr = cls(prob.hb, prob.fine)
        out = []
        for q in found:
            pk = copy.deepcopy(q)
            assert tr.locate(pk, p0)
            ok = tr.follow(pk, p0, p1, jump_rel=0.02)
            out.append((ok, pk.value, pk.y.copy(), tr.gradient(pk, p1) if ok else None))
        runs.append((out, tr.evaluations, tr.reused))
    (plain, n_plain, r_plain), (fast, n_fast, r_fast) = runs
    assert r_plain == 0 and r_fast > 0
    for a, b in zip(plain, fast):
        assert a[0] == b[0] and a[1] == b[1]
        assert np.array_equal(a[2], b[2])
        assert (a[3] is None and b[3] is None) or np.array_equal(a[3], b[3])
    if factor > 1:
        assert not all(a[0] for a in plain)  # the case where searches are rejected
    assert n_fast < n_plain


def _epigraph_solve(F, n, stall_window, is_force, x0, extra=None, max_iter=200):
    """IPOPT (L-BFGS, as the reduced NLP) on min t s.t. F(w) - t <= 0 (and ``extra`` <= 0)."""
    import casadi as ca
    from wm_casadi.design.reduced import _StallMonitor

    w = ca.MX.sym("w", n + 1)
    g = ca.vertcat(F(w) - w[n], *(extra(w) if extra else []))
    opts = {"ipopt.hessian_approximation": "limited-memory", "ipopt.print_level": 0, "print_time": False,
            "ipopt.sb": "yes", "ipopt.max_iter": max_iter}
    mon = None
    if stall_window:
        mon = _StallMonitor(n + 1, np.asarray(is_force, bool), stall_window, 1e-4)
        opts["iteration_callback"] = mon
    solver = ca.nlpsol("epigraph", "ipopt", {"x": w, "f": w[n], "g": g}, opts)
    sol = solver(x0=x0, lbg=-np.inf, ubg=0.0)
    return solver.stats(), np.asarray(sol["x"]).ravel(), mon


def test_a_thrashing_solve_is_stopped_with_its_best_iterate():
    """A rippled (kinked) objective, the stick/slip peaks' trouble in small: L-BFGS wanders
    around it until max_iter. The monitor stops the solve once 10 iterations have not
    improved the best objective, and keeps the best iterate, not the last."""
    import casadi as ca

    def F(w):
        return (w[0] - 1) ** 2 + 0.05 * ca.fabs(ca.sin(40 * w[0]))

    def f_num(x):
        return (x - 1) ** 2 + 0.05 * abs(np.sin(40 * x))

    st, _, _ = _epigraph_solve(F, 1, 0, [True], [3.0, 10.0])
    assert st["return_status"] == "Maximum_Iterations_Exceeded"  # the thrashing, without the monitor
    st, last, mon = _epigraph_solve(F, 1, 10, [True], [3.0, 10.0])
    assert st["return_status"] == "User_Requested_Stop" and mon.stopped
    assert st["iter_count"] < 60
    best = mon.best_x[0]
    assert f_num(best) == pytest.approx(min(mon.objs), rel=1e-12)
    assert f_num(best) <= f_num(last[0])
    # the stop came after 10 iterations without an improvement of 1e-4
    assert mon.best[-1] > mon.best[-11] * (1 - 1e-4)


def test_a_converging_solve_is_not_stopped():
    """A smooth problem with an active bound row: IPOPT converges (Solve_Succeeded) with the
    monitor's window at 3 iterations; the optimum is the closed form (w0 = 0.5, w1 = -1.5506...)."""
    def F(w):
        import casadi as ca
        return ca.vertcat((w[0] - 1) ** 2 + (w[1] + 2) ** 2 + 0.1, 0.5 * (w[0] + w[1]) ** 2)

    st, x, mon = _epigraph_solve(F, 2, 3, [True, True, False], [3.0, 1.0, 10.0],
                                 extra=lambda w: [w[0] - 0.5])
    assert st["return_status"] == "Solve_Succeeded" and not mon.stopped
    # at w0 = 0.5 the two rows are equal at the optimum: 0.25 + (w1 + 2)^2 + 0.1 = 0.5 (0.5 + w1)^2
    w1 = x[1]
    assert 0.25 + (w1 + 2) ** 2 + 0.1 == pytest.approx(0.5 * (0.5 + w1) ** 2, rel=1e-6)
    assert x[0] == pytest.approx(0.5, abs=1e-6)


def test_stall_settings_are_checked():
    from wm_casadi.config import ConfigError
    from wm_casadi.design import parse_design

    for sets, msg in ((["design.stall_iterations=1"], r"design.stall_iterations = 1: must be 0 \(off\) or in \[2, "),
                      (["design.stall_rel=-0.1"], r"design.stall_rel = -0.1: must be in \[0, 1\)")):
        with pytest.raises(ConfigError, match=msg):
            parse_design(load_design_config(CFG / "opt_2d_friction.toml", sets))
    s = parse_design(load_design_config(CFG / "opt_2d_friction.toml", ["design.stall_iterations=15"]))
    assert s.stall_iterations == 15 and s.stall_rel == 1e-4


def test_a_stalled_solve_returns_its_best_iterate_verified():
    """opt_2d_friction with a stall window of 2 iterations: a solve is stopped early ("Stalled"),
    the design it returns is its best iterate, whose tracked max is what the verification by a
    full continuation finds, and the run goes on to a feasible verified design."""
    prob = DesignProblem(load_design_config(CFG / "opt_2d_friction.toml", ["design.stall_iterations=2"]))
    res = solve_reduced(prob, dict(prob.settings.start))
    stalled = [s for s in res.solves if s["status"] == "Stalled"]
    assert stalled
    for s in stalled:
        assert s["t"] == pytest.approx(s["verified_N"], rel=1e-3)
        # the rows at the returned iterate: its largest tracked F_total peak is the active one
        top = max((t for t in s["tracked"] if t["column"] == "F_total"), key=lambda t: t["value"])
        assert top["active"]
        assert top["value"] == pytest.approx(s["t"], rel=1e-12)
    assert res.verification.complete and res.verification.feasible


def test_design_evaluations_count_every_hb_jacobian_made(monkeypatch):
    """``optimize``'s model evaluations are the HB Jacobians actually evaluated: the peak tracking's
    (each solve's tracked peaks located at its start design too, which were once left out) plus the
    verifications' continuations, and nothing taken from a memo."""
    from wm_casadi.design.optimization import optimize
    from wm_casadi.hb import HarmonicBalance

    sets = ["hb.harmonics=1", "hb.points=32", "hb.jenkins='located'", "output.fine_points=256"]
    prob = DesignProblem(load_design_config(CFG / "opt_2d_friction_gravity.toml", sets))
    calls = {"n": 0}
    jac = HarmonicBalance.jacobian

    def counted(self, *a, **k):
        calls["n"] += 1
        return jac(self, *a, **k)

    monkeypatch.setattr(HarmonicBalance, "jacobian", counted)
    res = optimize(prob)
    ev = res.evaluations
    assert len(res.solves) >= 2
    assert ev["nlp"] == sum(s["evaluations"] for s in res.solves)
    assert ev["total"] == ev["nlp"] + ev["continuation"] == calls["n"]
