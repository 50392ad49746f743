"""The baseline: differential evolution on the verified objective (:func:`baseline`, :class:`BaselineResult`)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from .problem import DesignProblem
from .verification import Verification, _force, _penalised


@dataclass
class BaselineResult:
    """Differential evolution on continuation-evaluated max F_total (the thesis used a GA).

    Attributes
    ----------
    design : dict
        Best member.
    objective : float
        Its penalised objective, N.
    verified : Verification
        Its verification (the same continuation, repeated for the record).
    evaluations : int
        Model evaluations (sum over the continuations of all members).
    continuations : int
        Members evaluated.
    wall_time : float
        Seconds.
    message : str
        scipy's message and the cost bound used.
    trace : list of dict
        Per generation: continuations, model evaluations, wall and process CPU seconds so far,
        best objective (N).
    target_reached : dict or None
        With a ``target``: the trace entry of the first generation whose best objective was
        at or below it (None if never).
    """

    design: dict
    objective: float
    verified: Verification
    evaluations: int
    continuations: int
    wall_time: float
    message: str
    trace: list = field(default_factory=list)
    target_reached: dict | None = None

    def to_dict(self, limits) -> dict:
        return {"design": self.design, "objective_N": self.objective,
                "max_total_force_N": self.verified.max_total_force_N,
                "max_total_force_rpm": self.verified.max_total_force_rpm, "feasible": self.verified.feasible,
                "model_evaluations": self.evaluations, "continuations": self.continuations,
                "wall_time_s": self.wall_time, "message": self.message, "target_reached": self.target_reached}


def baseline(problem: DesignProblem, limits: dict | None = None, maxiter: int | None = None,
             popsize: int | None = None, seed: int | None = None, target: float | None = None,
             max_points: int | None = None, max_wall_s: float | None = None,
             progress=None) -> BaselineResult:
    """``scipy.optimize.differential_evolution`` with a displacement penalty.

    The cost is bounded: ``maxiter`` generations of ``popsize * n_free`` members
    (``baseline_maxiter``, ``baseline_popsize`` of the settings), no polishing,
    one process, and at most ``baseline_max_points`` continuation points per member.
    Penalty: F_ref (10 v + 100 incomplete), v the largest relative displacement excess.
    With ``target`` (N) the search stops at the first generation whose best objective is
    at or below it (evaluations-to-target, for the benchmark). ``max_points`` overrides
    ``baseline_max_points``. With ``max_wall_s`` it also stops at the first generation that ends
    after that many seconds (a wall-time budget; the result then says so). ``progress``, if
    given, is called with each generation's trace entry as it is recorded.
    """
    from scipy.optimize import differential_evolution

    s = problem.settings
    limits = s.limits if limits is None else limits
    maxiter = s.baseline_maxiter if maxiter is None else maxiter
    popsize = s.baseline_popsize if popsize is None else popsize
    seed = s.seed if seed is None else seed
    t0 = time.perf_counter()
    c0 = time.process_time()
    ev0 = problem.evaluations
    count = {"n": 0}
    ref = {"F": None}
    cap = (s.baseline_max_points if max_points is None else max_points) or None
    trace = []
    hit = {"at": None}
    out_of_time = {"at": None}

    def obj(u):
        count["n"] += 1
        ver = problem.verify(problem.from_u(u), limits, max_points=cap)
        if ref["F"] is None:
            ref["F"] = _force(ver)
        return _penalised(ver, limits, ref["F"])

    n = len(problem.free)
    x0 = problem.to_u(s.start)

    def generation(intermediate_result):
        e = {"continuations": count["n"], "model_evaluations": problem.evaluations - ev0,
             "wall_time_s": time.perf_counter() - t0, "cpu_time_s": time.process_time() - c0,
             "best_objective_N": float(intermediate_result.fun)}
        trace.append(e)
        if progress is not None:
            progress(e)
        if target is not None and e["best_objective_N"] <= target and hit["at"] is None:
            hit["at"] = e
            return True
        if max_wall_s is not None and e["wall_time_s"] >= max_wall_s:
            out_of_time["at"] = e
            return True
        return False

    res = differential_evolution(obj, [(0.0, 1.0)] * n, maxiter=maxiter, popsize=popsize, seed=seed,
                                 polish=False, tol=1e-6, x0=x0, init="sobol" if n > 1 else "latinhypercube",
                                 updating="immediate", workers=1, callback=generation)
    evals = problem.evaluations - ev0
    wall = time.perf_counter() - t0
    design = problem.from_u(res.x)
    ver = problem.verify(design, limits)
    return BaselineResult(design, float(res.fun), ver, evals, count["n"], wall,
                          f"{res.message} (bounded: maxiter = {maxiter}, popsize = {popsize} x {n} free, "
                          f"no polishing, one process, <= {cap or problem.cont.max_points} continuation points "
                          "per member)"
                          + ("" if target is None else f"; target {target:.6g} N "
                             + ("reached" if hit["at"] else "not reached"))
                          + ("" if out_of_time["at"] is None else
                             f"; stopped by the wall-time budget of {max_wall_s:g} s after "
                             f"{len(trace)} generations"), trace, hit["at"])
