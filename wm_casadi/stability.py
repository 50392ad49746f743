"""Stability of harmonic-balance solutions, and bifurcations along a branch.

Two analysers: :class:`JenkinsMonodromy` (the default for models with Jenkins elements:
the monodromy matrix of the perturbation equations along the HB orbit with the element
forces as states, MODEL.md section 8; see its docstring) and :class:`HillStability`
(smooth models). :func:`branch_stability` labels every point ``stable`` / ``unstable`` /
``neutral`` (codes 1 / 0 / 2), samples long steps and locates every change.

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
d/dtau operator) and ``Delta2`` the projection of ``dr/dqdd`` (minus the mass): with
extra inputs Y, Z entering as ``qd += Y E0``, ``qdd += 2 Omega Y E1 + Z E0``,
``Delta1 = dR/dY`` and ``Delta2 = dR/dZ`` at Y = Z = 0. ``Delta0`` is the HB Jacobian;
``Delta1`` and ``Delta2`` are assembled by the chain rule from the per-sample AD
Jacobians ``dr/dqd``, ``dr/dqdd`` on the collocation grid (:class:`_HillMatrices`: no
whole-residual AD graph is built or expanded). The scaling of X (``x_scale``)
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
approximate (and can be wrong in both directions); :class:`JenkinsMonodromy` includes them
and is what ``method = "auto"`` uses for such models.
A never-slipping element carries ``kd (s - mean s)`` in the HB model, so its
AFT Jacobian has no stiffness for the mean harmonic.

Bifurcations
------------
Along a branch the number of exponents with ``Re(lambda) T > tol`` changes where
a multiplier leaves or enters the unit circle. Each change between consecutive
points (and of the label, e.g. stable to neutral) is located on the secant between them: the solution at
fraction ``s`` solves ``R(X, Omega) = 0`` with ``d . (y - y_a) = s |d|^2`` (bordered
Newton, ``d = y_b - y_a`` in the continuation's scaled unknowns), the test is the
label and unstable count; the bracket shrinks to ``2**-locate_iters`` of the step, by
regula falsi on the crossing multiplier's modulus where that varies smoothly and by
bisection elsewhere (:func:`_locate`). The points of a branch, its scan and every round
of the location are analysed in batches (``analyse_many``). It is classified by the crossing multiplier: a real one at +1 is a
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

from .compiled import compiled
from .continuation import RPM, FrequencyResponse, newton
from .errors import ConfigError
from .hb import Buffered, HarmonicBalance, MappedBuffered, basis
from .jenkins import jenkins_march_function

__all__ = ["StabilitySettings", "HillResult", "Bifurcation", "BranchStability", "HillStability",
           "hill_matrices", "hill_stability", "branch_stability", "floquet_exponents", "Switch",
           "FloquetResult", "JenkinsMonodromy", "make_analyser", "label_of", "LABEL_CODE"]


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
        Locate stability changes along a branch (bisection, or regula falsi where it pays).
    locate_iters : int or None
        The located change's bracket is at most 2**-iters of the step in the secant fraction
        (as after ``iters`` bisection steps); None:
        12 with Hill's method, 8 with the monodromy (a friction branch has many changes,
        and 2**-8 of a step is below 0.02 rpm at the scan spacing).
    scan : float
        Branch steps longer than ``scan`` times the speed are sampled at that relative
        spacing before stability changes are located (0 = off); not those between two
        fully stuck, neutral orbits above the range of parametric resonance
        (:func:`_no_parametric_resonance`).
    method : str
        ``"auto"`` (default: the Jenkins monodromy for models with Jenkins elements,
        Hill's method otherwise), ``"hill"`` or ``"monodromy"``.
    neutral_tol : float
        Monodromy method: a multiplier with ``| |mu| - 1 | <= neutral_tol`` is on the unit
        circle (neutral); unstable if ``|mu| > 1 + neutral_tol``. Well above the
        integration error (~1e-8), well below the 1e-3 at which a time-domain check
        can tell (> 0).
    step : float
        Monodromy method: Magnus step times the largest |eigenvalue| of the phase-domain
        state matrix (> 0; 0.2 keeps the multipliers to ~1e-9 on the oscillator, ~1e-5 on the
        main job); longer on orbits with every element stuck whose state matrix varies little
        (:meth:`JenkinsMonodromy._stuck_step_factor`).
    """

    selection: str = "symmetry"
    tol: float = 1e-6
    zero_tol: float = 1e-6
    locate: bool = True
    locate_iters: int | None = None
    scan: float = 0.02
    method: str = "auto"
    neutral_tol: float = 1e-4
    step: float = 0.2

    def __post_init__(self):
        if self.selection not in ("symmetry", "imag"):
            raise ConfigError(f"stability.selection = {self.selection!r}: must be 'symmetry' or 'imag'")
        for k in ("tol", "zero_tol"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"stability.{k} = {v!r}: must be a finite number > 0")
        if self.method not in ("auto", "hill", "monodromy"):
            raise ConfigError(f"stability.method = {self.method!r}: must be 'auto', 'hill' or 'monodromy'")
        if not (isinstance(self.scan, (int, float)) and math.isfinite(self.scan) and self.scan >= 0):
            raise ConfigError(f"stability.scan = {self.scan!r}: must be a finite number >= 0")
        for k in ("neutral_tol", "step"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"stability.{k} = {v!r}: must be a finite number > 0")
        if self.locate_iters is not None and (isinstance(self.locate_iters, bool) or
                                              not isinstance(self.locate_iters, int) or self.locate_iters < 1):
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

    @property
    def label(self) -> str:
        """``"stable"`` or ``"unstable"`` (Hill's method does not report neutral orbits)."""
        return "stable" if self.stable else "unstable"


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
        Per continuation point: 1 stable, 0 unstable, 2 neutral (:data:`LABEL_CODE`).
    growth : np.ndarray, shape (n_points,)
        ``max Re(lambda) T`` = log of the largest |multiplier| per point.
    n_unstable, n_neutral : np.ndarray of int
        Per point.
    exponents, multipliers : np.ndarray of complex, shape (n_points, m)
        Per point: Hill's selected exponents and multipliers (m = 2 n_dof) or the
        monodromy's (m = 2 n_dof + n_h).
    bifurcations : list of Bifurcation
        In branch order; ``index`` refers to ``response`` (the refined branch).
    success : bool
        Every point analysed.
    message : str
        Explanation.
    time_points : float
        Seconds spent on the per-point analysis.
    time_locate : float
        Seconds spent locating bifurcations.
    settings : StabilitySettings
    hysteretic : bool
        The model has Jenkins elements.
    method : str
        Class name of the analyser (``"JenkinsMonodromy"`` or ``"HillStability"``).
    response : FrequencyResponse
        The branch with the points inserted by the scan and the location of every
        stability change (``fr`` itself if none were).
    refined_stable, refined_growth : np.ndarray
        ``stable`` and ``growth`` of every point of ``response``.
    inserted : np.ndarray of bool
        Which points of ``response`` were inserted.
    scanned : int
        Points solved to sample long steps.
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
    method: str = "HillStability"
    response: FrequencyResponse | None = None
    refined_stable: np.ndarray | None = None
    refined_growth: np.ndarray | None = None
    inserted: np.ndarray | None = None
    scanned: int = 0

    def summary(self) -> dict:
        """JSON-ready statistics (without the per-point arrays)."""
        n = len(self.stable)
        st = self.settings
        codes = self.stable if self.refined_stable is None else self.refined_stable
        if self.method == "JenkinsMonodromy":
            method = {"method": "monodromy of the perturbation equations along the HB orbit, with the Jenkins "
                                "force perturbations as states and the stick/slip switches of the orbit "
                                "(MODEL.md section 8)",
                      "neutral_tol": st.neutral_tol, "step": st.step}
        else:
            method = {"method": "Hill (quadratic eigenvalue problem of the AD-linearised HB system)",
                      "selection": st.selection, "tol": st.tol, "zero_tol": st.zero_tol}
        return {
            **method,
            "stable_codes": {"1": "stable", "0": "unstable", "2": "neutral (multipliers on the unit circle "
                                                                "within neutral_tol, none outside)"},
            "continuation_points": int(n),
            "branch_points": int(len(codes)),
            "inserted_points": int(np.sum(self.inserted)) if self.inserted is not None else 0,
            "scanned_points": int(self.scanned),
            "stable_points": int(np.sum(codes == 1)), "unstable_points": int(np.sum(codes == 0)),
            "neutral_points": int(np.sum(codes == 2)),
            "points_with_neutral_exponents": int(np.sum(self.n_neutral > 0)),
            "success": bool(self.success), "message": self.message,
            "time_points_s": float(self.time_points), "time_locate_s": float(self.time_locate),
            **({"note": "Jenkins elements with Hill's method: exponents from the AFT Jacobian (no slider "
                        "state, no stick/slip saltation) are approximate and can misclassify points; use "
                        "stability.method = 'monodromy' (the default)"}
               if self.hysteretic and self.method != "JenkinsMonodromy" else {}),
        }


# ------------------------------------------------------------------------------ matrices
class _HillMatrices:
    """(X, Omega, p) -> (Delta0, Delta1, Delta2) as numpy arrays (scaled), built once per hb.

    ``Delta0`` is the HB Jacobian ``dR/dX`` at fixed Omega: :meth:`HarmonicBalance.jacobian`
    (built for the continuation anyway), except for Jenkins elements with located
    transitions, whose HB Jacobian is that of the located march: there Hill's method keeps
    the AFT Jacobian of the sampled march (module docstring), a CasADi Function of its own.
    ``Delta1`` and ``Delta2`` come by the chain rule from the per-sample Jacobians
    ``B = dr/dq'`` and ``C = dr/dq''`` on the collocation grid (the Jenkins forces enter
    neither):

        Delta1[h a, k b] = sum_j P[j, h] (B_j E0[k, j] + 2 Omega C_j E1[k, j])[a, b]
        Delta2[h a, k b] = sum_j P[j, h] C_j[a, b] E0[k, j]

    (``P`` the projection, ``E`` the basis rows in the layout of X), then scaled like X
    and R. This used to be one AD graph of the whole residual in (X, Y, Z) expanded to
    SX: at H = 25 / N = 204 (Duffing) the expansion alone was one uninterruptible
    CasADi call of 3 s, so a Ctrl-C waited for it, and each evaluation cost 25 ms.
    Here no CasADi call is longer than a small per-sample function's.
    """

    def __init__(self, hb: HarmonicBalance):
        m = hb.model
        n, N = hb.n_dof, hb.N
        self.hb = hb
        x, om, p = hb._sym
        tau = np.asarray(hb.tau, float)
        E0, E1, E2 = basis(hb.H, tau)
        Xm = hb.coefficient_matrix(x)
        Q, Qp, Qpp = (ca.mtimes(Xm, ca.DM(E)) for E in (E0, E1, E2))
        BC = [ca.jacobian(m.residual, m.qd), ca.jacobian(m.residual, m.qdd)]
        local = ca.Function("hill_local", m.sample_inputs(), [ca.densify(v) for v in BC], {"cse": True})
        reads_fh = bool(m.n_hyst) and any(ca.depends_on(v, m.fh) for v in BC)
        # the element forces as the residual sees them, only if dr/dq', dr/dq'' read them
        fh = hb._sig_mx["f_h_eff"] if reads_fh else ca.DM.zeros(m.n_hyst, N)
        B, C = local.map(N)(Q, om * Qp, om ** 2 * Qpp, ca.DM(tau).T, om, p, fh)
        f = ca.Function("hill_local_grid", [x, om, p], [B, C])
        if hb.graph == "sx" and not reads_fh:
            f = f.expand()   # a map of a small SX function: quick to expand
        self._buf = Buffered(f, [hb.n_x, 1, hb.n_p], [(n, n * N), (n, n * N)])
        rows = slice(0, None) if hb.settings.mean else slice(1, None)
        P = hb.projection()                                   # (N, n_harm)
        # Z[j, h nh + k] = P[j, h] E[k, j]: the j-sum as one BLAS product per matrix
        self._Z0, self._Z1 = ((P[:, :, None] * E[rows].T[:, None, :]).reshape(N, -1) for E in (E0, E1))
        self._scale = (1.0 / hb.r_scale)[:, None] * hb.x_scale[None, :]
        self._d0 = None
        if m.n_hyst and hb.settings.jenkins == "located":
            wkey = None if hb.settings.quadrature == "uniform" else tuple(float(v) for v in hb.weights)
            march = jenkins_march_function(N, wkey)
            sig = hb.signals(x, om, p, tau, march=march)
            R = ca.vec(ca.mtimes(sig["r"], ca.DM(hb.projection()))) / ca.DM(hb.r_scale)
            f0 = ca.Function("hill_delta0", [x, om, p], [ca.densify(ca.jacobian(R, x))])
            # expanding the whole residual's Jacobian is one long CasADi call (seconds at
            # large N n_x, during which a Ctrl-C waits): only for small graphs
            if hb.graph == "sx" and N * hb.n_x <= 4096:
                f0 = f0.expand()
            self._d0 = Buffered(f0, [hb.n_x, 1, hb.n_p], [(hb.n_x, hb.n_x)])

    def _assemble(self, M: np.ndarray) -> np.ndarray:
        """(n n, nh nh) local-pair-by-harmonic-pair matrix -> scaled (n_x, n_x) in the layout of X."""
        hb = self.hb
        n, nh = hb.n_dof, hb.n_harm
        return M.reshape(n, n, nh, nh).transpose(2, 0, 3, 1).reshape(nh * n, nh * n) * self._scale

    def __call__(self, x, omega: float, p):
        """(Delta0, Delta1, Delta2), new arrays, at scaled ``x``, speed ``omega`` (rad/s), parameters ``p``."""
        hb = self.hb
        n, N = hb.n_dof, hb.N
        x = np.asarray(x, float)
        omega = float(omega)
        p = np.asarray(p, float)
        if self._d0 is None:
            D0 = np.array(hb.jacobian(x, omega, p)[1])   # copy: the buffer is reused
        else:
            D0 = np.array(self._d0(x, omega, p)[0])
        B, C = self._buf(x, omega, p)
        # local pairs (a, b) as rows, samples j as columns: B_j[a, b] = B[a, b + n j]
        B = B.reshape(n, N, n).transpose(0, 2, 1).reshape(n * n, N)
        C = C.reshape(n, N, n).transpose(0, 2, 1).reshape(n * n, N)
        D1 = self._assemble(B @ self._Z0 + (2.0 * omega) * (C @ self._Z1))
        D2 = self._assemble(C @ self._Z0)
        return D0, D1, D2


def _hill_function(hb: HarmonicBalance) -> _HillMatrices:
    """The :class:`_HillMatrices` of ``hb``, built once and cached on it."""
    cache = hb.__dict__.get("_hill_fn")
    if cache is None:
        cache = hb.__dict__["_hill_fn"] = _HillMatrices(hb)
    return cache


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
    return _hill_function(hb)(x, omega, p)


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

    def analyse_many(self, xs, omegas, p=None) -> list:
        """:meth:`analyse` of each solution (a loop)."""
        return [self.analyse(x, om, p) for x, om in zip(xs, omegas)]

    def analyse(self, x, omega: float, p=None) -> HillResult:
        """Floquet exponents and stability of the HB solution ``x`` at speed ``omega`` (rad/s)."""
        hb, s = self.hb, self.settings
        p = hb.model.param_values if p is None else p
        D0, D1, D2 = self.f(x, omega, p)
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


# ------------------------------------------------------------------ Jenkins monodromy
@dataclass
class Switch:
    """A stick/slip transition of one Jenkins element along the HB orbit.

    Attributes
    ----------
    tau : float
        Phase of the transition in [0, 2 pi), rad.
    element : int
        Index of the hysteretic element.
    kind : str
        ``"slip+"``/``"slip-"`` (slip starts at f = +muN / -muN) or ``"stick"``.
    """

    tau: float
    element: int
    kind: str


@dataclass
class FloquetResult:
    """Floquet multipliers of one HB point from the monodromy of the perturbation equations.

    Attributes
    ----------
    omega : float
        Speed, rad/s.
    multipliers : np.ndarray of complex, shape (2 n_dof + n_h,)
        Eigenvalues of the monodromy matrix of (dq, dqd, df), sorted by decreasing modulus.
        An element slipping at tau = 0 contributes an exact zero (its force perturbation
        is erased there).
    exponents : np.ndarray of complex
        ``log(mu) / T`` (1/s), same order; ``-inf`` for a zero multiplier.
    label : str
        ``"stable"`` (every ``|mu| < 1 - neutral_tol``), ``"neutral"`` (none outside
        ``1 + neutral_tol``, at least one on the unit circle within ``neutral_tol``) or
        ``"unstable"``.
    stable : bool
        ``label != "unstable"`` (Lyapunov stable: neutral orbits do not grow).
    growth : float
        ``log max |mu|`` (dimensionless; = max Re(lambda) T).
    n_unstable : int
        Multipliers with ``|mu| > 1 + neutral_tol``.
    n_neutral : int
        Multipliers with ``| |mu| - 1 | <= neutral_tol``.
    matrix : np.ndarray
        The monodromy matrix (physical units: m, m/s, N).
    switches : list of Switch
        Stick/slip transitions over the period, in phase order.
    never_slipping : np.ndarray of bool, shape (n_h,)
        Elements stuck over the whole period (each leaves a free offset: a multiplier 1).
    steps : int
        Integration steps over the period.
    success : bool
    message : str
    slip_margin : np.ndarray, shape (n_h,), optional
        Per element, ``kd (max s - min s) / (2 muN) - 1`` over the collocation samples of the
        elongation (dimensionless): a stuck element's force range against the slip band,
        > 0 where the sampled return map slips. Continuous in the speed where the element
        starts or stops slipping (the multipliers jump there: a never-slipping element has
        one at exactly 1), so it places the location of such a change (:func:`_indicator`).
    frequency : float
        The largest ``|eigenvalue|`` of the phase-domain state matrix with every element
        stuck, over 16 phases (dimensionless: rad per rad of phase, i.e. the stiffest
        frozen-coefficient frequency of the stuck suspension over Omega); sets the
        integration step, and tells where a stuck suspension has no parametric resonance
        (:func:`_no_parametric_resonance`). NaN if not computed.
    """

    omega: float
    multipliers: np.ndarray
    exponents: np.ndarray
    label: str
    stable: bool
    growth: float
    n_unstable: int
    n_neutral: int
    matrix: np.ndarray
    switches: list
    never_slipping: np.ndarray
    steps: int
    success: bool = True
    message: str = ""
    slip_margin: np.ndarray | None = None
    frequency: float = math.nan


#: Taylor coefficients 1/k! of the degree-12 series, the Paterson-Stockmeyer blocks
#: sum_{i < 4} B^i / (4 j + i)! as rows of weights on (B, B^2, B^3) and on the identity
_PS_W = np.array([[1.0 / math.factorial(4 * j + i) for i in (1, 2, 3)] for j in range(3)])
_PS_I = np.array([1.0 / math.factorial(4 * j) for j in range(3)])
_PS_TOP = 1.0 / math.factorial(12)
#: matrices per chunk of :func:`_expm_taylor` (its temporaries ~1 MB, in cache)
_EXPM_CHUNK = 256


def _expm_taylor(A: np.ndarray) -> np.ndarray:
    """exp of a stack of small matrices (S, m, m) by scaling and squaring of a Taylor series.

    ``scipy.linalg.expm`` costs ~0.1 ms per 8 x 8 matrix; the steps here have a
    (balanced) norm around one, where the degree-12 series after scaling each matrix to a
    1-norm of at most 1/4 is exact to round-off (truncation below 3e-18). The series is
    evaluated by Paterson-Stockmeyer (B^2, B^3, B^4, the three blocks of powers below 4 as
    one BLAS product, then Horner in B^4: 5 matrix products instead of Horner's 11), each
    matrix is squared as often as its own norm needs (a count shared by the batch, set by
    its largest matrix, squared most of them 2-4 times too often), and the stack is done in
    chunks of ``_EXPM_CHUNK`` matrices, whose temporaries stay in cache. Same values as the
    plain Horner series to round-off (~1e-15 relative).
    """
    S, m = A.shape[0], A.shape[-1]
    out = np.empty_like(A)
    if not S:
        return out
    nrm = np.max(np.sum(np.abs(A), axis=-2), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.where(nrm > 0.25, np.ceil(np.log2(nrm / 0.25)), 0.0)
    sq = np.where(np.isfinite(sq), sq, 0.0).astype(int)
    L = min(S, _EXPM_CHUNK)
    P = np.empty((3, L, m, m))
    B4, tmp = np.empty((L, m, m)), np.empty((L, m, m))
    for c0 in range(0, S, L):
        c1 = min(S, c0 + L)
        n = c1 - c0
        k = sq[c0:c1]
        Pn, B4n = P[:, :n], B4[:n]
        np.multiply(A[c0:c1], np.ldexp(1.0, -k)[:, None, None], out=Pn[0])
        np.matmul(Pn[0], Pn[0], out=Pn[1])
        np.matmul(Pn[1], Pn[0], out=Pn[2])
        np.matmul(Pn[2], Pn[0], out=B4n)
        C = (_PS_W @ Pn.reshape(3, -1)).reshape(3, n, m, m)
        for j in range(3):
            C[j].reshape(n, m * m)[:, ::m + 1] += _PS_I[j]
        X, Y = C[2], tmp[:n]
        X += _PS_TOP * B4n
        for j in (1, 0):
            np.matmul(B4n, X, out=Y)
            Y += C[j]
            X, Y = Y, X
        for level in range(int(k.max())):
            sel = k > level
            if sel.all():
                np.matmul(X, X, out=Y)
                X, Y = Y, X
            else:
                X[sel] = X[sel] @ X[sel]
        out[c0:c1] = X
    return out


def _spectral_radius(A: np.ndarray, squarings: int = 10) -> np.ndarray:
    """``max`` over axis 1 of the spectral radii of a stack of matrices (P, k, m, m): the same
    numbers as ``np.max(np.abs(np.linalg.eigvals(A)), axis=(1, 2))``, with fewer eigenproblems.

    ``rho(M) <= ||M^(2^s)||_F^(2^-s)`` for every matrix; with ``s`` = 10 squarings (normalised
    every fourth: no overflow) the bound is within ~1 % of ``rho`` here. The eigenvalues are
    computed for the matrix of each row with the largest bound and then only for those whose
    bound reaches its radius (minus 1e-5 for round-off): every other one has a smaller
    radius. On the main job 2.6 of 16 phases instead of 16 (eigvals is ~12 us per 8 x 8
    matrix, the bound ~0.3 us).
    """
    P, k, m = A.shape[0], A.shape[1], A.shape[-1]
    M = A.reshape(P * k, m, m).copy()
    logb = np.zeros(P * k)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i in range(squarings):
            if i % 4 == 0:
                # entries at most 1 grow to at most m^15 in four squarings (4e13 for m = 8): no overflow
                sc = np.max(np.abs(M), axis=(1, 2))
                sc = np.where(sc > 0, sc, 1.0)
                M /= sc[:, None, None]
                logb += np.log(sc) / 2.0 ** i
            M = M @ M
        ub = np.exp(logb + np.log(np.sqrt(np.sum(M * M, axis=(1, 2)))) / 2.0 ** squarings).reshape(P, k)
    first = np.argmax(np.where(np.isfinite(ub), ub, np.inf), axis=1)
    rows = np.arange(P)
    flat = A.reshape(P * k, m, m)
    rho = np.max(np.abs(np.linalg.eigvals(flat[rows * k + first])), axis=1)
    need = ~(ub < rho[:, None] * (1.0 - 1e-5))          # a NaN bound: computed too
    need[rows, first] = False
    pi, ki = np.nonzero(need)
    if len(pi):
        r = np.max(np.abs(np.linalg.eigvals(flat[pi * k + ki])), axis=1)
        np.maximum.at(rho, pi, r)
    return rho


def _ordered_products(mats: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """M_{K-1} ... M_1 M_0 of each of the consecutive runs of ``counts`` matrices of a stack (S, m, m).

    Pairwise (log-depth) products, all runs advancing one level together: one batched
    product per level (a loop over the runs took ~7 per run); an odd run's last matrix is
    carried up (what its product with an identity padding gives, exactly). Returns
    (len(counts), m, m).
    """
    L = np.asarray(counts, int)
    if np.any(L < 1):
        raise ValueError("every run needs at least one matrix")
    if len(L) <= 8:
        # a few runs (the location's batches): the index bookkeeping of a joint level costs
        # more than a level of one run; the same pairs and carries, run by run
        out = np.empty((len(L),) + mats.shape[1:])
        for j, (o, c) in enumerate(zip(np.cumsum(L) - L, L)):
            run = mats[o:o + c]
            while len(run) > 1:
                prod = run[1::2] @ run[0:len(run) - 1:2]
                run = np.concatenate([prod, run[-1:]]) if len(run) % 2 else prod
            out[j] = run[0]
        return out
    while np.any(L > 1):
        off = np.cumsum(L) - L
        pairs = L // 2
        first = np.repeat(off, pairs) + 2 * (np.arange(int(pairs.sum())) - np.repeat(np.cumsum(pairs) - pairs, pairs))
        prod = mats[first + 1] @ mats[first]
        odd = L % 2 == 1
        nL = pairs + odd
        noff = np.cumsum(nL) - nL
        out = np.empty((int(nL.sum()),) + mats.shape[1:])
        out[np.repeat(noff, pairs) + (np.arange(len(first)) - np.repeat(np.cumsum(pairs) - pairs, pairs))] = prod
        out[(noff + pairs)[odd]] = mats[(off + L - 1)[odd]]
        mats, L = out, nL
    return mats


#: an all-stuck orbit whose state matrix varies by less than this (relative) over the period
#: integrates with longer steps, at most ``STUCK_MAX_FACTOR`` times (:meth:`JenkinsMonodromy._stuck_step_factor`)
STUCK_DELTA = 0.1
STUCK_MAX_FACTOR = 8.0


class JenkinsMonodromy:
    """Floquet multipliers of HB orbits of models with Jenkins elements (MODEL.md section 8).

    The state of the perturbation is ``z = (dq, dqd, df)`` with one force per element.
    Along the HB orbit ``q(tau)`` (the Fourier series, so also between collocation
    points) each element's force is the continuous-time play operator of its
    elongation ``s(q(tau))``: stick/slip instants are located on the orbit by root
    finding (slip starts where ``|f| = muN``, sticking where ``ds/dt`` changes sign),
    starting from the sampled return map. Between them the perturbation obeys

        M dqdd = dr/dq dq + dr/dqd dqd + dr/df df        (r: forces minus inertia)
        df/dt  = kd d(ds/dt)      while the element sticks,
        df     = 0                while it slips,

    and at a slip onset ``df`` is reset to zero (the saltation of the switch: the
    perturbed element reaches its limit earlier or later, after which its force is
    ``+-muN`` again); at a stick instant the force rate is continuous (``ds/dt = 0``),
    so nothing jumps and ``df`` grows from zero. The velocity and the acceleration are
    continuous at every switch (the force is), so ``dq, dqd`` do not jump. This is the
    exact linearisation of the Jenkins model about the HB orbit; its only errors are
    the HB orbit's own truncation and the integration error.

    The monodromy over one period is integrated in phase by the fourth-order Magnus
    method (two Gauss nodes per step, steps ending at every switch), each step's
    exponential by a Taylor series after a diagonal balancing of the state. The step
    is ``StabilitySettings.step / rho`` with ``rho`` the largest ``|eigenvalue|`` of the
    (all-stuck) phase-domain state matrix at 16 phases; up to 8 times longer on an orbit
    whose elements all stick throughout and whose state matrix varies little over the period
    (:meth:`_stuck_step_factor`).

    Parameters
    ----------
    hb : HarmonicBalance
        The discretisation whose solutions are analysed; its model must have
        constant ``kd`` and ``muN`` (independent of q).
    settings : StabilitySettings, optional
    """

    def __init__(self, hb: HarmonicBalance, settings: StabilitySettings | None = None):
        m = hb.model
        if not m.n_hyst:
            raise ConfigError(f"model {m.name!r} has no Jenkins elements: use Hill's method "
                              "(stability.method = 'hill')")
        if ca.depends_on(m.kd, m.q) or ca.depends_on(m.muN, m.q):
            raise ConfigError(f"model {m.name!r}: the Jenkins monodromy needs kd and muN independent of q")
        self.hb = hb
        self.settings = settings or StabilitySettings()
        self.n_dof, self.n_h = m.n_dof, m.n_hyst
        self.n_state = 2 * m.n_dof + m.n_hyst
        self._fn = self._functions(hb)

    @staticmethod
    def _functions(hb):
        cache = hb.__dict__.get("_monodromy_fn")
        if cache is not None:
            return cache
        m = hb.model
        q, qd, qdd = m.q, m.qd, m.qdd
        Js = ca.jacobian(m.s_h, q)
        sd = ca.mtimes(Js, qd)
        sdd = ca.mtimes(ca.jacobian(sd, q), qd) + ca.mtimes(Js, qdd)
        elem = ca.Function("jm_elem", [q, qd, m.p], [m.s_h, sd, m.kd, m.muN])
        # per phase: the elongations and their first two time derivatives (root finding of the
        # stick/slip instants, vectorised over phases)
        elem2 = compiled(ca.Function("jm_elem2", [q, qd, qdd, m.p],
                                     [ca.densify(v) for v in (m.s_h, sd, sdd, m.kd, m.muN)], {"cse": True}),
                         hb.settings.compile)
        lin_out = [ca.densify(-ca.jacobian(m.residual, qdd)), ca.densify(ca.jacobian(m.residual, q)),
                   ca.densify(ca.jacobian(m.residual, qd)), ca.densify(ca.jacobian(m.residual, m.fh)),
                   ca.densify(ca.jacobian(sd, q)), ca.densify(Js)]
        # with the element forces of the HB orbit's play operator substituted:
        # mode 0 stuck, f = f_ref + kd (s - s_ref); +-1 slipping, f = +-muN
        nh = m.n_hyst
        md, fr, sr = (ca.SX.sym(k, nh) for k in ("mode", "f_ref", "s_ref"))
        fh = ca.if_else(md == 0, fr + m.kd * (m.s_h - sr), md * m.muN)
        Mq, Aq, Av, Df, Gq, Gv = ca.substitute(lin_out, [m.fh], [fh])
        # the whole phase-domain state matrix d z / d tau of z = (dq, dqd, df): the rows
        # [0, I, 0] / Omega, the velocity rows M^-1 [dr/dq, dr/dqd, dr/df] / Omega (M solved
        # with per column: the 3D drum's moves with its rotations, and numpy's batched solve of
        # 6 x 6 systems cost more than the whole compiled function) and the force rows
        # kd [d(ds/dt)/dq, ds/dq] / Omega of the stuck elements (zero while slipping)
        n, nh = m.n_dof, m.n_hyst
        stuck = ca.if_else(md == 0, 1.0, 0.0)
        G = ca.mtimes(ca.diag(stuck * m.kd), ca.horzcat(Gq, Gv)) / m.omega
        A = ca.vertcat(ca.horzcat(ca.SX(n, n), ca.SX.eye(n) / m.omega, ca.SX(n, nh)),
                       ca.solve(Mq, ca.horzcat(Aq, Av, Df) / m.omega),
                       ca.horzcat(G, ca.SX(nh, nh)))
        # balanced by the similarity diag(1/d) A diag(d) of the orbit (d powers of 2: exact)
        d = ca.SX.sym("d", 2 * n + nh)
        A = ca.mtimes(ca.mtimes(ca.diag(1.0 / d), A), ca.diag(d))
        # transposed: the column-major output of L columns is the row-major (L, n_z, n_z) stack
        state = ca.Function("jm_state", [q, qd, qdd, m.tau, m.omega, m.p, md, fr, sr, d], [ca.densify(A.T)],
                            {"cse": True})
        # evaluated at every Magnus node of every orbit: 3D drum 36 -> 2 us a column compiled
        state = compiled(state, hb.settings.compile)
        cache = {"elem": elem, "elem2": elem2, "state": state, "maps": {}}
        hb.__dict__["_monodromy_fn"] = cache
        return cache

    # the inputs that are the same at every column (not mapped): p
    _REDUCED = {"elem2": (3,), "state": (5,), "march": ()}
    _CHUNK = 1024
    #: orbits analysed together by :meth:`analyse_many` (larger batches are split)
    _BATCH = 128

    def _buffered(self, name, L):
        """A zero-copy buffered map of Function ``name`` over ``L`` columns, rounded up to a power of 2
        (at most 11 maps per Function for ``_CHUNK`` = 1024; building one costs ~2.5 ms, more than
        the padding columns of the chunk it pads)."""
        L = max(1, int(L))
        Lb = 1 << (L - 1).bit_length()
        key = ("buffer", name, Lb)
        maps = self._fn["maps"]
        if key not in maps:
            maps[key] = MappedBuffered(self._fn[name], Lb, self._REDUCED[name])
        return maps[key]

    def _call(self, name, *args):
        """Function ``name`` at ``L`` columns: mapped inputs as (rows, L) arrays, reduced ones as values.

        Returns its outputs as (rows, cols * L) arrays (in chunks of ``_CHUNK`` columns through
        reused buffers)."""
        red = self._REDUCED[name]
        L = next(a.shape[1] for i, a in enumerate(args) if i not in red)
        outs = None
        for c0 in range(0, L, self._CHUNK):
            c1 = min(L, c0 + self._CHUNK)
            got = self._buffered(name, c1 - c0)(*[a if i in red else a[:, c0:c1] for i, a in enumerate(args)])
            Lb = got[0].shape[1] // (self._fn[name].size2_out(0))
            if outs is None:
                # every chunk written once into the full outputs (the buffers are reused)
                outs = [np.empty((g.shape[0], L * (g.shape[1] // Lb))) for g in got]
            for o, g in zip(outs, got):
                w = g.shape[1] // Lb
                o[:, c0 * w:c1 * w] = g[:, :(c1 - c0) * w]
        return outs

    # ---- orbit
    def _orbit(self, Xms, om, tau, pt=None):
        """q, dq/dt, d2q/dt2 (n_dof, L) of the HB orbits at phases ``tau`` (the Fourier series).

        ``pt`` (L,): which orbit (row of ``Xms`` (P, n_dof, 2H + 1), speed ``om[pt]``) each column
        is on; None: every orbit at every phase (columns point-major, L = P len(tau))."""
        t = np.atleast_1d(np.asarray(tau, float))
        h = np.arange(1, self.hb.H + 1, dtype=float)[:, None]
        ht = h * t[None, :]
        sn, cs = np.sin(ht), np.cos(ht)
        if pt is None:
            Xs, Xc = Xms[:, :, 1::2], Xms[:, :, 2::2]                       # (P, n, H)
            w = om[:, None, None]
            q = Xms[:, :, :1] + Xs @ sn + Xc @ cs
            qd = w * (Xs @ (h * cs) - Xc @ (h * sn))
            qdd = -w ** 2 * (Xs @ (h * h * sn) + Xc @ (h * h * cs))
            n = Xms.shape[1]
            return tuple(v.transpose(1, 0, 2).reshape(n, -1) for v in (q, qd, qdd))
        X = Xms[pt]                                                          # (L, n, 2H + 1)
        # the basis in the coefficients' layout (mean, sin 1, cos 1, sin 2, ...) and its phase
        # derivatives: one contraction per output instead of one per harmonic family
        K = X.shape[2]
        T = np.empty((3, K, len(t)))
        T[0, 0], T[1:, 0] = 1.0, 0.0
        T[0, 1::2], T[0, 2::2] = sn, cs
        T[1, 1::2], T[1, 2::2] = h * cs, -h * sn
        T[2, 1::2], T[2, 2::2] = -h * h * sn, -h * h * cs
        w = om[pt][None, :]
        q = np.einsum("lnk,kl->nl", X, T[0])
        qd = w * np.einsum("lnk,kl->nl", X, T[1])
        qdd = w ** 2 * np.einsum("lnk,kl->nl", X, T[2])
        return q, qd, qdd

    def _elements(self, Xms, om, p, tau, pt=None):
        """Elongations, their rates and accelerations (n_h, L) at the columns of :meth:`_orbit`; kd, muN."""
        q, qd, qdd = self._orbit(Xms, om, tau, pt)
        s, sd, sdd, kd, mu = self._call("elem2", q, qd, qdd, p)
        return s, sd, sdd, kd[:, 0].copy(), mu[:, 0].copy()

    def _roots(self, Xms, om, p, pt, elem, lo, hi, level, deriv, g_lo, g_hi, d_lo, d_hi):
        """Roots in [lo, hi] of ``g(tau) = F_e(tau) - level``, F the elongation (deriv 0) or its rate (1).

        Vectorised over brackets (orbit ``pt[k]``, element ``elem[k]``, ``g_lo[k] * g_hi[k] <= 0``,
        ``d_lo``, ``d_hi`` the derivatives dg/dtau at the ends): a start at the root of the cubic
        Hermite interpolant, then Newton steps with the exact derivative (bisection where a step
        leaves the bracket) until a step is below 1e-7 rad, which leaves an error of ~1e-13.
        Usually one evaluation. Returns the roots and the elongation there.
        """
        lo, hi = np.array(lo, float), np.array(hi, float)
        if not len(lo):
            return lo, lo.copy()
        g_lo, g_hi = np.asarray(g_lo, float), np.asarray(g_hi, float)
        sgn = np.where(g_hi >= g_lo, 1.0, -1.0)            # sgn * g rises from lo to hi
        w = hi - lo
        # root of the cubic Hermite interpolant in u = (tau - lo) / w (Newton from regula falsi)
        den = g_hi - g_lo
        u = np.clip(np.where(den != 0, -g_lo / np.where(den != 0, den, 1.0), 0.5), 0.0, 1.0)
        m0, m1 = np.asarray(d_lo, float) * w, np.asarray(d_hi, float) * w
        for _ in range(4):
            u2, u3 = u * u, u * u * u
            P = (2 * u3 - 3 * u2 + 1) * g_lo + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * g_hi + (u3 - u2) * m1
            dP = (6 * u2 - 6 * u) * g_lo + (3 * u2 - 4 * u + 1) * m0 + (-6 * u2 + 6 * u) * g_hi + (3 * u2 - 2 * u) * m1
            with np.errstate(divide="ignore", invalid="ignore"):
                un = u - P / dP
            u = np.where(np.isfinite(un) & (un >= 0) & (un <= 1), un, u)
        t = lo + u * w
        cols = np.arange(len(t))
        s_t = np.zeros(len(t))
        wpt = om[pt]
        for _ in range(40):
            S, SD, SDD, _, _ = self._elements(Xms, om, p, t, pt)
            s_t = S[elem, cols]
            F = SD[elem, cols] if deriv else s_t
            dF = (SDD[elem, cols] if deriv else SD[elem, cols]) / wpt
            g = sgn * (F - level)
            lo = np.where(g <= 0, t, lo)
            hi = np.where(g >= 0, t, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                tn = t - g / (sgn * dF)
            out = ~np.isfinite(tn) | (tn < lo) | (tn > hi)
            tn = np.where(out, 0.5 * (lo + hi), tn)
            step = np.abs(tn - t)
            if np.all(~out & (step <= 1e-7) | (g == 0) | (hi - lo <= 1e-13)):
                # quadratic convergence: the last step leaves an error of ~step^2
                keep = (g == 0) | out
                s_t = s_t + np.where(keep, 0.0, SD[elem, cols] / wpt * (tn - t))
                t = np.where(keep, t, tn)
                break
            t = tn
        return t, s_t

    def _march(self, Xms, om, p):
        """Continuous-time play operator of every element along each HB orbit (all orbits at once).

        Switches are detected where the HB itself sees them, at its collocation phases
        (a slip shorter than the sample spacing is absent from the HB force, so from
        the orbit's model too), and then located between two phases by root finding:
        the stick instants (zeros of ds/dt) first, the slip onsets (|f| = muN) of the kept
        period after the walk, both by vectorised Newton steps on the exact orbit (every
        orbit and element together); a switch that shares a sample interval with the
        previous one is located on the spot (scalar Brent).

        Returns
        -------
        (marches, kd, muN, margin)
            ``marches[j] = (pieces, switches, never)`` for orbit j: ``pieces[i]`` a list of
            ``(tau_start, tau_end, mode, f_ref, s_ref)`` covering [0, 2 pi) (mode 0 stuck with
            ``f = f_ref + kd (s - s_ref)``, +-1 slipping), ``switches`` the :class:`Switch`es in
            phase order, ``never`` the elements that never slip; ``margin`` (n_h, P) the
            :attr:`FloquetResult.slip_margin` of every element on every orbit.
        """
        nh = self.n_h
        P = len(om)
        two_pi = 2.0 * math.pi
        tg = np.asarray(self.hb.tau, float)
        grid = len(tg)
        S, SD, SDD, KD, MU = self._elements(Xms, om, p, tg)
        S, SD, SDD = (v.reshape(nh, P, grid) for v in (S, SD, SDD))
        # the HB's own convention for a never-slipping element: f = kd (s - mean s), mean
        # over the collocation quadrature
        wts = self.hb.weights / np.sum(self.hb.weights)
        s_mean = S @ wts                                                     # (nh, P)
        wkey = None if self.hb.settings.quadrature == "uniform" else tuple(float(v) for v in self.hb.weights)
        F = self._sampled_march(grid, wkey, S, KD, MU)                       # (nh, P, grid)
        # three periods of samples: the walk starts inside the first and runs for two
        t3 = np.concatenate([tg, tg + two_pi, tg + 2 * two_pi, [tg[0] + 3 * two_pi]])
        tnext = np.append(tg[1:], tg[0] + two_pi)
        # the zeros of ds/dt in every sample interval where it changes sign, all orbits at once
        SDn, SDDn = np.roll(SD, -1, axis=2), np.roll(SDD, -1, axis=2)
        ie, pe, je = np.nonzero(SD * SDn < 0)
        # only the elements whose sampled map slips are walked (and need them): at low speed,
        # where every element sticks, none
        with np.errstate(invalid="ignore"):
            walked = (np.any(np.abs(F) >= MU[:, None, None] * (1.0 - 1e-12), axis=2)
                      & ((KD > 0) & (MU > 0))[:, None])
        keep = walked[ie, pe]
        ie, pe, je = ie[keep], pe[keep], je[keep]
        r_t, r_s = self._roots(Xms, om, p, pe, ie, tg[je], tnext[je], 0.0, 1, SD[ie, pe, je], SDn[ie, pe, je],
                               SDD[ie, pe, je] / om[pe], SDDn[ie, pe, je] / om[pe])
        ext = {}
        for i, j_pt, j, t, s in zip(ie.tolist(), pe.tolist(), je.tolist(), r_t.tolist(), r_s.tolist()):
            ext[(j_pt, i, j)] = (t, s)
        walks = [[None] * nh for _ in range(P)]
        pending = []                        # slip onsets to locate: (orbit, element, event index, ...)
        for j_pt in range(P):
            ev1 = None
            for i in range(nh):
                kd, mu = float(KD[i]), float(MU[i])
                if not (kd > 0 and mu > 0):
                    continue                # no force at all (f = 0 identically): always slipping
                f = F[i, j_pt]
                slip = np.abs(f) >= mu * (1.0 - 1e-12)
                if not np.any(slip):
                    continue
                if ev1 is None:
                    ev1 = self._scalar_elements(Xms[j_pt], float(om[j_pt]), p)
                events, mine = self._walk(i, j_pt, S[i, j_pt], SD[i, j_pt], slip, f, kd, mu, t3, grid, ext, ev1,
                                          lambda *a, j_pt=j_pt: self._root_between(Xms, om, p, j_pt, *a))
                walks[j_pt][i] = events
                pending += mine
        if pending:
            # slip onsets of the kept periods: sig (fr + kd (s - sr)) = mu, i.e. s = sr + (sig mu - fr) / kd
            pe = np.array([e[0] for e in pending], int)
            el = np.array([e[1] for e in pending], int)
            lev = np.array([e[7] + (e[5] * MU[e[1]] - e[6]) / KD[e[1]] for e in pending])
            jj = np.array([e[8] for e in pending], int)
            jn = (jj + 1) % grid
            t_r, _ = self._roots(Xms, om, p, pe, el, [e[3] for e in pending], [e[4] for e in pending], lev, 0,
                                 S[el, pe, jj] - lev, S[el, pe, jn] - lev,
                                 SD[el, pe, jj] / om[pe], SD[el, pe, jn] / om[pe])
            for e, t in zip(pending, t_r.tolist()):
                walks[e[0]][e[1]][1][e[2]][0] = t
        out = []
        for j_pt in range(P):
            pieces, switches, never = [], [], np.zeros(nh, bool)
            for i in range(nh):
                w = walks[j_pt][i]
                if w is None:
                    if not (KD[i] > 0 and MU[i] > 0):
                        pieces.append([(0.0, two_pi, 1, 0.0, 0.0)])
                    else:
                        never[i] = True
                        pieces.append([(0.0, two_pi, 0, 0.0, float(s_mean[i, j_pt]))])
                    continue
                j0, events = w
                # the walk is exact after its first stick; keep its last period
                t_end = tg[j0] + 2 * two_pi
                last = [e for e in events if e[0] >= t_end - two_pi]
                if not last:
                    never[i] = True     # the sampled map slipped, the continuous one does not
                    pieces.append([(0.0, two_pi, 0, 0.0, float(s_mean[i, j_pt]))])
                    continue
                ev = sorted(((e[0] % two_pi, e[1], e[2], e[3]) for e in last), key=lambda e: e[0])
                # state on [0, first switch): the one after the last switch of the period
                _, kind, fr, sr = ev[-1]
                mode = 0 if kind == "stick" else (1 if kind == "slip+" else -1)
                segs, t0 = [], 0.0
                for t, kind, fr2, sr2 in ev:
                    segs.append((t0, t, mode, fr, sr))
                    switches.append(Switch(float(t), i, kind))
                    mode = 0 if kind == "stick" else (1 if kind == "slip+" else -1)
                    fr, sr, t0 = fr2, sr2, t
                segs.append((t0, two_pi, mode, fr, sr))
                pieces.append(segs)
            switches.sort(key=lambda w: w.tau)
            out.append((pieces, switches, never))
        with np.errstate(divide="ignore", invalid="ignore"):
            margin = KD[:, None] * (S.max(axis=2) - S.min(axis=2)) / (2.0 * MU[:, None]) - 1.0
        return out, KD, MU, margin

    def _walk(self, i, j_pt, s, sd, slip, f, kd, mu, t3, grid, ext, ev1, root):
        """The play operator of element ``i`` along orbit ``j_pt``, walked over two periods of samples.

        ``ev1(t)``: the elements' elongations and rates at one phase; ``root(i, a, b, level, deriv)``:
        :meth:`_root_between` on this orbit.

        Returns ``((j0, events), pending)``: ``events`` ``[tau, kind, f_ref, s_ref]`` along the
        walk, with provisional times for the slip onsets listed in ``pending`` (those that can be
        in the kept period; located afterwards, all together).
        """
        s3 = np.concatenate([s, s, s, s[:1]])
        sd3 = np.concatenate([sd, sd, sd, sd[:1]])
        # a slip in direction +-1 ends where the rate turns (mode * sd3 < 0): both masks once
        turns = {1: sd3 < 0, -1: sd3 > 0}
        j0 = int(np.argmax(slip))
        mode = 1 if f[j0] > 0 else -1
        fr = sr = 0.0
        events = []                         # [t, kind, f_ref, s_ref] along the walk
        k, a = j0, t3[j0]
        k_end = j0 + 2 * grid
        k_last = -1                         # sample interval of the last event
        mine = []                           # this element's provisional slip onsets
        while k < k_end and len(events) < 4 * grid:
            # next grid point past which the current mode cannot hold (vectorised scan)
            if mode == 0:
                bad = np.abs(fr + kd * (s3[k + 1:k_end + 1] - sr)) > mu
            else:
                bad = turns[mode][k + 1:k_end + 1]
            first = int(np.argmax(bad))
            if not bad[first]:
                break
            k += first
            same = k == k_last
            if same and mine and mine[-1][2] == len(events) - 1:
                # the previous (slip) event is in this interval: locate it now
                e = mine.pop()
                a = events[e[2]][0] = self._slip_onset(ev1, root, i, e[3], e[4], e[5], e[6], e[7], kd, mu)
            a, b = max(a, t3[k]), t3[k + 1]
            if mode == 0:
                sig = 1 if fr + kd * (s3[k + 1] - sr) > 0 else -1
                g_a = sig * (fr + kd * (s3[k] - sr)) - mu
                if same:
                    t_s = self._slip_onset(ev1, root, i, a, b, sig, fr, sr, kd, mu)
                elif g_a >= 0:
                    t_s = a
                else:
                    g_b = sig * (fr + kd * (s3[k + 1] - sr)) - mu
                    t_s = a - g_a * (b - a) / (g_b - g_a)          # provisional: located afterwards
                    mine.append((j_pt, i, len(events), a, b, sig, fr, sr, k % grid))
                mode = sig
                events.append([t_s, "slip+" if sig > 0 else "slip-", 0.0, 0.0])
            else:
                r = None if same or a > t3[k] else ext.get((j_pt, i, k % grid))
                if r is None and not same and mode * sd3[k] <= 0:
                    t_s, s_s = a, float(s3[k]) if a == t3[k] else float(ev1(a)[0][i])
                elif r is None:
                    # the rate's zero in [a, b], unless the rate has already turned at a
                    s_a, sd_a = ev1(a)
                    if mode * sd_a[i] <= 0:
                        t_s, s_s = a, float(s_a[i])
                    else:
                        t_s, s_s = root(i, a, b, 0.0, 1)
                else:
                    t_s, s_s = r[0] + (k // grid) * 2.0 * math.pi, r[1]
                fr, sr = mode * mu, s_s
                mode = 0
                events.append([t_s, "stick", fr, sr])
            a = t_s
            k_last = k
        t_keep = t3[j0] + 2.0 * math.pi     # the kept period starts here
        return (j0, events), [e for e in mine if e[4] >= t_keep]

    def _sampled_march(self, grid, wkey, S, KD, MU):
        """The HB's sampled return map of every element on every orbit (n_h, P, grid)."""
        nh, P = S.shape[0], S.shape[1]
        if "march" not in self._fn or self._fn["march"].size1_in(0) != grid:
            self._fn["march"] = jenkins_march_function(grid, wkey)
            self._fn["maps"] = {k: v for k, v in self._fn["maps"].items() if k[1] != "march"}
        cols = S.reshape(nh * P, grid).T                                    # one column per (element, orbit)
        kd = np.repeat(KD, P)[None, :]
        mu = np.repeat(MU, P)[None, :]
        (f,) = self._call("march", cols, kd, mu)
        return f.T.reshape(nh, P, grid)

    @staticmethod
    def _slip_onset(ev1, root, i, a, b, sig, fr, sr, kd, mu):
        """Slip onset of element ``i`` in [a, b]: sig (fr + kd (s - sr)) = mu, i.e. s = sr + (sig mu - fr) / kd."""
        if sig * (fr + kd * (ev1(a)[0][i] - sr)) - mu >= 0:
            return a
        return root(i, a, b, sr + (sig * mu - fr) / kd, 0)[0]

    def _root_between(self, Xms, om, p, j_pt, i, a, b, level, deriv):
        """A switch of element ``i`` on orbit ``j_pt`` in [a, b], located on the spot by the same
        vectorised Newton steps as the others (:meth:`_roots`, one bracket): the zero of
        ``F - level``, F the elongation (deriv 0) or its rate (1). Returns (tau, elongation there).

        (It used scipy's Brent, whose import costs each process of a run ~0.2 s.)
        """
        pt = np.array([j_pt, j_pt])
        S, SD, SDD, _, _ = self._elements(Xms, om, p, np.array([a, b], float), pt)
        w = om[j_pt]
        F, dF = (SD[i], SDD[i] / w) if deriv else (S[i], SD[i] / w)
        t, s_t = self._roots(Xms, om, p, pt[:1], np.array([i]), [a], [b], level, deriv,
                             F[:1] - level, F[1:] - level, dF[:1], dF[1:])
        return float(t[0]), float(s_t[0])

    def _scalar_elements(self, Xm, omega, p):
        """tau -> (s_h, ds_h/dt) at one phase, through a zero-copy buffer (~10 us per call)."""
        buf = self._fn.get("elem_buf")
        if buf is None:
            f = self._fn["elem"]
            buf = Buffered(f, [self.n_dof, self.n_dof, self.hb.n_p], [(self.n_h,)] * 4)
            self._fn["elem_buf"] = buf
        h = np.arange(1, self.hb.H + 1)
        X0, Xs, Xc = Xm[:, 0], Xm[:, 1::2], Xm[:, 2::2]

        def ev(t):
            sn, cs = np.sin(h * t), np.cos(h * t)
            q = X0 + Xs @ sn + Xc @ cs
            qd = omega * (Xs @ (h * cs) - Xc @ (h * sn))
            out = buf(q, qd, p)
            return out[0], out[1]

        return ev

    # ---- perturbation equations
    def _state_matrices(self, Xms, om, p, pt, tau, modes, fref, sref, balance=None):
        """Phase-domain state matrices d z / d tau (L, n_state, n_state) at the columns (orbit ``pt``,
        phase ``tau``), element modes, f_ref and s_ref (n_h, L); ``balance`` (P, n_state): each
        orbit's diagonal similarity ``d`` (powers of 2), the matrices returned as
        ``diag(1/d) A diag(d)`` (None: unbalanced)."""
        L, ns = len(tau), self.n_state
        q, qd, qdd = self._orbit(Xms, om, tau, pt)
        d = np.ones((ns, L)) if balance is None else balance[pt].T
        args = [q, qd, qdd, tau[None, :], om[pt][None, :], p, modes, fref, sref, d]
        A = np.empty((L, ns, ns))
        flat = A.reshape(L, ns * ns)
        for c0 in range(0, L, self._CHUNK):
            c1 = min(L, c0 + self._CHUNK)
            buf = self._buffered("state", c1 - c0)
            buf(*[a if i == 5 else a[:, c0:c1] for i, a in enumerate(args)])
            # the output buffer is the (c1 - c0, ns, ns) stack itself (see _functions): one copy
            flat[c0:c1] = buf.outs[0][:(c1 - c0) * ns * ns].reshape(c1 - c0, ns * ns)
        return A

    def _stuck_step_factor(self, Xms, om, p, marches, rho):
        """Per orbit, how many times longer than ``step / rho`` its Magnus steps may be (>= 1).

        Only orbits on which every element sticks over the whole period (one smooth piece, no
        switch) get a factor above 1: their state matrix is smooth and, at low speed, nearly
        constant, and the fourth-order Magnus method is exact for a constant one whatever the
        step. Its error grows with the variation ``delta`` of the state matrix over the period
        (``max ||A(tau) - mean A|| / rho`` over 16 phases, after a diagonal balancing):
        measured on the main job's stuck orbits like ``(h rho)^4 delta^2.5-3``. The factor
        ``sqrt(STUCK_DELTA / delta)``, at most ``STUCK_MAX_FACTOR``, keeps the error below that of
        an orbit with ``delta = STUCK_DELTA`` at the plain step even if it grew only like
        ``delta^2``. Against a fine-step integration (step 0.04) the stuck orbits' multipliers
        moved from within 1e-10 to within 6e-10 on the main job (at 1 rad/s 75 steps instead
        of 500), from 3e-8 to 8e-8 on 2d_friction_thesis (whose fast stuck orbits, unchanged,
        are off by up to 2e-3 at the plain step), and stayed within 2e-13 on chain8_jenkins
        (7688 -> 981 steps).

        Returns
        -------
        np.ndarray, shape (P,)
            The factor per orbit (dimensionless, 1 <= f <= STUCK_MAX_FACTOR).
        """
        P = len(om)
        f = np.ones(P)
        stuck = [j for j in range(P) if len(marches[j][2]) and np.all(marches[j][2])]
        if not stuck:
            return f
        nh = self.n_h
        t16 = 2.0 * math.pi * (np.arange(16) + 0.5) / 16
        # the stuck orbit's own element forces: f = kd (s - s_ref), s_ref its mean elongation
        sref = np.repeat(np.array([[segs[0][4] for segs in marches[j][0]] for j in stuck]).T, 16, axis=1)
        z = np.zeros((nh, 16 * len(stuck)))
        A = self._state_matrices(Xms, om, p, np.repeat(np.asarray(stuck), 16), np.tile(t16, len(stuck)),
                                 z, z, sref).reshape(len(stuck), 16, self.n_state, self.n_state)
        for k, j in enumerate(stuck):
            d = scipy.linalg.matrix_balance(np.mean(np.abs(A[k]), axis=0), permute=False, separate=True)[1][0]
            dev = (A[k] - np.mean(A[k], axis=0)) * ((1.0 / d)[:, None] * d[None, :])
            delta = float(np.max(np.sqrt(np.sum(dev ** 2, axis=(1, 2))))) / max(float(rho[j]), 1e-12)
            if delta > 0:
                f[j] = min(STUCK_MAX_FACTOR, max(1.0, math.sqrt(STUCK_DELTA / delta)))
            else:
                f[j] = STUCK_MAX_FACTOR
        return f

    def analyse(self, x, omega: float, p=None) -> FloquetResult:
        """Monodromy matrix and Floquet multipliers of the HB solution ``x`` at ``omega`` (rad/s)."""
        return self.analyse_many([x], [omega], p)[0]

    def analyse_many(self, xs, omegas, p=None) -> list:
        """:meth:`analyse` of many HB solutions at once (the same results, vectorised over them).

        The CasADi evaluations (elongations on the grid, the root finding of the switches, the
        state matrices at every Magnus node), the step exponentials and the eigenvalue problems
        run on all orbits together; only the walk of each element's play operator and the
        step bookkeeping are per orbit.
        """
        hb, st = self.hb, self.settings
        p = np.asarray(hb.model.param_values if p is None else p, float)
        om = np.asarray(omegas, float).ravel()
        P = len(om)
        if P == 0:
            return []
        if P > self._BATCH:
            # bounded memory: the step matrices of a batch take ~P * 100 * n_state^2 doubles
            xs = list(xs)
            return [r for k in range(0, P, self._BATCH)
                    for r in self.analyse_many(xs[k:k + self._BATCH], om[k:k + self._BATCH], p)]
        Xms = np.array([hb.coefficient_matrix(np.asarray(x, float).ravel()) for x in xs])
        n, nh, ns = self.n_dof, self.n_h, self.n_state
        marches, KD, MU, margin = self._march(Xms, om, p)
        # step size from the stiffest (all-stuck) state matrix, at 16 phases of each orbit
        t16 = 2.0 * math.pi * (np.arange(16) + 0.5) / 16
        pt16 = np.repeat(np.arange(P), 16)
        z16 = np.zeros((nh, 16 * P))
        A16 = self._state_matrices(Xms, om, p, pt16, np.tile(t16, P), z16, z16, z16)
        A16 = A16.reshape(P, 16, ns, ns)
        rho = _spectral_radius(A16)
        # ---- the step plan of every orbit, vectorised over orbits and pieces
        # breakpoints: every switch; on each piece between them the element modes are constant
        two_pi = 2.0 * math.pi
        h_max = st.step / np.maximum(rho, 1e-12)
        h_max *= self._stuck_step_factor(Xms, om, p, marches, rho)
        pa, pb, porb = [], [], []
        resets = []                          # (orbit, phase, element) of every slip onset
        for j in range(P):
            sw = marches[j][1]
            cuts = np.unique(np.concatenate([[0.0, two_pi], [w.tau for w in sw]]))
            pa.append(cuts[:-1])
            pb.append(cuts[1:])
            porb.append(np.full(len(cuts) - 1, j))
            resets += [(j, w.tau, w.element) for w in sw if w.kind != "stick"]
        pa, pb, porb = np.concatenate(pa), np.concatenate(pb), np.concatenate(porb)
        keep = pb - pa > 1e-15
        pa, pb, porb = pa[keep], pb[keep], porb[keep]
        k = np.maximum(1, np.ceil((pb - pa) / h_max[porb])).astype(int)
        # each piece in k equal steps, as np.linspace(a, b, k + 1): a + i (b - a) / k, the last end b
        piece = np.repeat(np.arange(len(k)), k)
        first = np.cumsum(k) - k
        i = (np.arange(int(k.sum())) - first[piece]).astype(float)
        dt = ((pb - pa) / k)[piece]
        lo = i * dt + pa[piece]
        hi = np.where(i == (k - 1)[piece], pb[piece], (i + 1.0) * dt + pa[piece])
        orb = porb[piece]                                                   # orbit of every step
        K = np.bincount(orb, minlength=P)
        off = np.cumsum(K) - K
        h = hi - lo
        mid = 0.5 * (lo + hi)
        c = h / (2.0 * math.sqrt(3.0))
        # element modes at the step midpoints (constant over a step); the pieces of an element
        # are contiguous and ordered, [a_0 = 0, a_1), [a_1, a_2), ... up to 2 pi
        S_all = len(mid)
        modes, fref, sref = np.zeros((nh, S_all)), np.zeros((nh, S_all)), np.zeros((nh, S_all))
        for j in range(P):
            sl = slice(off[j], off[j] + K[j])
            for e, segs in enumerate(marches[j][0]):
                seg = np.array(segs, float)                                 # (m, 5): a, b, mode, f_ref, s_ref
                q = np.searchsorted(seg[:, 0], mid[sl], side="right") - 1
                modes[e, sl], fref[e, sl], sref[e, sl] = seg[q, 2], seg[q, 3], seg[q, 4]
        # a slip onset resets the element's force perturbation after the step that ends there
        last = {(int(j), float(b)): int(t) for j, b, t in zip(porb, pb, first + k - 1)}
        rs = [(last[(j, t)], e) for j, t, e in resets if (j, t) in last]
        # diagonal balancing per orbit (a similarity: the multipliers do not change) keeps the
        # Taylor series of every step well scaled although q, qd and f differ in units; the
        # 16 all-stuck matrices of the step size set the scale (the mean over every step's
        # first Gauss node, ~6x the matrices, gave the same labels, multipliers to ~1e-12)
        mean = np.mean(np.abs(A16), axis=1)
        ds = np.array([scipy.linalg.matrix_balance(mean[j], permute=False, separate=True)[1][0] for j in range(P)])
        # the two Gauss nodes of every step, balanced: all first nodes, then all second ones
        A = self._state_matrices(Xms, om, p, np.concatenate([orb, orb]), np.concatenate([mid - c, mid + c]),
                                 np.tile(modes, 2), np.tile(fref, 2), np.tile(sref, 2), balance=ds)
        A1, A2 = A[:S_all], A[S_all:]
        # fourth-order Magnus: (h/2)(B1 + B2) + (sqrt(3)/12) h^2 [B2, B1] of the balanced node
        # matrices, in place in A1 (which becomes the stack of exponents) and in cache-sized chunks
        for c0 in range(0, S_all, _EXPM_CHUNK):
            sl = slice(c0, min(S_all, c0 + _EXPM_CHUNK))
            B1, B2 = A1[sl], A2[sl]
            hh = h[sl, None, None]
            C = B2 @ B1
            C -= B1 @ B2
            C *= (math.sqrt(3.0) / 12.0) * hh ** 2
            B1 += B2
            B1 *= 0.5 * hh
            B1 += C
        E_all = _expm_taylor(A1)
        for t, e in rs:
            E_all[t, 2 * n + e, :] = 0.0
        Phis = []
        prods = _ordered_products(E_all, K)
        for j in range(P):
            Phi = prods[j]
            # an element slipping at tau = 0 has no force perturbation to start with
            for e, segs in enumerate(marches[j][0]):
                if segs[0][2] != 0:
                    Phi[:, 2 * n + e] = 0.0
            d = ds[j]
            Phis.append(Phi * d[:, None] / d[None, :])
        mus = np.linalg.eigvals(np.array(Phis))
        return [self._result(float(om[j]), Phis[j], marches[j][1], marches[j][2], int(K[j]), mus[j], margin[:, j],
                             float(rho[j])) for j in range(P)]

    def _result(self, omega, Phi, switches, never, steps, mu=None, margin=None, rho=math.nan) -> FloquetResult:
        st = self.settings
        mu = np.linalg.eigvals(Phi) if mu is None else mu
        mu = mu[np.argsort(-np.abs(mu), kind="stable")]
        T = 2.0 * math.pi / omega
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.log(mu.astype(complex)) / T
        a = np.abs(mu)
        ok = bool(np.all(np.isfinite(mu)))
        tol = st.neutral_tol
        n_un = int(np.sum(a > 1.0 + tol))
        n_neu = int(np.sum(np.abs(a - 1.0) <= tol))
        label = "unstable" if n_un else ("neutral" if n_neu else "stable")
        growth = float(np.log(a.max())) if ok and a.max() > 0 else -math.inf
        return FloquetResult(omega=omega, multipliers=mu, exponents=lam, label=label,
                             stable=label != "unstable", growth=growth, n_unstable=n_un, n_neutral=n_neu,
                             matrix=Phi, switches=switches, never_slipping=never, steps=int(steps),
                             success=ok, message="" if ok else "monodromy matrix not finite",
                             slip_margin=None if margin is None else np.array(margin, float), frequency=rho)

    __call__ = analyse


# ---------------------------------------------------------------------------- branches
#: codes of the ``stable`` column
LABEL_CODE = {"unstable": 0, "stable": 1, "neutral": 2}


def label_of(result) -> str:
    """``"stable"``, ``"unstable"`` or ``"neutral"`` of a HillResult or FloquetResult."""
    return getattr(result, "label", None) or ("stable" if result.stable else "unstable")


def make_analyser(hb: HarmonicBalance, settings: StabilitySettings | None = None):
    """The stability analyser that ``settings.method`` selects for ``hb``.

    ``"auto"``: :class:`JenkinsMonodromy` for models with Jenkins elements (Hill's
    method on the AFT Jacobian is not a stability test for them, MODEL.md section 8),
    :class:`HillStability` otherwise.
    """
    s = settings or StabilitySettings()
    method = s.method
    if method == "auto":
        method = "monodromy" if hb.model.n_hyst else "hill"
    return JenkinsMonodromy(hb, s) if method == "monodromy" else HillStability(hb, s)


#: Levenberg-Marquardt steps a secant solve of :func:`branch_stability` may take (:func:`_secant_solver`)
SECANT_MAX_LM = 1


def _secant_solver(hb, p, oscale, ya, yb, tol):
    """HB solution at fraction ``frac`` of the secant ya -> yb: R = 0 and d.(y - ya) = frac |d|^2.

    ``solve(frac, guess, jac0=None)``: with ``jac0`` (the bordered Jacobian at a nearby
    solution on the same secant, ``result.jac`` of an earlier solve) Newton starts with
    Broyden steps, which need only residuals; without, it evaluates the exact Jacobian at
    ``guess`` and continues with Broyden steps from there (an HB Jacobian costs ~4
    residuals here: the first solve of a secant took 3 Jacobians with plain Newton, 1 and
    2-3 residuals so). Either falls back to exact Jacobians where Broyden steps do not
    contract (:func:`~wm_casadi.continuation.newton`). A solve gives up after
    ``SECANT_MAX_LM`` Levenberg-Marquardt steps: a secant point where Newton finds no descent
    (a super-harmonic resonance the continuation stepped over, where the chord meets the
    branch at a fold) took 15-25 of them, ~25 ms each solve on the main job, and failed anyway;
    the successful solves of the main job, 2d_friction_thesis, 2d_linear_friction,
    chain8_jenkins, jenkins_oscillator and 2d_viscous needed at most one (none with the
    scan's parabolic start).
    """
    d = yb - ya
    dd = float(d @ d)

    def solve(frac, guess, jac0=None):
        target = frac * dd

        def G(y):
            R, Jx, Jo = hb.jacobian(y[:-1], y[-1] * oscale, p)
            return (np.append(R, d @ (y - ya) - target),
                    np.vstack([np.hstack([Jx, (Jo * oscale)[:, None]]), d[None, :]]))

        def G_r(y):
            return np.append(hb.residual_fast(y[:-1], y[-1] * oscale, p), d @ (y - ya) - target)

        return newton(G, guess, tol=tol, max_iters=30, max_step=2.0 * math.sqrt(dd), fun_r=G_r, jac0=jac0,
                      max_lm=SECANT_MAX_LM)

    return solve


def _pd_collision(res, tol: float) -> float:
    """``max -(Re(mu + 1/mu)/2 + 1)`` over the multipliers with ``|mu| >= 1 - tol`` (dimensionless).

    For a multiplier pair on the unit circle, ``mu = exp(+-i theta)``, it is
    ``-(1 + cos theta) < 0`` (0 at -1); for a real pair ``-r, -1/r`` off it,
    ``(r + 1/r)/2 - 1 > 0``. Where a pair of an undamped (symplectic) perturbation
    system collides at -1 and leaves the circle (a period doubling of a stuck, undamped
    suspension), it is smooth and, to first order, linear in the speed on both sides,
    whereas ``log |mu|`` is exactly 0 on one side and grows like a square root on the other.
    """
    mu = np.asarray(res.multipliers)
    if not len(mu) or not np.all(np.isfinite(mu)):
        return math.nan
    mu = mu[np.abs(mu) >= 1.0 - tol]
    if not len(mu):
        return math.nan
    return float(np.max(-(mu.real + (1.0 / mu).real) / 2.0 - 1.0))


def _indicator_mode(ra, rb, la, lb, neutral: bool, tol: float) -> str:
    """Which :func:`_indicator` places the trials of a location between the results ``ra`` (label
    pair ``la``) and ``rb`` (``lb``): the one that changes sign between the two ends.

    ``"margin"``: stable <-> neutral where an element starts or stops slipping (its
    :attr:`FloquetResult.slip_margin` changes sign; the neutral end has a multiplier at
    exactly 1, so the multipliers give no trend). ``"collision"``: neutral <-> unstable
    through -1 (:func:`_pd_collision`). ``"modulus"`` otherwise (the crossing
    multiplier's modulus).
    """
    if not neutral:
        return "modulus"
    labels = {la[0], lb[0]}
    if la[1] == lb[1] and labels == {"neutral", "stable"}:
        ma, mb = getattr(ra, "slip_margin", None), getattr(rb, "slip_margin", None)
        if ma is not None and mb is not None and len(ma) and np.all(np.isfinite(ma)) and np.all(np.isfinite(mb)):
            g_a, g_b = float(np.min(ma)), float(np.min(mb))
            if (g_a < 0 < g_b) if la[0] == "neutral" else (g_b < 0 < g_a):
                return "margin"
    elif la[1] != lb[1] and "neutral" in labels:
        thr = math.cosh(math.log1p(tol)) - 1.0
        g_a, g_b = _pd_collision(ra, tol) - thr, _pd_collision(rb, tol) - thr
        if (g_a < 0 < g_b) if lb[1] > la[1] else (g_b < 0 < g_a):
            return "collision"
    return "modulus"


def _indicator(res, la, lb, neutral: bool, threshold: float, mode: str = "modulus", tol: float = 0.0):
    """A number that changes sign where the label pair (label, n_unstable) goes from ``la`` to ``lb``.

    ``mode`` (:func:`_indicator_mode`): ``"modulus"``: a change of the unstable count from
    ``na`` to ``nb``: the log of the ``max(na, nb)``-th largest |multiplier| minus the
    instability threshold (from a stable ``la`` with the monodromy: log max |mu| -
    log(1 - neutral_tol), where the label first changes); stable <-> neutral (no unstable
    multiplier on either side): log max |mu| - log(1 - neutral_tol). ``"margin"``: the smallest slip margin of the
    elements (``tol`` unused); ``"collision"``: :func:`_pd_collision` minus its value at
    ``|mu| = 1 + tol``. Only used to place the next trial of the location (the bracket
    itself is kept by the labels).
    """
    if mode == "margin":
        m = getattr(res, "slip_margin", None)
        if m is None or not len(m) or not np.all(np.isfinite(m)):
            return math.nan
        return float(np.min(m)) * (1.0 if lb[0] == "stable" else -1.0)
    if mode == "collision":
        g = _pd_collision(res, tol) - (math.cosh(math.log1p(tol)) - 1.0)
        return g * (1.0 if lb[1] > la[1] else -1.0)
    mu = np.abs(np.asarray(res.multipliers))
    if not len(mu) or not np.all(np.isfinite(mu)):
        return math.nan
    mu = np.sort(mu)[::-1]
    na, nb = la[1], lb[1]
    if na != nb and neutral and la[0] == "stable":
        # the bracket keeps the stable side and ends where the label is no longer stable: the
        # largest multiplier reaching 1 - neutral_tol (the neutral band lies before the unstable)
        v, sign, thr = mu[0], 1.0, math.log1p(-threshold)
    elif na != nb:
        k = min(max(na, nb), len(mu)) - 1
        v, sign, thr = mu[k], (1.0 if nb > na else -1.0), threshold
    elif neutral:
        v, sign, thr = mu[0], (1.0 if lb[0] == "neutral" else -1.0), math.log1p(-threshold)
    else:
        return math.nan
    if not v > 0 or (neutral and abs(v - 1.0) < 1e-9):
        return math.nan           # a structural multiplier 1 (a stuck element's free offset): no trend
    return float(np.log(v) - thr) * sign


def _classify(lo, hi):
    """Kind and crossing multiplier of a label change between the bracket ends ``lo``, ``hi``.

    The crossing multiplier is outside the unit circle on the side with more unstable
    ones and inside on the other (see the code for the pairing). Its angle names the bifurcation:
    ``fold`` (+1), ``period-doubling`` (-1), ``neimark-sacker`` (a complex pair).
    Without a change of the unstable count the change is a ``neutral-boundary``
    (multipliers reach the unit circle from inside, e.g. every element stops slipping).
    """
    if lo.n_unstable == hi.n_unstable:
        r = hi if label_of(hi) == "neutral" else lo
        a = np.abs(r.multipliers)
        j = int(np.argmin(np.abs(a - 1.0))) if len(a) else 0
        return "neutral-boundary", complex(r.multipliers[j]) if len(a) else complex("nan")
    un, st = (hi, lo) if hi.n_unstable > lo.n_unstable else (lo, hi)
    mu = np.asarray(un.multipliers)
    a = np.abs(mu)
    # the crossing multiplier: one of the unstable ones (the largest moduli) on one side, its
    # nearest partner among the not unstable ones on the other, the pair whose moduli differ
    # most (a stuck element's free offset sits at 1 on both sides, within round-off, and an
    # undamped pair on the circle may be a hair outside it: neither is taken)
    mo = np.asarray(st.multipliers)
    mo = mo[np.argsort(-np.abs(mo), kind="stable")]
    j, best = None, -1.0
    for k in np.argsort(-a, kind="stable")[:int(un.n_unstable)]:
        if len(mo):
            i_o = int(np.argmin(np.abs(mo - mu[k])))
            if i_o >= st.n_unstable and a[k] - abs(mo[i_o]) > best:
                j, best = int(k), a[k] - abs(mo[i_o])
    if j is None:
        out = np.nonzero(a > 1.0)[0]
        j = out[int(np.argmin(a[out]))] if len(out) else int(np.argmin(np.abs(a - 1.0)))
    mc = complex(mu[j])
    theta = abs(math.atan2(mc.imag, mc.real))
    dn = abs(hi.n_unstable - lo.n_unstable)
    if dn >= 2 and 1e-3 < theta < math.pi - 1e-3:
        kind = "neimark-sacker"
    elif theta > math.pi / 2:
        kind = "period-doubling"
    else:
        kind = "fold"
    return kind, mc


def _locate(a, b, la, lb, solve, y_of, unanalysed, iters, mono, threshold):
    """Bracket of a label change between the points ``a`` (label ``la``) and ``b`` on the secant.

    The bracket in the secant fraction ends no wider than ``2**-iters`` (as after ``iters``
    bisections), its ends labelled ``la`` and not ``la``, as with plain bisection. Where an
    indicator of the change varies smoothly (:func:`_indicator`, chosen by
    :func:`_indicator_mode`: the crossing multiplier's modulus, an element's slip margin,
    or the collision of a pair at -1), regula falsi (Illinois variant) trials converge on
    the change and, once the estimate has settled next to the last one, a trial just across
    closes the bracket: 2-5 HB solves instead of ``iters``. Bisection wherever the indicator
    is not defined (no trend at either end) or two trials did not halve the bracket.

    A generator: it yields each trial point (a ``_Pt`` without ``res``) and is sent it back
    analysed, so that the brackets of many changes can share one batched analysis; it
    returns ``(lo_pt, hi_pt)``.
    """
    width = 2.0 ** -iters
    lo, hi = 0.0, 1.0
    lo_pt, hi_pt = a, b
    tol = math.expm1(threshold) if mono else 0.0      # neutral_tol
    mode = _indicator_mode(a.res, b.res, la, lb, mono, tol)

    def indicator(res):
        return _indicator(res, la, lb, mono, threshold, mode, tol)

    g_lo, g_hi = indicator(a.res), indicator(b.res)
    raw = [g_lo, g_hi]            # the indicator at the bracket ends (without Illinois' halving)
    jac = None
    n_try = 0
    interp_ok = True
    last = None                   # (fraction, side) of the last interpolated trial
    widths = [hi - lo]
    while hi - lo > width * (1.0 + 1e-9) and n_try < 2 * iters + 2:
        w = hi - lo
        t, kind = 0.5 * (lo + hi), "bisect"
        # bisect when two trials did not halve the bracket: at most ~2 iters trials in all
        halving = len(widths) < 3 or widths[-1] <= 0.5 * widths[-3]
        if interp_ok and halving and math.isfinite(g_lo) and math.isfinite(g_hi) and g_lo < 0 < g_hi:
            t, kind = lo + w * g_lo / (g_lo - g_hi), "interp"
            if last is not None and abs(t - last[0]) <= 0.4 * width:
                # the estimate has settled next to the last trial: a trial 0.45 width beyond
                # it, across the change, closes the bracket
                t, kind = last[0] + (0.45 if last[1] == "lo" else -0.45) * width, "cross"
            t = min(max(t, lo + 0.4 * width), hi - 0.4 * width)
        yl, yh = y_of(lo_pt), y_of(hi_pt)
        rc = solve(t, yl + (t - lo) / (hi - lo) * (yh - yl), jac)
        n_try += 1
        if not rc.success:
            if kind == "bisect":
                break
            interp_ok = False
            continue
        jac = rc.jac
        m_pt = yield unanalysed(rc)
        g = indicator(m_pt.res)
        on_lo = (label_of(m_pt.res), m_pt.res.n_unstable) == la
        # a trial placed by the indicator whose value is as far from 0 as the end it replaces:
        # the indicator jumps at the change (e.g. the multipliers jump where a slip interval
        # appears) and says nothing about where it is: bisect from here on
        g_end = raw[0] if on_lo else raw[1]
        if kind != "bisect" and math.isfinite(g) and math.isfinite(g_end) and abs(g) > 0.9 * abs(g_end):
            interp_ok = False
        if on_lo:
            raw[0] = g
        else:
            raw[1] = g
        # Illinois: an end kept twice in a row has its value halved, so that regula falsi
        # does not creep up on the change from one side (superlinear instead of linear)
        same = kind != "bisect" and last is not None and last[1] == ("lo" if on_lo else "hi")
        if on_lo:
            lo, lo_pt, g_lo = t, m_pt, (g if math.isfinite(g) and g < 0 else math.nan)
            g_hi *= 0.5 if same else 1.0
        else:
            hi, hi_pt, g_hi = t, m_pt, (g if math.isfinite(g) and g > 0 else math.nan)
            g_lo *= 0.5 if same else 1.0
        last = (t, "lo" if on_lo else "hi") if kind != "bisect" else None
        widths.append(hi - lo)
    return lo_pt, hi_pt


#: a stuck suspension whose frozen-coefficient frequencies stay below this fraction of the
#: speed at both ends of a step has no parametric resonance in it (:func:`_no_parametric_resonance`)
PARAMETRIC_FREE = 0.45


def _no_parametric_resonance(ra, rb) -> bool:
    """True where no stability change can hide between two neutral, fully stuck orbits.

    With every element stuck over the period at both ends, the perturbation system is the
    undamped suspension with periodic coefficients; its multipliers stay on the unit
    circle (the label stays neutral) unless a parametric resonance puts a pair at -1, +1
    or two pairs together, which needs instantaneous frequencies of at least half the
    speed: by the Lyapunov-Krein criterion an undamped system with every frozen frequency
    below Omega / 2 at every phase is stable. Below ``PARAMETRIC_FREE`` (0.45, a margin
    for the 16 sampled phases and for the frequencies inside the step, which fall with the
    speed here: stiffness ~ constant, frequency / Omega ~ 1 / Omega) at both ends, the scan
    of the step cannot find anything. On the main job: every step above 37 rad/s (the
    last parametric zone of the stuck suspension, a period doubling of its stiffest mode,
    ends at 32.7 rad/s, where that frequency is 0.51 Omega).
    """
    for r in (ra, rb):
        nev = getattr(r, "never_slipping", None)
        f = getattr(r, "frequency", math.nan)
        if (label_of(r) != "neutral" or nev is None or not len(nev) or not np.all(nev)
                or not (f < PARAMETRIC_FREE)):
            return False
    return True


@dataclass
class _Pt:
    """One point of the refined branch: a continuation point (origin >= 0) or an inserted one."""

    x: np.ndarray
    omega: float
    segment: int
    res: object
    origin: int = -1
    residual: float = 0.0
    iters: int = 0


def _y_of(pt, oscale):
    """A branch point in the continuation's scaled unknowns (coefficients, speed / oscale)."""
    return np.append(pt.x, pt.omega / oscale)


def _unanalysed(rc, segment, oscale):
    # the residual as the continuation records its points: the bordered system's norm
    # at the solution (the border row is linear, solved to round-off)
    return _Pt(rc.x[:-1].copy(), float(rc.x[-1] * oscale), segment, None, -1, float(rc.residual),
               int(rc.iterations))


def _label_key(pt):
    """What a label change between two analysed points is judged by: label and unstable count."""
    return label_of(pt.res), pt.res.n_unstable


def locate_changes(hb, p, oscale, tol, pairs, iters, mono, threshold, analyse) -> list:
    """Brackets of the label changes between the analysed points of each pair ``(a, b)``
    (:func:`_locate` on their secant), all advancing together: one call of ``analyse(points)``,
    which sets each point's ``res``, per round of trials.

    Returns ``[(lo_pt, hi_pt)]`` in the order of ``pairs`` (an end that did not move is the
    pair's own ``a`` or ``b``).
    """
    gens = [_locate(a, b, _label_key(a), _label_key(b),
                    _secant_solver(hb, p, oscale, _y_of(a, oscale), _y_of(b, oscale), tol),
                    lambda pt: _y_of(pt, oscale), lambda rc, seg=a.segment: _unanalysed(rc, seg, oscale),
                    iters, mono, threshold) for a, b in pairs]
    ends = [None] * len(gens)
    req = {}
    for j, g in enumerate(gens):
        try:
            req[j] = next(g)
        except StopIteration as e:
            ends[j] = e.value
    while req:
        analyse(list(req.values()))
        nxt = {}
        for j, pt in req.items():
            try:
                nxt[j] = gens[j].send(pt)
            except StopIteration as e:
                ends[j] = e.value
        req = nxt
    return ends


def branch_stability(fr: FrequencyResponse, settings: StabilitySettings | None = None,
                     hill=None, many=None, locate_many=None) -> BranchStability:
    """Stability of every point of a branch, stability changes located between points.

    1. every continuation point is analysed (:func:`make_analyser`);
    2. steps longer than ``settings.scan`` times the speed are sampled at that spacing
       (HB solutions on the secant), so that a stability zone inside one long step
       (e.g. a parametric instability of a stuck friction suspension) is seen; except
       steps between two fully stuck, neutral orbits above the range of parametric
       resonance (:func:`_no_parametric_resonance`);
    3. every change of the label or of the number of multipliers outside the unit
       circle between neighbours is located by bisection on the secant and classified (:func:`_classify`); both bracket ends are inserted into the branch.

    Parameters
    ----------
    fr : FrequencyResponse
        The branch (its ``hb``, ``p`` and continuation ``settings`` are used).
    settings : StabilitySettings, optional
    hill : HillStability or JenkinsMonodromy, optional
        Reuse a built analyser.
    many : callable, optional
        ``many(xs, omegas, p) -> list`` in place of the analyser's ``analyse_many``, with the
        same results (e.g. :meth:`wm_casadi.worker.RunWorker.split`, half in a second process).
    locate_many : callable, optional
        ``locate_many(pairs, p, oscale, tol, iters, mono, threshold, settings, here)`` in place
        of ``here(pairs)`` (:func:`locate_changes` in this process), with the same brackets
        (e.g. :meth:`wm_casadi.worker.RunWorker.split_locate`, half of the pairs located in a
        second process).

    Returns
    -------
    BranchStability
        Per-point arrays aligned with ``fr``; ``response`` / ``refined_stable`` the
        branch with the inserted points.
    """
    s = settings or StabilitySettings()
    hb = fr.hb
    an = hill or make_analyser(hb, s)
    an.settings = s
    n = len(fr)
    seg = np.zeros(n, int) if fr.segment is None or len(fr.segment) != n else np.asarray(fr.segment, int)
    t0 = time.perf_counter()
    many = many or getattr(an, "analyse_many", None) or (
        lambda xs, oms, p: [an.analyse(x, o, p) for x, o in zip(xs, oms)])
    res = many(fr.x, fr.omega, fr.p) if n else []
    pts = [_Pt(fr.x[i].copy(), float(fr.omega[i]), int(seg[i]), res[i], i,
               float(fr.residual[i]), int(fr.newton_iters[i])) for i in range(n)]
    t1 = time.perf_counter()
    cs = fr.settings
    oscale = (cs.omega_scale or (cs.omega_max - cs.omega_min)) if cs is not None else 1.0
    tol = cs.tol if cs is not None else 1e-9

    def y_of(pt):
        return _y_of(pt, oscale)

    def unanalysed(rc, segment):
        return _unanalysed(rc, segment, oscale)

    def analyse_all(new):
        for pt, r in zip(new, many([q.x for q in new], [q.omega for q in new], fr.p) if new else []):
            pt.res = r

    # 2. scan long steps: every HB solve first, then one batched analysis
    n_scan = 0
    if s.scan > 0 and n > 1:
        out, new = [pts[0]], []
        for a, b in zip(pts[:-1], pts[1:]):
            lim = s.scan * max(abs(a.omega), abs(b.omega))
            if a.segment == b.segment and abs(b.omega - a.omega) > lim and not _no_parametric_resonance(a.res, b.res):
                m = int(math.ceil(abs(b.omega - a.omega) / lim))
                ya, yb = y_of(a), y_of(b)
                solve = _secant_solver(hb, fr.p, oscale, ya, yb, tol)
                jac, prev = None, None
                for k in range(1, m):
                    fk = k / m
                    guess = ya + fk * (yb - ya)
                    if prev is not None:
                        # the branch's bow away from the chord, as a parabola through the last
                        # scanned point (0 at both ends; orthogonal to the chord, so the guess
                        # keeps its fraction): a closer start than the chord, one residual less
                        fc, yc = prev
                        guess += fk * (fk - 1.0) / (fc * (fc - 1.0)) * (yc - ya - fc * (yb - ya))
                    # the bordered Jacobian of the last scanned point starts the next solve (Broyden)
                    rc = solve(fk, guess, jac)
                    jac = rc.jac if rc.success else None
                    prev = (fk, rc.x) if rc.success else prev
                    if rc.success:
                        out.append(unanalysed(rc, a.segment))
                        new.append(out[-1])
                        n_scan += 1
            out.append(b)
        analyse_all(new)
        pts = out
    # 3. locate label changes: all brackets of a pass advance together (one batched analysis
    # per round); a change found, a further one between its upper end and the old upper
    # neighbour is looked at in the next pass (as a walk along the branch would)
    mono = isinstance(an, JenkinsMonodromy)
    iters = s.locate_iters or (8 if mono else 12)
    threshold = math.log1p(s.neutral_tol) if mono else s.tol

    located = []
    todo = [(pts[k - 1], pts[k]) for k in range(1, len(pts))
            if pts[k - 1].segment == pts[k].segment and _label_key(pts[k - 1]) != _label_key(pts[k])]

    def here(pairs):
        return locate_changes(hb, fr.p, oscale, tol, pairs, iters, mono, threshold, analyse_all)

    while todo:
        found = []
        if s.locate:
            ends = (locate_many(todo, fr.p, oscale, tol, iters, mono, threshold, s, here) if locate_many is not None
                    else here(todo))
            found = [(a, b, lo_pt, hi_pt) for (a, b), (lo_pt, hi_pt) in zip(todo, ends)]
        else:
            found = [(a, b, a, b) for a, b in todo]
        todo = []
        for a, b, lo_pt, hi_pt in found:
            k = next(i for i in range(len(pts)) if pts[i] is b)
            pts[k:k] = [q for q in (lo_pt, hi_pt) if q is not a and q is not b]
            located.append((lo_pt, hi_pt))
            if hi_pt is not b and _label_key(hi_pt) != _label_key(b):
                todo.append((hi_pt, b))
    index = {id(pt): k for k, pt in enumerate(pts)}
    bifs = []
    for lo_pt, hi_pt in located:
        kind, mc = _classify(lo_pt.res, hi_pt.res)
        om = 0.5 * (lo_pt.omega + hi_pt.omega)
        bifs.append(Bifurcation(kind=kind, index=index[id(hi_pt)], fraction=0.5, omega=om, rpm=om * RPM,
                                multiplier=mc, n_unstable_before=int(lo_pt.res.n_unstable),
                                n_unstable_after=int(hi_pt.res.n_unstable), x=0.5 * (lo_pt.x + hi_pt.x)))
    # continuation folds without a located stability change
    where = {pt.origin: k for k, pt in enumerate(pts) if pt.origin >= 0}
    for f in fr.folds:
        k = where.get(f.index, where.get(min(f.index, n - 1), 0))
        if not any(b.kind == "fold" and abs(b.index - k) <= 2 for b in bifs):
            bifs.append(Bifurcation(kind="fold", index=k, fraction=0.5, omega=f.omega, rpm=f.rpm,
                                    multiplier=complex(1.0, 0.0),
                                    n_unstable_before=int(pts[max(k - 1, 0)].res.n_unstable),
                                    n_unstable_after=int(pts[k].res.n_unstable), detected_by="continuation"))
    bifs.sort(key=lambda bf: (bf.index, bf.fraction))
    t2 = time.perf_counter()
    refined = _refined_response(fr, pts, where)
    nm = len(res[0].multipliers) if res else 0

    def pad(v):
        out = np.full(nm, np.nan + 0j)
        out[:min(len(v), nm)] = v[:nm]
        return out

    failed = [k for k, r in enumerate(res) if not r.success]
    msg = "all points analysed" if not failed else f"{len(failed)} points: {res[failed[0]].message}"
    code = np.array([LABEL_CODE[label_of(r)] for r in res], int)
    return BranchStability(
        stable=code, growth=np.array([r.growth for r in res]), n_unstable=np.array([r.n_unstable for r in res], int),
        n_neutral=np.array([r.n_neutral for r in res], int),
        exponents=np.array([pad(r.exponents) for r in res]).reshape(n, nm),
        multipliers=np.array([pad(r.multipliers) for r in res]).reshape(n, nm), bifurcations=bifs,
        success=not failed, message=msg, time_points=t1 - t0, time_locate=t2 - t1, settings=s,
        hysteretic=bool(hb.model.n_hyst), method=type(an).__name__, response=refined,
        refined_stable=np.array([LABEL_CODE[label_of(pt.res)] for pt in pts], int),
        refined_growth=np.array([pt.res.growth for pt in pts]),
        inserted=np.array([pt.origin < 0 for pt in pts], bool), scanned=n_scan)


def _refined_response(fr: FrequencyResponse, pts: list, where: dict) -> FrequencyResponse:
    """``fr`` with the points inserted by :func:`branch_stability` (folds and gaps re-indexed)."""
    import dataclasses

    if all(pt.origin >= 0 for pt in pts):
        return fr
    n = len(fr)
    prev = 0
    tan = []
    for pt in pts:
        prev = pt.origin if pt.origin >= 0 else prev
        tan.append(fr.tangent_omega[prev] if len(fr.tangent_omega) == n else 0.0)

    def remap(i):
        return where.get(i, where.get(min(i, n - 1), i))

    return dataclasses.replace(
        fr, omega=np.array([pt.omega for pt in pts]), x=np.array([pt.x for pt in pts]),
        residual=np.array([pt.residual for pt in pts]), newton_iters=np.array([pt.iters for pt in pts], int),
        tangent_omega=np.array(tan), segment=np.array([pt.segment for pt in pts], int),
        folds=[dataclasses.replace(f, index=remap(f.index)) for f in fr.folds],
        gaps=[dataclasses.replace(g, index=remap(g.index)) for g in fr.gaps])
