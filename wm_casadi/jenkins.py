"""The Jenkins element: a spring kd in series with a Coulomb slider of slip load muN.

Over a sampled period the force follows the return map (MODEL.md section 3)

    f_j = clip(f_{j-1} + kd (s_j - s_{j-1}), -muN, muN),

marched over the samples twice: the first pass settles the hysteresis, the
second is kept. The march starts from ``kd (s_0 - mean(s))`` so that an
element that never slips carries ``kd (s - mean(s))`` (the undetermined
slider offset is taken as zero). The march is written with ``fmin``/``fmax``
so it lives inside a CasADi graph and is differentiable by AD (the derivative
is the piecewise one: ``kd`` while stuck, zero while slipping).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np


def march(s, kd, muN, fmin, fmax, mean):
    """Steady-state Jenkins force samples of the slider displacements ``s`` (two sweeps of the return map).

    ``fmin``/``fmax`` are the clip operations (exact or smoothed), ``mean`` the period mean of ``s``.
    """
    n = len(s)
    f = fmin(fmax(kd * (s[0] - mean), -muN), muN)
    out = [None] * n
    for sweep in range(2):
        for j in range(n):
            if sweep or j:
                f = fmin(fmax(f + kd * (s[j] - s[j - 1]), -muN), muN)
            if sweep:
                out[j] = f
    return out


_march = march


def period_mean(s, n_points: int, weights):
    """Quadrature mean of the SX samples ``s`` (uniform if ``weights`` is None)."""
    if weights is None:
        return ca.sum1(s) / n_points
    w = np.asarray(weights, dtype=float)
    return ca.dot(ca.DM(w / w.sum()), s)


_period_mean = period_mean


@lru_cache(maxsize=64)
def jenkins_march_function(n_points: int, weights: tuple | None = None) -> ca.Function:
    """SX Function ``(s[N], kd, muN) -> f[N]``: steady-state Jenkins force samples.

    Parameters
    ----------
    n_points : int
        Number of samples N over one period (in time order; need not be uniform).
    weights : tuple of float, optional
        Quadrature weights of the samples for the period mean; uniform if None.
    """
    s = ca.SX.sym("s", n_points)
    kd = ca.SX.sym("kd")
    muN = ca.SX.sym("muN")
    mean = _period_mean(s, n_points, weights)
    start = kd * (s[0] - mean)
    F, _ = _sweeps(s, n_points, kd, muN, start)
    return ca.Function("jenkins_march", [s, kd, muN], [F[:, n_points - 1:].T],
                       ["s", "kd", "muN"], ["f"])


def _sweeps(s, n_points: int, kd, muN, start):
    """The return map's 2N - 1 steps after ``start`` (the settling sweep from sample 1, then the
    kept sweep from sample 0): (forces, saturation flags) as 1 x (2N - 1) rows.

    Built as a ``mapaccum`` of one step and expanded: the same SX operations in the same order
    as :func:`march` unrolled in Python (the same generated C code, so the same compiled
    libraries), built 4-5x faster (N = 512: 0.12 s -> 0.025 s, paid by every process of a run).
    """
    f, sj, sp, k, m = (ca.SX.sym(v) for v in ("f", "s_j", "s_prev", "kd", "muN"))
    pre = f + k * (sj - sp)
    step = ca.Function("jenkins_step", [f, sj, sp, k, m], [ca.fmin(ca.fmax(pre, -m), m), ca.fabs(pre) > m])
    jj = list(range(1, n_points)) + list(range(n_points))
    cur = ca.horzcat(*[s[j] for j in jj])
    prev = ca.horzcat(*[s[j - 1] for j in jj])
    F, flags = step.mapaccum("jenkins_sweeps", 2 * n_points - 1)(ca.fmin(ca.fmax(start, -muN), muN), cur, prev,
                                                                 kd, muN)
    return F, flags


@lru_cache(maxsize=64)
def jenkins_clip_function(n_points: int, weights: tuple | None = None) -> ca.Function:
    """SX Function ``(s[N], kd, muN) -> clipped[2N]``: 1 where the return map saturates.

    Entry t < N is step t of the settling pass (t = 0: the start value), entry
    N + j step j of the kept pass. With the march's derivative being
    ``kd (e_j - e_c)`` after the last saturation c (or ``kd (e_j - mean)`` if
    there was none), these flags give the exact Jacobian of the march cheaply.
    """
    s = ca.SX.sym("s", n_points)
    kd = ca.SX.sym("kd")
    muN = ca.SX.sym("muN")
    mean = _period_mean(s, n_points, weights)
    start = kd * (s[0] - mean)
    _, flags = _sweeps(s, n_points, kd, muN, start)
    return ca.Function("jenkins_clip", [s, kd, muN], [ca.vertcat(ca.fabs(start) > muN, flags.T)],
                       ["s", "kd", "muN"], ["clipped"])


def jenkins_force(s, kd: float, muN: float, weights=None) -> np.ndarray:
    """Steady-state Jenkins force over one sampled period.

    Parameters
    ----------
    s : array_like, shape (N,)
        Elongation samples over one period in time order, m.
    kd : float
        Stiffness of the spring in series with the slider, N/m (>= 0).
    muN : float
        Slip load of the slider, N (>= 0).
    weights : array_like, optional
        Quadrature weights of the samples, used for the period mean that fixes
        the offset of a never-slipping element; uniform if omitted.

    Returns
    -------
    np.ndarray, shape (N,)
        Force f (tension positive), N, from the second pass of the return map.

    Examples
    --------
    >>> import numpy as np
    >>> tau = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    >>> f = jenkins_force(0.1 * np.cos(tau), kd=1000.0, muN=50.0)
    >>> float(f.max())
    50.0
    """
    s = np.asarray(s, dtype=float).ravel()
    if kd < 0 or muN < 0:
        raise ValueError(f"kd = {kd}, muN = {muN}: both must be >= 0")
    mean = float(np.average(s, weights=weights))
    clip_lo = lambda a, b: np.minimum(a, b)  # noqa: E731
    clip_hi = lambda a, b: np.maximum(a, b)  # noqa: E731
    return np.array(_march(list(s), kd, muN, clip_lo, clip_hi, mean), dtype=float)


def jenkins_first_harmonic(A: float, kd: float, muN: float):
    """Single-harmonic describing function of the Jenkins element for s = A cos(tau).

    Returns
    -------
    (a1, b1) : tuple of float
        Cosine and sine Fourier coefficients of the force, N: f ~ a1 cos tau + b1 sin tau.
        Fully stuck (A <= muN/kd): (kd A, 0).
    """
    if kd == 0.0:
        return 0.0, 0.0
    if A <= muN / kd:
        return kd * A, 0.0
    beta = np.arccos(1.0 - 2.0 * muN / (kd * A))
    a1 = kd * A / np.pi * (beta - 0.5 * np.sin(2 * beta))
    b1 = -4.0 * muN / np.pi * (1.0 - muN / (kd * A))
    return float(a1), float(b1)


def jenkins_energy_per_cycle(A: float, kd: float, muN: float) -> float:
    """Energy dissipated per cycle for s = A cos(tau), J: 4 muN (A - muN/kd), zero if stuck."""
    if kd == 0.0 or A <= muN / kd:
        return 0.0
    return 4.0 * muN * (A - muN / kd)


@dataclass(frozen=True)
class JenkinsDamper:
    """A Jenkins dry-friction damper.

    Attributes
    ----------
    kd : float
        Series stiffness, N/m.
    muN : float
        Slip load, N.
    """

    kd: float
    muN: float

    def force(self, s, weights=None) -> np.ndarray:
        """Steady-state force samples for sampled elongations over one period, N."""
        return jenkins_force(s, self.kd, self.muN, weights)

    def first_harmonic(self, A: float):
        """(a1, b1) for s = A cos(tau); see :func:`jenkins_first_harmonic`."""
        return jenkins_first_harmonic(A, self.kd, self.muN)

    @property
    def slip_amplitude(self) -> float:
        """Amplitude above which the element slips, m."""
        return self.muN / self.kd if self.kd > 0 else np.inf


def _hermite_extremum(s0, s1, M0, M1):
    """Value of the extremum of the cubic Hermite interpolant on one sample interval.

    ``s0, s1`` are the end values, ``M0, M1`` the end slopes times the interval length;
    the caller guarantees M0 M1 < 0 (one extremum inside). With p'(t) = a t^2 + b t + c
    on t in [0, 1], the root is taken in the cancellation-free form.
    """
    # outside a turn the caller discards the value, but AD still multiplies its partials by
    # zero: evaluate it on a valid turn (slopes +1, -1) there so that no partial is inf or NaN
    turn = M0 * M1 < 0
    M0 = ca.if_else(turn, M0, 1.0)
    M1 = ca.if_else(turn, M1, -1.0)
    a = 6 * s0 + 3 * M0 - 6 * s1 + 3 * M1
    b = -6 * s0 - 4 * M0 + 6 * s1 - 2 * M1
    c = M0
    # p'(0) p'(1) < 0: one simple root in (0, 1), so the discriminant is positive
    disc = ca.fmax(b * b - 4 * a * c, 0)
    sgn = ca.if_else(b >= 0, 1, -1)
    q = -0.5 * (b + sgn * ca.sqrt(disc))
    tiny = 1e-30
    q = ca.if_else(ca.fabs(q) > tiny, q, tiny)
    t1 = c / q
    a_safe = ca.if_else(ca.fabs(a) > tiny, a, tiny)
    t2 = q / a_safe
    t = ca.if_else(ca.logic_and(t1 >= 0, t1 <= 1), t1, t2)
    t = ca.fmin(ca.fmax(t, 0), 1)
    h00, h10, h01, h11 = hermite_basis(t)
    return h00 * s0 + h10 * M0 + h01 * s1 + h11 * M1, t


@lru_cache(maxsize=64)
def jenkins_located_march_function(n_points: int) -> ca.Function:
    """SX Function ``(s[N], m[N], kd, muN) -> (f[N], f_eff[N], trace[6N])`` with transitions located in the samples.

    The sampled return map puts every stick/slip transition on a sample, so the
    force, and the HB solution through it, move in steps of one sample as the
    unknowns or parameters change (a ripple of ~1 N per 0.5 rad/s in max F_total at
    64 points). Here, on uniform phases with the elongation ``s`` and its phase
    derivative ``m = ds/dtau`` at every sample:

    - a reversal (slip to stick) falls where the cubic Hermite interpolant of
      (s, m) has its extremum inside an interval; the step is the return map in
      two monotone pieces, s_j -> e_j -> s_(j+1), which is continuous in e_j and
      reduces to the plain step when the extremum reaches an end of the interval;
    - a slip onset (stick to slip) inside an interval j (|f_j| < muN, the
      stick predictor beyond muN) is located at the fraction theta where the
      linear predictor reaches the slip load; the force there has a corner that
      the trapezoidal rule through f_j, f_(j+1) misses by a triangle of height
      delta = (1 - theta)(+-muN - f_j), which ``f_eff`` adds to the two samples
      in proportion to its centroid (1 + theta)/3. The trapezoidal sum of
      ``f_eff`` (times any smooth weight) is then the integral of the located
      force to second order, and it is continuous with a continuous derivative
      when a transition crosses a sample.

    ``f`` are the force values at the samples (for output quantities), ``f_eff``
    the samples to balance (uniform trapezoidal quadrature only), ``trace`` the saturation
    pattern of the structured Jacobian (:func:`jenkins_located_jacobian`). The expansion of
    :func:`jenkins_located_march_loop` (the same operations: the same bits).
    """
    return jenkins_located_march_loop(n_points).expand()


@lru_cache(maxsize=64)
def jenkins_located_march_loop(n_points: int) -> ca.Function:
    """:func:`jenkins_located_march_function` as an MX Function of loops: the Hermite extrema of
    the N intervals as a map, the 2N - 1 steps of the return map as a ``mapaccum``.

    Generated as C (``wm_casadi.compiled``) it is a loop over a small step (N = 128: 24 us
    against 65 us for the straight-line code of the SX Function, which also compiles slower).
    """
    N = n_points
    h = 2 * np.pi / N
    # per interval i = j - 1 -> j, independent of the force: the reversal point e (the Hermite
    # extremum at a turn, else s_i)
    s0, s1, m0, m1 = (ca.SX.sym(k) for k in ("s0", "s1", "m0", "m1"))
    M0, M1 = h * m0, h * m1
    turn = M0 * M1 < 0
    e_h, t_h = _hermite_extremum(s0, s1, M0, M1)
    interval = ca.Function("jl_interval", [s0, s1, m0, m1],
                           [ca.if_else(turn, e_h, s0), turn, ca.if_else(turn, t_h, 0)])
    # one step of the return map in two monotone pieces, s_i -> e -> s_j, and the share of a
    # located slip onset's corner triangle for the samples i and j
    f, e, tr, kd, muN = (ca.SX.sym(k) for k in ("f", "e", "turn", "kd", "muN"))
    clip = lambda z: ca.fmin(ca.fmax(z, -muN), muN)  # noqa: E731
    pre = f + kd * (s1 - s0)
    z1 = f + kd * (e - s0)
    z2 = clip(z1) + kd * (s1 - e)
    sig = ca.if_else(pre >= 0, 1, -1)
    lim = sig * muN
    onset = ca.logic_and(ca.logic_not(tr), ca.fabs(pre) > muN)
    den = pre - f
    den = ca.if_else(ca.fabs(den) > 1e-30, den, 1e-30)
    theta = ca.fmin(ca.fmax((lim - f) / den, 0), 1)
    delta = ca.if_else(onset, (1 - theta) * (lim - f), 0)
    cen = (1 + theta) / 3
    step = ca.Function("jl_step", [f, s0, s1, e, tr, kd, muN],
                       [clip(z2), ca.fabs(z2) > muN, ca.fabs(z1) > muN, 0.5 * delta * (1 - cen), 0.5 * delta * cen])
    s, m = ca.MX.sym("s", N), ca.MX.sym("m", N)
    KD, MU = ca.MX.sym("kd"), ca.MX.sym("muN")
    ii = [(j - 1) % N for j in range(N)]
    si, sj = s[ii].T, s.T
    E, T, TS = interval.map(N)(si, sj, m[ii].T, m.T)
    # the interval of each step: a settling sweep from j = 1, then the kept sweep from j = 0
    jj = list(range(1, N)) + list(range(N))
    mean = ca.sum1(s) / N
    start = KD * (s[0] - mean)
    F, OUT, INN, CI, CJ = step.mapaccum("jl_steps", 2 * N - 1)(
        ca.fmin(ca.fmax(start, -MU), MU), si[:, jj], sj[:, jj], E[:, jj], T[:, jj], KD, MU)
    kept = F[:, N - 1:].T
    # sample j gets the onset share of its own step and that of step j + 1 (interval j -> j + 1)
    corr = CJ[:, N - 1:] + CI[:, N - 1:][:, list(range(1, N)) + [0]]
    trace = ca.vertcat(ca.fabs(start) > MU, OUT.T, ca.MX(1, 1), INN.T, T.T, TS.T)
    return ca.Function("jenkins_located_march", [s, m, KD, MU], [kept, kept + corr.T, trace],
                       ["s", "m", "kd", "muN"], ["f", "f_eff", "trace"])


def jenkins_located_jacobian(s, m, f, trace, kd: float, muN: float):
    """Exact derivative of ``f_eff`` of :func:`jenkins_located_march_function` from its saturation trace.

    Between saturations the force is +-muN + kd (s_j - r) with r the reference at the
    last saturation: s_c after a full (outer) clip, the interval's Hermite extremum
    e_c after a clip at a reversal, the period mean when there was none; a located
    slip onset adds the derivative of its triangle. Cost O(N) instead of the O(N^2)
    of AD through the march.

    Parameters
    ----------
    s, m, f : np.ndarray, shape (N,)
        Elongation samples (m), their phase derivative ds/dtau (m/rad), kept force samples (N).
    trace : np.ndarray, shape (6N,)
        The march's ``trace`` output.

    Returns
    -------
    Gs, Gm : scipy.sparse.csr_matrix, shape (N, N)
        d f_eff / d s and d f_eff / d m (mean part excluded).
    g_mean : np.ndarray, shape (N,)
        Coefficient of d mean(s) in each row.
    """
    G, g_mean = jenkins_located_jacobian_matrix(s, m, f, trace, kd, muN)
    N = len(s)
    return G[:, :N], G[:, N:], g_mean


def jenkins_located_jacobian_matrix(s, m, f, trace, kd, muN):
    """:func:`jenkins_located_jacobian` as one sparse matrix [d f_eff / d s, d f_eff / d m] and the
    mean coefficients, for one element or several at once.

    With 1-D ``s``, ``m``, ``f`` (N,), ``trace`` (6N,) and scalar ``kd``, ``muN``: G is (N, 2N) and
    ``g_mean`` (N,). With rows of ``n_e`` elements, (n_e, N), (n_e, 6N) and (n_e,) arrays: G is the
    block-diagonal (n_e N, 2 n_e N) matrix whose block e has rows e N + j and columns
    2 e N + [s_j, m_j], and ``g_mean`` is (n_e, N). Assembled from one list of entries (one sparse
    construction per call: at N = 128-256 the scipy overheads of composing the slip-onset
    correction as sparse products, or of one construction per element, cost more than the
    arithmetic).
    """
    import scipy.sparse as sp

    one = np.ndim(s) == 1
    s, m, f, trace = (np.atleast_2d(np.asarray(v, float)) for v in (s, m, f, trace))
    kd, muN = np.atleast_1d(np.asarray(kd, float)), np.atleast_1d(np.asarray(muN, float))
    ne, N = s.shape
    h = 2 * np.pi / N
    outer = trace[:, :2 * N] > 0.5
    inner = trace[:, 2 * N:4 * N] > 0.5
    turn = trace[:, 4 * N:5 * N] > 0.5
    t = trace[:, 5 * N:6 * N]
    h00, h10, h01, h11 = hermite_basis(t)
    code = np.where(outer, 2, np.where(inner, 1, 0))
    seq = np.arange(2 * N)
    L = np.maximum.accumulate(np.where(code > 0, seq, -1), axis=1)[:, N:]      # (ne, N)
    el = np.repeat(np.arange(ne), N).reshape(ne, N)
    j = np.broadcast_to(np.arange(N), (ne, N))
    row = el * N + j                                     # global row of (element, sample)
    base = 2 * N * el                                    # first column of the element's block
    prev = (np.arange(N) - 1) % N
    kdb = np.broadcast_to(kd[:, None], (ne, N))
    sat = code[:, N:] == 2
    Lc = np.where(L >= 0, np.take_along_axis(code, np.maximum(L, 0), axis=1), 0)
    Lj = L % N
    # D f_j as sparse entries (row, column in [s; m] of its element, value) and a mean coefficient
    rows, cols, vals = [], [], []
    free = ~sat
    rows.append(row[free]); cols.append(base[free] + j[free]); vals.append(kdb[free])
    g_mean = np.where(free & (L < 0), -kdb, 0.0)
    ref_s = free & (Lc == 2)
    rows.append(row[ref_s]); cols.append(base[ref_s] + Lj[ref_s]); vals.append(-kdb[ref_s])
    ref_e = free & (Lc == 1)
    c, ec = Lj[ref_e], el[ref_e]
    ce = prev[c]
    te = turn[ec, c]
    r, b, kr = row[ref_e], base[ref_e], kdb[ref_e]
    # e_c = s_(c-1) without a turn, the Hermite extremum (envelope: p'(t*) = 0) with one
    for cc, vv in ((ce, np.where(te, h00[ec, c], 1.0)), (N + ce, np.where(te, h * h10[ec, c], 0.0)),
                   (c, np.where(te, h01[ec, c], 0.0)), (N + c, np.where(te, h * h11[ec, c], 0.0))):
        rows.append(r); cols.append(b + cc); vals.append(-kr * vv)
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    # located slip onsets: interval prev -> j without a turn whose stick predictor passes muN
    pre = f[:, prev] + kdb * (s - s[:, prev])
    onset = (~turn) & (np.abs(pre) > muN[:, None])
    eo, jo = np.nonzero(onset)
    io = prev[jo]
    n_o = len(jo)
    if n_o:
        lim = np.where(pre[eo, jo] >= 0, muN[eo], -muN[eo])
        u = lim - f[eo, io]
        v = pre[eo, jo] - f[eo, io]
        v = np.where(np.abs(v) > 1e-300, v, 1e-300)
        th = u / v
        inside = (th > 0) & (th < 1)
        th = np.clip(th, 0.0, 1.0)
        # the triangle's sample shares alpha = delta (2 - th)/6, beta = delta (1 + th)/6 with
        # delta = (1 - th) u, th = u / v, u = lim - f_i, v = kd (s_j - s_i) give
        # d alpha, d beta = a * D f_i + b * kd (e_sj - e_si)
        a_al = np.where(inside, ((2 - th) * (2 * th - 1) + th * (1 - th)) / 6, 0.0)
        b_al = np.where(inside, th ** 2 * (3 - 2 * th) / 6, 0.0)
        a_be = np.where(inside, ((1 + th) * (2 * th - 1) - th * (1 - th)) / 6, 0.0)
        b_be = np.where(inside, 2 * th ** 3 / 6, 0.0)
        ri, rj, bo, ko = eo * N + io, eo * N + jo, 2 * N * eo, kd[eo]
        # a * D f_i: the entries of row i (the onsets' rows i are distinct) copied to rows i and j
        of_row = np.full(ne * N, -1)
        of_row[ri] = np.arange(n_o)
        sel = of_row[rows] >= 0
        k = of_row[rows[sel]]
        cs, vs = cols[sel], vals[sel]
        rows = np.concatenate([rows, ri[k], rj[k], ri, ri, rj, rj])
        cols = np.concatenate([cols, cs, cs, bo + jo, bo + io, bo + jo, bo + io])
        vals = np.concatenate([vals, a_al[k] * vs, a_be[k] * vs, ko * b_al, -ko * b_al, ko * b_be, -ko * b_be])
        gm_i = g_mean[eo, io]
        g_mean = g_mean + (np.bincount(ri, a_al * gm_i, ne * N) + np.bincount(rj, a_be * gm_i, ne * N)).reshape(ne, N)
    G = sp.csr_matrix((vals, (rows, cols)), shape=(ne * N, 2 * ne * N))  # duplicates are summed
    return (G, g_mean[0]) if one else (G, g_mean)


def hermite_basis(t):
    """The cubic Hermite basis ``h00, h10, h01, h11`` at the fractions ``t`` of a sample interval
    (the interval's extremum of :func:`jenkins_located_march_function`)."""
    return 2 * t ** 3 - 3 * t ** 2 + 1, t ** 3 - 2 * t ** 2 + t, -2 * t ** 3 + 3 * t ** 2, t ** 3 - t ** 2
