"""A design judged by a full continuation with the exact model: :class:`Verification`.

:func:`verify_design` (:meth:`DesignProblem.verify`) runs the continuation over the
design speed range, searches the maxima between its points and checks the
displacement limits; the verified numbers are the ones reported. :func:`_best` picks
among verified candidates and :func:`_penalised` is the verified objective of the
derivative-free searches (polish, differential evolution).
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..continuation import RPM, bridge_gap, frequency_response
from ..hb import HarmonicBalance
from ..postprocess import range_max, refine_peaks, response_table

if TYPE_CHECKING:
    from .problem import DesignProblem


@dataclass
class Verification:
    """A design evaluated by a full continuation with the exact model.

    Attributes
    ----------
    design : dict
        Free parameter -> value.
    max_total_force_N, max_total_force_rpm : float
        Verified max F_total over the branch and where it occurs.
    max_peak_force_N : float
        Verified max of the peak resultant max_tau |F(tau)|, N.
    max_displacement : dict
        DOF -> verified max_tau |q| over the branch (m or rad).
    max_mean : dict
        DOF -> largest |mean| over the branch.
    feasible : bool
        Complete branch and every displacement within limit (1 + feasibility_tol).
    complete : bool
        The continuation reached omega_max.
    message : str
        Continuation message plus infeasibility reasons.
    evaluations : int
        Model evaluations of the continuation.
    response, table : FrequencyResponse, dict
        Branch and output columns.
    refined_peaks : list of RefinedPeak
        Maxima of F_total and of the limited displacements searched between
        continuation points (``refine_peaks``); the maxima above include them.
    case : str or None
        The load case verified (None: the single operating condition of ``[params]``).
    cases : list of Verification
        With load cases, the verification of every case (this one is then their worst case:
        max F_total and displacements over the cases, feasible only if every case is, the
        branch and table of the case with the largest F_total).
    gap_near_max : bool
        The branch has a gap (a stretch the continuation skipped and restarted after) with an end
        where F_total is above (1 - ``GAP_REL``) = half of the max: a higher peak may lie in the
        skipped stretch (measured: a stick/slip tongue of 404.7 N whose narrow neck the continuation
        could not pass, between gap ends at 304 and 307 N, reported max 374.5 N), and the gap could
        not be bridged (:func:`~wm_casadi.continuation.bridge_gap`: the branch after the restart
        followed backwards until it meets the branch before it; a bridged gap's stretch is part of
        the verified maxima, and that tongue is found so at 404.78 N). The max is then only a lower
        bound; the optimisers do not take such a design as an improvement.
    """

    design: dict
    max_total_force_N: float
    max_total_force_rpm: float
    max_peak_force_N: float
    max_displacement: dict
    max_mean: dict
    feasible: bool
    complete: bool
    message: str
    evaluations: int
    wall_time: float
    response: object = None
    table: dict = None
    refined_peaks: list = field(default_factory=list)
    case: str | None = None
    cases: list = field(default_factory=list)
    gap_near_max: bool = False

    @property
    def worst_case(self) -> str | None:
        """Name of the load case whose max F_total is the objective (None without cases)."""
        return self.case

    def violation(self, limits) -> float:
        """Largest relative excess of a displacement over its limit (0 if none)."""
        return max([0.0] + [self.max_displacement[d] / v - 1.0 for d, v in limits.items()])

    def summary(self, limits) -> dict:
        out = self._summary(limits)
        if self.cases:
            out["worst_case"] = self.case
            out["cases"] = [c._summary(limits) for c in self.cases]
        elif self.case is not None:
            out["case"] = self.case
        return out

    def _summary(self, limits) -> dict:
        return {
            **({"case": self.case} if self.case is not None else {}),
            "design": dict(self.design), "max_total_force_N": self.max_total_force_N,
            "max_total_force_rpm": self.max_total_force_rpm, "max_peak_force_N": self.max_peak_force_N,
            "max_displacement": {d: {"value": self.max_displacement[d], "limit": limits.get(d),
                                     "max_abs_mean": self.max_mean[d]} for d in self.max_displacement},
            "feasible": self.feasible, "branch_complete": self.complete, "message": self.message,
            "continuation_evaluations": self.evaluations, "continuation_time_s": self.wall_time,
        }


def verify_design(problem: DesignProblem, design: dict, limits: dict | None = None, max_points: int | None = None,
                  hb: HarmonicBalance | None = None, case: int | None = None, window=None) -> Verification:
    """Full continuation of ``design`` with the exact model; verified maxima and feasibility.

    ``max_points`` (optional) lowers the point cap of this continuation (DE members);
    ``hb`` replaces the ``[hb]`` discretisation (the NLP's own, for its grid refinement);
    ``case`` is the index of a load case of the problem (None: ``[params]`` as given);
    ``window`` = (omega_a, omega_b, x0) follows the branch over [omega_a, omega_b] rad/s only,
    from the guess x0 at omega_a (the converged check's windowed levels): its maxima and
    limits are those of that window.
    """
    limits = problem.settings.limits if limits is None else limits
    t0 = time.perf_counter()
    cont = problem.cont
    if max_points:
        cont = copy.copy(cont)
        cont.max_points = max(2, min(int(max_points), cont.max_points))
    x0 = None
    if window is not None:
        cont = dataclasses.replace(cont, omega_min=float(window[0]), omega_max=float(window[1]))
        x0 = window[2]
    fr = frequency_response(hb or problem.hb, cont, p=problem.p_of(design, case), x0=x0)
    problem.evaluations += fr.n_evaluations
    tab = response_table(fr, problem.fine)
    m = problem.model
    if len(fr):
        i = int(np.argmax(tab["F_total"]))
        fmax, frpm, fpk = float(tab["F_total"][i]), float(tab["rpm"][i]), float(np.max(tab["F_peak"]))
    else:
        fmax = frpm = fpk = float("nan")
    lo = problem.settings.limit_from
    maxd, ev_from = {}, 0
    for d in m.dofs:
        maxd[d], e = range_max(fr, tab, f"max_{d}", lo.get(d), problem.fine) if len(fr) else (float("nan"), 0)
        ev_from += e
    # the continuation resolves a sharp (stick/slip) peak only to its step: search between its points
    refined = []
    if len(fr) and problem.settings.refine_peaks:
        for col in ["F_total"] + [f"max_{d}" for d in limits]:
            refined += refine_peaks(fr, tab, col, problem.fine)
    for r in refined:
        if r.column == "F_total" and r.value > fmax:
            fmax, frpm = r.value, r.rpm
        elif r.column != "F_total" and r.omega >= lo.get(r.column[4:], -np.inf):
            d = r.column[4:]
            maxd[d] = max(maxd[d], r.value)
    ev_refine = sum(r.evaluations for r in refined) + ev_from
    problem.evaluations += ev_refine
    maxm = {d: float(np.max(np.abs(tab[f"mean_{d}"])[fr.omega >= lo.get(d, -np.inf)], initial=0.0))
            if len(fr) else float("nan") for d in m.dofs}
    msgs = [fr.message]
    complete = bool(fr.success)
    if not complete:
        reached = float(np.max(fr.omega)) if len(fr) else problem.cont.omega_min
        why = ("the gravity-free nonlinear suspension is a mechanism, MODEL.md section 1" if problem.mechanism
               else "e.g. an unbounded resonance of an underdamped design")
        msgs.append(f"the branch could not be continued over the whole speed range (reached "
                    f"{reached:.5g} rad/s = {reached * RPM:.1f} rpm; {why}): the design is NOT "
                    "verified beyond the speed reached and counts as infeasible")
    elif fr.gaps:
        msgs.append(f"{len(fr.gaps)} gap(s) in the branch: the maxima exclude the skipped stretches")
    # a gap near the max is bridged (the branch after it followed backwards until it meets the
    # branch before it): its stretch is then verified too, and the max is no lower bound
    open_gaps, ev_bridge = [], 0
    for g in fr.gaps:
        if not _gap_near(fr, tab, g, fmax):
            continue
        spent = []
        b = bridge_gap(fr, g, spent=spent)
        ev_bridge += sum(spent)  # a bridge that fails has evaluated too
        if b is None:
            open_gaps.append(g)
            continue
        tb = response_table(b, problem.fine)
        k = int(np.argmax(tb["F_total"]))
        msgs.append(f"the gap at {g.omega_from:.5g} rad/s bridged in {len(b)} points (its stretch peaks at "
                    f"{float(tb['F_total'][k]):.5g} N)")
        if float(tb["F_total"][k]) > fmax:
            fmax, frpm = float(tb["F_total"][k]), float(tb["rpm"][k])
        fpk = max(fpk, float(np.max(tb["F_peak"])))
        for d in m.dofs:
            sel = b.omega >= lo.get(d, -np.inf)
            if sel.any():
                maxd[d] = max(maxd[d], float(np.max(np.asarray(tb[f"max_{d}"])[sel])))
    problem.evaluations += ev_bridge
    ev_refine += ev_bridge
    gap_near_max = any(_gap_near(fr, tab, g, fmax) for g in open_gaps)
    if gap_near_max:
        msgs.append(f"a gap of the branch ends where F_total is above {1 - GAP_REL:.0%} of its max: the max may "
                    "lie in the skipped stretch (a lower bound only)")
    tol = problem.settings.feasibility_tol
    for d, v in limits.items():
        if not maxd[d] <= v * (1 + tol):
            why = "mean offset" if maxm[d] > v else "displacement"
            msgs.append(f"max |{d}| = {maxd[d]:.5g} exceeds its limit {v:g} ({why})")
    feasible = complete and all(maxd[d] <= v * (1 + tol) for d, v in limits.items())
    return Verification(dict(design), fmax, frpm, fpk, maxd, maxm, feasible, complete,
                        "; ".join(msgs), fr.n_evaluations + ev_refine,
                        time.perf_counter() - t0, fr, tab, refined,
                        case=None if case is None else problem.cases[case]["name"], gap_near_max=gap_near_max)


GAP_REL = 0.5


def _gap_near(fr, tab, g, fmax: float) -> bool:
    """Whether gap ``g`` of branch ``fr`` has an end where F_total (its table ``tab``, one row per
    branch point) is above (1 - GAP_REL) ``fmax``."""
    if not math.isfinite(fmax):
        return False
    om, F = np.asarray(tab["omega"]), np.asarray(tab["F_total"])
    near = (np.abs(om - g.omega_from) <= 1e-9 * g.omega_from) | (np.abs(om - g.omega_to) <= 1e-9 * g.omega_to)
    if not near.any():
        # ends not among the rows: the rows next to the gap's speeds
        near = np.zeros(len(om), bool)
        near[np.argmin(np.abs(om - g.omega_from))] = near[np.argmin(np.abs(om - g.omega_to))] = True
    return bool(np.max(F[near]) >= (1 - GAP_REL) * fmax)


def combine_cases(vers: list, names: list, limits: dict) -> Verification:
    """The worst case of per-load-case verifications ``vers`` (named ``names``) of one design.

    max F_total and every displacement maximum are the largest over the cases; the design is
    complete / feasible only if every case is; the branch, table and refined peaks are those of
    the case with the largest F_total (``case`` names it), ``cases`` keeps them all.
    """
    def force(v):
        return v.max_total_force_N if math.isfinite(v.max_total_force_N) else math.inf

    # an incomplete case (no number beyond the speed reached) is the worst
    worst = max(vers, key=lambda v: (not v.complete, force(v)))
    dofs = list(worst.max_displacement)
    maxd = {d: max(v.max_displacement[d] for v in vers) for d in dofs}
    maxm = {d: max(v.max_mean[d] for v in vers) for d in dofs}
    msgs = [f"{n}: {v.message}" for n, v in zip(names, vers)]
    return Verification(dict(worst.design), worst.max_total_force_N, worst.max_total_force_rpm,
                        max(v.max_peak_force_N for v in vers), maxd, maxm, all(v.feasible for v in vers),
                        all(v.complete for v in vers), "; ".join(msgs), sum(v.evaluations for v in vers),
                        sum(v.wall_time for v in vers), worst.response, worst.table, worst.refined_peaks,
                        case=worst.case, cases=list(vers), gap_near_max=any(v.gap_near_max for v in vers))


def _better(v, ref, rel: float = 0.0) -> bool:
    """Whether verification ``v`` is a better design than ``ref``.

    A max that may lie in a gap of the branch (``gap_near_max``) is only a lower bound: a design
    verified without one beats any design with one, and among designs of the same kind the lower
    max F_total (by more than ``rel``) wins.
    """
    if v.gap_near_max != ref.gap_near_max:
        return ref.gap_near_max
    return v.max_total_force_N < ref.max_total_force_N * (1 - rel)


def _best(cands, limits):
    feas = [c for c in cands if c.feasible and math.isfinite(c.max_total_force_N)]
    if feas:
        # the order of _better: gap-free designs first, then the lower max
        return min(feas, key=lambda c: (c.gap_near_max, c.max_total_force_N))
    ok = [c for c in cands if math.isfinite(c.max_total_force_N)] or cands
    return min(ok, key=lambda c: (not c.complete, c.violation(limits), c.max_total_force_N))


def _penalised(ver: Verification, limits: dict, F_ref: float) -> float:
    """Verified max F_total plus F_ref (10 v + 100 incomplete), v the largest relative excess."""
    return _force(ver) + F_ref * (10.0 * ver.violation(limits) + (0.0 if ver.complete else 100.0))


def _force(ver: Verification) -> float:
    """Verified max F_total, 1e6 N where there is none (no branch)."""
    return ver.max_total_force_N if math.isfinite(ver.max_total_force_N) else 1e6


@dataclass
class ConvergedVerification:
    """The verified objective of one design as the HB discretisation is refined.

    Attributes
    ----------
    levels : list of dict
        Per discretisation: harmonics, points, max F_total (N) and where (rpm),
        relative change from the previous level, feasibility, whether the max may lie in a gap
        (``gap_near_max``); a windowed level also its window (``window_rpm``) and ``complete``.
    converged : bool
        The last change was below ``rel``, between two maxima neither of which may lie in a gap
        of its branch (``gap_near_max`` of each level).
    harmonics, points : int
        The last discretisation.
    max_total_force_N : float
        Its verified max F_total.
    """

    levels: list
    converged: bool
    harmonics: int
    points: int
    max_total_force_N: float
    verification: object = None

    def to_dict(self) -> dict:
        first = self.levels[0]
        return {"levels": self.levels, "converged": self.converged, "harmonics": self.harmonics,
                "points": self.points, "max_total_force_N": self.max_total_force_N,
                "config_harmonics": first["harmonics"], "config_points": first["points"],
                "config_max_total_force_N": first["max_total_force_N"],
                "relative_change_from_config": (self.max_total_force_N - first["max_total_force_N"])
                / first["max_total_force_N"]}


def lift(x, hb_from: HarmonicBalance, hb_to: HarmonicBalance) -> np.ndarray:
    """Scaled HB coefficients of ``hb_from`` as a guess for ``hb_to`` (higher harmonics zero, lower ones cut)."""
    X = hb_from.coefficient_matrix(np.asarray(x, float))
    out = np.zeros((hb_to.n_dof, 2 * hb_to.H + 1))
    k = min(X.shape[1], out.shape[1])
    out[:, :k] = X[:, :k]
    if not hb_to.settings.mean:
        out = out[:, 1:]
    return hb_to.scale(out.ravel(order="F"))


START_MARGINS = (0.15, 0.4, 1.0)


def peak_window(ver: Verification, rel: float = 0.1, margin: float = 0.15, start_margin: float | None = None):
    """The stretch of ``ver``'s branch that holds every point with F_total within ``rel`` of its max.

    From the last branch point before them below the lowest such speed / (1 + ``start_margin``,
    default ``margin``) that
    the branch does not pass again below its own speed before them, to the highest such speed
    x (1 + ``margin``) (clipped to the branch's range), so that a refined
    discretisation can re-locate the max on that stretch alone.

    Returns
    -------
    (index, omega_end) or None
        The branch point to start from and the window's upper end (rad/s); None when the stretch
        is the whole branch or the branch leaves and re-enters it (a fold back across the end).
    """
    fr, F = ver.response, np.asarray(ver.table["F_total"], float)
    om = np.asarray(fr.omega, float)
    n = len(om)
    if n < 3:
        return None
    top = (1 - rel) * ver.max_total_force_N
    # every point that high, not only the peaks: a shoulder can become the peak at a higher H
    idx = [int(i) for i in np.flatnonzero(F >= top)]
    ws = [om[i] for i in idx] + [r.omega for r in ver.refined_peaks if r.column == "F_total" and r.value >= top]
    if not idx:
        return None
    a = min(ws) / (1 + (margin if start_margin is None else start_margin))
    b = min(max(ws) * (1 + margin), float(np.max(om)))
    # a start that the branch never passes again below its own speed before the peaks: on a
    # folded stretch (stick/slip tongues) a start inside the folds is left backwards at a higher H
    later_min = np.minimum.accumulate(om[:idx[0]][::-1])[::-1]  # min of om[i:idx[0]]
    before = [i for i in range(idx[0] - 1) if om[i] <= a and om[i] < later_min[i + 1]]
    if not before:
        return None
    i_s = before[-1]
    past = np.flatnonzero((np.arange(n) > i_s) & (om >= b))
    if len(past) == 0 or past[0] < idx[-1] or b >= float(np.max(om)) and i_s == 0:
        return None
    return i_s, float(b)


def converged_verification(problem, design: dict, limits: dict | None = None, rel: float = 1e-3,
                           max_harmonics: int = 15, max_points: int = 4096, first=None,
                           window_harmonics: int = 0, window_points: int = 0) -> ConvergedVerification:
    """Verify ``design`` at the problem's H/N, then raise H by 2 and double N until F_total moves < ``rel``.

    Levels up to ``max_harmonics`` / ``max_points`` are full continuations. Beyond them, up to
    ``window_harmonics`` / ``window_points``, each level follows only the stretch of the branch
    where F_total is within 10 % of the max (:func:`peak_window` of the last full level; started from
    that level's solution lifted to the new H): the max of a full branch at a level the run
    cannot afford, with every other part of the range judged at the last full level. Such a
    level says so (``window_rpm``); a branch that turns back below the window's start at the new H
    is followed again from further below (``START_MARGINS``); without a window (the max at a range
    end, a fold back across it) the check stops.

    Parameters
    ----------
    first : Verification, optional
        The verification at the problem's own discretisation, if already computed.
    """
    limits = problem.settings.limits if limits is None else limits
    hs = problem.hb.settings
    H, N = hs.harmonics, hs.points
    ver = first if first is not None else problem.verify(design, limits)
    levels = [{"harmonics": H, "points": N, "max_total_force_N": ver.max_total_force_N,
               "rpm": ver.max_total_force_rpm, "feasible": bool(ver.feasible), "change": None,
               "gap_near_max": bool(ver.gap_near_max)}]
    converged = False
    full = ver  # the last full-branch level: the windows are cut from it
    while H + 2 <= max(max_harmonics, window_harmonics) and 2 * N <= max(max_points, window_points):
        windowed = not (H + 2 <= max_harmonics and 2 * N <= max_points)
        if windowed and not (H + 2 <= window_harmonics and 2 * N <= window_points):
            break
        wins = {}
        if windowed and not problem.cases:  # (with load cases the worst case may move between cases)
            for start_margin in START_MARGINS:
                win = peak_window(full, start_margin=start_margin)
                if win is None and not wins:
                    break  # the nearest start has no window: neither do the further ones count
                if win is not None:
                    wins.setdefault(win[0], win)  # by start point: a start reached twice is tried once
        if windowed and not wins:
            break  # full levels only: no window (load cases, the max at a range end, a fold back across it)
        H, N = H + 2, 2 * N
        hb = HarmonicBalance(problem.model, dataclasses.replace(hs, harmonics=H, points=N))
        if windowed:
            fr_full = full.response
            for i_s, w_end in wins.values():
                # a branch that turns back below the start at this H (a fold there that the last full
                # level did not have): again from further below
                new = verify_design(problem, design, limits, hb=hb,
                                    window=(float(fr_full.omega[i_s]), w_end, lift(fr_full.x[i_s], fr_full.hb, hb)))
                if new.complete:
                    break
        else:
            new = problem.verify(design, limits, hb=hb)
            full = new
        change = abs(new.max_total_force_N - ver.max_total_force_N) / abs(ver.max_total_force_N)
        level = {"harmonics": H, "points": N, "max_total_force_N": new.max_total_force_N,
                 "rpm": new.max_total_force_rpm, "feasible": bool(new.feasible), "change": change,
                 "gap_near_max": bool(new.gap_near_max)}
        if windowed:
            level["window_rpm"] = [float(fr_full.omega[i_s]) * RPM, w_end * RPM]
            level["complete"] = bool(new.complete)
        levels.append(level)
        if windowed and not new.complete:
            break  # (the last complete level stands)
        # (a max that may lie in a gap of either branch is a lower bound: no agreement of two values)
        if change < rel and not (new.gap_near_max or ver.gap_near_max):
            ver = new
            converged = True
            break
        ver = new
    return ConvergedVerification(levels, converged, H, N, ver.max_total_force_N, ver)


def neighbour_check(problem, v_opt: Verification, limits: dict | None = None, step: float = 0.02,
                    rel: float = 1e-3, keep: list | None = None) -> dict:
    """Verify the designs one step from ``v_opt`` along each free parameter.

    Each free parameter in turn is moved by +``step`` and -``step`` (fraction of its box; moves
    that leave the box are skipped) and the design verified by a full continuation. A check of
    the label "optimum" by the exact model, independent of the NLP: a neighbour that verifies
    better by more than ``rel`` means the optimum is not a local one at this step (a jump *down*
    of the verified max next to it, which the NLP's peaks cannot see). With load cases, a
    neighbour is continued first in ``v_opt``'s worst case; where that case alone is already
    not better (its max not lower by ``rel``, or it breaks a limit or stops short), the worst
    case over all cases cannot be either, and the other cases are not continued.

    Returns
    -------
    dict
        ``step``; ``neighbours``: per move the parameter, the direction (+1 / -1), the design,
        its verified max F_total, feasibility and ``gap_near_max`` (over ``cases_verified``, the
        load cases continued: where that is not every case, the max is a lower bound of the
        design's and ``feasible`` is False or None, unknown); ``better``: the moves that are
        feasible and verify better; ``maybe_better``: those whose max is lower but only a lower
        bound (``gap_near_max``); ``local_optimum``: neither kind exists. ``keep``, if given, gets
        the neighbours' Verifications appended (in the order of ``neighbours``; of the one case
        continued where the check stopped there).
    """
    limits = problem.settings.limits if limits is None else limits
    u = problem.to_u(v_opt.design)
    names = [c["name"] for c in problem.cases]
    first = problem.case_index(v_opt.case) if problem.cases else None
    bar = v_opt.max_total_force_N * (1 - rel)
    rows = []
    for i, name in enumerate(problem.free):
        for sign in (1, -1):
            ui = u.copy()
            ui[i] += sign * step
            if ui[i] < 0.0 or ui[i] > 1.0:
                continue
            design = problem.from_u(ui)
            v, seen = None, names
            if first is not None:
                v1 = problem.verify(design, limits, case=first)
                if not (v1.complete and v1.feasible and v1.max_total_force_N < bar):
                    v, seen = v1, [names[first]]
            if v is None:
                v = problem.verify(design, limits)
            if keep is not None:
                keep.append(v)
            whole = len(seen) == len(names)
            rows.append({"parameter": name, "direction": sign, "design": dict(v.design),
                         "max_total_force_N": v.max_total_force_N, "change_N": v.max_total_force_N
                         - v_opt.max_total_force_N, "feasible": bool(v.feasible) if whole or not v.feasible else None,
                         "gap_near_max": bool(v.gap_near_max), "cases_verified": list(seen),
                         "lower": bool(whole and v.complete and v.feasible and v.max_total_force_N < bar)})
    better = [r for r in rows if r["lower"] and not r["gap_near_max"]]
    maybe = [r for r in rows if r["lower"] and r["gap_near_max"]]
    return {"step": step, "neighbours": rows, "better": better, "maybe_better": maybe,
            "local_optimum": not (better or maybe)}
