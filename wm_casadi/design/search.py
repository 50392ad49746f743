"""Derivative-free searches around a design on the verified objective: :func:`polish`, :func:`perturbations`.

Polish: the exact friction model's max over speed is rippled (the AFT quantises
the stick/slip instants to the collocation points) and a speed grid adds its own
ripple, so the NLP may stop a few per cent short of the verified optimum. With
``polish = n`` a bounded Nelder-Mead on the verified objective (at most n full
continuations) starts from the NLP's design; it only replaces it by a design
that verifies better and feasible, and its evaluations are counted.
"""
from __future__ import annotations

import numpy as np

from .problem import DesignProblem
from .verification import Verification, _penalised


def polish(problem: DesignProblem, start: Verification, limits: dict, budget: int, log=None) -> tuple:
    """Bounded Nelder-Mead on the verified objective from ``start`` (at most ``budget`` verifications).

    The objective is the verified max F_total plus the baseline's penalty
    F_start (10 v + 100 incomplete), v the largest relative displacement excess.

    ``log`` (optional) is called with one line per verified design.

    Returns
    -------
    (list of Verification, int)
        Every design verified, and their number.
    """
    from scipy.optimize import minimize

    F0 = start.max_total_force_N
    found = []

    def obj(u):
        ver = problem.verify(problem.from_u(u), limits)
        found.append(ver)
        if log:
            log(f"    search {len(found)}: " + ", ".join(f"{k} = {v:.6g}" for k, v in ver.design.items())
                + f": max F_total {ver.max_total_force_N:.6g} N" + ("" if ver.case is None else f" ({ver.case})")
                + ("" if ver.feasible else " INFEASIBLE"))
        return _penalised(ver, limits, F0)

    u0 = problem.to_u(start.design)
    n = len(u0)
    simplex = [u0]
    for i in range(n):
        u = u0.copy()
        # 5 % of the box, inward from a bound
        u[i] += 0.05 if u[i] <= 0.5 else -0.05
        simplex.append(u)
    minimize(obj, u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * n,
             options={"maxfev": int(budget), "initial_simplex": np.array(simplex), "xatol": 1e-4,
                      "fatol": 1e-4 * max(F0, 1e-12)})
    return found, len(found)


def perturbations(problem: DesignProblem, design: dict, steps=(0.01, 0.03), limits: dict | None = None) -> list:
    """KKT sanity of a verified optimum: ``design`` moved by +-step of its box along each parameter.

    Moves that would leave the box are skipped (a parameter at a bound moves inward only).

    Returns
    -------
    list of Verification
        One per move, in the order step, parameter, sign.
    """
    u0 = problem.to_u(design)
    out = []
    for step in steps:
        for i in range(len(u0)):
            for sgn in (-1.0, 1.0):
                u = u0.copy()
                u[i] += sgn * step
                if 0.0 <= u[i] <= 1.0:
                    out.append(problem.verify(problem.from_u(u), limits))
    return out
