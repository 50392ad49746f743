"""The Pareto front of max F_total against the clearance: :func:`pareto` (epsilon-constraint sweep)."""
from __future__ import annotations

import math

from .optimization import optimize
from .problem import DesignProblem


def pareto(problem: DesignProblem, clearances, start: dict | None = None, log=None, verified=()) -> list:
    """epsilon-constraint sweep: the optimum for each clearance (m) of the ``pareto_dofs``.

    Sequential, from the loosest clearance to the tightest. Each solve starts from the best
    design verified so far (the configured start, every solve's start and optimum) that
    already meets the new clearance, or from the one closest to meeting it (``verified``:
    Verifications already at hand, e.g. of the start and the optimum, reused rather than
    recomputed). Started from the previous optimum, which a tighter
    clearance makes infeasible, the friction NLP wandered with a growing dual infeasibility
    (measured: opt_2d_friction at 22 mm, > 10 min and 4 GB without converging, against 37 s
    to 299.4 N from the configured start, which meets 22 mm).
    """
    s = problem.settings
    dofs = s.pareto_dofs or [d for d, v in s.limits.items() if v == max(s.limits.values())]
    out = []
    first = dict(s.start if start is None else start)
    # verified designs with complete branches; the configured start is one (often the
    # well-damped corner that meets tight clearances) even when the sweep starts elsewhere
    seeds = [first] + ([dict(s.start)] if dict(s.start) != first else [])
    known = {tuple(sorted(v.design.items())): v for v in verified}
    pool = [v for v in (known.get(tuple(sorted(d.items()))) or problem.verify(d, dict(s.limits)) for d in seeds)
            if v.complete]
    for L in sorted(clearances, reverse=True):
        lim = dict(s.limits)
        for d in dofs:
            lim[d] = float(L)
        cur = first
        if pool:
            excess = lambda v: max(v.max_displacement[d] / lim[d] - 1.0 for d in lim)  # noqa: E731
            ok = [v for v in pool if excess(v) <= s.feasibility_tol]
            pick = min(ok, key=lambda v: v.max_total_force_N) if ok else min(pool, key=excess)
            cur = dict(pick.design)
        r = optimize(problem, start=cur, limits=lim, log=log)
        pool += [v for v in (r.start, r.verified) if v.complete and math.isfinite(v.max_total_force_N)]
        out.append({"clearance_m": float(L), "dofs": dofs, "success": r.success, "message": r.message,
                    "design": r.design, "max_total_force_N": r.verified.max_total_force_N,
                    "max_total_force_rpm": r.verified.max_total_force_rpm, "feasible": r.verified.feasible,
                    "max_displacement": r.verified.max_displacement, "evaluations": r.evaluations["total"],
                    "start": cur})
    return out
