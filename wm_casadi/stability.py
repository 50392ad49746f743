"""Stability of harmonic-balance solutions by Hill's method, and bifurcations along a branch.

Hill's method
-------------
Perturb a periodic HB solution q*(t) by ``dq(t) = exp(lambda t) v(tau)`` with ``v``
2 pi-periodic and expanded in the same harmonics as ``q`` (coefficients V, same
layout and scaling as X). Then

    dq   = e^{lambda t} v
    dqd  = e^{lambda t} (lambda v + Omega v')
    dqdd = e^{lambda t} (lambda^2 v + 2 lambda Omega v' + Omega^2 v'')

and the Galerkin projection of the linearised per-sample residual gives the
quadratic eigenvalue problem

    (Delta0 + lambda Delta1 + lambda^2 Delta2) V = 0

with ``Delta0 = dR/dX`` (the HB Jacobian at fixed Omega), ``Delta1`` the projection
of ``dr/dqd`` on ``v`` plus ``2 Omega dr/dqdd`` on ``v'`` (the coupling through the
d/dtau operator) and ``Delta2`` the projection of ``dr/dqdd`` (minus the mass). All
three come from CasADi AD of one graph: the HB residual with two extra inputs
Y, Z entering as ``qd += Y E0``, ``qdd += 2 Omega Y E1 + Z E0``, differentiated at
Y = Z = 0 (``Delta1 = dR/dY``, ``Delta2 = dR/dZ``). The scaling of X (``x_scale``)
and R (``r_scale``) is a diagonal two-sided scaling of the pencil and leaves the
eigenvalues unchanged. The companion linearisation of size ``2 n_x`` is solved with
LAPACK (``Delta2`` is the projected mass, invertible; a generalised problem is used
if it is not).

The ``2 n_x`` eigenvalues approximate the Floquet exponents ``lambda_j + i k Omega``
(k = -H..H). Selection (``StabilitySettings.selection``):

* ``"symmetry"`` (default, Lazarus & Thomas 2010): the eigenvector of the copy
  ``lambda_j + i k Omega`` is the Floquet mode shifted by k harmonics; write it in
  complex exponentials ``sum_k c_k e^{i k tau}`` and keep the 2n eigenvalues whose
  weight centroid ``sum k |c_k|^2 / sum |c_k|^2`` is closest to 0 (the best
  resolved copy, least affected by the truncation at H);
* ``"imag"``: the 2n eigenvalues with the smallest ``|Im lambda|``.

A copy of an already selected exponent (same real part, imaginary parts differing
by a nonzero multiple of Omega: this happens for real negative multipliers, whose
copies ``a +- i Omega/2`` tie) is skipped. Floquet multipliers are ``exp(lambda T)``,
``T = 2 pi / Omega``; they do not depend on which copy is selected.

Classification: a point is ``stable`` if ``max Re(lambda) T <= tol`` (spectral radius
of the monodromy at most ``exp(tol)``; default ``tol = 1e-6``). Exponents with
``|lambda| T < zero_tol`` (a multiplier at +1 within ``zero_tol``) are *neutral*:
zero-stiffness directions (the gravity-free drum suspensions are mechanisms,
MODEL.md section 1) give such exponents; they are counted in ``n_neutral``, do not
make a point unstable unless their real part exceeds ``tol``, and are reported.

Jenkins elements
----------------
The element force on the collocation grid is the steady-state return map marched
over the period (MODEL.md section 3, :mod:`wm_casadi.jenkins`). Its Jacobian with
respect to the samples of the elongation (AD through the march: ``kd`` times the
elongation increment since the last slip while stuck, zero while slipping) is what
enters ``Delta0``; the element contributes nothing to ``Delta1`` and ``Delta2``. This
is the standard "AFT Jacobian" treatment of piecewise-smooth forces in Hill's
method: it treats the element as a periodic, memoryless-in-lambda stiffness
along the *periodic* orbit. It is exact at lambda = 0 (folds, the HB Jacobian
itself) but ignores the element's own state (the slider position) and the
saltation at stick/slip switches, so for friction models the exponents are
approximate; the time-domain monodromy in :mod:`wm_casadi.verify` includes them.
A never-slipping element carries ``kd (s - mean s)`` in the HB model, so its
AFT Jacobian has no stiffness for the mean harmonic.

Bifurcations
------------
Along a branch the number of exponents with ``Re(lambda) T > tol`` changes where
a multiplier leaves or enters the unit circle. Each change between consecutive
points is located by bisection on the secant between them: the solution at
fraction ``s`` solves ``R(X, Omega) = 0`` with ``d . (y - y_a) = s |d|^2`` (bordered
Newton, ``d = y_b - y_a`` in the continuation's scaled unknowns), the test is the
unstable count. It is classified by the crossing multiplier: a real one at +1 is a
``fold`` (limit point, or a branch point), a real one at -1 ``period-doubling``, a
complex pair ``neimark-sacker``. Continuation folds without a stability change are
listed too (``detected_by = "continuation"``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg

from .continuation import RPM, FrequencyResponse, newton
from .errors import ConfigError
from .hb import HarmonicBalance, basis
from .jenkins import jenkins_march_function

__all__ = ["StabilitySettings", "HillResult", "Bifurcation", "BranchStability", "HillStability",
           "hill_matrices", "hill_stability", "branch_stability", "floquet_exponents"]


@dataclass
class StabilitySettings:
    """How Floquet exponents are selected and points classified.

    Attributes
    ----------
    selection : str
        ``"symmetry"`` (eigenvector centroid, default) or ``"imag"`` (smallest |Im|).
    tol : float
        Stable if ``max Re(lambda) * T <= tol`` (dimensionless, > 0).
    zero_tol : float
        Exponents with ``|lambda| * T < zero_tol`` are counted as neutral (> 0).
    locate : bool
        Locate stability changes along a branch by bisection.
    locate_iters : int
        Bisection steps per change (the secant fraction is known to 2**-iters).
    """

    selection: str = "symmetry"
    tol: float = 1e-6
    zero_tol: float = 1e-6
    locate: bool = True
    locate_iters: int = 12

    def __post_init__(self):
        if self.selection not in ("symmetry", "imag"):
            raise ConfigError(f"stability.selection = {self.selection!r}: must be 'symmetry' or 'imag'")
        for k in ("tol", "zero_tol"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"stability.{k} = {v!r}: must be a finite number > 0")
        if not isinstance(self.locate_iters, int) or self.locate_iters < 1:
            raise ConfigError(f"stability.locate_iters = {self.locate_iters!r}: must be an integer >= 1")


@dataclass
class HillResult:
    """Floquet exponents of one HB point.

    Attributes
    ----------
    omega : float
        Speed, rad/s.
    exponents : np.ndarray of complex, shape (2 n_dof,)
        Selected Floquet exponents lambda, 1/s, sorted by decreasing real part.
    multipliers : np.ndarray of complex, shape (2 n_dof,)
        ``exp(lambda T)``, same order.
    centroid : np.ndarray, shape (2 n_dof,)
        Harmonic weight centroid of each selected eigenvector (0 = centred).
    stable : bool
        ``max Re(lambda) T <= tol``.
    growth : float
        ``max Re(lambda) T`` = log of the spectral radius of the monodromy matrix.
    n_unstable : int
        Exponents with ``Re(lambda) T > tol``.
    n_neutral : int
        Exponents with ``|lambda| T < zero_tol``.
    eigenvalues : np.ndarray of complex
        All ``2 n_x`` eigenvalues of the quadratic problem.
    success : bool
        Eigenvalues finite and 2 n_dof selected.
    message : str
        Explanation.
    """

    omega: float
    exponents: np.ndarray
    multipliers: np.ndarray
    centroid: np.ndarray
    stable: bool
    growth: float
    n_unstable: int
    n_neutral: int
    eigenvalues: np.ndarray
    success: bool = True
    message: str = ""


@dataclass
class Bifurcation:
    """A change of stability (or a fold) along a branch.

    Attributes
    ----------
    kind : str
        ``"fold"``, ``"period-doubling"`` or ``"neimark-sacker"``.
    index : int
        Index of the first branch point past it.
    fraction : float
        Position between points ``index - 1`` and ``index`` along the secant (0..1).
    omega, rpm : float
        Located speed, rad/s and rpm.
    multiplier : complex
        The crossing Floquet multiplier at the located point (|mu| ~ 1).
    n_unstable_before, n_unstable_after : int
        Unstable exponents on either side.
    detected_by : str
        ``"stability"`` (Hill's exponents, located by bisection) or ``"continuation"``
        (a turning point of the branch without a stability change).
    x : np.ndarray or None
        Scaled HB unknowns at the located point.
    """

    kind: str
    index: int
    fraction: float
    omega: float
    rpm: float
    multiplier: complex
    n_unstable_before: int
    n_unstable_after: int
    detected_by: str = "stability"
    x: np.ndarray | None = None

    def to_dict(self) -> dict:
        mu = complex(self.multiplier)
        return {"kind": self.kind, "index": int(self.index), "fraction": float(self.fraction),
                "omega": float(self.omega), "rpm": float(self.rpm),
                "multiplier": [mu.real, mu.imag], "multiplier_abs": abs(mu),
                "multiplier_angle_deg": math.degrees(math.atan2(mu.imag, mu.real)),
                "n_unstable_before": int(self.n_unstable_before),
                "n_unstable_after": int(self.n_unstable_after), "detected_by": self.detected_by}


@dataclass
class BranchStability:
    """Stability of every point of a branch.

    Attributes
    ----------
    stable : np.ndarray of int, shape (n_points,)
        1 stable, 0 unstable.
    growth : np.ndarray, shape (n_points,)
        ``max Re(lambda) T`` per point.
    n_unstable, n_neutral : np.ndarray of int
        Per point.
    exponents, multipliers : np.ndarray of complex, shape (n_points, 2 n_dof)
        Selected exponents and multipliers per point.
    bifurcations : list of Bifurcation
        In branch order.
    success : bool
        Every point analysed.
    message : str
        Explanation.
    time_points : float
        Seconds spent on the per-point analysis.
    time_locate : float
        Seconds spent locating bifurcations.
    settings : StabilitySettings
    """

    stable: np.ndarray
    growth: np.ndarray
    n_unstable: np.ndarray
    n_neutral: np.ndarray
    exponents: np.ndarray
    multipliers: np.ndarray
    bifurcations: list
    success: bool
    message: str
    time_points: float = 0.0
    time_locate: float = 0.0
    settings: StabilitySettings = field(default_factory=StabilitySettings)
    hysteretic: bool = False

    def summary(self) -> dict:
        """JSON-ready statistics (without the per-point arrays)."""
        n = len(self.stable)
        return {
            "method": "Hill (quadratic eigenvalue problem of the AD-linearised HB system)",
            "selection": self.settings.selection, "tol": self.settings.tol,
            "zero_tol": self.settings.zero_tol, "points": int(n),
            "unstable_points": int(n - int(np.sum(self.stable))),
            "points_with_neutral_exponents": int(np.sum(self.n_neutral > 0)),
            "success": bool(self.success), "message": self.message,
            "time_points_s": float(self.time_points), "time_locate_s": float(self.time_locate),
            **({"note": "Jenkins elements: exponents from the AFT Jacobian (no slider state, no "
                        "stick/slip saltation) are approximate and can misclassify points; check "
                        "with `wm-casadi verify` (time-domain monodromy)"} if self.hysteretic else {}),
        }


# ------------------------------------------------------------------------------ matrices
def _hill_function(hb: HarmonicBalance) -> ca.Function:
    """CasADi Function (X, Omega, p) -> (Delta0, Delta1, Delta2), built once per hb."""
    cache = hb.__dict__.get("_hill_fn")
    if cache is not None:
        return cache
    m = hb.model
    n_x, N = hb.n_x, hb.N
    x = ca.MX.sym("X", n_x)
    y = ca.MX.sym("Y", n_x)
    z = ca.MX.sym("Z", n_x)
    om = ca.MX.sym("Omega")
    p = ca.MX.sym("p", hb.n_p)
    tau = np.asarray(hb.tau, float)
    E0, E1, E2 = (ca.DM(E) for E in basis(hb.H, tau))
    Xm, Ym, Zm = hb.coefficient_matrix(x), hb.coefficient_matrix(y), hb.coefficient_matrix(z)
    Q = ca.mtimes(Xm, E0)
    Qd = om * ca.mtimes(Xm, E1) + ca.mtimes(Ym, E0)
    Qdd = om ** 2 * ca.mtimes(Xm, E2) + 2 * om * ca.mtimes(Ym, E1) + ca.mtimes(Zm, E0)
    if m.n_hyst:
        S, KD, MU = hb._hyst.map(N)(Q, p)
        wkey = None if hb.settings.quadrature == "uniform" else tuple(float(v) for v in hb.weights)
        march = jenkins_march_function(N, wkey)
        FH = ca.vertcat(*[ca.transpose(march(ca.transpose(S[i, :]), KD[i, 0], MU[i, 0]))
                          for i in range(m.n_hyst)])
    else:
        FH = ca.DM.zeros(0, N)
    Rs, _ = hb._sample.map(N)(Q, Qd, Qdd, ca.DM(tau).T, om, p, FH)
    R = ca.vec(ca.mtimes(Rs, ca.DM(hb._projection()))) / ca.DM(hb.r_scale)
    J = [ca.densify(ca.jacobian(R, v)) for v in (x, y, z)]
    f_full = ca.Function("hill_full", [x, om, p, y, z], J)
    zero = ca.DM.zeros(n_x)
    outs = f_full(x, om, p, zero, zero)
    f = ca.Function("hill_matrices", [x, om, p], outs, ["X", "Omega", "p"],
                    ["Delta0", "Delta1", "Delta2"])
    if hb.graph == "sx":
        f = f.expand()
    hb.__dict__["_hill_fn"] = f
    return f


def hill_matrices(hb: HarmonicBalance, x, omega: float, p=None):
    """(Delta0, Delta1, Delta2) of the quadratic eigenvalue problem at one HB point (scaled).

    Parameters
    ----------
    hb : HarmonicBalance
    x : array_like
        Scaled HB unknowns.
    omega : float
        Speed, rad/s.
    p : array_like, optional
        Parameters (``hb.model.param_values``).
    """
    p = hb.model.param_values if p is None else p
    f = _hill_function(hb)
    return tuple(np.asarray(v) for v in f(np.asarray(x, float), float(omega), np.asarray(p, float)))


def _centroids(hb: HarmonicBalance, V: np.ndarray) -> np.ndarray:
    """Harmonic weight centroid of each eigenvector column of V (n_x x m complex)."""
    n, nh = hb.n_dof, hb.n_harm
    m = V.shape[1]
    W = V.reshape((n, nh, m), order="F")
    off = 0
    num = np.zeros(m)
    den = np.zeros(m)
    if hb.settings.mean:
        den += np.sum(np.abs(W[:, 0, :]) ** 2, axis=0)
        off = 1
    for h in range(1, hb.H + 1):
        s = W[:, off + 2 * h - 2, :]
        c = W[:, off + 2 * h - 1, :]
        wp = np.sum(np.abs(c - 1j * s) ** 2, axis=0) / 4.0   # e^{+i h tau}
        wm = np.sum(np.abs(c + 1j * s) ** 2, axis=0) / 4.0   # e^{-i h tau}
        num += h * (wp - wm)
        den += wp + wm
    return num / np.where(den > 0, den, 1.0)


def floquet_exponents(hb: HarmonicBalance, D0, D1, D2, omega: float,
                      settings: StabilitySettings | None = None):
    """Solve the quadratic eigenvalue problem and select 2 n_dof Floquet exponents.

    Returns
    -------
    (exponents, centroids, eigenvalues) : tuple of np.ndarray
    """
    s = settings or StabilitySettings()
    n_x = D0.shape[0]
    A = np.zeros((2 * n_x, 2 * n_x))
    A[:n_x, n_x:] = np.eye(n_x)
    ev = None
    scale = float(np.max(np.abs(D2))) if D2.size else 0.0
    try:
        S = np.linalg.solve(D2, np.hstack([D0, D1]))
        if np.all(np.isfinite(S)):
            A[n_x:, :n_x] = -S[:, :n_x]
            A[n_x:, n_x:] = -S[:, n_x:]
            ev, vec = np.linalg.eig(A)
    except np.linalg.LinAlgError:
        pass
    if ev is None or scale == 0.0:
        # singular projected mass: generalised problem of the companion pencil
        A[n_x:, :n_x] = -D0
        A[n_x:, n_x:] = -D1
        B = np.eye(2 * n_x)
        B[n_x:, n_x:] = D2
        ev, vec = scipy.linalg.eig(A, B)
    ok = np.isfinite(ev)
    ev, vec = ev[ok], vec[:n_x, ok]
    cen = _centroids(hb, vec)
    key = np.abs(cen) if s.selection == "symmetry" else np.abs(ev.imag)
    order = np.lexsort((np.abs(ev.imag), key))
    want = 2 * hb.n_dof
    chosen = []
    tol_re = 1e-6 * max(omega, 1e-300)
    for j in order:
        if len(chosen) == want:
            break
        lam = ev[j]
        dup = False
        for i in chosen:
            d = lam - ev[i]
            k = round(d.imag / omega)
            if k != 0 and abs(d.real) <= tol_re and abs(d.imag - k * omega) <= tol_re:
                dup = True
                break
        if not dup:
            chosen.append(j)
    chosen = np.array(chosen, int)
    sel = ev[chosen]
    order = np.argsort(-sel.real, kind="stable")
    return sel[order], cen[chosen][order], ev


class HillStability:
    """Hill's method for one HarmonicBalance (the CasADi Function is built once and cached).

    Parameters
    ----------
    hb : HarmonicBalance
    settings : StabilitySettings, optional
    """

    def __init__(self, hb: HarmonicBalance, settings: StabilitySettings | None = None):
        self.hb = hb
        self.settings = settings or StabilitySettings()
        self.f = _hill_function(hb)

    def analyse(self, x, omega: float, p=None) -> HillResult:
        """Floquet exponents and stability of the HB solution ``x`` at speed ``omega`` (rad/s)."""
        hb, s = self.hb, self.settings
        p = hb.model.param_values if p is None else p
        D0, D1, D2 = (np.asarray(v) for v in self.f(np.asarray(x, float), float(omega), np.asarray(p, float)))
        T = 2.0 * math.pi / omega
        lam, cen, ev = floquet_exponents(hb, D0, D1, D2, omega, s)
        mu = np.exp(lam * T)
        ok = len(lam) == 2 * hb.n_dof and bool(np.all(np.isfinite(lam)))
        growth = float(np.max(lam.real) * T) if len(lam) else math.nan
        n_un = int(np.sum(lam.real * T > s.tol))
        n_neu = int(np.sum(np.abs(lam) * T < s.zero_tol))
        msg = "" if ok else f"selected {len(lam)} of {2 * hb.n_dof} exponents"
        return HillResult(omega=float(omega), exponents=lam, multipliers=mu, centroid=cen,
                          stable=bool(ok and growth <= s.tol), growth=growth, n_unstable=n_un,
                          n_neutral=n_neu, eigenvalues=ev, success=ok, message=msg)

    __call__ = analyse


def hill_stability(hb: HarmonicBalance, x, omega: float, p=None,
                   settings: StabilitySettings | None = None) -> HillResult:
    """Floquet exponents of one HB point by Hill's method; see :class:`HillStability`."""
    return HillStability(hb, settings).analyse(x, omega, p)


# ---------------------------------------------------------------------------- branches
def _secant_solver(hb, p, oscale, ya, yb, tol):
    d = yb - ya
    dd = float(d @ d)

    def solve(frac, guess):
        target = frac * dd

        def G(y):
            R, Jx, Jo = hb.jacobian(y[:-1], y[-1] * oscale, p)
            return (np.append(R, d @ (y - ya) - target),
                    np.vstack([np.hstack([Jx, (Jo * oscale)[:, None]]), d[None, :]]))

        return newton(G, guess, tol=tol, max_iters=30, max_step=2.0 * math.sqrt(dd))

    return solve


def _classify(before: HillResult, after: HillResult, at: HillResult):
    """Kind and crossing multiplier of a change of the unstable count."""
    dn = abs(after.n_unstable - before.n_unstable)
    mu = at.multipliers
    # the crossing multiplier is the one closest to the unit circle at the located point
    j = int(np.argmin(np.abs(np.abs(mu) - 1.0))) if len(mu) else 0
    mc = complex(mu[j]) if len(mu) else complex("nan")
    lam = at.exponents[j] if len(mu) else complex("nan")
    T = 2 * math.pi / at.omega
    theta = abs(math.remainder(lam.imag * T, 2 * math.pi)) if np.isfinite(lam) else math.nan
    if dn >= 2 and 1e-3 < theta < math.pi - 1e-3:
        kind = "neimark-sacker"
    elif theta > math.pi / 2:
        kind = "period-doubling"
    else:
        kind = "fold"
    return kind, mc


def branch_stability(fr: FrequencyResponse, settings: StabilitySettings | None = None,
                     hill: HillStability | None = None) -> BranchStability:
    """Hill's stability of every point of a branch and its bifurcations.

    Parameters
    ----------
    fr : FrequencyResponse
        The branch (its ``hb``, ``p`` and continuation ``settings`` are used).
    settings : StabilitySettings, optional
    hill : HillStability, optional
        Reuse a built analyser.

    Returns
    -------
    BranchStability
    """
    s = settings or StabilitySettings()
    hb = fr.hb
    hill = hill or HillStability(hb, s)
    hill.settings = s
    n = len(fr)
    nd2 = 2 * hb.n_dof
    t0 = time.perf_counter()
    res = [hill.analyse(fr.x[i], fr.omega[i], fr.p) for i in range(n)]
    t1 = time.perf_counter()

    def pad(a):
        out = np.full(nd2, np.nan + 0j)
        out[:len(a)] = a[:nd2]
        return out

    lam = np.array([pad(r.exponents) for r in res]).reshape(n, nd2)
    mu = np.array([pad(r.multipliers) for r in res]).reshape(n, nd2)
    stable = np.array([int(r.stable) for r in res], int)
    n_un = np.array([r.n_unstable for r in res], int)
    bifs: list = []
    cs = fr.settings
    oscale = (cs.omega_scale or (cs.omega_max - cs.omega_min)) if cs is not None else 1.0
    tol = cs.tol if cs is not None else 1e-9
    for i in range(1, n):
        if n_un[i] == n_un[i - 1]:
            continue
        ya = np.append(fr.x[i - 1], fr.omega[i - 1] / oscale)
        yb = np.append(fr.x[i], fr.omega[i] / oscale)
        lo, hi = 0.0, 1.0
        r_lo, r_hi = res[i - 1], res[i]
        y_lo, y_hi = ya, yb
        if s.locate:
            solve = _secant_solver(hb, fr.p, oscale, ya, yb, tol)
            for _ in range(s.locate_iters):
                mid = 0.5 * (lo + hi)
                rc = solve(mid, y_lo + (mid - lo) / (hi - lo) * (y_hi - y_lo))
                if not rc.success:
                    break
                r_mid = hill.analyse(rc.x[:-1], rc.x[-1] * oscale, fr.p)
                if r_mid.n_unstable == r_lo.n_unstable:
                    lo, r_lo, y_lo = mid, r_mid, rc.x
                else:
                    hi, r_hi, y_hi = mid, r_mid, rc.x
        # the crossing multiplier's modulus is ~ linear in the fraction: interpolate |mu| = 1
        g_lo, g_hi = r_lo.growth, r_hi.growth
        at = r_hi if abs(g_hi) < abs(g_lo) else r_lo
        kind, mc = _classify(res[i - 1], res[i], at)
        frac = 0.5 * (lo + hi)
        y_at = 0.5 * (y_lo + y_hi)
        om = float(y_at[-1] * oscale)
        bifs.append(Bifurcation(kind=kind, index=i, fraction=frac, omega=om, rpm=om * RPM,
                                multiplier=mc, n_unstable_before=int(n_un[i - 1]),
                                n_unstable_after=int(n_un[i]), x=y_at[:-1].copy()))
    seen = {b.index for b in bifs if b.kind == "fold"}
    for f in fr.folds:
        if not any(abs(f.index - j) <= 1 for j in seen):
            bifs.append(Bifurcation(kind="fold", index=f.index, fraction=0.5, omega=f.omega, rpm=f.rpm,
                                    multiplier=complex(1.0, 0.0), n_unstable_before=int(n_un[f.index - 1]),
                                    n_unstable_after=int(n_un[min(f.index, n - 1)]),
                                    detected_by="continuation"))
    bifs.sort(key=lambda b: (b.index, b.fraction))
    t2 = time.perf_counter()
    failed = [i for i, r in enumerate(res) if not r.success]
    msg = "all points analysed" if not failed else f"{len(failed)} points: {res[failed[0]].message}"
    return BranchStability(stable=stable, growth=np.array([r.growth for r in res]), n_unstable=n_un,
                           n_neutral=np.array([r.n_neutral for r in res], int), exponents=lam,
                           multipliers=mu, bifurcations=bifs, success=not failed, message=msg,
                           time_points=t1 - t0, time_locate=t2 - t1, settings=s,
                           hysteretic=bool(hb.model.n_hyst))
