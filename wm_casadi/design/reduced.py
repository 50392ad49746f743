"""Reduced-space design NLP: IPOPT over the design variables only.

IPOPT sees the free parameters u (normalised to [0, 1] in their bounds) and an
epigraph variable t:

    min t   s.t.   F_k(u) / F_ref <= t            every tracked peak k of F_total
                   D_jk(u) / limit_j - 1 <= 0       every tracked peak of max_tau |q_j|

Each F_k, D_jk is a peak of the verified branch followed as the design changes
(:class:`wm_casadi.peaks.PeakTracker`: the HB equations solved by Newton at every
evaluation, warm-started from the previous one; gradients by the envelope theorem
and one adjoint solve of the AD Jacobian). Memory is that of one HB system.
The Hessian is IPOPT's limited-memory (L-BFGS) approximation.

Between IPOPT solves the design is re-verified by a full continuation: peaks that
have appeared (or grown above the threshold) are added and IPOPT is restarted,
until the verified maximum equals the NLP's objective (``verify_tol``) and the
verified displacements meet their limits.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .. import interrupt
from ..continuation import frequency_response
from ..peaks import OMEGA_SCALE, PeakTracker, TrackedPeak, peaks_from_branch, value_continues
from ..postprocess import response_table
from .edges import locate_edge, same_jump
from .grid import _branch_guess
from .verification import _better


@dataclass
class ReducedSettings:
    """Settings of the reduced-space NLP.

    Attributes
    ----------
    track_rel : float
        Peaks of F_total within this fraction of the branch maximum are tracked (-). A
        lower peak that the design raises to the maximum is found by the verification
        after the solve, which restarts IPOPT tracking more of them (the fraction raised
        to 2 f + 0.2, at most 0.98); tracking every small maximum of a stick/slip zigzag
        from the start costs a Newton search each and can jump between neighbours.
    track_limit_rel : float
        Displacement peaks above this fraction of their limit are tracked (-); a limit
        broken by a peak below it is found by the verification in the same way.
    max_outer : int
        IPOPT solves, each followed by a full verification.
    max_iter : int
        IPOPT iterations per solve.
    tol : float
        IPOPT tolerance (objective in units of F_ref).
    verify_tol : float
        Accepted relative gap between the verified maximum and the NLP's objective.
    jump_rel : float or None
        A tracked peak whose located value departs from its first-order prediction by more
        than this fraction of its value (plus half the predicted change) is taken as lost,
        not followed (-): on folded stick/slip responses the search can land on another
        tongue of the branch, and a value that jumps between IPOPT's trial points breaks its
        line search. A lost peak stands in by its first-order model from where it was last
        located for the rest of the solve (as in a trust-region SLP step); a higher peak nearby
        is found by the verification after the solve. None: no check.
    trust_radius : float
        Each IPOPT solve keeps the design within this fraction of the box around its start
        (a trust region, doubled after a confirmed solve that ends on it until a verification
        has disagreed and then from the third such solve in a row, halved after each one whose
        verification disagrees): L-BFGS's first
        steps can cross the whole box, where every peak would have to be followed from far away.
    min_radius : float
        When every solve disagrees with its verification down to a trust region of this
        fraction of the box, the best design sits at a jump of the verified max (a response
        that changes shape there); the run stops with it, not as a success.
    backtrack : int
        After a solve whose design verifies worse than the best one, up to this many halvings
        of its step are verified (a line search on the verified objective), and the first
        that is better is kept: the step's direction is usually right up to the place where
        the max jumps.
    edges : bool
        After a solve whose design verifies worse than the best one (and within the limits), look
        for a jump of the verified max between the two (:func:`wm_casadi.design.edges.locate_edge`); a jump up is
        kept as a linear cut of the design space in every later solve (IPOPT then stays on the
        side it came from and slides along the edge), a jump down gives a better design. Backtracking
        is used where no jump is found.
    edge_tol : float
        Width to which a jump is bracketed, fraction of the box (each halving: one verification).
        A located jump only has to hold IPOPT on the kept side, so no finer (measured on the 2D
        drum with gravity: 2.5e-4 took 161 253 evaluations to 374.566 N, 10^-3 111 002 to
        374.653 N; on the six-parameter problem 10^-3 also reached a better optimum, 334.83 N
        against 341.79 N).
    edge_offset : float
        Sideways shift of the segments along which the jump is found again for the edge's
        tangent plane, fraction of the box.
    stall_iterations : int
        Stop a solve after this many IPOPT iterations without progress (``_StallMonitor``;
        0: off).
    stall_rel : float
        Relative improvement of a solve's best objective that counts as progress.
    """

    track_rel: float = 0.15
    track_limit_rel: float = 0.5
    max_outer: int = 4
    max_iter: int = 60
    tol: float = 1e-7
    verify_tol: float = 1e-3
    jump_rel: float | None = 0.02
    trust_radius: float = 0.2
    min_radius: float = 1.0 / 512
    backtrack: int = 3
    edges: bool = True
    edge_tol: float = 1e-3
    edge_offset: float = 0.02
    stall_iterations: int = 0
    stall_rel: float = 1e-4


def reseed(problem, tracker: PeakTracker, pk: TrackedPeak, fr_ref, p, width: float = 0.06):
    """The peak of ``pk.column`` near ``pk`` at parameters p, from a continuation over a window of speeds.

    The fallback when following the peak in the design fails (a stick/slip tongue of the
    response that changes shape, a maximum that merges with a minimum): the branch is traced
    over ``pk.omega`` (1 -+ width) at the new design, started from the reference branch
    ``fr_ref`` at the window's lower end, and its highest local maximum of the column (the
    window's end for a range-end peak) is located and returned; None when there is none, and
    for the lowest speed of a limit's range (several branch points may lie at that speed: the
    verification after the solve finds them again).
    """
    if pk.end and pk.omega < problem.cont.omega_max * (1 - 1e-9):
        return None
    cs = copy.copy(problem.cont)
    cs.omega_min = max(problem.cont.omega_min, pk.omega * (1 - width))
    cs.omega_max = problem.cont.omega_max if pk.end else min(problem.cont.omega_max, pk.omega * (1 + width))
    cs.max_points = min(cs.max_points, 600)
    fr = frequency_response(problem.hb, cs, p=p, x0=_branch_guess(fr_ref, cs.omega_min, problem.hb))
    tracker.evaluations += fr.n_evaluations
    if len(fr) < 3:
        return None
    if pk.end:
        if abs(fr.omega[-1] - cs.omega_max) > 1e-9 * cs.omega_max:
            return None
        y = np.append(fr.x[-1], fr.omega[-1] / OMEGA_SCALE)
        new = TrackedPeak(pk.column, y, None, 0.0, end=True)
    else:
        found = peaks_from_branch(fr, response_table(fr, problem.fine), pk.column, 0.0, max_count=12)
        if not found:
            return None
        new = max(found, key=lambda q: q.value)
    new.case = pk.case
    return new if tracker.locate(new, p) else None


class _Constraints:
    """Values and Jacobian of the tracked peaks as functions of u, cached per u."""

    def __init__(self, problem, tracker: PeakTracker, peaks: list, limits: dict, F_ref: float, log,
                 p0: dict, fr_ref: dict, jump_rel: float | None = None):
        self.jump_rel = jump_rel
        self._gone = {}  # peak index -> d value / d p where it was lost (this solve): its linear model
        self._alias = {}  # peak index -> the index of the peak it merged with
        self.pb, self.tr, self.peaks, self.limits, self.F_ref = problem, tracker, peaks, limits, F_ref
        self.log = log
        # load case (None: no cases) -> parameter vector of the tracking's start design, and its
        # verified branch
        self.p0 = {c: np.asarray(v, float) for c, v in p0.items()}
        self.fr_ref = fr_ref
        self._p_ok = [self.p0[pk.case].copy() for pk in peaks]
        self._u = None
        self._val = None
        self._jac = None
        self.failures = 0
        self.calls = 0

    def keep(self, idx: list):
        """Track only the peaks ``idx`` (indices into ``peaks``), keeping what is located."""
        new = {k: i for i, k in enumerate(idx)}
        self.peaks = [self.peaks[k] for k in idx]
        self._p_ok = [self._p_ok[k] for k in idx]
        self._gone = {new[k]: g for k, g in self._gone.items() if k in new}
        self._alias = {new[k]: new[j] for k, j in self._alias.items() if k in new and j in new}
        if self._val is not None:
            self._val = self._val[idx]
            self._jac = None if self._jac is None else self._jac[idx]

    def _scale(self, pk):
        if pk.column == "F_total":
            return 1.0 / self.F_ref, 0.0
        return 1.0 / self.limits[pk.column[4:]], -1.0

    def evaluate(self, u, need_jac: bool):
        u = np.asarray(u, float).ravel()
        same = self._u is not None and np.array_equal(u, self._u)
        if same and (self._jac is not None or not need_jac):
            return self._val, self._jac
        design = self.pb.from_u(u)
        ps = {c: self.pb.p_of(design, c) for c in self.p0}
        if same:
            # the peaks are already located at u: only the gradients are missing (re-tracking
            # would cost as much again and could land on a neighbouring maximum of a zigzag)
            self._jac = self._jacobian(ps, len(u))
            return self._val, self._jac
        self.calls += 1
        vals = np.zeros(len(self.peaks))
        for k, pk in enumerate(self.peaks):
            p = ps[pk.case]
            if k in self._gone or k in self._alias:
                # lost earlier in this solve (not sought again at every trial point: a continuation
                # over its window each time; its linear model stands in below), or merged
                continue
            # from the last design where it was located, by a walk in the design (follow updates
            # the peak only when it succeeds)
            ok = self.tr.follow(pk, self._p_ok[k], p, jump_rel=self.jump_rel)
            if not ok:
                # the branch around it traced again at this design
                new = reseed(self.pb, self.tr, pk, self.fr_ref[pk.case], p)
                ok = new is not None
                g_ok = None
                if ok and self.jump_rel is not None and pk.y is not None:
                    g_ok = self.tr.gradient(pk, self._p_ok[k])
                    change = float(g_ok @ (p - self._p_ok[k]))
                    # only a maximum whose value continues this one's: a higher one elsewhere in the
                    # window, or at the same speed after the response has changed shape (a stick/slip
                    # tongue that has snapped out), is a jump of the max, not a smooth function
                    ok = value_continues(pk.value, new.value, change, self.jump_rel)
                    if not ok and self.log:
                        self.log(f"    {pk.column} peak near {pk.omega:.5g} rad/s lost: the continuation over its "
                                 f"speed window finds {new.value:.6g} at {new.omega:.5g} rad/s, predicted "
                                 f"{pk.value + change:.6g}")
                if ok:
                    pk = new
                    if self.log:
                        self.log(f"    {pk.column} peak re-found by a continuation over its speed window: "
                                 f"{pk.value:.6g} at {pk.omega:.5g} rad/s")
                elif pk.y is None:
                    # never located (lost at the first design): no model of it to stand in
                    self.failures += 1
                    vals[k] = np.nan
                    continue
                else:
                    self._gone[k] = g_ok if g_ok is not None else self.tr.gradient(pk, self._p_ok[k])
                    continue
            self._p_ok[k] = p.copy()
            self.peaks[k] = pk
            a, b = self._scale(pk)
            vals[k] = pk.value * a + b
            for j, q in enumerate(self.peaks[:k]):
                # two peaks that the search has brought onto the same maximum stay one: following
                # both costs twice and adds a duplicate constraint
                if (j not in self._alias and j not in self._gone and q.column == pk.column and q.case == pk.case
                        and q.end == pk.end and abs(q.omega - pk.omega) <= 1e-7 * abs(pk.omega)
                        and abs(q.value - pk.value) <= 1e-9 * abs(pk.value)):
                    self._alias[k] = j
                    self.peaks[k] = q  # one object: what is reported for it is the merged peak
                    break
        # a peak that cannot be followed (a small maximum of a stick/slip zigzag that merges
        # with its neighbours) is replaced by its first-order model from where it was last
        # located, as in a trust-region SLP step: IPOPT is neither held by it nor blind to it,
        # and the verification after the solve judges the design on the exact branch
        for k, g in self._gone.items():
            pk = self.peaks[k]
            a, b = self._scale(pk)
            vals[k] = (pk.value + float(g @ (ps[pk.case] - self._p_ok[k]))) * a + b
            if not np.isfinite(vals[k]):
                self.failures += 1
        for k, j in self._alias.items():
            vals[k] = vals[j]
        self._u, self._val, self._jac = u.copy(), vals, None
        if need_jac:
            self._jac = self._jacobian(ps, len(u))
        if self.log:
            self.log(f"    eval {self.calls}: {self.pb.from_u(u)} -> {np.round(vals, 6).tolist()}"
                     f"{' +jac' if need_jac else ''} ({self.tr.evaluations} HB evaluations so far)")
        return vals, self._jac

    def _jacobian(self, ps, n):
        """d (scaled peak values) / d u at the peaks located last (None if one was not located).

        ``ps``: load case (None without cases) -> parameter vector at u.
        """
        if not np.all(np.isfinite(self._val)):
            return None
        span = self.pb.hi - self.pb.lo
        jac = np.zeros((len(self.peaks), n))
        for k, pk in enumerate(self.peaks):
            if k in self._alias:
                continue
            g = self._gone[k] if k in self._gone else self.tr.gradient(pk, ps[pk.case])
            a, _ = self._scale(pk)
            jac[k] = a * g[self.pb.idx] * span
        for k, j in self._alias.items():
            jac[k] = jac[j]
        if not np.all(np.isfinite(jac)):
            self.failures += 1
            bad = [self.peaks[k].column for k in range(len(self.peaks)) if not np.all(np.isfinite(jac[k]))]
            raise FloatingPointError("non-finite implicit-function gradient of the tracked peak(s) "
                                     + ", ".join(bad) + f" at {self.pb.p_of(self.pb.from_u(self._u))}")
        return jac


class _ValueCallback(ca.Callback):
    def __init__(self, cons: _Constraints, n: int, m: int):
        ca.Callback.__init__(self)
        self.cons, self.n, self.m = cons, n, m
        self.construct("tracked_peaks", {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.m, 1)

    def eval(self, arg):
        v, _ = self.cons.evaluate(np.asarray(arg[0]), False)
        # a peak that could not be followed is NaN: IPOPT's line search then shortens the step
        return [ca.DM(v)]

    def has_jacobian(self, *args):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _JacobianCallback(name, self.cons, self.n, self.m, opts)
        return self._jac


class _StallMonitor(ca.Callback):
    """IPOPT's iteration callback: stops a solve whose best objective no longer improves.

    The objective of an iterate is its largest tracked F_total row (value / F_ref; the
    epigraph variable t is only a bound on it) when every other row (limits, cuts) is
    within ``viol``; otherwise the iterate does not count. The solve is stopped when the
    last ``window`` iterations have not lowered the best objective by ``rel`` (relative)
    while they wander: one of them lies more than ``rel`` from the best or does not count.
    A solve whose iterates have settled within ``rel`` of its best is converging, and IPOPT
    goes on to its own test. The best iterate is kept in ``best_x``.
    """

    def __init__(self, n_x: int, is_force: np.ndarray, window: int, rel: float, viol: float = 1e-3):
        ca.Callback.__init__(self)
        self.n_x, self.is_force = n_x, np.asarray(is_force, bool)
        self.n_g = len(self.is_force)
        self.window, self.rel, self.viol = int(window), float(rel), float(viol)
        self.best = []  # best objective after each iteration (inf while none counts)
        self.objs = []  # objective of each iterate (inf: it does not count)
        self.best_x = None
        self.stopped = False
        self.construct("stall_monitor", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "stop"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.n_x)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.n_g)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        x, t, g = np.asarray(arg[0]).ravel(), float(arg[1]), np.asarray(arg[2]).ravel()
        other = g[~self.is_force]
        obj = float(np.max(g[self.is_force])) + t if self.is_force.any() else t
        counts = np.isfinite(obj) and (other.size == 0 or float(np.max(other)) <= self.viol)
        self.objs.append(obj if counts else np.inf)
        prev = self.best[-1] if self.best else np.inf
        if counts and obj < prev:
            prev, self.best_x = obj, x.copy()
        self.best.append(prev)
        k = len(self.best) - 1 - self.window
        if k < 0 or not np.isfinite(self.best[k]):
            return [0]
        stuck = self.best[-1] > self.best[k] - self.rel * abs(self.best[k])
        wander = max(abs(v - prev) for v in self.objs[k + 1:]) > self.rel * abs(prev)
        if stuck and wander:
            self.stopped = True
            return [1]
        return [0]


class _JacobianCallback(ca.Callback):
    def __init__(self, name, cons, n, m, opts):
        ca.Callback.__init__(self)
        self.cons, self.n, self.m = cons, n, m
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1) if i == 0 else ca.Sparsity.dense(self.m, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.m, self.n)

    def eval(self, arg):
        _, J = self.cons.evaluate(np.asarray(arg[0]), True)
        if J is None:
            J = np.zeros((self.m, self.n))
        return [ca.DM(J)]


@dataclass
class ReducedResult:
    """Outcome of the reduced-space design NLP (like scipy's OptimizeResult).

    Attributes
    ----------
    design : dict
        Free parameter -> value at the last IPOPT solution, or the best verified design when the
        run ends without success on a solve that did not improve.
    objective_N : float
        NLP objective there (the largest tracked F_total peak), N; nan for a design kept from
        part of a step.
    verification : object
        Full-continuation verification of ``design``.
    success : bool
        IPOPT converged and the verification agrees within ``verify_tol``.
    message : str
    status : str
        IPOPT's return status of the last solve.
    iterations : int
        IPOPT iterations over all solves.
    evaluations : int
        HB residual-and-Jacobian evaluations (peak tracking) plus the verifications'.
    nlp_evaluations : int
        Those of the peak tracking alone: every solve's (its peaks located at its start design,
        IPOPT's calls) and any made between solves.
    solves : list of dict
        Per IPOPT solve: status, iterations, objective, verified maximum, tracked peaks.
    backtracked : list of Verification
        Designs kept from part of a step (the verified line search after a worse solve) or from
        locating a jump of the verified max.
    edges : list of JumpEdge
        Jumps of the verified max located between designs and kept as cuts of the design space.
    """

    design: dict
    objective_N: float
    verification: object
    success: bool
    message: str
    status: str
    iterations: int
    evaluations: int
    wall_time: float
    solves: list = field(default_factory=list)
    backtracked: list = field(default_factory=list)
    edges: list = field(default_factory=list)
    nlp_evaluations: int = 0


def _track(problem, ver, limits, force_rel: float, limit_rel: dict) -> list:
    """The peaks to track: of every load case's verified branch (``pk.case`` its index), or of ``ver``'s."""
    per_case = list(enumerate(ver.cases)) if ver.cases else [(None, ver)]
    # one threshold for all cases: a light case's peaks far below the worst case's cannot become the max
    top = max(float(np.max(v.table["F_total"])) for _, v in per_case)
    out = []
    for c, v in per_case:
        fr, tab = v.response, v.table
        pk = peaks_from_branch(fr, tab, "F_total", (1 - force_rel) * top, problem.settings.omega_max, max_count=6)
        for d, lim in limits.items():
            pk += peaks_from_branch(fr, tab, f"max_{d}", limit_rel[d] * lim, problem.settings.omega_max,
                                    max_count=6, omega_start=problem.settings.limit_from.get(d))
        for q in pk:
            q.case = c
        out += pk
    return out


def reduced_settings(problem, **changes) -> ReducedSettings:
    """The reduced NLP's settings from the problem's ``[design]`` (solves, iterations, tolerance),
    with ``changes`` (field -> value, e.g. ``trust_radius``) applied."""
    ds = problem.settings
    return replace(ReducedSettings(max_outer=max(ds.max_refinements + 1, 8), max_iter=min(ds.max_iter, 100),
                                   verify_tol=min(ds.verify_tol, 1e-3), stall_iterations=ds.stall_iterations,
                                   stall_rel=ds.stall_rel), **changes)


def solve_reduced(problem, start: dict, limits: dict | None = None, settings: ReducedSettings | None = None,
                  log=None, trace=None, start_verification=None) -> ReducedResult:
    """Minimise the verified max F_total over the design by IPOPT in the design variables only.

    Parameters
    ----------
    problem : DesignProblem
        Model, discretisation (``[hb]``, the verification's) and bounds.
    start : dict
        Start design (free parameter -> value).
    limits : dict, optional
        DOF -> clearance (m or rad); the problem's limits if None.
    settings : ReducedSettings, optional
        Defaults from the problem's ``[design]`` (max_iter, tol, verify_tol, max_refinements).
    log, trace : callable, optional
        Progress lines per IPOPT solve, and per evaluation of the tracked peaks.
    start_verification : Verification, optional
        The start design's verification, if already computed.
    """
    ds = problem.settings
    s = settings or reduced_settings(problem)
    limits = problem.settings.limits if limits is None else limits
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    tracker = PeakTracker(problem.hb, problem.fine)
    ev0 = problem.evaluations
    design = dict(start)
    ver = start_verification if start_verification is not None else problem.verify(design, limits)
    if not ver.complete:
        return ReducedResult(design, float("nan"), ver, False, "start design: " + ver.message, "not started", 0,
                             problem.evaluations - ev0, time.perf_counter() - t0)
    F_ref = ver.max_total_force_N
    n = len(problem.free)
    solves = []
    iters = 0
    status = "not started"
    obj = float("nan")
    msg = ""
    success = False
    best = ver if ver.feasible else None
    radius = s.trust_radius
    shrunk = False
    confirmed = 0  # solves in a row confirmed by their verification and ended on the trust region
    best_solve = None  # (NLP objective (nan: kept from part of a step), IPOPT status) of the best design
    backtracked = []  # verifications of the parts of steps kept by backtracking
    edges = []  # located jumps of the verified max, kept as linear cuts of u
    all_edges = []
    last = None  # (start, solution) in u of the last solve
    # displacement peaks tracked per DOF: above track_limit_rel of the limit, all but the
    # smallest once a solve's design has broken that limit
    limit_rel = {d: s.track_limit_rel for d in limits}
    # and the F_total peaks, more of them after a solve whose verification found a higher one
    force_rel = s.track_rel
    for outer in range(s.max_outer):
        if best is not None and ver is not best:
            # a solve that ended on a worse verified design restarts from the best verified one
            ver, design = best, dict(best.design)
        peaks = _track(problem, ver, limits, force_rel, limit_rel)
        cases = {pk.case for pk in peaks}
        cons = _Constraints(problem, tracker, peaks, limits, F_ref, trace,
                            p0={c: problem.p_of(design, c) for c in cases},
                            fr_ref={c: (ver.response if c is None else ver.cases[c].response) for c in cases},
                            jump_rel=s.jump_rel)
        names = [c["name"] for c in problem.cases]
        u0 = problem.to_u(design)
        # the solve's evaluations: its tracked peaks located at the start design, then IPOPT's
        ev_solve = tracker.evaluations
        v0, _ = cons.evaluate(u0, False)
        if not np.all(np.isfinite(v0)) and np.any(np.isfinite(v0)):
            # a maximum of the table that the search cannot locate at the start design (a corner
            # of a zigzag between two points): it cannot be followed either; the verification
            # after the solve still judges the design with it
            keep = [k for k in range(len(peaks)) if np.isfinite(v0[k])]
            log(f"reduced NLP solve {outer + 1}: not located at the start design, not tracked: " + ", ".join(
                f"{peaks[k].column} {peaks[k].omega:.4g} rad/s" for k in range(len(peaks)) if k not in keep))
            cons.keep(keep)
            peaks = cons.peaks
            v0 = v0[keep]
        log(f"reduced NLP solve {outer + 1}: tracking " + ", ".join(
            ("" if pk.case is None else f"[{names[pk.case]}] ")
            + f"{pk.column} {'end' if pk.end else f'{pk.omega:.4g} rad/s'} ({pk.value:.4g})" for pk in peaks))
        m = len(peaks)
        # a cut that a verified design on its kept side violates was placed wrongly (a curved edge
        # seen from far): it would exclude designs that are known to be fine
        dropped = [e for e in edges if e.margin(u0) < -s.edge_tol]
        edges = [e for e in edges if e not in dropped]
        if dropped:
            log(f"reduced NLP solve {outer + 1}: {len(dropped)} jump cut(s) dropped (the start design is beyond them)")
        cb = _ValueCallback(cons, n, m)
        w = ca.MX.sym("w", n + 1)
        g = cb(w[:n])
        isF = np.array([pk.column == "F_total" for pk in peaks])
        # each cut in units of its bracket width, so that IPOPT's constraint tolerance is far below it
        gexpr = ca.vertcat(*[g[k] - w[n] if isF[k] else g[k] for k in range(m)],
                           *[-ca.dot(ca.DM(e.normal), w[:n] - ca.DM(e.u)) / s.edge_tol for e in edges])
        nlp = {"x": w, "f": w[n], "g": gexpr}
        opts = {"ipopt.hessian_approximation": "limited-memory", "ipopt.max_iter": s.max_iter,
                "ipopt.tol": s.tol, "ipopt.acceptable_tol": 1e-5, "ipopt.acceptable_iter": 5,
                "ipopt.print_level": int(ds.print_level), "print_time": False, "ipopt.sb": "yes",
                "ipopt.mu_strategy": "adaptive"}
        stall = None
        if s.stall_iterations:
            stall = _StallMonitor(n + 1, np.append(isF, np.zeros(len(edges), bool)), s.stall_iterations,
                                  s.stall_rel)
            opts["iteration_callback"] = stall
        solver = ca.nlpsol("reduced_design", "ipopt", nlp, opts)
        t_solve = time.perf_counter()
        t_init = float(np.nanmax(np.where(isF, v0, -np.inf))) if isF.any() else 1.0
        lo_u, hi_u = np.maximum(0.0, u0 - radius), np.minimum(1.0, u0 + radius)
        sol = solver(x0=np.append(u0, t_init), lbx=np.append(lo_u, -np.inf),
                     ubx=np.append(hi_u, np.inf), lbg=-np.inf, ubg=0.0)
        interrupt.check()  # CasADi ends IPOPT on Ctrl-C/SIGTERM but swallows it: stop the command
        st = solver.stats()
        status = st.get("return_status", "?")
        iters += int(st.get("iter_count", 0))
        wopt = np.asarray(sol["x"]).ravel()
        stalled = stall is not None and stall.stopped
        if stalled:
            # its best iterate, not the last one of its thrashing
            status = "Stalled"
            if stall.best_x is not None:
                wopt = stall.best_x
        design = problem.from_u(wopt[:n])
        vals, _ = cons.evaluate(wopt[:n], False)
        obj = float(np.nanmax(vals[isF])) * F_ref if isF.any() else float("nan")
        ver = problem.verify(design, limits)
        gap = (ver.max_total_force_N - obj) / obj if obj > 0 else np.inf
        lam = np.asarray(sol["lam_g"]).ravel()
        gval = np.asarray(sol["g"]).ravel()
        if stalled and stall.best_x is not None:
            # the rows at the returned (best) iterate; the multipliers stay IPOPT's last ones
            t_best = float(np.nanmax(np.where(isF, vals, -np.inf))) if isF.any() else wopt[n]
            gval = np.concatenate([np.where(isF, vals - t_best, vals),
                                   [-float(e.normal @ (wopt[:n] - e.u)) / s.edge_tol for e in edges]])
        tracked = []
        for k, pk in enumerate(cons.peaks):
            a, _ = cons._scale(pk)
            unit = "N" if pk.column == "F_total" else "m"
            tracked.append({**({} if pk.case is None else {"case": names[pk.case]}),
                            "column": pk.column, "omega": pk.omega, "rpm": pk.omega * 30 / np.pi,
                            "value": pk.value, "range_end": pk.end, "active": bool(gval[k] > -1e-4),
                            # d(max F_total)/d(limit): IPOPT's multiplier in N per unit of the limit
                            # epigraph rows: the peak's weight in the max (the weights sum to 1);
                            # limit rows: d(optimal max F_total)/d(limit) in N per m (or rad)
                            "multiplier": float(lam[k]) if pk.column == "F_total" else -float(lam[k]) * F_ref * a,
                            "multiplier_unit": "-" if pk.column == "F_total" else f"N/{unit}"})
        solves.append({"status": status, "iterations": int(st.get("iter_count", 0)),
                       "time_s": time.perf_counter() - t_solve, "grid_points": 0, "section_points": 0,
                       "eps": None, "t": obj, "evaluations": tracker.evaluations - ev_solve,
                       "verified_N": ver.max_total_force_N, "feasible": bool(ver.feasible), "design": dict(design),
                       "tracked": tracked,
                       "active": [(f"[{t['case']}] " if "case" in t else "") + f"{t['column']} at {t['rpm']:.1f} rpm"
                                  for t in tracked if t["active"]]
                       + [f"jump edge of the verified max ({e.kept_N:.1f} N at {e.kept_rpm:.1f} rpm on this side, "
                          f"{e.crossed_N:.1f} N at {e.crossed_rpm:.1f} rpm across)"
                          for j, e in enumerate(edges) if gval[m + j] > -1e-2],
                       # d(optimal max F_total)/d(bound) of each free parameter, N per parameter unit
                       "bound_sensitivity": {nm: float(-v * F_ref / sp) for nm, v, sp in
                                             zip(problem.free, np.asarray(sol["lam_x"]).ravel()[:n],
                                                 np.where(problem.hi > problem.lo, problem.hi - problem.lo, 1.0))},
                       "edges": [{"kept_N": e.kept_N, "crossed_N": e.crossed_N, "kept_rpm": e.kept_rpm,
                                  "crossed_rpm": e.crossed_rpm, "design": problem.from_u(e.u),
                                  "active": bool(gval[m + j] > -1e-2),
                                  # d(optimal max F_total)/d(shift of the cut into the kept side), N per box
                                  "multiplier_N_per_box": float(lam[m + j]) * F_ref / s.edge_tol}
                                 for j, e in enumerate(edges)],
                       "verification": ver})
        log(f"reduced NLP solve {outer + 1}: {status}, {st.get('iter_count', 0)} iterations, objective "
            f"{obj:.4f} N, verified {ver.max_total_force_N:.4f} N ({gap:+.2e}), feasible {ver.feasible}"
            + ("; a gap of its branch lies near the max (a lower bound)" if ver.gap_near_max else ""))
        for d, lim in limits.items():
            if ver.complete and ver.max_displacement.get(d, 0.0) > lim * (1 + problem.settings.feasibility_tol):
                limit_rel[d] = min(limit_rel[d], 0.1)
        if ver.complete and gap > s.verify_tol:
            force_rel = min(0.98, 2 * force_rel + 0.2)
        prev_best = best
        improved = ver.complete and ver.feasible and (best is None or _better(ver, best))
        if (not improved and last is not None and np.allclose(u0, last[0], rtol=0, atol=1e-12)
                and np.allclose(wopt[:n], last[1], rtol=0, atol=1e-9)):
            # the same start and the same end as the solve before, whose verification changed
            # nothing: every further solve would repeat it (measured: the 3D gasket problem at
            # H = 7, solves 8-12 identical)
            msg = (f"IPOPT {status}; the solve repeats the one before it (same start and solution, verified "
                   f"{ver.max_total_force_N:.4f} N" + ("" if ver.feasible else ", breaks a limit")
                   + "): best verified design kept")
            break
        last = (u0.copy(), wopt[:n].copy())
        if improved:
            best = ver
            best_solve = (obj, status)
        ok_status = status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        uo = wopt[:n]
        on_trust = bool(np.any(((uo - lo_u < 1e-6) & (lo_u > 0)) | ((hi_u - uo < 1e-6) & (hi_u < 1))))
        agrees = ver.complete and abs(gap) <= s.verify_tol

        def keep_part(v, what):
            """``v`` (from part of this solve's step, not its solution) as the best design."""
            backtracked.append(v)
            log(f"reduced NLP solve {outer + 1}: {what} verifies at {v.max_total_force_N:.4f} N (best so far)")
            return v, (float("nan"), status)

        edge = None
        if s.edges and ver.complete and ver.feasible and not improved and prev_best is not None:
            # a jump of the verified max between the best design and this one: located, and kept as a
            # cut if it is a jump up (the region beyond it is not what the NLP's peaks model). Not for
            # a design that breaks a limit: its displacement peaks are the NLP's constraints already,
            # and a response that runs away there (a max of thousands of N) has no edge worth
            # locating: the trust region and backtracking handle it
            edge, better = locate_edge(problem, limits, problem.to_u(prev_best.design), prev_best,
                                       wopt[:n], ver, tol=s.edge_tol,
                                       jump_rel=s.jump_rel if s.jump_rel is not None else 0.02,
                                       offset=s.edge_offset, log=log, earlier=all_edges)
            if edge is not None:
                # an edge of a jump already cut (or found again near a cut) replaces that cut: its
                # tangent plane is the one measured nearer to where IPOPT now steps, with the tangents
                # its own search missed taken from the earlier points of the same edge
                edges = [e for e in edges if np.max(np.abs(e.u - edge.u)) > s.edge_offset
                         and not same_jump(e, edge)] + [edge]
                all_edges.append(edge)
            if better is not None and _better(better, prev_best, 1e-6):
                best, best_solve = keep_part(better, "a design at the jump of the verified max")
            u_best = problem.to_u(best.design)
            if (edge is not None and ok_status and not on_trust and best.feasible and not best.gap_near_max
                    and np.max(np.abs(edge.u - u_best)) <= 2 * s.edge_tol
                    and np.max(np.abs(wopt[:n] - u_best)) <= s.edge_offset
                    and abs(obj - best.max_total_force_N) <= s.verify_tol * best.max_total_force_N):
                # the best verified design lies on the jump (the edge located from it has it as its
                # kept end, to the bracket width) and IPOPT's optimum is a step just across it, at a
                # value the best design verifies to within verify_tol: the optimum is on the jump,
                # and this kept-side design is it (another solve would cross the same place again)
                ver, design = best, dict(best.design)
                success = True
                msg = (f"IPOPT {status} on a jump of the verified max: its solution lies "
                       f"{np.max(np.abs(wopt[:n] - u_best)):.1e} of the box across the jump from the best "
                       f"verified design, whose verified max equals the NLP objective to "
                       f"{abs(obj - best.max_total_force_N) / best.max_total_force_N:.1e}")
                break
        confirmed = confirmed + 1 if (agrees and on_trust and improved) else 0
        if not agrees and edge is None:
            # the NLP's model of the max was wrong over this region (a peak it did not see, or one
            # that jumped): the next solve looks closer, from the best verified design (a located
            # jump explains the disagreement instead: its cut keeps the next solve off it, and the
            # trust region stays)
            radius *= 0.5
            shrunk = True
        elif on_trust and improved and (not shrunk or confirmed >= 3):
            # a trust region grows only after steps that the verification confirms; once it has had
            # to shrink (the max jumps somewhere near: a response that changes shape, and growing
            # would cross that place again) only from the third confirmed step in a row, each ended
            # on it (measured on the 3D drum with gravity: solves 6-8 crept along kd at 1.25 % of the
            # box per solve towards the bound, each confirmed to 1e-11)
            radius = min(1.0, 2 * radius)
        if ver.complete and not improved and prev_best is not None and s.backtrack > 0 and edge is None \
                and best is prev_best:
            # the step as a whole is worse on the verified branch: the part of it that is still
            # better (short of the place where the max jumps) is kept, judged by verifications
            u_b = problem.to_u(prev_best.design)
            for j in range(1, s.backtrack + 1):
                d_a = problem.from_u(u_b + 0.5 ** j * (wopt[:n] - u_b))
                v_a = problem.verify(d_a, limits)
                if v_a.complete and v_a.feasible and _better(v_a, prev_best, 1e-6):
                    best, best_solve = keep_part(v_a, f"{0.5 ** j:g} of its step")
                    break
        if status in ("Invalid_Number_Detected", "Restoration_Failed", "Error_In_Step_Computation") and \
                int(st.get("iter_count", 0)) == 0:
            msg = (f"IPOPT {status} at its first iteration (peak tracking failed at the start design: "
                   f"{cons.failures} failed evaluations); best verified design kept")
            break
        if not ok_status and best is prev_best and edge is None:
            # another solve from the same point would end the same way. An infeasibility that IPOPT
            # reports is believed only here: a solve whose restoration phase stalls on the peak
            # model (its rows are feasible at the start by construction, with t free, unless a limit
            # row is violated) but whose point verifies better and within the limits goes on from it
            msg = (f"IPOPT {status}" + (": no design within the bounds meets the limits" if status ==
                                        "Infeasible_Problem_Detected" and not (ver.complete and ver.feasible)
                                        else " without a better verified design")
                   + "; best verified design kept")
            break
        if agrees and ver.feasible and not ver.gap_near_max and ok_status and not on_trust:
            success = True
            msg = f"IPOPT {status}; the verified maximum equals the NLP objective to {abs(gap):.1e}"
            break
        msg = (f"IPOPT {status}; verified {ver.max_total_force_N:.4f} N against the NLP objective {obj:.4f} N"
               + ("" if ver.feasible else "; verified design breaks a limit")
               + ("; the last solve ended on its trust region" if on_trust else ""))
        if shrunk and radius < s.min_radius and best_solve is not None:
            # every solve from the best verified design crosses a place where the verified max
            # jumps (the response changes shape: a stick/slip tongue snaps out), however small
            # the region: the NLP's peaks cannot see that place, so its solution is not a
            # verified optimum; the best design is kept and the run says so (not success: a
            # better design may lie along that place)
            ver, design = best, dict(best.design)
            obj, status = best_solve[0], best_solve[1]
            msg = (f"stopped: every IPOPT step from the best verified design crosses a jump of the verified max "
                   f"(its verification disagrees with the NLP; trust region shrunk to {radius:.1e} of the box); "
                   f"best verified design kept")
            break
    if not success and best is not None and best is not ver and (
            not (ver.complete and ver.feasible) or _better(best, ver)):
        # the run ended on a solve that did not improve: what it returns is the best verified design
        ver, design, obj = best, dict(best.design), best_solve[0] if best_solve is not None else float("nan")
    problem.jacobians_reused += tracker.reused
    return ReducedResult(design, obj, ver, success, msg, status, iters,
                         problem.evaluations - ev0 + tracker.evaluations, time.perf_counter() - t0, solves,
                         backtracked, all_edges, tracker.evaluations)

