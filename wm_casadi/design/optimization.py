"""The design driver: :func:`optimize` (NLP solves, verification, grid refinement) and :class:`DesignResult`.

The peak must not fall between grid points: after every NLP solve the
optimum is verified by a full continuation with the exact model
(:func:`wm_casadi.continuation.frequency_response`); while the verified
max F_total exceeds the NLP's t by more than ``verify_tol`` (or a verified
displacement breaks its limit) speeds around the verified peaks are added and
the NLP is re-solved, warm-started from the verified branch. Reported numbers
are always the verified ones, and the verified maxima are searched between the
continuation's points (:func:`wm_casadi.postprocess.refine_peaks`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..continuation import RPM
from .grid import _interp_columns, _outside, _unique
from .problem import DesignProblem
from .search import kkt_multipliers, polish
from .sections import _fold_note, _fold_stops, _section_stops
from .verification import Verification, _best


@dataclass
class DesignResult:
    """Outcome of :func:`optimize`.

    Attributes
    ----------
    success : bool
        IPOPT converged, the verified peak agrees with the NLP's to ``verify_tol``
        and the verified design is feasible.
    message : str
        What happened (IPOPT status, refinements, verification, infeasibility).
    design : dict
        The best verified design (free parameter -> value); the start if nothing better.
    verified : Verification
        Its full-continuation verification (the reported numbers).
    start : Verification
        The starting design, verified.
    solves : list of dict
        Every IPOPT solve: status, iterations, time, grid size, eps, NLP objective.
    evaluations : dict
        Model evaluations: ``nlp`` (IPOPT calls x grid points), ``continuation``
        (warm starts and verifications), ``total``.
    wall_time : float
        Seconds.
    limits : dict
        Displacement limits used.
    formulation : str
        ``reduced``, ``simultaneous`` or ``search``.
    kkt : dict or None
        Without an NLP (``search``): the multipliers fitted to the KKT conditions at the
        optimum (:func:`~wm_casadi.design.search.kkt_multipliers`).
    """

    success: bool
    message: str
    design: dict
    verified: Verification
    start: Verification
    solves: list
    evaluations: dict
    wall_time: float
    limits: dict
    formulation: str = ""
    kkt: dict | None = None

    def source(self) -> tuple:
        """``(index, record)`` of the IPOPT solve whose solution is the returned design (its active
        constraints and multipliers describe the optimum); the last solve (index None) if no solve
        ended there (a design found on the way: at a jump, by backtracking or by the polish), and
        the search's KKT fit if there was no solve."""
        for k in range(len(self.solves) - 1, -1, -1):
            d = self.solves[k].get("design")
            if d is not None and d.keys() == self.design.keys() and all(
                    math.isclose(float(d[n]), float(self.design[n]), rel_tol=1e-12, abs_tol=1e-12) for n in d):
                return k, self.solves[k]
        return None, (self.solves[-1] if self.solves else (self.kkt or {}))

    def to_dict(self) -> dict:
        v = self.verified
        k_src, src = self.source()
        last = self.solves[-1] if self.solves else (self.kkt or {})
        return {
            "success": self.success, "message": self.message, "design": dict(self.design),
            "max_total_force_N": v.max_total_force_N, "max_total_force_rpm": v.max_total_force_rpm,
            "max_peak_force_N": v.max_peak_force_N,
            "max_displacement": {d: {"value": v.max_displacement[d], "limit": self.limits.get(d),
                                     "max_abs_mean": v.max_mean[d],
                                     "active": (d in self.limits and v.max_displacement[d]
                                                >= self.limits[d] * (1 - 1e-3))}
                                 for d in v.max_displacement},
            "feasible": v.feasible, "verified_over_whole_range": v.complete, "verification": v.message,
            "active_constraints": src.get("active", []),
            # 1-based; None: the returned design is no solve's solution (the last solve's are given)
            "constraints_from_solve": None if k_src is None else k_src + 1,
            "nlp_max_total_force_N": src.get("t"),
            # no solve: the NLP was skipped (unverifiable start), which is not an IPOPT status
            "ipopt": {"status": last.get("status", "not run"),
                      "iterations": sum(s["iterations"] for s in self.solves),
                      "time_s": sum(s["time_s"] for s in self.solves), "solves": len(self.solves)},
            "solves": [{k: s[k] for k in ("status", "iterations", "time_s", "grid_points", "section_points", "eps",
                                          "t", "evaluations", "tracked", "edges", "verified_N", "design") if k in s}
                       for s in self.solves],
            "formulation": self.formulation or ("reduced" if any("tracked" in s for s in self.solves)
                                                else "simultaneous"),
            "bound_sensitivity_N_per_unit": src.get("bound_sensitivity"),
            "model_evaluations": dict(self.evaluations),
            "wall_time_s": self.wall_time,
            "start": self.start.summary(self.limits),
        }


def optimize(problem: DesignProblem, start: dict | None = None, limits: dict | None = None,
             log=None, trust_radius: float | None = None, start_verification=None) -> DesignResult:
    """Solve the min-max design NLP with grid refinement until the verified peak agrees.

    Parameters
    ----------
    problem : DesignProblem
    start : dict, optional
        Starting design (default ``settings.start``).
    limits : dict, optional
        Displacement limits (default ``settings.limits``), e.g. for the Pareto sweep.
    log : callable, optional
        Called with progress lines.
    trust_radius : float, optional
        Reduced NLP only: the first solve's trust region (fraction of the box; default
        :class:`~wm_casadi.design.reduced.ReducedSettings`'s), e.g. to search near a restart.
    start_verification : Verification, optional
        The start design's verification with these ``limits``, if already computed.
    """
    t0 = time.perf_counter()
    s = problem.settings
    limits = dict(s.limits if limits is None else limits)
    say = log or (lambda msg: None)
    ev0 = problem.evaluations
    design = dict(s.start if start is None else start)
    ver0 = problem.verify(design, limits) if start_verification is None else start_verification
    say(f"start {_fmt(design)}: max F_total {ver0.max_total_force_N:.6g} N ({ver0.message[:60]})")
    cands = [ver0]
    solves = []
    nlp_evals = 0
    ws_evals = 0

    def result(success, message):
        best = _best(cands, limits)
        n = 0
        if s.polish and best.complete and solves:
            found, n = polish(problem, best, limits, s.polish)
            cands.extend(found)
            new = _best(cands, limits)
            if new is not best and new.feasible:
                say(f"  polish ({n} verified evaluations): {_fmt(new.design)} max F_total "
                    f"{new.max_total_force_N:.6g} N (NLP design {best.max_total_force_N:.6g} N)")
                message += (f"; polished by {n} verified evaluations (Nelder-Mead): "
                            f"{best.max_total_force_N:.6g} -> {new.max_total_force_N:.6g} N")
            else:
                message += f"; polish ({n} verified evaluations) found no better feasible design"
            best = new
        ev = {"nlp": nlp_evals, "continuation": problem.evaluations - ev0 + ws_evals}
        ev["total"] = ev["nlp"] + ev["continuation"]
        ev["polish_verifications"] = n
        if not best.feasible and limits:
            # is a limit attainable at all? the least any verified design reached
            low = {d: min(c.max_displacement.get(d, float("inf")) for c in cands) for d in limits}
            bad = [f"max |{d}| >= {low[d]:.4g} (limit {limits[d]:g})" for d in limits
                   if low[d] > limits[d] * (1 + s.feasibility_tol)]
            if bad:
                message += (f"; of the {len(cands)} designs verified none met " + ", ".join(bad)
                            + ": the limit may be unattainable within the bounds")
        return DesignResult(success, message, dict(best.design), best, ver0, solves, ev,
                            time.perf_counter() - t0, limits, s.formulation)

    if not len(ver0.response.omega):
        return result(False, f"no solution at the starting design: {ver0.message}")
    if problem.mechanism and not ver0.complete:
        # an optimum could never be verified over the range: do not spend an NLP on it
        return result(False, "the starting design cannot be verified: " + ver0.message + "; the NLP is not "
                      "attempted because no design of this gravity-free nonlinear model can be verified over "
                      "the speed range (use the linearised model, which the thesis's numbers match, or "
                      "gravity = true)")
    if s.formulation == "search":
        # no NLP: the bounded Nelder-Mead on the verified (worst-case) objective from the start
        found, n = polish(problem, ver0, limits, s.polish, log=say)
        cands.extend(found)
        best = _best(cands, limits)
        say(f"  search ({n} verified evaluations): {_fmt(best.design)} max F_total {best.max_total_force_N:.6g} N")
        # no NLP, so no multipliers from one: fitted to the KKT conditions at the optimum
        kkt = kkt_multipliers(problem, best, limits) if best.complete else None
        res = result(bool(best.feasible), f"derivative-free search (bounded Nelder-Mead, {n} verified "
                     f"evaluations of the worst case over {max(len(problem.cases), 1)} operating condition(s)); "
                     + ("no NLP, no multipliers" if kkt is None else
                        f"no NLP; multipliers fitted to the KKT conditions there (residual {kkt['kkt_residual']:.1e})"))
        res.evaluations["polish_verifications"] = n
        res.kkt = kkt
        return res
    if s.formulation == "reduced":
        from .reduced import reduced_settings, solve_reduced
        rs = None if trust_radius is None else reduced_settings(problem, trust_radius=trust_radius)
        red = solve_reduced(problem, design, limits, settings=rs, log=say, start_verification=ver0)
        for sol in red.solves:
            cands.append(sol.pop("verification"))
            solves.append(sol)
        cands.extend(red.backtracked)
        # all of the peak tracking's evaluations, also those outside IPOPT's calls
        nlp_evals = red.nlp_evaluations
        return result(red.success, "reduced-space NLP: " + red.message)
    F_ref = ver0.max_total_force_N if math.isfinite(ver0.max_total_force_N) and ver0.max_total_force_N > 0 else 1.0
    # grid windows and warm start in the NLP's own discretisation (a richer branch truncated
    # to fewer harmonics is not a solution of the poorer one)
    ver0_g = ver0 if problem.hb_nlp is problem.hb else problem.verify(design, limits, hb=problem.hb_nlp)
    grid, secs, drop, e = problem.sectioned(problem.initial_grid(ver0_g), ver0_g, limits)
    ws_evals += e
    X, e = problem.warm_start(ver0_g.response, grid, design)
    ws_evals += e
    hyst = problem.model.n_hyst > 0
    seq = list(s.smoothing) if hyst else []
    if not seq or s.exact_final:
        seq.append(None)
    msg = []
    full = True  # run the whole smoothing homotopy (first solve, and restarts from the start design)
    for level in range(s.max_refinements + 1):
        sol = None
        for eps in (seq if full else seq[-1:]):
            # the next smoothing stage on the same grid starts from this one's primal-dual point
            sol = problem.solve_nlp(grid, X, design, limits, F_ref, eps, secs, warm=sol["warm"] if sol else None)
            nlp_evals += sol["evaluations"]
            solves.append(sol)
            say(f"  IPOPT {sol['status']} ({sol['iterations']} it, {sol['time_s']:.2f} s, {len(grid)} speeds"
                f"{f' + {len(secs)} fold sections' if secs else ''}{'' if eps is None else f', eps {eps:g}'}): "
                f"{_fmt(sol['design'])} t = {sol['t']:.6g} N")
            if sol["status"] in ("Infeasible_Problem_Detected", "Restoration_Failed", "Invalid_Number_Detected"):
                break
            X, design, secs = sol["X"], sol["design"], sol["sections"]
        miss = problem.missing_resonances(grid, sol["design"]) if sol["success"] else []
        miss = list(_outside(miss, drop))  # inside a fold the sections stand for the fixed speeds
        if miss and level < s.max_refinements:
            # the NLP moved a (narrow, possibly unbounded) resonance off the grid: put it on and re-solve
            say("  natural frequencies of the NLP design off the grid: "
                + ", ".join(f"{w:.4g}" for w in miss) + " rad/s; re-solving with them")
            new = _outside(_unique(list(grid) + problem.resonance_speeds([sol["design"]]), s.omega_min,
                                   s.omega_max), drop)
            X, grid = _interp_columns(grid, sol["X"], new), new
            design = sol["design"]
            full = False
            continue
        ver = problem.verify(sol["design"], limits)
        cands.append(ver)
        # the grid is judged in the NLP's own discretisation (nlp_harmonics / nlp_points)
        ver_g = ver if problem.hb_nlp is problem.hb else problem.verify(sol["design"], limits, hb=problem.hb_nlp)
        gap = ver_g.max_total_force_N / sol["t"] - 1.0 if sol["t"] > 0 else float("inf")
        say(f"  verified: max F_total {ver.max_total_force_N:.6g} N at {ver.max_total_force_rpm:.1f} rpm"
            + ("" if ver_g is ver else f" (NLP's H = {problem.hb_nlp.H}: {ver_g.max_total_force_N:.6g} N)")
            + f" (gap {100 * gap:+.3f} %), feasible {ver.feasible}")
        if sol["status"] == "Infeasible_Problem_Detected":
            return result(False, "IPOPT: infeasible problem detected: no design within the bounds satisfies "
                                 "the displacement limits " + _fmt(limits) + "; best verified design written")
        if not sol["success"] and sol["status"] != "Solved_To_Acceptable_Level":
            return result(False, f"IPOPT failed ({sol['status']}); best verified design written")
        if not ver.complete and problem.mechanism:
            return result(False, "optimum found by the NLP on the speed grid, but " + ver.message)
        if not ver.complete and len(ver.response.omega):
            # the branch stops where the design fails (e.g. unbounded resonance): resolve that speed
            top = float(np.max(ver.response.omega))
            if any(abs(top - w) <= 1e-6 * top for w in grid) and level:
                return result(False, "the verified branch of the NLP optimum stops at a grid speed "
                                     f"({top:.5g} rad/s): " + ver.message + "; best verified design written")
            grid = _unique(list(grid) + list(top * (1 + np.linspace(-0.01, 0.01, s.peak_points))),
                           s.omega_min, s.omega_max)
            grid, secs, drop, e = problem.sectioned(grid, ver0_g, limits)
            X, e2 = problem.warm_start(ver0_g.response, grid, ver0.design)
            ws_evals += e + e2
            design = dict(ver0.design)
            full = True
            continue
        stops = _fold_stops(grid, ver_g.response)
        if stops:
            say("  a fold of the verified branch sits on the fixed speed(s) "
                + ", ".join(f"{w * RPM:.2f}" for w in stops) + " rpm: the NLP may be stopped there")
        tangent = _section_stops(problem.hb_nlp, sol["sections"], problem.p_of(sol["design"]))
        if tangent:
            say("  the branch is tangent to the section(s) at " + ", ".join(f"{w * RPM:.2f}" for w in tangent)
                + " rpm: the NLP may be stopped there")
            stops = stops + tangent
        if gap <= s.verify_tol and ver_g.violation(limits) <= s.feasibility_tol and not stops:
            msg.append(f"converged after {level} refinement(s): verified peak within "
                       f"{100 * max(gap, 0):.3f} % of the NLP's")
            best = _best(cands, limits)
            ok = best.feasible
            if not ok:
                msg.append("but the verified design is infeasible: " + best.message)
            return result(ok, "; ".join(msg))
        # the branch has moved with the design: new sections through its points
        grid, secs, drop, e = problem.sectioned(problem.refine(grid, ver_g, level + 1), ver_g, limits,
                                                [(w * (1 - 1e-3), w * (1 + 1e-3)) for w in stops])
        full = False
        X, e2 = problem.warm_start(ver_g.response, grid, sol["design"])
        ws_evals += e + e2
        design = sol["design"]
    if not cands[-1].complete:
        return result(False, "the verified branch of the last NLP optimum is incomplete: " + cands[-1].message)
    return result(False, f"verified peak still {100 * gap:.3f} % above the NLP's after "
                         f"{s.max_refinements} refinements" + _fold_note(ver_g) + "; best verified design written")


def _fmt(d: dict) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in d.items())


def restart_from_neighbours(problem: DesignProblem, res: DesignResult, log=None) -> tuple:
    """Check the optimum's neighbours and start the NLP again from a better one.

    The neighbour check (:func:`~wm_casadi.design.verification.neighbour_check`, step
    ``settings.neighbour_check``) verifies the designs one step from ``res`` along each free
    parameter. Where one verifies lower (or only a lower bound of its max is lower), the
    optimum is not a local one of the verified objective: a jump *down* of the max lies next
    to it (a stick/slip tongue that detaches), which the NLP's peaks cannot see. The NLP is then
    run again, its trust region at the check's step, from the lowest such neighbour (one whose
    max is known before one bounded below), or from just past the jump between the optimum and
    it where the max jumps down there (bracketed to 1e-3 of the box by
    :func:`~wm_casadi.design.edges.locate_jump`: a verified value next to the jump, where the
    neighbour's may be only a bound). At most ``settings.neighbour_restarts`` times, while a run
    improves the best verified design by more than 1e-4. Measured on opt_2d_friction_loads
    (H = 3): the optimum 601.48 N at muN 198.98 (the heavy case's 161-rpm tongue attached), the
    neighbour muN + 5.8 N a lower bound of 580.68 N, the jump between at muN 201.88-202.07, and
    the NLP from its far side ends there at 576.01 N, every neighbour worse.

    Returns
    -------
    (DesignResult, dict or None, list)
        The best result (solves, evaluations and wall time of all runs, the checks that led to
        a restart counted as ``neighbour_check`` evaluations), the last neighbour check (None if
        not done: check disabled, or the optimum infeasible or not verified over the range) and
        one record per restart.
    """
    from .edges import locate_jump
    from .verification import neighbour_check
    s = problem.settings
    say = log or (lambda msg: None)
    restarts = []
    nb = None
    limits = res.limits
    while s.neighbour_check > 0 and res.verified.complete and res.verified.feasible:
        e0, t0 = problem.evaluations, time.perf_counter()
        vers = []
        nb = neighbour_check(problem, res.verified, limits, s.neighbour_check, keep=vers)
        ch = [r["change_N"] for r in nb["neighbours"]]
        if nb["local_optimum"]:
            say(f"neighbour check (+-{s.neighbour_check:g} of the box per parameter, {len(ch)} designs): every "
                f"one verifies worse" + (f" (by {min(ch):+.4g} to {max(ch):+.4g} N" + (
                    "; at least, where its worst case alone was continued" if any(
                        len(r["cases_verified"]) < len(problem.cases) for r in nb["neighbours"]) else "") + ")"
                    if ch else ""))
            break
        lower = nb["better"] + nb["maybe_better"]
        say(f"neighbour check (+-{s.neighbour_check:g} of the box per parameter): NOT a local optimum: " + ", ".join(
            f"{r['parameter']} {'+' if r['direction'] > 0 else '-'} -> {r['max_total_force_N']:.5g} N"
            + (" (a lower bound: a gap near its max)" if r["gap_near_max"] else "") for r in lower))
        if len(restarts) >= s.neighbour_restarts:
            break
        # a neighbour whose max is known beats one whose max is only bounded below
        pick = min(lower, key=lambda r: (r["gap_near_max"], r["max_total_force_N"]))
        i_pick = nb["neighbours"].index(pick)
        start, v_start = pick["design"], vers[i_pick]
        move = f"{pick['parameter']} {'+' if pick['direction'] > 0 else '-'}"
        what = move
        # the jump down lies between the optimum and that neighbour: start just past it (a verified
        # value there, where the neighbour's may be a lower bound, and the NLP then slides along it)
        found, n_j = locate_jump(problem, limits, problem.to_u(res.verified.design), res.verified,
                                 problem.to_u(pick["design"]), v_start,
                                 min(s.neighbour_check, 1e-3), 0.02)
        # (the check and the bracket: part of the search now)
        e_nb, t_nb = problem.evaluations - e0, time.perf_counter() - t0
        if found is not None and found[3].max_total_force_N < res.verified.max_total_force_N \
                and found[3].feasible and not found[3].gap_near_max:
            start, v_start = dict(found[3].design), found[3]
            what += f", past the jump down ({n_j} verifications)"
        say(f"restart {len(restarts) + 1} of at most {s.neighbour_restarts}: the NLP from {what} "
            f"({pick['max_total_force_N']:.6g} N), trust region {s.neighbour_check:g} of the box")
        new = optimize(problem, start=start, limits=limits, log=log, trust_radius=s.neighbour_check,
                       start_verification=v_start)
        best = _best([res.verified, new.verified], limits)
        # (a restart that comes back to the same optimum is no improvement)
        improved = (best is new.verified
                    and new.verified.max_total_force_N < res.verified.max_total_force_N * (1 - 1e-4))
        restarts.append({"from": {k: pick[k] for k in ("parameter", "direction", "design", "max_total_force_N",
                                                       "gap_near_max")}, "start": dict(start),
                         "previous": {"design": dict(res.design), "max_total_force_N": res.verified.max_total_force_N},
                         "max_total_force_N": new.verified.max_total_force_N, "feasible": bool(new.verified.feasible),
                         "improved": bool(improved), "success": bool(new.success), "message": new.message,
                         "model_evaluations": new.evaluations["total"], "neighbour_check_evaluations": e_nb})
        say(f"restart {len(restarts)}: {new.verified.max_total_force_N:.6g} N "
            + ("(better: kept)" if improved else f"(not better than {res.verified.max_total_force_N:.6g} N)"))
        ev = {k: res.evaluations.get(k, 0) + new.evaluations.get(k, 0)
              for k in set(res.evaluations) | set(new.evaluations)}
        ev["neighbour_check"] = ev.get("neighbour_check", 0) + e_nb
        ev["total"] += e_nb
        keep = new if improved else res
        msg = (new.message + f"; the NLP started again from the neighbour {move} of the first optimum "
               f"({res.verified.max_total_force_N:.6g} N)" if improved else
               res.message + f"; a restart from its neighbour {move} ended at {new.verified.max_total_force_N:.6g} N "
               "(not better)")
        res = DesignResult(keep.success, msg, dict(keep.design), keep.verified, res.start, res.solves + new.solves,
                           ev, res.wall_time + t_nb + new.wall_time, limits, res.formulation, keep.kkt)
        if not improved:
            break
    return res, nb, restarts
