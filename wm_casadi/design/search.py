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


def kkt_multipliers(problem: DesignProblem, ver: Verification, limits: dict, active_tol: float = 2e-3) -> dict:
    """Multipliers of a verified design found without an NLP, from the KKT conditions there.

    The active peaks of the verified branch (F_total within ``active_tol`` of the worst case's
    max, displacements within it of their limit) are located between the continuation's points
    and their gradients taken by the envelope theorem and one adjoint solve
    (:class:`~wm_casadi.peaks.PeakTracker`); the weights w of the F_total peaks (sum 1), the
    limit multipliers and the active bounds' multipliers are then fitted by non-negative least
    squares to stationarity, sum_k w_k dF_k/dp + sum_j lam_j dD_j/dp - mu_lo + mu_hi = 0.

    Returns
    -------
    dict
        ``tracked`` (one entry per active peak: column, case, omega, rpm, value, active, multiplier
        and its unit, as the reduced NLP reports them), ``bound_sensitivity`` (free parameter ->
        d(optimal max F_total)/d(its active bound), N per unit; 0 where no bound is active),
        ``active`` (labels) and ``kkt_residual`` (norm of the fitted stationarity over that of the
        objective's gradient; large where the design is not a KKT point, e.g. a search stopped
        short of it).
    """
    from scipy.optimize import nnls

    from ..peaks import PeakTracker
    from .reduced import _track

    tr = PeakTracker(problem.hb, problem.fine)
    peaks = _track(problem, ver, limits, 0.02, {d: 0.98 for d in limits})
    names = [c["name"] for c in problem.cases]
    located = []
    for pk in peaks:
        p = problem.p_of(ver.design, pk.case)
        if tr.locate(pk, p):
            located.append((pk, p))
    top = max((pk.value for pk, _ in located if pk.column == "F_total"), default=float("nan"))
    act = [(pk, p) for pk, p in located
           if (pk.column == "F_total" and pk.value >= top * (1 - active_tol))
           or (pk.column != "F_total" and pk.value >= limits[pk.column[4:]] * (1 - active_tol))]
    u = problem.to_u(ver.design)
    n = len(u)
    lo_act = [i for i in range(n) if u[i] <= 1e-6]
    hi_act = [i for i in range(n) if u[i] >= 1 - 1e-6]
    grads = [tr.gradient(pk, p)[problem.idx] for pk, p in act]
    isF = [pk.column == "F_total" for pk, _ in act]
    if not any(isF):
        return {"tracked": [], "bound_sensitivity": {nm: 0.0 for nm in problem.free}, "active": [],
                "kkt_residual": float("nan")}
    # in the box coordinates u (each parameter over its bounds: gradients of comparable size);
    # columns: w_k (F peaks), lam_j (displacement peaks), mu_lo, mu_hi; rows: stationarity in u,
    # then sum w = 1, weighted so that the fit keeps it
    span = np.where(problem.hi > problem.lo, problem.hi - problem.lo, 1.0)
    G = [g * span for g in grads]
    cols = np.array(G + [-np.eye(n)[i] for i in lo_act] + [np.eye(n)[i] for i in hi_act]).T
    gF = max(float(np.max(np.abs(np.array([g for g, f in zip(G, isF) if f])))), 1e-300)
    wrow = np.array([1.0 if f else 0.0 for f in isF] + [0.0] * (len(lo_act) + len(hi_act)))
    z, _ = nnls(np.vstack([cols / gF, 1e3 * wrow]), np.append(np.zeros(n), 1e3))
    g_obj = sum(z[k] * G[k] for k in range(len(act)) if isF[k])
    resid = float(np.linalg.norm(cols @ z) / max(np.linalg.norm(g_obj), 1e-300))
    z_b = z[len(act):] / np.array([span[i] for i in lo_act + hi_act]) if lo_act + hi_act else z[len(act):]
    tracked = []
    for k, (pk, _) in enumerate(act):
        unit = "N" if pk.column == "F_total" else (
            "rad" if problem.model.dof_units[problem.model.dofs.index(pk.column[4:])] == "rad" else "m")
        tracked.append({**({} if pk.case is None else {"case": names[pk.case]}),
                        "column": pk.column, "omega": pk.omega, "rpm": pk.omega * 30 / np.pi, "value": pk.value,
                        "range_end": pk.end, "active": True,
                        # F_total rows: the peak's weight in the max; limit rows: d(opt)/d(limit)
                        "multiplier": float(z[k]) if pk.column == "F_total" else -float(z[k]),
                        "multiplier_unit": "-" if pk.column == "F_total" else f"N/{unit}"})
    sens = {nm: 0.0 for nm in problem.free}
    for j, i in enumerate(lo_act + hi_act):
        # raising an active lower bound raises the optimum, raising an upper one lowers it
        sens[problem.free[i]] = float(z_b[j]) if j < len(lo_act) else -float(z_b[j])
    return {"tracked": tracked, "bound_sensitivity": sens, "kkt_residual": resid,
            "active": [(f"[{t['case']}] " if "case" in t else "") + f"{t['column']} at {t['rpm']:.1f} rpm"
                       for t in tracked]}
