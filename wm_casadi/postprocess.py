"""Output quantities of harmonic-balance solutions (MODEL.md section 6).

- amplitude A(a) = max_tau |a(tau) - a0| with a0 the period mean,
- max |q_j(tau)| including the mean (what displacement limits apply to),
- force transmitted to the cabinet by component, the total
  F_tot = sqrt(sum_c A(F_c)^2) (the thesis's metric) and the peak resultant
  max_tau |F(tau)| (what the cabinet feels).

Signals are evaluated on a fine uniform phase grid (hysteretic forces are
re-marched there) and the maxima refined by a parabola through the three
samples around the largest one, so values do not depend on the collocation grid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .continuation import RPM, FrequencyResponse, solve_fixed


def refined_max(a: np.ndarray) -> np.ndarray:
    """Maximum of periodic samples along the last axis, refined by a parabola.

    Parameters
    ----------
    a : np.ndarray, shape (..., M)
        Uniform samples of a periodic function over one period.
    """
    a = np.asarray(a, float)
    j = np.argmax(a, axis=-1)
    ym = np.take_along_axis(a, ((j - 1) % a.shape[-1])[..., None], -1)[..., 0]
    y0 = np.take_along_axis(a, j[..., None], -1)[..., 0]
    yp = np.take_along_axis(a, ((j + 1) % a.shape[-1])[..., None], -1)[..., 0]
    den = ym - 2 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = np.where(den < 0, -(yp - ym) ** 2 / (8 * den), 0.0)
    # a kink (e.g. a friction force at its slip limit) is not a parabola: never refine past it
    corr = np.clip(corr, 0.0, np.maximum(np.abs(yp - y0), np.abs(ym - y0)))
    return y0 + corr


def amplitude(a: np.ndarray, mean: np.ndarray | None = None) -> np.ndarray:
    """A(a) = max |a - mean| over the last axis (mean of the samples if not given)."""
    a = np.asarray(a, float)
    m = a.mean(axis=-1) if mean is None else np.asarray(mean, float)
    return refined_max(np.abs(a - m[..., None]))


def response_table(fr: FrequencyResponse, fine_points: int = 512, columns=None) -> dict:
    """Per-point output columns of a frequency response.

    ``columns``: ``columns(xs, omegas, p, fine_points) -> dict`` in place of this module's
    sampling of the signal columns, with the same rows (e.g. half of them sampled in a second
    process, :meth:`wm_casadi.worker.RunWorker.split_columns`).

    Returns
    -------
    dict of str -> np.ndarray
        ``omega`` (rad/s), ``rpm``, per DOF ``mean_<d>``, ``amp_<d>``,
        ``max_<d>`` (m or rad); for models with cabinet forces ``F_<c>``
        amplitudes, ``F_total`` and ``F_peak`` (N); ``residual``, ``newton_iters``,
        ``segment`` (continuation segment; a new one starts after every gap).
    """
    hb = fr.hb
    m = hb.model
    n = len(fr)
    cols = {"omega": fr.omega.copy(), "rpm": fr.omega * RPM}
    if n == 0:
        for d in m.dofs:
            cols[f"mean_{d}"] = cols[f"amp_{d}"] = cols[f"max_{d}"] = np.zeros(0)
        for c in m.force_components:
            cols[c] = np.zeros(0)
        if m.n_force:
            cols["F_total"] = cols["F_peak"] = np.zeros(0)
        cols["residual"] = np.zeros(0)
        cols["newton_iters"] = np.zeros(0, int)
        cols["segment"] = np.zeros(0, int)
        return cols
    if columns is None:
        cols.update(output_columns(hb, fine_points, fr.x, fr.omega, fr.p))
    else:
        cols.update(columns(fr.x, fr.omega, fr.p, fine_points))
    cols["residual"] = fr.residual.copy()
    cols["newton_iters"] = fr.newton_iters.copy()
    cols["segment"] = (np.zeros(n, int) if fr.segment is None or len(fr.segment) != n
                       else fr.segment.copy())
    return cols


#: points per output-sampler call (the table's rows are evaluated in chunks of this many)
ROWS_PER_CALL = 32


def output_columns(hb, fine_points: int, xs, omegas, p) -> dict:
    """The signal columns of :func:`response_table` for solutions ``xs`` (n, n_x) at ``omegas`` (rad/s).

    The sampler runs on chunks of ``ROWS_PER_CALL`` points (or one point); each chunk's columns are
    reduced from its samples at once, so the samples of the whole branch are never held.

    Returns
    -------
    dict of str -> np.ndarray, shape (n,)
        ``mean_<d>``, ``amp_<d>``, ``max_<d>`` (m or rad) and for models with cabinet forces
        ``F_<c>``, ``F_total``, ``F_peak`` (N).
    """
    xs = np.atleast_2d(np.asarray(xs, float))
    om = np.atleast_1d(np.asarray(omegas, float))
    n, fine_points = len(om), int(fine_points)
    buf = _sampler_buffer(hb, fine_points, 1 if n == 1 else ROWS_PER_CALL)
    cols = {}
    for c0 in range(0, n, buf.L):
        c1 = min(n, c0 + buf.L)
        k = c1 - c0
        vq, vF, vFe = buf(xs[c0:c1].T, om[None, c0:c1], p)
        # C-ordered copies: numpy's pairwise sum (the period means) depends on the memory layout
        q, F, Fe = (np.ascontiguousarray(v.reshape(-1, buf.L, fine_points)[:, :k]) for v in (vq, vF, vFe))
        X0 = np.array([hb.coefficient_matrix(x)[:, 0] for x in xs[c0:c1]])  # (k, n_dof)
        for name, v in _signal_columns(hb.model, q, F, X0, Fe).items():
            cols.setdefault(name, np.empty(n))[c0:c1] = v
    return cols


def _sampler_buffer(hb, fine_points: int, size: int):
    """``hb.output_sampler`` mapped over ``size`` points, evaluated into reused numpy buffers
    (kept on ``hb``: no map is built per branch length and no CasADi matrix is converted)."""
    from .hb import MappedBuffered

    cache = hb.__dict__.setdefault("_sample_buffers", {})
    key = (fine_points, size)
    if key not in cache:
        cache[key] = MappedBuffered(hb.output_sampler(fine_points), size, [2])  # p: the same for every point
    return cache[key]


def _signal_columns(m, q: np.ndarray, F: np.ndarray, X0: np.ndarray, F_eff: np.ndarray | None = None) -> dict:
    """Displacement and force columns from samples q (n_dof, n, M), F (n_force, n, M), means X0 (n, n_dof).

    ``F_eff`` (same shape): the quadrature-equivalent force samples whose mean is the period
    mean (with located Jenkins transitions they differ from the values at the samples).
    Every maximum is taken by one :func:`refined_max` over the stacked signals (per signal the
    same operations as one call each, which cost more in numpy overhead than in arithmetic).
    """
    nd = m.n_dof
    sig = [np.abs(q - X0.T[:, :, None]), np.abs(q)]  # amplitudes about the mean, |q| with the mean
    if m.n_force:
        mean = (F if F_eff is None else F_eff).mean(axis=-1)
        sig += [np.abs(F - mean[..., None]), np.sqrt(np.sum(F ** 2, axis=0))[None]]
    top = refined_max(np.concatenate(sig))
    cols = {}
    for j, d in enumerate(m.dofs):
        cols[f"mean_{d}"] = X0[:, j]
        cols[f"amp_{d}"] = top[j]
        cols[f"max_{d}"] = top[nd + j]
    if m.n_force:
        amps = top[2 * nd:2 * nd + m.n_force]
        for j, c in enumerate(m.force_components):
            cols[c] = amps[j]
        cols["F_total"] = np.sqrt(np.sum(np.square(amps), axis=0))
        cols["F_peak"] = top[-1]
    return cols


def peaks(cols: dict, names) -> dict:
    """Global maximum of each column with the speed where it occurs."""
    out = {}
    for k in names:
        v = cols.get(k)
        if v is None or len(v) == 0:
            continue
        i = int(np.nanargmax(v))
        out[k] = {"value": float(v[i]), "omega": float(cols["omega"][i]), "rpm": float(cols["rpm"][i])}
    return out


def local_maxima(cols: dict, name: str, min_rel: float = 0.02) -> list:
    """Local maxima of a column along the branch (interior points), largest first."""
    v = np.asarray(cols[name], float)
    out = []
    for i in range(1, len(v) - 1):
        if v[i] >= v[i - 1] and v[i] > v[i + 1]:
            out.append({"value": float(v[i]), "omega": float(cols["omega"][i]), "rpm": float(cols["rpm"][i])})
    if len(v) >= 2 and v[-1] > v[-2]:
        out.append({"value": float(v[-1]), "omega": float(cols["omega"][-1]), "rpm": float(cols["rpm"][-1]),
                    "at_range_end": True})
    top = max((o["value"] for o in out), default=0.0)
    out = [o for o in out if o["value"] >= min_rel * top]
    return sorted(out, key=lambda o: -o["value"])


def point_columns(hb, x, omega: float, p, fine_points: int = 512) -> dict:
    """The output columns of :func:`response_table` for one solution ``x`` at ``omega`` (rad/s)."""
    cols = output_columns(hb, fine_points, np.asarray(x, float).ravel()[None, :], [float(omega)], p)
    return {k: float(v[0]) for k, v in cols.items()}


@dataclass
class RefinedPeak:
    """A local maximum of an output column located between continuation points.

    Attributes
    ----------
    column : str
        Column name (e.g. ``F_total``, ``max_x``).
    value : float
        Refined maximum (the column's unit).
    omega, rpm : float
        Where it occurs (rad/s, rpm).
    table_value : float
        The largest value at the continuation points around it.
    x : np.ndarray
        HB coefficients of the solution there (scaled, as in ``FrequencyResponse.x``).
    evaluations : int
        Newton iterations spent (one HB residual + Jacobian each).
    """

    column: str
    value: float
    omega: float
    rpm: float
    table_value: float
    x: np.ndarray
    evaluations: int


def refine_peaks(fr: FrequencyResponse, cols: dict, column: str, fine_points: int = 512,
                 count: int = 3, within: float = 0.05, xtol: float = 1e-5) -> list:
    """Maxima of ``column`` between continuation points, by a bounded scalar search in Omega.

    The continuation resolves a sharp peak (e.g. a stick/slip resonance) only to its
    step size; here each of the ``count`` largest interior local maxima within
    ``within`` (relative) of the column's maximum is searched on [Omega_(i-1), Omega_(i+1)]
    (Brent, relative tolerance ``xtol``), the HB equations re-solved at every trial
    speed from the branch interpolated there. Stretches where the branch turns (a fold)
    are skipped: there the peak is the continuation point itself.

    Returns
    -------
    list of RefinedPeak
        Largest first; empty when there is nothing to refine.
    """
    from scipy.optimize import minimize_scalar

    hb = fr.hb
    v = np.asarray(cols.get(column, ()), float)
    n = len(v)
    if n < 3:
        return []
    om = fr.omega
    top = float(np.nanmax(v))
    idx = [i for i in range(1, n - 1) if v[i] >= v[i - 1] and v[i] >= v[i + 1] and v[i] >= (1 - within) * top]
    idx = sorted(idx, key=lambda i: -v[i])[:count]
    out = []
    for i in idx:
        a, b, c = om[i - 1], om[i], om[i + 1]
        if not (a < b < c or a > b > c):
            continue
        lo, hi = min(a, c), max(a, c)
        order = [i - 1, i, i + 1] if a < c else [i + 1, i, i - 1]
        w_pts = om[order]
        x_pts = fr.x[order]
        evals = [0]
        best = {"value": v[i], "omega": b, "x": fr.x[i].copy()}

        def f(w):
            x0 = np.array([np.interp(w, w_pts, x_pts[:, k]) for k in range(x_pts.shape[1])])
            r = solve_fixed(hb, float(w), x0, fr.p)
            evals[0] += r.evaluations
            if not r.success:
                return np.inf
            val = point_columns(hb, r.x, float(w), fr.p, fine_points)[column]
            if val > best["value"]:
                best.update(value=val, omega=float(w), x=np.array(r.x, float))
            return -val

        minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": xtol * hi})
        out.append(RefinedPeak(column, float(best["value"]), float(best["omega"]), float(best["omega"] * RPM),
                               float(v[i]), best["x"], evals[0]))
    return sorted(out, key=lambda r: -r.value)


def crossings(omega, omega_c: float) -> list:
    """Where a branch (speeds ``omega``, rad/s) passes ``omega_c`` between two of its points:
    [(i, w)], the crossing at (1 - w) point i + w point i+1, 0 < w < 1."""
    a, b = np.asarray(omega[:-1], float) - omega_c, np.asarray(omega[1:], float) - omega_c
    return [(int(i), float(a[i] / (a[i] - b[i]))) for i in np.flatnonzero(a * b < 0.0)]


def range_max(fr: FrequencyResponse, cols: dict, column: str, omega_from: float | None = None,
              fine_points: int = 512) -> tuple:
    """Max of ``column`` along branch ``fr`` over the speeds >= ``omega_from`` (rad/s).

    Where the branch crosses ``omega_from`` (between two of its points) the HB equations are
    solved at that speed from the branch interpolated there and the column's value at the
    solution counts too (linear between the two points if Newton fails). ``omega_from``
    None: the max of the whole column. Returns (max, HB evaluations spent).
    """
    v = np.asarray(cols[column], float)
    if omega_from is None:
        return float(np.max(v)), 0
    om = fr.omega
    vals = list(v[om >= omega_from])
    evals = 0
    for i, w in crossings(om, omega_from):
        r = solve_fixed(fr.hb, float(omega_from), (1 - w) * fr.x[i] + w * fr.x[i + 1], fr.p)
        evals += r.evaluations
        vals.append(point_columns(fr.hb, r.x, float(omega_from), fr.p, fine_points)[column] if r.success
                    else (1 - w) * v[i] + w * v[i + 1])
    return (float(max(vals)) if vals else float("nan")), evals


@dataclass
class LocatedMaximum:
    """The maximum of an output column along the branch, located between continuation points.

    Attributes
    ----------
    column : str
        Column name (``F_total``, ``F_peak``, ``amp_<dof>``, ``max_<dof>``, ...).
    value : float
        The located maximum (the column's unit).
    omega, rpm : float
        Where it occurs (rad/s, rpm).
    table_value, table_omega : float
        The largest value among the branch points and its speed (rad/s).
    located : bool
        Whether a search between points was made (False: a branch with fewer than two
        points, or the largest value at a branch end that is also a range end).
    evaluations : int
        HB solves spent (each a few Newton iterations).
    """

    column: str
    value: float
    omega: float
    rpm: float
    table_value: float
    table_omega: float
    located: bool
    evaluations: int

    def to_dict(self) -> dict:
        return {"value": self.value, "omega": self.omega, "rpm": self.rpm, "table_value": self.table_value,
                "table_omega": self.table_omega, "located": self.located, "evaluations": self.evaluations}


#: secant fractions probed in each step beside the largest row (both ends, 1e-4 inside)
_PROBES = (1e-4, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0 - 1e-4)


class _Secant:
    """The branch between continuation points ``a`` and ``b``, solved at fractions of their secant.

    Every solution is kept with its output columns (all of them: the columns searched on this
    step share the solves). A solve starts from the piecewise-linear interpolation, in the
    fraction, of the solutions known on this secant (its two ends at first): the trial points of
    a scalar search close in on each other, and the neighbours' solutions are a far better start
    than the secant point, which is off the branch by its curvature (main job: 0-2 Broyden steps
    a solve instead of 3, the located maxima 0.74 -> 0.50 s).
    """

    def __init__(self, fr, a: int, b: int, oscale: float, tol: float, fine_points: int):
        from .stability import _secant_solver   # (stability imports this package's continuation)

        self.fr, self.oscale, self.fine_points = fr, oscale, fine_points
        self.ya = np.append(fr.x[a], fr.omega[a] / oscale)
        self.yb = np.append(fr.x[b], fr.omega[b] / oscale)
        self.solve = _secant_solver(fr.hb, fr.p, oscale, self.ya, self.yb, tol)
        self.fracs, self.ys = [0.0, 1.0], [self.ya, self.yb]   # the solutions known, by fraction
        self.jac = None
        self.values = {}
        self.solves = 0

    def columns(self, frac: float):
        """``(omega, columns)`` of the solution at secant fraction ``frac``, or None if none converged."""
        key = round(float(frac), 12)
        if key not in self.values:
            j = min(max(int(np.searchsorted(self.fracs, frac)), 1), len(self.fracs) - 1)
            f0, f1 = self.fracs[j - 1], self.fracs[j]
            guess = self.ys[j - 1] + (frac - f0) / (f1 - f0) * (self.ys[j] - self.ys[j - 1])
            # the bordered Jacobian of the last solve on this secant starts Newton (Broyden)
            rc = self.solve(frac, guess, self.jac)
            self.solves += 1
            if not rc.success:
                self.values[key] = None
            else:
                self.jac = rc.jac
                if f0 < frac < f1:
                    self.fracs.insert(j, float(frac))
                    self.ys.insert(j, np.array(rc.x, float))
                om = float(rc.x[-1] * self.oscale)
                self.values[key] = (om, point_columns(self.fr.hb, rc.x[:-1], om, self.fr.p, self.fine_points))
        return self.values[key]


def locate_maxima(fr: FrequencyResponse, cols: dict, names, fine_points: int = 512,
                  xtol: float = 1e-7) -> dict:
    """Maxima of output columns located between the continuation points around the largest one.

    The branch between points ``i-1``, ``i`` and ``i``, ``i+1`` (``i`` the largest value) is
    followed exactly: the HB solution at fraction ``s`` of the secant ``y_a -> y_b`` in the
    continuation's scaled unknowns (``R = 0`` and ``d . (y - y_a) = s |d|^2``, so also through a
    fold, where a search in the speed cannot go), sampled at the fractions ``_PROBES`` (shared by
    all columns) and, where a probe exceeds the largest row, refined by a bounded scalar search
    (Brent, tolerance ``xtol``) between the best probe's neighbours; a step whose probes all lie
    below the largest row has its maximum there. The located value therefore does not depend on
    where the continuation happened to put its points: two equivalent models report the same
    maximum.

    Parameters
    ----------
    fr : FrequencyResponse
        The branch ``cols`` was computed from (same points, same order).
    cols : dict
        Output columns (:func:`response_table`).
    names : iterable of str
        Columns to locate.
    fine_points : int
        Phase samples of the output quantities (as in the table).
    xtol : float
        Tolerance of the secant fraction.

    Returns
    -------
    dict of str -> LocatedMaximum
    """
    # (the columns are not smooth in the fraction, e.g. where the largest phase sample changes:
    # Brent's parabolic steps are rejected there and it takes 20-30 golden-section steps; started
    # from the probes' values instead of its own golden-section point it saved 3 % of the solves)
    from scipy.optimize import minimize_scalar

    n = len(fr)
    cs = fr.settings
    oscale = (cs.omega_scale or (cs.omega_max - cs.omega_min)) if cs is not None else 1.0
    tol = cs.tol if cs is not None else 1e-9
    seg = np.zeros(n, int) if fr.segment is None or len(fr.segment) != n else np.asarray(fr.segment)
    secants = {}
    out = {}
    for name in names:
        v = np.asarray(cols.get(name, ()), float)
        if len(v) == 0 or not np.any(np.isfinite(v)):
            continue
        i = int(np.nanargmax(v))
        best = LocatedMaximum(name, float(v[i]), float(fr.omega[i]), float(fr.omega[i] * RPM), float(v[i]),
                              float(fr.omega[i]), False, 0)
        for a, b in ((i - 1, i), (i, i + 1)):
            if a < 0 or b >= n or seg[a] != seg[b]:
                continue
            best.located = True
            if (a, b) not in secants:
                secants[(a, b)] = _Secant(fr, a, b, oscale, tol, int(fine_points))
            sec = secants[(a, b)]

            def value(frac, sec=sec):
                solves = sec.solves
                got = sec.columns(frac)
                best.evaluations += sec.solves - solves
                if got is None:
                    return np.inf
                om, pc = got
                if pc[name] > best.value:
                    best.value, best.omega, best.rpm = float(pc[name]), om, om * RPM
                return -pc[name]

            # probes along the step (solved once for every column): none above the largest row,
            # the step's maximum is that row; else the search brackets the best probe
            vals = [-value(f) for f in _PROBES]
            k = int(np.argmax(vals))
            if not vals[k] > v[i]:
                continue
            lo, hi = _PROBES[max(k - 1, 0)], _PROBES[min(k + 1, len(_PROBES) - 1)]
            minimize_scalar(value, bounds=(lo, hi), method="bounded", options={"xatol": xtol})
        out[name] = best
    return out
