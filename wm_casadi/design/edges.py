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

IPOPT then slides along the cut; where the edge curves away from the cut the next step crosses
it a little further on, nearly along it, and the sideways searches find nothing. The trial is
then projected back onto the edge along the earlier cut's normal (a point of the edge where
IPOPT went, often the better design), and the tangents still missing are secants to the earlier
points of the same jump (:func:`merged`), so that the new cut follows the edge instead of
standing across it.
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
        Kept-side edge points (the first along the step, the others along shifted segments, then
        any taken over from earlier edges of the same jump by :func:`merged`).
    verification : Verification
        The kept-side end's verification (a verified design on the edge).
    evaluations : int
        Verifications spent locating the edge.
    direction : ndarray or None
        Unit direction of the crossing step (from the kept side across).
    tangents_found : int
        Independent tangent directions that this edge's own sideways searches found (n - 1: all).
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
    direction: np.ndarray | None = None
    tangents_found: int = 0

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


def _tangents(origin, points, tol: float) -> np.ndarray:
    """Orthonormal rows spanning the directions from ``origin`` to ``points`` (rank-revealing)."""
    if not points:
        return np.zeros((0, len(origin)))
    # a clipped shift can repeat a direction: the rank decides, counting a direction only where the
    # points spread along it by more than their location error (``tol`` each)
    _, sv, vt = np.linalg.svd(np.array([p - origin for p in points]), full_matrices=False)
    return vt[sv > max(1e-6 * sv[0], 8 * tol)]


def _normal(guess, tangents) -> np.ndarray:
    """``guess`` made orthogonal to the rows of ``tangents``, unit length."""
    n = guess - tangents.T @ (tangents @ guess)
    return n / np.linalg.norm(n)


def same_jump_rpm(a: JumpEdge, kept_rpm: float, crossed_rpm: float, rel: float = 0.02) -> bool:
    """Whether edge ``a`` is the jump between peaks at ``kept_rpm`` (kept side) and ``crossed_rpm``."""
    return abs(np.log(a.kept_rpm / kept_rpm)) <= rel and abs(np.log(a.crossed_rpm / crossed_rpm)) <= rel


def same_jump(a: JumpEdge, b: JumpEdge, rel: float = 0.02) -> bool:
    """Whether two located edges are one jump: the same peak kept and the same peak across (rpm)."""
    return same_jump_rpm(a, b.kept_rpm, b.crossed_rpm, rel)


SECANT_REACH = 0.25  # farthest earlier edge point used for a secant (fraction of the box, max norm)
SEARCH_REACH = 0.32  # farthest a sideways search for an edge point goes along the step (fraction of the box)


def _secants(origin, own: list, older: list, tol: float):
    """The ``older`` points, nearest first, that add directions to those of ``own`` (from ``origin``).

    Returns (points taken, orthonormal tangent rows of ``own`` and them together), at most
    n - 1 directions; points nearer than 8 ``tol`` or farther than ``SECANT_REACH`` add nothing.
    """
    n = len(origin)
    tangents = _tangents(origin, own, tol)
    taken = []
    for p in sorted(older, key=lambda p: float(np.max(np.abs(p - origin)))):
        if len(tangents) >= n - 1:
            break
        dist = np.max(np.abs(p - origin))
        if dist <= 8 * tol or dist > SECANT_REACH:
            continue
        t = _tangents(origin, own + taken + [p], tol)
        if len(t) > len(tangents):
            taken.append(p)
            tangents = t
    return taken, tangents


def merged(edge: JumpEdge, older: list, tol: float) -> JumpEdge:
    """``edge`` with the tangents its own sideways searches missed taken from ``older`` edges of its jump.

    A sideways search fails where the crossing step runs nearly along the edge (IPOPT sliding along
    an earlier cut of the same jump, past where that cut still fits a curved edge): the cut would
    then be the plane normal to the step, nearly *across* the edge, and with the earlier cut it
    would make a wedge that stops IPOPT short of the best design along the edge (measured on the
    2D drum with gravity: 379.3 N against 374.6 N at the kd bound). The earlier edges' points are
    points of the same edge: the nearest ones that add a direction give the missing tangents
    (secants of the edge), and the most recent earlier normal, rather than the step, is the guess
    made orthogonal to them.

    Parameters
    ----------
    edge : JumpEdge
        Just located.
    older : list of JumpEdge
        Earlier edges, oldest first; only those of the same jump (:func:`same_jump`) are used.
    tol : float
        Bracket width of the location (fraction of the box): points nearer than that add nothing.

    Returns
    -------
    JumpEdge
        ``edge`` itself when its own search found every tangent or no earlier edge is of its jump,
        else a copy with the points taken over appended and the new normal.
    """
    n = len(edge.u)
    same = [e for e in older if same_jump(e, edge)]
    if edge.tangents_found >= n - 1 or not same:
        return edge
    own = list(edge.points)
    taken, tangents = _secants(edge.u, own[1:], [p for e in same for p in e.points], tol)
    if not taken:
        return edge
    into = -edge.direction if edge.direction is not None else edge.normal
    normal = None
    for guess in (same[-1].normal, into):
        cand = guess - tangents.T @ (tangents @ guess)
        if np.linalg.norm(cand) > 1e-3 and cand @ into > 0:
            # (the kept side is where the step came from: a normal pointing away from it is no cut of it)
            normal = cand / np.linalg.norm(cand)
            break
    if normal is None:
        return edge
    return JumpEdge(edge.u, normal, edge.kept_N, edge.crossed_N, edge.kept_rpm, edge.crossed_rpm, edge.width,
                    edge.verification, own + taken, edge.evaluations, edge.direction, edge.tangents_found)


def judging_case(problem, v_a, v_b):
    """The load case whose jump a bisection between ``v_a`` and ``v_b`` can follow alone (index or None).

    With load cases the verified max is the worst case's; where both ends have their max in the same
    case, the jump between them is that case's max jumping (a tongue of its branch detaching), and the
    other cases, continuous across it, need not be continued at the designs in between.
    """
    if not getattr(problem, "cases", None) or not v_a.cases or not v_b.cases or v_a.case is None or v_a.case != v_b.case:
        return None
    return problem.case_index(v_a.case)


def _verify(problem, u, limits, case):
    """``problem``'s verification of the normalised design ``u`` (of load case ``case`` alone if given)."""
    if case is None:
        return problem.verify(problem.from_u(u), limits)
    return problem.verify(problem.from_u(u), limits, case=case)


def _bisect(problem, limits, u_a, v_a, u_b, v_b, tol: float, case):
    """Halve [u_a, u_b] (max norm) down to ``tol``, keeping the jump between ``v_a``'s and ``v_b``'s sides.

    ``case`` (an index or None): continue that load case alone at the midpoints, the ends being
    that case's verifications. Returns ((u_a, v_a, u_b, v_b), count), the bracket None where a
    midpoint's continuation is incomplete.
    """
    count = 0
    while np.max(np.abs(u_b - u_a)) > tol:
        u_m = 0.5 * (u_a + u_b)
        v_m = _verify(problem, u_m, limits, case)
        count += 1
        if not v_m.complete:
            return None, count
        if _kept(v_m, v_a, v_b):
            u_a, v_a = u_m, v_m
        else:
            u_b, v_b = u_m, v_m
    return (u_a, v_a, u_b, v_b), count


def locate_jump(problem, limits, u_a, v_a, u_b, v_b, tol: float, jump_rel: float):
    """Bracket the place between designs ``u_a`` and ``u_b`` where the verified max jumps.

    With load cases whose jump is one case's (:func:`judging_case`) the midpoints continue that
    case alone; the bracket's ends are then verified in every case, and the bracket is kept only if
    they still lie on their sides (else the bisection is repeated with every case).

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
        ``count`` the verifications run (of one case or of all).
    """
    u_a, u_b = np.asarray(u_a, float), np.asarray(u_b, float)
    k = judging_case(problem, v_a, v_b)
    if k is None:
        found, count = _bisect(problem, limits, u_a, v_a, u_b, v_b, tol, None)
    else:
        found, count = _bisect(problem, limits, u_a, v_a.cases[k], u_b, v_b.cases[k], tol, k)
        if found is not None:
            ends = []
            for u, v, full in ((found[0], found[1], v_a), (found[2], found[3], v_b)):
                if v is full.cases[k]:
                    ends.append(full)  # an end that did not move: the caller's verification of every case
                else:
                    # verified in the other cases now, its own case's continuation taken over
                    ends.append(problem.verify(problem.from_u(u), limits))
                    count += 1
            if all(v.complete for v in ends) and _kept(ends[0], v_a, v_b) and not _kept(ends[1], v_a, v_b):
                found = (found[0], ends[0], found[2], ends[1])
            else:
                # another case's max or gap decides a side there: the bracket of the worst case is
                # not that one case's
                found, c2 = _bisect(problem, limits, u_a, v_a, u_b, v_b, tol, None)
                count += c2
    return _jump(found, jump_rel), count


def _jump(found, jump_rel: float):
    """The bracket ``found`` if its two maxima differ by more than ``jump_rel`` (relative), else None."""
    if found is None:
        return None
    Fa, Fb = found[1].max_total_force_N, found[3].max_total_force_N
    if abs(Fb - Fa) <= jump_rel * min(Fa, Fb) and not found[3].gap_near_max:
        # (an end whose max may lie in a gap is no verified value: the bracket ends where the
        # verification stops being trustworthy, which is a place to stay away from as well)
        return None
    return found


def _edge_point(problem, limits, u0, v0, direction, h, ka, kb, tol: float, jump_rel: float, steps: int = 6,
                reach: float = np.inf, case: int | None = None):
    """A point of the edge between ``ka``'s and ``kb``'s sides, searched from ``u0`` along ``direction``.

    Doubling steps from ``h`` (``steps`` at most, clipped to the box, none that would end further than
    ``reach`` from ``u0``), forwards from a kept-side start and backwards from a crossed-side one, until
    the side changes; then bisected (as :func:`locate_jump`). ``case`` (a load case index, see
    :func:`judging_case`): continue that case alone and judge the sides by it.

    Returns
    -------
    ((u, Verification) or None, int)
        The kept-side end of the bracket and its verification (of ``case`` alone where given; None if
        not found), and the verifications run.
    """
    count = 0
    ra, rb = (ka, kb) if case is None else (ka.cases[case], kb.cases[case])
    if v0 is None:
        v0 = _verify(problem, u0, limits, case)
        count += 1
    elif case is not None and v0.cases:
        v0 = v0.cases[case]
    if not v0.complete:
        return None, count
    kept = _kept(v0, ra, rb)
    got = None
    went = 0.0
    for _ in range(steps):
        if went + h > reach:
            break
        went += h
        u1 = np.clip(u0 + (h if kept else -h) * direction, 0.0, 1.0)
        if np.allclose(u1, u0):
            break
        v1 = _verify(problem, u1, limits, case)
        count += 1
        if not v1.complete:
            break
        if _kept(v1, ra, rb) != kept:
            got = (u0, v0, u1, v1) if kept else (u1, v1, u0, v0)
            break
        u0, v0, h = u1, v1, 2 * h
    if got is None:
        return None, count
    found, c2 = _bisect(problem, limits, *got, tol, case)
    found = _jump(found, jump_rel)
    return (None if found is None else (found[0], found[1])), count + c2


def locate_edge(problem, limits, u_a, v_a, u_b, v_b, tol: float = 1e-4, jump_rel: float = 0.02,
                offset: float = 0.02, log=None, earlier: list = ()):
    """The jump of the verified max between a design and a worse trial, as a :class:`JumpEdge`.

    The jump is bracketed along the step ``u_a -> u_b``; if the max jumps *down* crossing it
    (the trial is worse only further on), the far end of the bracket is a better verified design
    and is returned instead (as ``(None, verification)``). Otherwise the jump is found again along
    n - 1 lines parallel to the step, through the edge point shifted by ``offset`` (fraction of
    the box) in directions orthogonal to it and to each other (taken the other way where they leave
    the box), searched from the shifted point in doubling steps (clipped to the box) until the side
    changes; the normal of the plane through the edge points is the cut's; where a shifted
    search fails, the normal is the step direction orthogonalised against the tangents found.

    With ``earlier`` edges of the same jump (same peaks on the two sides) and a sideways search
    that failed, the trial ``u_b`` is also projected back onto the edge along the latest such
    edge's normal (a point of the edge where IPOPT went, and a candidate design), and the
    tangents still missing come from the earlier edges' points (:func:`merged`).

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
    better = ka
    # the designs searched for more edge points only tell a side: where one case's max jumps, that
    # case alone (the kept end and any design taken as a candidate are verified in every case)
    k = judging_case(problem, ka, kb)
    points = [ea]
    n = len(ea)
    half = max(offset, 8 * tol)
    same = [e for e in earlier if same_jump_rpm(e, ka.max_total_force_rpm, kb.max_total_force_rpm)]
    if same:
        # an edge of a jump cut before: IPOPT slid along that cut and crossed the edge where it
        # curves away, the step running nearly along it. The trial design projected back onto the
        # edge along that cut's normal is a point of the edge near where IPOPT went, and may be the
        # better design (from a short first step: the trial usually ends just across, and far from
        # the edge the kept side's peak has moved on, so that its speed no longer tells the side)
        p, c2 = _edge_point(problem, limits, np.asarray(u_b, float), v_b, -same[-1].normal, 4 * tol, ka, kb, tol,
                            jump_rel, steps=int(np.ceil(np.log2(0.1 / (4 * tol)))) + 1,  # out to ~0.1 of the box
                            case=k)
        count += c2
        if p is not None and np.max(np.abs(p[0] - ea)) > 8 * tol:
            points.append(p[0])
            if k is not None:
                # a candidate design: judged by every case
                p = (p[0], problem.verify(problem.from_u(p[0]), limits))
                count += 1
            if p[1].feasible and p[1].max_total_force_N < ka.max_total_force_N:
                better = p[1]
            log(f"    jump edge: the trial projected onto it verifies at {p[1].max_total_force_N:.4f} N")
    if same and len(_secants(ea, points[1:], [q for e in same for q in e.points], tol)[1]) >= n - 1:
        sideways = []  # the earlier points of the edge give the tangents: no sideways search
    else:
        # n - 1 sideways directions, orthonormal and orthogonal to the step
        sideways = list(np.linalg.qr(np.column_stack([d, np.eye(n)]))[0][:, 1:n].T)
    for j, w in enumerate(sideways):
        for sign in (1.0, -1.0):
            c = ea + sign * offset * w
            if c.min() >= 0.0 and c.max() <= 1.0:
                break
        else:
            c = np.clip(ea + offset * w, 0.0, 1.0)  # the edge at a corner of the box: as far as it allows
        # from the shifted point along the step (towards the other side) in doubling steps until the
        # side changes: the step can be nearly tangent to the edge, which then crosses the shifted
        # line far from the shifted point
        # (out to SEARCH_REACH: an edge that crosses the shifted line further away gives a secant
        # across the box, not the local tangent, and the designs out there are the expensive ones
        # to verify: measured on the 2D drum with gravity, 17 300 of 178 500 evaluations on two
        # designs 0.6 and 1.3 of the box away whose search found nothing)
        p, c2 = _edge_point(problem, limits, c, None, d, half, ka, kb, tol, jump_rel, reach=SEARCH_REACH, case=k)
        count += c2
        if p is None:
            log(f"    jump edge: not found along sideways shift {j + 1}")
        else:
            points.append(p[0])
    tangents = _tangents(ea, points[1:], tol)
    normal = _normal(-d, tangents)  # into the kept side
    edge = JumpEdge(ea, normal, ka.max_total_force_N, kb.max_total_force_N, ka.max_total_force_rpm,
                    kb.max_total_force_rpm, float(np.max(np.abs(eb - ea))), ka, points, count, d, len(tangents))
    edge = merged(edge, same, tol)
    log(f"    jump edge located ({count} verifications, {len(points)} points): {ka.max_total_force_N:.4f} N at "
        f"{ka.max_total_force_rpm:.1f} rpm on the kept side, {kb.max_total_force_N:.4f} N at "
        f"{kb.max_total_force_rpm:.1f} rpm across; design {problem.from_u(ea)}")
    return edge, better
