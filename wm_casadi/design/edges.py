"""Places where the verified max jumps, located between two designs and kept as linear cuts.

On friction drums with gravity a stick/slip tongue of the response can detach from the
branch as the design changes (an isola is born): the verified max F_total, a max over the
branch, then jumps. No smooth model of tracked peaks sees that place, so a gradient step
that crosses it is judged worse by the verification whatever its model predicted. The
best design then often lies *on* that place, reached from the side where the max is lower.

:func:`locate_jump` bisects the segment between a verified design and a worse trial design
on verified continuations until the jump is bracketed to ``tol`` of the box. Found again
along segments shifted sideways (:func:`locate_edge`), its points give the edge's local
tangent plane, and the edge enters the reduced NLP as a linear inequality
n . (u - u_edge) >= 0 in the normalised design u: IPOPT then slides along it to the best
design on the kept side, and reports its multiplier like any other constraint.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class JumpEdge:
    """The located place where the verified max jumps, as a linear cut in the normalised design.

    Attributes
    ----------
    u : ndarray
        Kept-side end of the bracket along the crossing step (normalised design, 0..1 in the box).
    normal : ndarray
        Unit normal pointing into the kept side (the side of the design the step started from).
    kept_N, crossed_N : float
        Verified max F_total at the two ends of that bracket (N): crossed_N > kept_N.
    kept_rpm, crossed_rpm : float
        Where the two maxima occur (rpm).
    width : float
        Bracket width along the step (fraction of the box).
    points : list of ndarray
        Kept-side edge points found (the first along the step, the others along shifted segments).
    verification : Verification
        The kept-side end's verification (a verified design on the edge).
    evaluations : int
        Verifications spent locating the edge.
    """

    u: np.ndarray
    normal: np.ndarray
    kept_N: float
    crossed_N: float
    kept_rpm: float
    crossed_rpm: float
    width: float
    verification: object
    points: list = field(default_factory=list)
    evaluations: int = 0

    def margin(self, u) -> float:
        """Distance of ``u`` from the cut into the kept side (fraction of the box; < 0: crossed)."""
        return float(self.normal @ (np.asarray(u, float) - self.u))


def _same_side(v, a, b) -> bool:
    """Whether verification ``v``'s max belongs with end ``a`` rather than end ``b``.

    The max on either side of a jump is usually a different peak (a tongue that has detached:
    the max moves to another resonance), told apart by where it occurs; when both ends have
    their max at the same speed, by its value.
    """
    wa, wb, w = a.max_total_force_rpm, b.max_total_force_rpm, v.max_total_force_rpm
    if abs(wa - wb) > 0.02 * max(wa, wb):
        return abs(np.log(w / wa)) <= abs(np.log(w / wb))
    Fa, Fb, F = a.max_total_force_N, b.max_total_force_N, v.max_total_force_N
    return abs(F - Fa) <= abs(F - Fb)


def _kept(v, a, b) -> bool:
    """Whether ``v`` is on the side of ``a``: its max is ``a``'s peak and is not hidden in a gap.

    A branch whose gap lies near its max (``Verification.gap_near_max``: the continuation could not
    pass the narrow neck of a tongue that is about to detach) may hide the other side's peak: it
    counts as across, so a kept end is always a fully verified design.
    """
    if v.gap_near_max:
        return False
    if b.gap_near_max:
        # the far end's max is no verified value to compare with: a design is on the kept side when
        # its max is the kept end's peak
        return abs(np.log(v.max_total_force_rpm / a.max_total_force_rpm)) <= 0.02
    return _same_side(v, a, b)


def locate_jump(problem, limits, u_a, v_a, u_b, v_b, tol: float, jump_rel: float):
    """Bracket the place between designs ``u_a`` and ``u_b`` where the verified max jumps.

    Parameters
    ----------
    problem : DesignProblem
    limits : dict
        DOF -> clearance, for the verifications.
    u_a, u_b : ndarray
        Normalised designs; ``v_a``, ``v_b`` their (complete) verifications.
    tol : float
        Bracket width to reach, fraction of the box (max norm).
    jump_rel : float
        A bracket whose two maxima differ by less than this fraction is no jump (the max moving
        smoothly from one peak to another, which the tracked peaks model).

    Returns
    -------
    (bracket, count)
        ``bracket`` = (u_a, v_a, u_b, v_b), the ends of the bracket with their verifications, or None
        when the verified max is continuous along the segment or a verification is incomplete;
        ``count`` the verifications run.
    """
    u_a, u_b = np.asarray(u_a, float), np.asarray(u_b, float)
    count = 0
    while np.max(np.abs(u_b - u_a)) > tol:
        u_m = 0.5 * (u_a + u_b)
        v_m = problem.verify(problem.from_u(u_m), limits)
        count += 1
        if not v_m.complete:
            return None, count
        if _kept(v_m, v_a, v_b):
            u_a, v_a = u_m, v_m
        else:
            u_b, v_b = u_m, v_m
    Fa, Fb = v_a.max_total_force_N, v_b.max_total_force_N
    if abs(Fb - Fa) <= jump_rel * min(Fa, Fb) and not v_b.gap_near_max:
        # (an end whose max may lie in a gap is no verified value: the bracket ends where the
        # verification stops being trustworthy, which is a place to stay away from as well)
        return None, count
    return (u_a, v_a, u_b, v_b), count


def locate_edge(problem, limits, u_a, v_a, u_b, v_b, tol: float = 1e-4, jump_rel: float = 0.02,
                offset: float = 0.02, log=None):
    """The jump of the verified max between a design and a worse trial, as a :class:`JumpEdge`.

    The jump is bracketed along the step ``u_a -> u_b``; if the max jumps *down* crossing it
    (the trial is worse only further on), the far end of the bracket is a better verified design
    and is returned instead (as ``(None, verification)``). Otherwise the jump is found again along
    n - 1 lines parallel to the step, through the edge point shifted by ``offset`` (fraction of
    the box) in directions orthogonal to it and to each other (taken the other way where they leave
    the box), searched from the shifted point in doubling steps (clipped to the box) until the side
    changes; the normal of the plane through the edge points is the cut's; where a shifted
    search fails, the normal is the step direction orthogonalised against the tangents found.

    Returns
    -------
    (JumpEdge or None, Verification or None)
        The edge (None if the max is continuous along the step) and the verified design found on
        the way that may be better than ``v_a`` (the edge's kept end, or the far end of a jump
        down; None if there is none): the caller judges it.
    """
    log = log or (lambda msg: None)
    found, count = locate_jump(problem, limits, u_a, v_a, u_b, v_b, tol, jump_rel)
    if found is None:
        return None, None
    ea, ka, eb, kb = found
    if kb.max_total_force_N < ka.max_total_force_N and not kb.gap_near_max:
        # the max drops crossing it: the far side is better near the edge
        return None, kb if kb.feasible else None
    if not ka.feasible:
        return None, None
    d = (eb - ea) / np.linalg.norm(eb - ea)
    points = [ea]
    n = len(ea)
    half = max(offset, 8 * tol)
    # n - 1 sideways directions, orthonormal and orthogonal to the step
    basis = np.linalg.qr(np.column_stack([d, np.eye(n)]))[0][:, 1:n]
    for j in range(n - 1):
        w = basis[:, j]
        for sign in (1.0, -1.0):
            c = ea + sign * offset * w
            if c.min() >= 0.0 and c.max() <= 1.0:
                break
        else:
            c = np.clip(ea + offset * w, 0.0, 1.0)  # the edge at a corner of the box: as far as it allows
        # from the shifted point along the step (towards the other side) in doubling steps until the
        # side changes: the step can be nearly tangent to the edge, which then crosses the shifted
        # line far from the shifted point
        v_c = problem.verify(problem.from_u(c), limits)
        count += 1
        if not v_c.complete:
            continue
        kept = _kept(v_c, ka, kb)
        u0, v0, h, got = c, v_c, half, None
        for _ in range(6):
            u1 = np.clip(u0 + (h if kept else -h) * d, 0.0, 1.0)
            if np.allclose(u1, u0):
                break
            v1 = problem.verify(problem.from_u(u1), limits)
            count += 1
            if not v1.complete:
                break
            if _kept(v1, ka, kb) != kept:
                got = (u0, v0, u1, v1) if kept else (u1, v1, u0, v0)
                break
            u0, v0, h = u1, v1, 2 * h
        if got is None:
            log(f"    jump edge: not found along sideways shift {j + 1}")
            continue
        lo, v_lo, hi, v_hi = got
        got, c2 = locate_jump(problem, limits, lo, v_lo, hi, v_hi, tol, jump_rel)
        count += c2
        if got is not None:
            points.append(got[0])
    normal = -d.copy()  # into the kept side
    if len(points) > 1:
        # the tangents found (a clipped shift can repeat a direction: the rank decides)
        _, sv, vt = np.linalg.svd(np.array([p - ea for p in points[1:]]), full_matrices=False)
        tangents = vt[sv > 1e-6 * max(sv[0], tol)]
        normal -= tangents.T @ (tangents @ normal)
        normal /= np.linalg.norm(normal)
    edge = JumpEdge(ea, normal, ka.max_total_force_N, kb.max_total_force_N, ka.max_total_force_rpm,
                    kb.max_total_force_rpm, float(np.max(np.abs(eb - ea))), ka, points, count)
    log(f"    jump edge located ({count} verifications, {len(points)} points): {ka.max_total_force_N:.4f} N at "
        f"{ka.max_total_force_rpm:.1f} rpm on the kept side, {kb.max_total_force_N:.4f} N at "
        f"{kb.max_total_force_rpm:.1f} rpm across; design {problem.from_u(ea)}")
    return edge, ka
