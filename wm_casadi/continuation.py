"""Newton correctors and arc-length continuation of harmonic-balance equations.

The unknowns are y = (X, w) with X the scaled HB coefficients and
w = Omega / omega_scale. From the solution at the lowest speed the branch is
followed with a tangent predictor and a corrector on the bordered system

    R(X, Omega) = 0,   t_k . (y - y_k) = ds          (pseudo-arc-length, default)
    R(X, Omega) = 0,   |y - y_k|^2 = ds^2            (arc length, thesis eq. 2.38)

The step ds adapts to the corrector's iteration count; turning points (folds)
are where the Omega-component of the tangent changes sign and are traversed.

Near-singular Jacobians (the gravity-free drum suspensions are mechanisms,
MODEL.md section 1) are handled by the corrector: a Newton step that does not
reduce the residual is backtracked, and if that fails the iteration switches
to Levenberg-Marquardt steps (J^T J + lambda I) dy = -J^T G with adaptive
lambda; a singular system is solved in the least-squares sense.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv, dgetrf as _dgetrf, dgetrs as _dgetrs

from .errors import ConfigError
from .hb import HarmonicBalance

RPM = 30.0 / math.pi


@dataclass
class ContinuationSettings:
    """Arc-length continuation settings.

    Attributes
    ----------
    omega_min : float
        Lowest speed, rad/s (> 0); the branch starts here.
    omega_max : float
        Highest speed, rad/s (> omega_min); the branch ends here.
    step : float
        Initial arc-length step in scaled units (> 0).
    step_min : float
        Smallest step before giving up, scaled units (> 0).
    step_max : float
        Largest step, scaled units (>= step).
    method : str
        ``"pseudo"`` (pseudo-arc-length) or ``"arclength"`` (sphere, thesis eq. 2.38).
    target_iters : int
        Newton iterations per point the step control aims at (>= 1).
    max_iters : int
        Newton iterations before a step is rejected and halved (>= 2).
    tol : float
        Convergence tolerance on the scaled residual norm (> 0).
    max_points : int
        Maximum number of accepted points (>= 2).
    max_angle : float
        Largest angle between consecutive tangents, degrees; larger turns are
        rejected and the step halved (guards against branch jumping).
    omega_scale : float
        Speed unit of the arc length, rad/s; 0 means (omega_max - omega_min).
    max_jumps : int
        How often the branch may be restarted past a point where it cannot be
        followed (a stick-slip corner; a stall: ``stall_points`` points without
        a new highest speed; a branch that turns back below omega_min, as the
        drifting branches of a mechanism do) by a fixed-speed solve slightly
        beyond the highest speed reached, from the last solution there or else
        from the linear solution; every jump is reported as a gap. 0 disables.
    jump : float
        First relative speed increment of a jump (doubled up to 6 times).
    stall_points : int
        Accepted points without progress beyond the highest speed reached that
        count as a stall (>= 10) if their mean step is below a quarter of ``step_max``
        (creeping at a corner; a branch that climbs a tall resonance peak of an
        undamped stuck suspension at full steps is followed, and one that closes on
        itself is caught by the ``retrace`` check).
    broyden : bool
        Corrector iterations after the first use Broyden updates of the Jacobian
        and residual-only evaluations while they contract fast (an HB Jacobian
        costs 5-30 residuals); otherwise full Newton. The tangent at each new
        point is taken from an exact Jacobian (the corrector's own when its last
        step was a Newton step).
    retrace : int
        Rollbacks allowed after the branch was found retracing itself (0 disables them, and
        then every stall counts, whatever its steps). Two legs
        of a narrow stick-slip loop can pass a fraction of a step apart and nearly parallel:
        a long step can then land on the other leg, which is the same branch traversed the
        other way, and the continuation walks back along what it has already traced (at the
        thesis friction design with gravity, H = 9, back to omega_min). Each accepted point
        is compared with the points before it; one that lies on the branch already traced,
        traversed the other way, is confirmed by a corrector from the old point onto the
        plane through the new one normal to its tangent (it converges to the new point only
        if the old curve passes through it); then the points back to where the retrace began
        are dropped and the continuation resumes there with a quarter of the step.
    cross_corners : bool
        Take a step across a corner of the branch (a Jenkins element starting to slip) at the
        size where the corner was seen, once a step half as long turns by the same angle to the
        same outgoing piece (``_Tracer.crossed_corner``), instead of halving down to
        ``100 step_min``. It saves about a third of the Jacobians of the Jenkins chains (8 masses,
        H = 3: 830 -> 576) and 14 % on the 3D drum with gravity, with the same folds. With it, a step
        whose secant is more than ``max_angle`` off the tangent is rejected too (a point on
        another part of the branch, which larger steps reach more often). Off by default: the
        larger steps move the points at which three stability tests of the main job judge its
        labels against shooting, and those labels are not yet re-judged (BENCHMARKS.md). (The
        bridge trace of the gravity load cases that once failed with it on ran back along
        itself at a kink fold with either setting; that was a backward trace without its own
        previous point, since fixed.)
    backfill : int
        After a restart, follow the new branch backwards for at most this many points;
        if it comes back below the speed where the old one was left, those points are
        put before the restart point and the gap is closed (the speed range between
        is covered, by a branch not connected to the one before; ``Gap.backfilled``).
        0 disables.
    """

    omega_min: float = 0.1
    omega_max: float = 3.0
    step: float = 0.02
    step_min: float = 1e-6
    step_max: float = 0.2
    method: str = "pseudo"
    target_iters: int = 4
    max_iters: int = 12
    tol: float = 1e-9
    max_points: int = 20000
    max_angle: float = 30.0
    omega_scale: float = 0.0
    max_jumps: int = 20
    jump: float = 0.002
    stall_points: int = 300
    broyden: bool = True
    cross_corners: bool = False
    backfill: int = 400
    retrace: int = 20

    def __post_init__(self):
        self.validate()

    def validate(self):
        def num(name, lo=None, lo_open=False, integer=False):
            v = getattr(self, name)
            ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
            if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(v)):
                kind = "an integer" if integer else "a finite number"
                raise ConfigError(f"continuation.{name} = {v!r}: must be {kind}")
            if lo is not None and (v <= lo if lo_open else v < lo):
                raise ConfigError(f"continuation.{name} = {v!r}: must be {'>' if lo_open else '>='} {lo:g}")
            return v

        num("omega_min", 0.0, lo_open=True)
        num("omega_max")
        if self.omega_max <= self.omega_min:
            raise ConfigError(f"continuation.omega_max = {self.omega_max:g}: must be > "
                              f"continuation.omega_min = {self.omega_min:g} rad/s")
        num("step", 0.0, lo_open=True)
        num("step_min", 0.0, lo_open=True)
        num("step_max", self.step)
        if self.step_min > self.step:
            raise ConfigError(f"continuation.step_min = {self.step_min:g}: must be <= continuation.step = {self.step:g}")
        if self.method not in ("pseudo", "arclength"):
            raise ConfigError(f"continuation.method = {self.method!r}: must be 'pseudo' or 'arclength'")
        num("target_iters", 1, integer=True)
        num("max_iters", 2, integer=True)
        num("tol", 0.0, lo_open=True)
        num("max_points", 2, integer=True)
        num("max_angle", 0.0, lo_open=True)
        num("omega_scale", 0.0)
        num("max_jumps", 0, integer=True)
        num("jump", 0.0, lo_open=True)
        num("stall_points", 10, integer=True)
        num("backfill", 0, integer=True)
        num("retrace", 0, integer=True)
        for name in ("broyden", "cross_corners"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"continuation.{name} = {getattr(self, name)!r}: must be true or false")

    def to_dict(self):
        return asdict(self)


@dataclass
class NewtonResult:
    """Outcome of a Newton solve (like scipy's OptimizeResult).

    Attributes
    ----------
    x : np.ndarray
        Final iterate.
    success : bool
        Residual norm below tolerance.
    message : str
        Why it stopped.
    iterations : int
        Jacobian evaluations used.
    residual : float
        Final residual norm (scaled).
    lm_steps : int
        Iterations that needed Levenberg-Marquardt steps.
    jac : np.ndarray or None
        Jacobian at the final iterate (saves an evaluation for the tangent).
    broyden_steps : int
        Iterations done as residual-only Broyden steps (included in ``iterations``).
    jac_exact : bool
        ``jac`` was evaluated at ``x`` (False: a Broyden update or a stale start).
    evaluations : int
        Calls of ``fun`` (each a residual and Jacobian), line-search trials included.
    """

    x: np.ndarray
    success: bool
    message: str
    iterations: int
    residual: float
    lm_steps: int = 0
    jac: np.ndarray | None = None
    broyden_steps: int = 0
    jac_exact: bool = False
    evaluations: int = 0


def _norm(v) -> float:
    """Euclidean norm of a vector (np.linalg.norm's generality costs ~3 us a call, several per
    Newton iteration; on the Duffing oscillator at H = 1 a tenth of the continuation)."""
    s = float(v @ v)
    return math.sqrt(s) if s < math.inf else float(np.linalg.norm(v))   # overflow, nan: the exact one


class _InverseUpdates:
    """Solves with Broyden-updated matrices A_k = A_0 + rank-one updates from one LU of A_0.

    Good Broyden's inverse H_{k+1} = H_k + (s - H_k y) (H_k^T s)^T / (s . H_k y) (Sherman-Morrison),
    kept as H_k = H_0 + sum_i a_i b_i^T: a solve is one LU back-substitution and k dot products
    instead of a new factorisation (16-mass Jenkins chain, 113 unknowns: 72 us a gesv, 8 us a
    back-substitution).
    """

    def __init__(self, A0):
        self.lu, self.piv, info = _dgetrf(A0)
        self.ok = info == 0
        self.a, self.b = [], []

    def solve(self, v):
        """H_k v."""
        x = _dgetrs(self.lu, self.piv, v)[0]
        for a, b in zip(self.a, self.b):
            x += a * float(b @ v)
        return x

    def solve_t(self, v):
        """H_k^T v."""
        x = _dgetrs(self.lu, self.piv, v, trans=1)[0]
        for a, b in zip(self.a, self.b):
            x += b * float(a @ v)
        return x

    def update(self, s, y):
        """After A_{k+1} = A_k + (y - A_k s) s^T / (s . s)."""
        Hy = self.solve(y)
        sHy = float(s @ Hy)
        if not (abs(sHy) > 1e-12 * _norm(s) * _norm(Hy)) or len(self.a) >= 30:
            self.ok = False   # nearly singular update (or a long run): plain solves from here
            return
        self.b.append(self.solve_t(s))
        self.a.append((s - Hy) / sHy)


#: unknowns from which the Broyden steps' solves reuse one LU (below, a gesv costs less than the bookkeeping)
BROYDEN_LU_MIN = 40


def _solve(A, b):
    # LAPACK's gesv directly: numpy's solve costs 4-7 us more a call on small systems
    # (Duffing H = 1: 4 x 4, ~370 solves in a continuation of 64 points)
    _, _, d, info = _dgesv(A, b)
    if info == 0 and math.isfinite(float(d.sum())):
        return d
    return np.linalg.lstsq(A, b, rcond=None)[0]


def newton(fun: Callable, y0: np.ndarray, tol: float = 1e-9, max_iters: int = 20,
           max_step: float | None = None, reject_slow: bool = False,
           fun_r: Callable | None = None, jac0: np.ndarray | None = None,
           max_lm: int | None = None, broyden: bool = True) -> NewtonResult:
    """Damped Newton with Levenberg-Marquardt fallback for square systems G(y) = 0.

    Parameters
    ----------
    fun : callable
        ``fun(y) -> (G, dG/dy)`` as numpy arrays (they are copied, so buffers may be reused).
    y0 : np.ndarray
        Start.
    tol : float
        Converged when |G| <= tol.
    max_iters : int
        Outer iterations allowed.
    max_step : float, optional
        Trust bound on the norm of a Newton step.
    reject_slow : bool
        Give up early when the residual stops contracting (continuation correctors,
        where a shorter step is the better remedy).
    fun_r : callable, optional
        ``fun_r(y) -> G`` alone. When given, steps are first tried as Broyden
        quasi-Newton steps that need only the residual (an HB Jacobian costs about
        20 residuals); a step that does not halve the residual falls back to a
        full Newton step with a fresh Jacobian.
    jac0 : np.ndarray, optional
        Jacobian approximation at ``y0`` (with ``fun_r``): saves the first
        Jacobian evaluation, e.g. the exact Jacobian at the last branch point.
    broyden : bool
        With ``fun_r``: try the Broyden steps (False: Newton steps only, ``fun_r`` evaluating
        the line search's trial points, so that a rejected trial costs a residual, not a Jacobian).
    max_lm : int, optional
        Levenberg-Marquardt iterations allowed before giving up (None: no limit but
        ``max_iters``). For solves whose failure is cheap to handle (a skipped scan point,
        a bisection instead of a placed trial): there LM creeps for dozens of iterations.
    """
    calls = [0]

    def counted(z):
        calls[0] += 1
        return fun(z)

    r = _newton(counted, y0, tol, max_iters, max_step, reject_slow, fun_r, jac0, max_lm, broyden)
    r.evaluations = calls[0]
    return r


def _newton(fun, y0, tol, max_iters, max_step, reject_slow, fun_r, jac0, max_lm, broyden) -> NewtonResult:
    """:func:`newton`'s iteration (its ``fun`` counted by the caller)."""
    y = np.array(y0, dtype=float)

    def trial(z, need_jac):
        # a rejected trial point needs only its residual: with fun_r the Jacobian (worth
        # 5-30 residuals) is evaluated once a point is accepted, or when asked for
        if fun_r is not None and not need_jac:
            return np.array(fun_r(z)), None
        Gz, Az = fun(z)
        return np.array(Gz), np.array(Az)

    if jac0 is not None and fun_r is not None:
        G, A = np.array(fun_r(y)), np.array(jac0, dtype=float)
        exact = False
    else:
        G, A = (np.array(v) for v in fun(y))
        exact = True
    r = _norm(G)
    lam = None  # None: plain (damped) Newton; a number: Levenberg-Marquardt
    lm = 0
    r_hist = [r]
    broyden_ok = broyden
    inv = None   # the Broyden steps' solves from one LU of their first matrix (False: small system)
    n_broyden = 0
    for it in range(1, max_iters + 1):
        if not np.isfinite(r):
            return NewtonResult(y, False, "residual is not finite", it - 1, r, lm)
        if r <= tol:
            return NewtonResult(y, True, "converged", it - 1, r, lm, A, n_broyden, exact)
        if reject_slow and it > 3 and lam is None and r > (0.5 if broyden_ok else 0.25) * r_hist[-1]:
            # no longer contracting like Newton: a smaller continuation step is cheaper
            if reject_slow:
                return NewtonResult(y, False, f"not contracting (residual {r:.3e})", it - 1, r, lm, A, n_broyden, exact)
        r_hist.append(r)
        accepted = False
        if lam is None and fun_r is not None and broyden_ok:
            if inv is None:
                inv = _InverseUpdates(A) if len(y) >= BROYDEN_LU_MIN else False
            d = inv.solve(-G) if inv and inv.ok else None
            if d is None or not math.isfinite(float(d.sum())):
                if inv:
                    inv.ok = False
                d = _solve(A, -G)
            if max_step is not None and _norm(d) > max_step:
                d *= max_step / _norm(d)
            Gn = np.array(fun_r(y + d))
            rn = _norm(Gn)
            if np.isfinite(rn) and rn < 0.5 * r:
                dd = d @ d
                if dd > 0:
                    if inv and inv.ok:
                        inv.update(d, Gn - G)
                    A = A + np.outer(Gn - G - A @ d, d) / dd  # Broyden's good update
                y, G, r = y + d, Gn, rn
                n_broyden += 1
                exact = False
                continue
            broyden_ok = False  # this solve needs true Jacobians from here on
            G, A = (np.array(v) for v in fun(y))
            exact = True
        if lam is None:
            d = _solve(A, -G)
            if r <= 1e3 * tol and _norm(d) <= 1e-10 * (1.0 + _norm(y)):
                # a piecewise-smooth residual (a friction sample on its kink) can stall Newton
                # just above tol although the iterate no longer moves: that is converged
                return NewtonResult(y, True, "converged (step below round-off)", it - 1, r, lm, A, n_broyden, exact)
            if max_step is not None and _norm(d) > max_step:
                d *= max_step / _norm(d)
            alpha = 1.0
            A_far = None
            for _ in range(3 if reject_slow else 5):
                Gn, An = trial(y + alpha * d, A_far is None)
                rn = _norm(Gn)
                if np.isfinite(rn) and rn < r:
                    y, G, r = y + alpha * d, Gn, rn
                    A = An if An is not None else np.array(fun(y)[1])
                    accepted = True
                    break
                if A_far is None:
                    A_far = An
                alpha *= 0.5
            if not accepted and A_far is not None:
                # a root across a kink of a piecewise-smooth residual (stick-slip): Newton
                # cycles between the two sides; the far side's Jacobian is the right one there
                d = _solve(A_far, -G)
                Gn, An = fun(y + d)
                rn = _norm(Gn)
                if np.isfinite(rn) and rn < r:
                    y, G, A, r = y + d, np.array(Gn), np.array(An), rn
                    accepted = True
            if not accepted:
                # the Newton direction does not descend: the system is near-singular here
                lam = 1e-3 * max(1.0, float(np.max(np.diag(A.T @ A))))
        if not accepted:
            if reject_slow and lm >= 2:
                # LM creeps at a corner; in continuation a shorter step is the cheaper cure
                return NewtonResult(y, False, f"Levenberg-Marquardt too slow (residual {r:.3e})", it - 1, r, lm,
                                    A, n_broyden, exact)
            if max_lm is not None and lm >= max_lm:
                return NewtonResult(y, False, f"{lm} Levenberg-Marquardt steps did not converge (residual {r:.3e})",
                                    it - 1, r, lm, A, n_broyden, exact)
            lm += 1
            AtA, g = A.T @ A, A.T @ G
            I = np.eye(len(y))
            for _ in range(14):
                d = _solve(AtA + lam * I, -g)
                Gn, An = trial(y + d, False)
                rn = _norm(Gn)
                if np.isfinite(rn) and rn < r:
                    y, G, r = y + d, Gn, rn
                    A = An if An is not None else np.array(fun(y)[1])
                    lam /= 10.0
                    if lam < 1e-12:
                        lam = None  # well-conditioned again: back to Newton
                    break
                lam *= 10.0
            else:
                return NewtonResult(y, False, f"no descent step (residual {r:.3e})", it, r, lm, A, n_broyden, exact)
    ok = r <= tol
    return NewtonResult(y, ok, "converged" if ok else
                        f"no convergence in {max_iters} iterations (residual {r:.3e})", max_iters, r, lm, A,
                        n_broyden, exact)


def solve_fixed(hb: HarmonicBalance, omega: float, x0=None, p=None, tol: float = 1e-9,
                max_iters: int = 50) -> NewtonResult:
    """Solve R(X, omega) = 0 at a fixed speed (rad/s) from ``x0`` (zeros: the linear solution)."""
    p = hb.model.param_values if p is None else p
    x0 = hb.zero() if x0 is None else x0

    def fun(x):
        R, J, _ = hb.jacobian(x, omega, p)
        return R, J

    return newton(fun, x0, tol=tol, max_iters=max_iters)


@dataclass
class Fold:
    """A turning point of the branch (dOmega/ds = 0).

    Attributes
    ----------
    index : int
        Index of the first point past the fold.
    omega : float
        Estimated speed of the fold, rad/s.
    rpm : float
        The same in rpm.
    kind : str
        ``"turn back"`` (Omega starts decreasing) or ``"turn forward"``.
    """

    index: int
    omega: float
    rpm: float
    kind: str


@dataclass
class Gap:
    """A stretch the continuation could not follow and jumped over.

    Attributes
    ----------
    index : int
        Index of the first point after the gap (the start of a new segment).
    omega_from, omega_to : float
        Highest speed reached before the gap and the speed solved after it, rad/s.
    reason : str
        Why the branch could not be followed there.
    backfilled : bool
        The branch after the restart was followed backwards below ``omega_from``: the
        speed range is covered (``index`` is then the first of those points).
    closed : bool
        The branch before the gap closed on itself (a loop, traced whole): nothing of it
        continues into the gap.
    """

    index: int
    omega_from: float
    omega_to: float
    reason: str
    backfilled: bool = False
    closed: bool = False


@dataclass
class FrequencyResponse:
    """A branch of steady-state harmonic-balance solutions.

    Attributes
    ----------
    omega : np.ndarray
        Speed of each point, rad/s, in branch order.
    x : np.ndarray
        Scaled HB coefficients, one row per point (see :class:`HarmonicBalance`).
    residual : np.ndarray
        Scaled residual norm |R| at each point.
    newton_iters : np.ndarray
        Newton iterations of each point's corrector.
    folds : list of Fold
        Turning points traversed.
    success : bool
        Whether the branch reached omega_max.
    message : str
        How the continuation ended.
    hb : HarmonicBalance
        The discretisation the points belong to.
    p : np.ndarray
        Model parameters used.
    tangent_omega : np.ndarray
        Omega-component of the unit tangent at each point (sign: direction).
    n_evaluations : int
        Residual-and-Jacobian evaluations.
    n_residuals : int
        Residual-only evaluations (Broyden steps).
    wall_time : float
        Seconds spent.
    rejected_steps : int
        Corrector failures that halved the step.
    lm_points : int
        Points whose corrector needed Levenberg-Marquardt steps.
    kinks : int
        Corners of the piecewise-smooth branch (stick-slip thresholds) left along
        one-sided null directions.
    retraces : int
        Rollbacks after the branch retraced itself (``ContinuationSettings.retrace``).
    reoriented : int
        Points past a corner whose tangent the determinant orientation reversed against
        the secant (the branch turns there by more than 90 degrees; ``_Tracer.orientation``).
    corners : int
        Corners passed by a fixed-speed step where the corrector failed at ``step_min``
        (``_Tracer.pass_corner``; each a gap before).
    crossed : int
        Steps across a corner taken at the size where the corner was seen, not halved down
        to it (``_Tracer.crossed_corner``).
    gaps : list of Gap
        Restarts past stretches that could not be followed (see ``max_jumps``).
    segment : np.ndarray
        Segment number of each point (incremented at every gap).
    """

    omega: np.ndarray
    x: np.ndarray
    residual: np.ndarray
    newton_iters: np.ndarray
    folds: list
    success: bool
    message: str
    hb: HarmonicBalance
    p: np.ndarray
    tangent_omega: np.ndarray
    n_evaluations: int = 0
    n_residuals: int = 0
    wall_time: float = 0.0
    rejected_steps: int = 0
    lm_points: int = 0
    kinks: int = 0
    corners: int = 0
    retraces: int = 0
    reoriented: int = 0
    crossed: int = 0
    gaps: list = field(default_factory=list)
    segment: np.ndarray | None = None
    settings: ContinuationSettings | None = None

    @property
    def rpm(self) -> np.ndarray:
        return self.omega * RPM

    def __len__(self):
        return len(self.omega)

    def coefficients(self, i: int) -> np.ndarray:
        """Physical coefficients of point i, (n_dof x 2H+1), columns [0, s1, c1, ...]."""
        return self.hb.coefficient_matrix(self.x[i])

    def stats(self) -> dict:
        return {
            "points": int(len(self.omega)),
            "folds": len(self.folds),
            "success": bool(self.success),
            "message": self.message,
            "newton_iterations_total": int(np.sum(self.newton_iters)),
            "newton_iterations_mean": float(np.mean(self.newton_iters)) if len(self.omega) else 0.0,
            "residual_max": float(np.max(self.residual)) if len(self.omega) else float("nan"),
            "evaluations": int(self.n_evaluations),
            "residual_evaluations": int(self.n_residuals),
            "rejected_steps": int(self.rejected_steps),
            "levenberg_marquardt_points": int(self.lm_points),
            "kinks": int(self.kinks),
            "corners": int(self.corners),
            "retraces": int(self.retraces),
            "reoriented": int(self.reoriented),
            "crossed_corners": int(self.crossed),
            "gaps": len(self.gaps),
            "wall_time_s": float(self.wall_time),
        }


class Counter:
    """Scaled (X, w) interface to the HB equations that counts evaluations."""

    def __init__(self, hb, p, oscale):
        self.hb, self.p, self.oscale, self.n, self.n_r = hb, p, oscale, 0, 0

    def __call__(self, y):
        self.n += 1
        R, Jx, Jo = self.hb.jacobian(y[:-1], y[-1] * self.oscale, self.p)
        return R, Jx, Jo * self.oscale

    def r(self, y):
        self.n_r += 1
        return self.hb.residual_fast(y[:-1], y[-1] * self.oscale, self.p)


_Counter = Counter


def oriented_tangent(jac, t_ref):
    """(:func:`bordered_tangent`, sign of det [dR/dy; t] for that tangent t, 0 if singular).

    The bordered solve's LU gives the sign: with [dR/dy; t_ref] z = e_n, z is the cofactor
    vector of the last row over det [dR/dy; t_ref], so det [dR/dy; z/|z|] = det [dR/dy; t_ref] |z|
    (one LU where the tangent and :func:`_orientation` took two).
    """
    lu, piv, z, info = _dgesv(*_bordered_system(jac, t_ref))
    if info != 0 or not math.isfinite(float(z.sum())):
        t = bordered_tangent(jac, t_ref)
        return t, _orientation(jac, t)
    neg = int(np.count_nonzero(np.diagonal(lu) < 0)) + int(np.count_nonzero(piv != np.arange(len(piv))))
    return z / _norm(z), -1.0 if neg % 2 else 1.0


def _bordered_system(jac, t_ref):
    """[dR/dy; t_ref] and the right-hand side (0, ..., 0, 1) of the bordered tangent solve."""
    b = np.zeros(jac.shape[0] + 1)
    b[-1] = 1.0
    return np.vstack([jac, t_ref[None, :]]), b


def bordered_tangent(jac, t_ref):
    """Unit tangent of the branch R(y) = 0 from its Jacobian ``jac`` (n x n+1) at a point.

    The solution t of [dR/dy; t_ref] t = (0, ..., 0, 1), normalised: the null vector of
    dR/dy oriented along the reference direction ``t_ref`` (the previous tangent or a secant).
    """
    t = _solve(*_bordered_system(jac, t_ref))
    return t / np.linalg.norm(t)


def _jacobian(F, y) -> np.ndarray:
    """[dR/dX, dR/dw] of ``F`` (a :class:`Counter`) at ``y``, n x (n+1)."""
    R, Jx, Jo = F(y)
    return np.hstack([Jx, Jo[:, None]])


def _null(jac) -> np.ndarray:
    """Unit null direction (unoriented) of an n x (n+1) Jacobian."""
    return np.linalg.svd(jac)[2][-1]


def null_direction(F, y):
    """Unit null direction (unoriented) of the Jacobian [dR/dX, dR/dw] of ``F`` (a :class:`Counter`) at ``y``."""
    return _null(_jacobian(F, y))


_null_direction = null_direction


def _orientation(jac, t) -> float:
    """Sign of det [dR/dy; t] for the Jacobian ``jac`` (its first n rows; 0 if singular)."""
    return float(np.linalg.slogdet(np.vstack([jac[:jac.shape[1] - 1], t[None, :]]))[0])


def _kink_step(F, yk, tk, y_prev, ds, s):
    """Try to leave a corner of the branch along one-sided null directions.

    A found point is kept if its secant does not run back along the way we came (angle
    test); where no candidate passes that, a stick/slip corner may turn the branch back by
    more than 120 degrees (measured: the 3D drum with gravity, located transitions, H = 5,
    N = 256, 14.5029 rad/s, a turn of 158 degrees, a gap to 16.36 rad/s before), and the
    orientation sign det [dR/dy; t], which a branch of a continuous piecewise-smooth residual
    keeps across a facet (see ``_Tracer.orientation``), tells the outgoing piece from the
    incoming one. Not the orientation first: where more than two pieces meet within the
    step it admits more than one way out (2D drum with gravity at 15.0992 rad/s, 3D drum
    with gravity at H = 3 near 5.28 rad/s: the branch closed on itself).

    Returns (NewtonResult, y_new, t_new) or None.
    """
    J_k = _jacobian(F, yk)
    o_in = _orientation(J_k, tk)
    J_ahead = _jacobian(F, yk + ds * tk)
    cands = [(_null(J_k), J_k), (_null(J_ahead), J_ahead), (tk, J_k)]
    back = None if y_prev is None else (yk - y_prev) / max(np.linalg.norm(yk - y_prev), 1e-300)
    solved = {}

    def solve(i, sign):
        if (i, sign) not in solved:
            d = sign * cands[i][0]

            def G(z, d=d):
                R, Jx, Jo = F(z)
                return np.append(R, d @ (z - yk) - ds), np.vstack([np.hstack([Jx, Jo[:, None]]), d[None, :]])

            def Gr(z, d=d):
                return np.append(F.r(z), d @ (z - yk) - ds)

            # a candidate that leads nowhere runs all max_iters, each with up to five line-search
            # trials: residuals for the rejected ones (3D drum, H = 12: 26-67 Jacobians a failed solve)
            rc = newton(G, yk + ds * d, tol=s.tol, max_iters=s.max_iters, max_step=2.0 * ds, fun_r=Gr, broyden=False)
            nul = None
            if rc.success:
                J_n = _jacobian(F, rc.x)
                t_n = _null(J_n)
                nul = (t_n, _orientation(J_n, t_n))
            solved[i, sign] = (rc, nul)
        return solved[i, sign]

    # first the angle to the way we came (the rule that passes most corners, kept because where
    # more than two pieces meet within the step, the orientation admits more than one way out:
    # the 3D drum with gravity at H = 3 near 5.28 rad/s, where the orientation's first choice
    # led the branch round a closed loop and left two gaps)
    for i in range(len(cands)):
        for sign in (1.0, -1.0):
            if back is not None and float(sign * cands[i][0] @ back) < -0.5:
                continue
            rc, nul = solve(i, sign)
            if nul is None:
                continue
            sec = rc.x - yk
            if back is not None and float(sec @ back) < -0.5 * np.linalg.norm(sec):
                continue
            tn = nul[0] if float(nul[0] @ sec) >= 0 else -nul[0]
            return rc, rc.x, tn
    # none: a corner that turns the branch back by more than ~120 degrees, where the angle test
    # takes the outgoing piece for the incoming one; the orientation tells them apart
    if o_in != 0:
        for i, (d0, J_d) in enumerate(cands):
            o_d = _orientation(J_d, d0)
            # the sign the orientation of the candidate's own piece says first, the other one
            # too: where two facets meet within the step that piece need not be the outgoing
            # one; the found point's orientation decides
            for sign in ((1.0, -1.0) if o_d in (o_in, 0.0) else (-1.0, 1.0)):
                rc, nul = solve(i, sign)
                if nul is None or nul[1] == 0:
                    continue
                sec = rc.x - yk
                tn = nul[0] if nul[1] == o_in else -nul[0]
                if back is not None and float(sec @ back) < -RETRACE_COS * np.linalg.norm(sec) \
                        and float(tn @ tk) < -RETRACE_COS:
                    # straight back along the way we came (within 0.8 degrees), its tangent reversed:
                    # the incoming piece, not a turn. A backstop: the reversal measured on the gravity
                    # load cases (heavy case, k 6000, muN 204.78, kd 200000, a backward trace at
                    # 14.4164 rad/s turned by 179.997 degrees and went to and fro along itself) came
                    # from a backward trace that passed no previous point (back = None, where this
                    # test cannot act either); with its own previous point the angle rule above takes
                    # a way out first, and this keeps the orientation fallback from the way back
                    continue
                if float(tn @ sec) > 0:  # oriented along the branch it leads away from y_k
                    return rc, rc.x, tn
    return None


#: cosine of the turn (179.2 degrees) beyond which a kink step's way out is the way we came
RETRACE_COS = 0.9999


def frequency_response(hb: HarmonicBalance, settings: ContinuationSettings, p=None, x0=None,
                       progress: Callable[[float], None] | None = None,
                       on_point: Callable[[np.ndarray, float], None] | None = None) -> FrequencyResponse:
    """Follow the HB branch from ``omega_min`` to ``omega_max`` by arc-length continuation.

    Parameters
    ----------
    hb : HarmonicBalance
        Frequency-domain equations.
    settings : ContinuationSettings
        Range and step control.
    p : np.ndarray, optional
        Model parameters (defaults to the model's values).
    x0 : np.ndarray, optional
        Start guess at omega_min (zeros: Newton's first step is the linear solution).
    progress : callable, optional
        Called with the current speed (rad/s) after each accepted point.
    on_point : callable, optional
        Called with ``(x, omega)`` of each accepted point: its scaled coefficients (a read-only
        view of the stored copy) and speed (rad/s), equal to the bit to that row of the result
        (e.g. to analyse the points while the branch is traced, :meth:`wm_casadi.worker.RunWorker.on_point`).
        A point that a retrace later removes was reported too.

    Returns
    -------
    FrequencyResponse
        Every accepted point. Where the branch cannot be followed (after step
        halving to ``step_min`` or a stall) it is restarted beyond the highest
        speed reached and the gap is listed; ``success`` is False, with a
        message naming the speed reached, when that fails too.
    """
    return _Tracer(hb, settings, p, progress, on_point).run(x0)


def bridge_gap(fr: FrequencyResponse, gap: Gap, max_points: int = 400, spent: list | None = None
               ) -> FrequencyResponse | None:
    """The stretch of branch ``fr`` skipped at ``gap``, traced backwards from the point after it.

    The continuation restarts past a place where it could not go on (a corner of the
    piecewise-smooth branch that the corrector failed at, a stall); the stretch it skipped may
    hold a higher response (a stick/slip tongue behind a narrow neck) or nothing at all (the
    branch passes the corner and comes back as the lower branch of a jump). The branch after the
    restart, followed against its direction with the same corrector and step control, shows
    which: if it passes within a fraction of a step of the last point before the gap, the
    branch is connected and its points are the skipped stretch. Measured on the 2D drum with
    gravity (light load case, N = 128): a jump down at 15.09 rad/s whose upper branch turns back
    to a corner at 14.160 rad/s, 360.7 N; the lower branch followed backwards from the restart at
    15.08 rad/s climbs to 360.66 N at 14.1604 rad/s and meets it after 34 points.

    Where the branch before the gap closed on itself (``gap.closed``: a loop traced whole, which
    does not run into the gap), a backward trace that leaves the speed range instead also
    settles it: both pieces are then traced whole. (The gravity load cases' heavy case, k 6000,
    muN 204.78, kd 200000, was once settled so, wrongly: the trace turned back on itself at a
    kink fold at 14.4164 rad/s and left the range along the forward branch. With kink steps that
    know the trace's own previous point it meets the point before that gap after 281 points,
    13.96-15.77 rad/s, a stretch that peaks at 455 N.)

    Parameters
    ----------
    fr : FrequencyResponse
        A branch with ``gap`` among its gaps.
    gap : Gap
        The gap to bridge (``gap.index`` the first point after it).
    max_points : int
        Points followed at most.
    spent : list, optional
        The trace's evaluations are appended to it, also when it returns None.

    Returns
    -------
    FrequencyResponse or None
        The connecting stretch in branch order, from the meeting point (the last before the gap)
        to the point after the gap, both included (for a closed gap: the backward trace, from its
        last point inside the range to the point after the gap); None if the backward trace did
        not settle it within ``max_points`` (then the stretch stays unknown). Its
        ``n_evaluations`` counts the trace.
    """
    s = fr.settings
    i = int(gap.index)
    if s is None or i < 1 or i >= len(fr):
        return None
    tr = _Tracer(fr.hb, s, fr.p, None)
    try:
        return _bridge(fr, gap, max_points, tr, i)
    finally:
        if spent is not None:
            spent.append(tr.F.n)


def _bridge(fr, gap, max_points, tr, i):
    """:func:`bridge_gap`'s backward trace of ``fr`` from its point ``i`` with the tracer ``tr``."""
    sc = tr.oscale
    y_end = np.append(fr.x[i - 1], fr.omega[i - 1] / sc)
    y0 = np.append(fr.x[i], fr.omega[i] / sc)
    if i + 1 < len(fr) and fr.segment[i + 1] == fr.segment[i]:
        ref = np.append(fr.x[i + 1], fr.omega[i + 1] / sc) - y0  # branch order
    else:
        ref = tr.e_w
    got = [(y0, 0.0, 0)]
    y_prev = y0
    for yn, rc, _ in tr.backward(y0, tr.tangent(y0, ref)):
        got.append((yn, rc.residual, rc.iterations))
        # met: the last point before the gap lies within a tenth of this step's chord of it, or
        # within 1e-3 of its size (the corrector stops short of a corner in ever smaller steps:
        # measured, 6.6e-4 of a point of norm 6.3 after 36 points)
        seg = yn - y_prev
        h = float(np.linalg.norm(seg))
        lam = min(1.0, max(0.0, float((y_end - y_prev) @ seg) / max(h * h, 1e-300)))
        if np.linalg.norm(y_prev + lam * seg - y_end) <= max(0.1 * h, 1e-3 * (1.0 + np.linalg.norm(y_end))):
            got[-1] = (y_end, 0.0, 0)
            return _piece(got[::-1], tr, fr, f"bridged the gap at {gap.omega_from:.6g} rad/s in {len(got)} points")
        if yn[-1] < tr.w_lo or yn[-1] > tr.w_end:
            if gap.closed:
                # the branch before the gap is a closed loop (nothing of it runs into the gap) and
                # the one after it, followed backwards, leaves the speed range: both are traced
                # whole, so the gap hides no part of either. The last step is cut at the range's end
                w_b = tr.w_end if yn[-1] > tr.w_end else tr.w_lo
                lam = (w_b - y_prev[-1]) / (yn[-1] - y_prev[-1])
                r = tr.fixed(y_prev[:-1] + lam * (yn[:-1] - y_prev[:-1]), w_b)
                if not r.success:
                    return None
                got[-1] = (np.append(r.x, w_b), r.residual, r.iterations)
                return _piece(got[::-1], tr, fr, f"the branch after the gap at {gap.omega_from:.6g} rad/s "
                              f"followed backwards to {yn[-1] * sc:.6g} rad/s, out of the range")
            return None
        if len(got) > max_points:
            return None
        y_prev = yn
    return None


def _piece(got, tr, fr, message) -> FrequencyResponse:
    """The points ``got`` = [(y, residual, iterations), ...] (scaled y) as a branch piece."""
    sc = tr.oscale
    P = np.array([g[0] for g in got])
    return FrequencyResponse(
        omega=P[:, -1] * sc, x=P[:, :-1], residual=np.array([g[1] for g in got]),
        newton_iters=np.array([g[2] for g in got], int), folds=[], success=True, message=message, hb=fr.hb,
        p=fr.p, tangent_omega=np.zeros(len(P)), n_evaluations=tr.F.n, n_residuals=tr.F.n_r,
        wall_time=time.perf_counter() - tr.t0, segment=np.zeros(len(P), int), settings=fr.settings)


class _Tracer:
    """The state of one continuation and its pieces (see :func:`frequency_response`).

    * start: :meth:`start` (fixed-speed solve at ``omega_min``; :meth:`fixed_homotopy`
      for a mechanism whose mean is not held at rest);
    * predictor: :meth:`predict` (tangent step, landing on ``omega_max``);
    * corrector: :meth:`correct` (Newton on the bordered plane, the sphere for sharp
      kinks, one-sided null directions at a corner of the piecewise-smooth residual);
    * step control: :meth:`control_step` (from the corrector's effort), :meth:`reject`
      (halve after a failure; at ``step_min`` first :meth:`pass_corner`, a fixed-speed step);
    * restart: :meth:`restart` (past the highest speed reached, after a stall, a corrector
      failure at ``step_min`` or a branch turning back below ``omega_min``; a gap each).
    """

    def __init__(self, hb: HarmonicBalance, settings: ContinuationSettings, p, progress, on_point=None):
        s = self.s = settings
        self.hb = hb
        self.p = np.asarray(hb.model.param_values if p is None else p, dtype=float)
        self.t0 = time.perf_counter()
        self.oscale = s.omega_scale or (s.omega_max - s.omega_min)
        self.F = _Counter(hb, self.p, self.oscale)
        self.n = hb.n_x
        self.e_w = np.append(np.zeros(self.n), 1.0)
        self.progress = progress
        self.on_point = on_point
        self.pts, self.res, self.its, self.tw, self.seg = [], [], [], [], []
        self.folds: list = []
        self.gaps: list = []
        self.stats = {"rejected": 0, "lm": 0, "kinks": 0, "retraces": 0, "reoriented": 0, "corners": 0,
                      "crossed": 0}
        # (y_k, ds, t, y) of the last step from y_k that converged but turned by more than max_angle
        self.turned = None
        self.tan = []  # full unit tangents of the accepted points (retrace check)
        self.ds_cap, self.cap_left = math.inf, 0
        self._P, self._P_n = np.zeros((0, hb.n_x + 1)), 0
        self.closed = None
        self.mean_idx = np.arange(hb.n_dof) if hb.settings.mean else np.zeros(0, int)
        self.w_end = s.omega_max / self.oscale
        self.w_lo = s.omega_min / self.oscale
        self.cos_max = math.cos(math.radians(s.max_angle))
        # current point, tangent, step; exact [dR/dX, dR/dw] at the last accepted point
        self.y = self.t = None
        self.back_prev = None   # [previous point] while a backward trace runs
        self._o_memo = None     # (y, t, orientation) of the current point (orientation_from)
        self.ds = s.step
        self.J_last = None
        self.top = None

    # ------------------------------------------------------------------ bookkeeping
    def finish(self, success, message) -> FrequencyResponse:
        n, st = self.n, self.stats
        P = np.array(self.pts) if self.pts else np.zeros((0, n + 1))
        return FrequencyResponse(
            omega=P[:, -1] * self.oscale, x=P[:, :-1], residual=np.array(self.res),
            newton_iters=np.array(self.its, int), folds=self.folds, success=success, message=message,
            hb=self.hb, p=self.p, tangent_omega=np.array(self.tw), n_evaluations=self.F.n,
            n_residuals=self.F.n_r, wall_time=time.perf_counter() - self.t0, rejected_steps=st["rejected"],
            lm_points=st["lm"], kinks=st["kinks"], retraces=st["retraces"], reoriented=st["reoriented"],
            corners=st["corners"], crossed=st["crossed"],
            gaps=self.gaps, segment=np.array(self.seg, int), settings=self.s)

    def accept(self, y, r: NewtonResult, t):
        self.pts.append(np.array(y)); self.res.append(r.residual); self.its.append(r.iterations)
        self.tw.append(t[-1]); self.seg.append(len(self.gaps)); self.tan.append(np.array(t))
        self.stats["lm"] += r.lm_steps > 0
        if self.on_point is not None:
            y = self.pts[-1]
            x = y[:-1]
            x.flags.writeable = False
            self.on_point(x, float(y[-1] * self.oscale))
        if self.progress:
            self.progress(y[-1] * self.oscale)

    def previous_point(self):
        """The point before the current one on the trace being followed (None at its start):
        the forward branch's, or a backward trace's own (:meth:`backward`)."""
        if self.back_prev is not None:
            return self.back_prev[0]
        pts = self.pts
        return pts[-2] if len(pts) > 1 else None

    def tangent(self, y, t_ref, jac=None):
        return bordered_tangent((_jacobian(self.F, y) if jac is None else jac)[:self.n], t_ref)

    def orientation_from(self, y, t, jac=None) -> float:
        """:meth:`orientation` at the current point of the trace, computed once per point
        (every corrector attempt from it asks, a rejected step's too)."""
        memo = self._o_memo
        if memo is not None and memo[0] is y and memo[1] is t:
            return memo[2]
        o = self.orientation(y, t, jac)
        self._o_memo = (y, t, o)
        return o

    def forward_tangent(self, y):
        t = self.tangent(y, self.e_w)
        return -t if t[-1] < 0 else t

    # ------------------------------------------------------------ fixed-speed solves
    def fixed(self, x_guess, w):
        def fun(x):
            R, Jx, _ = self.F(np.append(x, w))
            return R, Jx
        return newton(fun, x_guess, tol=self.s.tol, max_iters=max(50, self.s.max_iters))

    def fixed_homotopy(self, w):
        """Solve at speed w from rest through an artificial stiffness on the mean, relaxed to zero.

        A mechanism has no stiffness along its zero-energy path, so Newton from rest
        wanders off. The term eps * X0 added to the mean equations anchors it at
        eps = 1; the solution is then followed by pseudo-arc-length in (X, eps)
        down to eps = 0, because as eps shrinks the mean drifts far along the path
        and the eps-path may fold.
        """
        s, n, F, mean_idx, hb = self.s, self.n, self.F, self.mean_idx, self.hb

        def fun(z):
            x, eps = z[:-1], z[-1]
            R, Jx, _ = F(np.append(x, w))
            R = R.copy(); Jx = Jx.copy()
            R[mean_idx] += eps * x[mean_idx]
            Jx[mean_idx, mean_idx] += eps
            Je = np.zeros(n); Je[mean_idx] = x[mean_idx]
            return R, np.hstack([Jx, Je[:, None]])

        r = newton(lambda x: (lambda R, J: (R, J[:, :-1]))(*fun(np.append(x, 1.0))), hb.zero(),
                   tol=s.tol, max_iters=50)
        if not r.success:
            return r
        z = np.append(r.x, 1.0)
        _, J = fun(z)
        tz = _null(J)
        if tz[-1] > 0:
            tz = -tz
        h = 0.05
        for _ in range(2000):
            zp = z + h * tz
            if zp[-1] < 0.0:
                # land on eps = 0
                rr = self.fixed(z[:-1] + (zp[:-1] - z[:-1]) * z[-1] / (z[-1] - zp[-1]), w)
                if rr.success:
                    return rr
                h *= 0.5
                if h < 1e-8:
                    return rr
                continue
            zk, tk = z, tz

            def G(q):
                R, J = fun(q)
                return np.append(R, tk @ (q - zk) - h), np.vstack([J, tk[None, :]])

            rc = newton(G, zp, tol=s.tol, max_iters=10, reject_slow=True)
            if not rc.success:
                h *= 0.5
                if h < 1e-8:
                    return NewtonResult(z[:-1], False, f"artificial-stiffness homotopy stalled at eps = "
                                        f"{z[-1]:.3g} ({rc.message})", rc.iterations, rc.residual)
                continue
            z = rc.x
            A = np.vstack([rc.jac[:n], tk[None, :]])
            b = np.zeros(n + 1); b[-1] = 1.0
            tz = _solve(A, b); tz /= np.linalg.norm(tz)
            h = min(0.5, h * (1.5 if rc.iterations <= 3 else 0.7))
        return NewtonResult(z[:-1], False, "artificial-stiffness homotopy: too many steps", 0, float("nan"))

    def start(self, x0):
        """First point at omega_min; None if there is no solution (then ``self.message``)."""
        s = self.s
        w0 = self.w_lo
        r0 = self.fixed(self.hb.zero() if x0 is None else np.asarray(x0, float), w0)
        if not r0.success and len(self.mean_idx):
            # a mechanism: nothing holds the mean at rest, anchor it and let go (see fixed_homotopy)
            r0 = self.fixed_homotopy(w0)
        if not r0.success:
            self.message = (f"no solution at omega_min = {s.omega_min:g} rad/s "
                            f"({s.omega_min * RPM:.1f} rpm): {r0.message}")
            return None
        y = np.append(r0.x, w0)
        t = self.forward_tangent(y)
        self.accept(y, r0, t)
        self.y, self.t = y, t
        self.top = {"w": y[-1], "y": y.copy(), "since": 0, "arc": 0.0}
        return y

    # ------------------------------------------------------------------- restart
    def jump(self, reason, closed: bool = False):
        """Restart past the highest speed reached; returns (y, t) or None."""
        s, top = self.s, self.top
        if len(self.gaps) >= s.max_jumps:
            return None
        yb = top["y"]
        for k in range(7):
            w = min(yb[-1] * (1.0 + s.jump * 2 ** k), self.w_end)
            if w <= yb[-1]:
                return None
            r = self.fixed(yb[:-1], w)
            if not r.success:
                # no solution near the old one (a fold of a mechanism's drifting branch):
                # start afresh from rest, as at omega_min
                r = self.fixed(self.hb.zero(), w)
            if not r.success and len(self.mean_idx):
                r = self.fixed_homotopy(w)
            if r.success:
                gap = Gap(len(self.pts), float(yb[-1] * self.oscale), float(w * self.oscale), reason, closed=closed)
                self.gaps.append(gap)
                yn = np.append(r.x, w)
                tn = self.forward_tangent(yn)
                back = self.backfill(yn, tn, yb[-1])
                for yy, rr, tt in back:
                    self.accept(yy, rr, tt)
                gap.backfilled = bool(back)
                self.accept(yn, r, tn)
                top.update(w=w, y=yn.copy(), since=0, arc=0.0)
                return yn, tn
        return None

    def backfill(self, y0, t0, w_stop):
        """Follow the branch through ``y0`` backwards (against ``t0``) until below ``w_stop``.

        Returns the points in forward order (with forward tangents) if it got there within
        ``settings.backfill`` points, else an empty list. Uses the same corrector and step
        control as the forward continuation; the forward state is restored.
        """
        s = self.s
        if not s.backfill:
            return []
        saved = (self.y, self.t, self.ds, self.J_last, self.back_prev)
        got = []
        try:
            for yn, rc, tn in self.backward(y0, t0):
                got.append((yn, rc, -tn))
                if yn[-1] < w_stop:
                    return got[::-1]
                if yn[-1] < self.w_lo or yn[-1] > self.w_end or len(got) >= s.backfill:
                    return []
            return []
        finally:
            self.y, self.t, self.ds, self.J_last, self.back_prev = saved

    def backward(self, y0, t0):
        """Follow the branch through ``y0`` against ``t0`` with the corrector and step control.

        Yields ``(y, NewtonResult, tangent)`` for every accepted point (the tangent along the
        way followed); the step for the next one is set when the caller asks for it. Ends when
        the corrector fails at ``step_min``. Overwrites the current state (``y``, ``t``, ``ds``,
        ``J_last``): a caller that goes on afterwards saves it.
        """
        s = self.s
        self.y, self.t, self.ds, self.J_last = y0, -t0, s.step, None
        # the way this trace came (for kink steps), not the forward branch's
        self.back_prev = [None]
        while True:
            ok, rc, yn, tn, jac_n = self.correct(self.y + self.ds * self.t)
            if not ok:
                self.ds *= 0.5
                if self.ds < s.step_min:
                    return
                continue
            self.back_prev[0] = self.y
            self.y, self.t = yn, tn
            self.J_last = np.array(jac_n[:self.n]) if jac_n is not None else None
            yield yn, rc, tn
            self.control_step(rc)

    def restart(self, reason, closed: bool = False) -> bool:
        """Jump past the highest speed reached and reset the step; False if that failed."""
        got = self.jump(reason, closed)
        if got is None:
            return False
        self.y, self.t = got
        self.J_last = None
        self.ds = self.s.step
        return True

    # ----------------------------------------------------------------- predictor
    def predict(self):
        """Tangent predictor; lands exactly on omega_max when the step passes it.

        Returns ``("point", yp)``, ``("done", None)`` (omega_max reached and accepted) or
        ``("retry", None)`` (step halved).
        """
        s, y, t, ds = self.s, self.y, self.t, self.ds
        yp = y + ds * t
        if yp[-1] > self.w_end and t[-1] > 0:
            w_end = self.w_end
            frac = (w_end - y[-1]) / (yp[-1] - y[-1]) if yp[-1] != y[-1] else 1.0
            rend = self.fixed(y[:-1] + frac * (yp[:-1] - y[:-1]), w_end)
            if rend.success and np.linalg.norm(np.append(rend.x, w_end) - y) <= 2 * ds:
                self.accept(np.append(rend.x, w_end), rend, t)
                return "done", None
            self.ds *= 0.5
            return "retry", None
        return "point", yp

    # ----------------------------------------------------------------- corrector
    def correct(self, yp):
        """Corrector from the prediction ``yp``.

        Returns (ok, rc, yn, tn, jac_n): success, the Newton result, the new point, its
        tangent and the exact extended Jacobian there (None if not available).
        """
        s, F, yk, tk, ds = self.s, self.F, self.y, self.t, self.ds

        def G_plane(z):
            R, Jx, Jo = F(z)
            return np.append(R, tk @ (z - yk) - ds), np.vstack([np.hstack([Jx, Jo[:, None]]), tk[None, :]])

        def G_sphere(z):
            R, Jx, Jo = F(z)
            dz = z - yk
            return (np.append(R, 0.5 * (dz @ dz - ds * ds) / ds),
                    np.vstack([np.hstack([Jx, Jo[:, None]]), (dz / ds)[None, :]]))

        def Gr_plane(z):
            return np.append(F.r(z), tk @ (z - yk) - ds)

        def Gr_sphere(z):
            dz = z - yk
            return np.append(F.r(z), 0.5 * (dz @ dz - ds * ds) / ds)

        ok, rc, tn, yn, jac_n = False, None, None, None, None
        J_last = self.J_last
        # the sphere fallback is for sharp kinks, which matter once the step is small
        tries = (G_plane, G_sphere) if ds <= 1e-2 else (G_plane,)
        for G in (tries if s.method == "pseudo" else (G_sphere,)):
            rc = newton(G, yp, tol=s.tol, max_iters=s.max_iters, max_step=max(ds, 1e-12) * 2.0,
                        reject_slow=True, fun_r=(Gr_plane if G is G_plane else Gr_sphere) if s.broyden else None,
                        jac0=np.vstack([J_last, tk[None, :]]) if (s.broyden and J_last is not None) else None)
            if not rc.success:
                # A sharp kink of a friction branch can turn it back by more than 90 degrees:
                # then the plane ahead misses the branch, but the sphere around y_k still cuts it.
                continue
            yn = rc.x
            sec = yn - yk
            # the exact Jacobian at the new point gives an exact tangent (folds are located
            # by its sign) and starts the next corrector's Broyden iteration; the corrector's
            # own is exact there if its last step was a Newton step (a Broyden-updated one
            # would save the evaluation but mislead the predictor at stick-slip kinks)
            jac_n = rc.jac if rc.jac_exact else _jacobian(F, yn)
            if G is G_sphere and float(sec @ tk) < -0.9 * ds:
                # the sphere's other root, the branch we came along, or a corner that turns the
                # branch back by more than 154 degrees: the orientation tells them apart
                t_o = bordered_tangent(jac_n[:self.n], tk)
                if self.orientation(yn, t_o, jac_n) * self.orientation_from(yk, tk, J_last) < 0:
                    t_o = -t_o
                if float(t_o @ sec) <= 0:
                    continue
            tn, o_n = oriented_tangent(jac_n[:self.n], sec / max(_norm(sec), 1e-300))
            flipped = abs(float(tn @ tk)) < self.cos_max and o_n * self.orientation_from(yk, tk, J_last) < 0
            if flipped:
                # the tangent line turned by more than max_angle within the step: a corner, where
                # the secant (mostly along the incoming piece when yn is just past the corner)
                # orients the new piece's tangent backwards if the branch turns by more than
                # 90 degrees; the determinant orientation carries across the corner
                tn = -tn
            # a non-smooth force (stick-slip onset) puts genuine kinks in the branch:
            # once the step is tiny a sharp turn is a kink, not a jump to another branch
            smooth = float(tn @ tk) >= self.cos_max
            if smooth and s.cross_corners:
                # on a smooth piece that turns by less than max_angle the secant lies within
                # max_angle of the tangent too; a secant further off is a point on another part of
                # the branch (measured on the 8-mass cubic chain, H = 3, with corners crossed: a 0.2
                # step from 0.5776 rad/s landed back at 0.5173 rad/s, the tangents 22 degrees
                # apart, the secant 33 degrees off)
                smooth = float(sec @ tk) >= self.cos_max * float(np.linalg.norm(sec))
            finite = bool(np.all(np.isfinite(tn)))
            ok = finite and (smooth or ds <= 100 * s.step_min)
            if not ok and s.cross_corners and G is G_plane and finite:
                if self.crossed_corner(yk, tk, ds, yn, tn):
                    ok = True
                    self.stats["crossed"] += 1
                else:
                    self.turned = (yk, ds, tn, yn)
            if ok:
                self.stats["reoriented"] += flipped
                break
        if not ok and ds <= 1e3 * s.step_min:
            # still failing at a tiny step: the point sits on a corner of the piecewise-smooth
            # residual (a Jenkins element exactly at its slip threshold). Leave along the
            # null directions of the one-sided Jacobians there.
            rec = _kink_step(F, yk, tk, self.previous_point(), max(ds, 10 * s.step_min), s)
            if rec is not None:
                rc, yn, tn = rec
                jac_n = None  # one-sided at a corner: let the next corrector start afresh
                ok = True
                self.stats["kinks"] += 1
        return ok, rc, yn, tn, jac_n

    def crossed_corner(self, yk, tk, ds, yn, tn) -> bool:
        """Is the turn from ``tk`` to ``tn`` beyond max_angle within this step a corner of the
        branch, crossed by the step, rather than curvature or a point on another sheet?

        A corner (a Jenkins element starting to slip: the dissipation grows linearly from the
        threshold, so the branch has a kink there) turns the tangent by the same angle whatever
        the step, while on a smooth branch the turn halves with the step. Halving down to
        ``100 step_min`` approached such a corner by halves of the distance left (measured on the
        8-mass Jenkins chain, H = 3: corners of 44-51 degrees, 7-10 rejections each, 116
        rejections for 137 points). So the step is taken if the last step from the same point,
        at least twice as long, turned by the same angle (0.8-1.25 times, where curvature would
        give about half), to a point on the same outgoing piece (the two tangents and the
        secant between the two points within a quarter of the turn), and the incoming tangent
        line from ``yk`` and the outgoing one through ``yn`` meet within the step (to 0.1 ds).
        Turns beyond 90 degrees are left to the orientation rules and kink steps.
        """
        if self.turned is None:
            return False
        y_from, ds0, t0, y0 = self.turned
        if y_from is not yk or not ds0 >= 1.9 * ds:
            return False
        c, c0 = float(tn @ tk), float(t0 @ tk)
        if not (0.0 < c < 1.0 and 0.0 < c0 < 1.0):
            return False
        a, a0 = math.acos(c), math.acos(c0)
        if not 0.8 * a0 <= a <= 1.25 * a0:
            return False
        cos_piece = math.cos(0.25 * a)
        sec = y0 - yn
        d = float(np.linalg.norm(sec))
        if float(tn @ t0) < cos_piece or d == 0.0 or float(sec @ tn) < cos_piece * d:
            return False
        # yk + alpha tk = yn - beta tn, in the least-squares sense
        M = np.stack([tk, tn], axis=1)
        ab, *_ = np.linalg.lstsq(M, yn - yk, rcond=None)
        miss = float(np.linalg.norm(M @ ab - (yn - yk)))
        alpha, beta = float(ab[0]), float(ab[1])
        return miss <= 0.1 * ds and -0.05 * ds <= alpha <= 1.1 * ds and -0.05 * ds <= beta <= 1.1 * ds

    def orientation(self, y, t, jac=None) -> float:
        """Sign of det [dR/dy; t] at ``y`` (+1 or -1; 0 if singular), ``jac`` the n x (n+1)
        Jacobian there (evaluated if None).

        Along a branch of a continuous, piecewise-smooth residual it does not change when
        the tangent is oriented the way the branch is traversed, also across a corner
        (a facet between smooth pieces, where the one-sided Jacobians differ by c n^T:
        the cofactor vector u of either, which is parallel to its null vector and gives
        det [J; t] = t . u, has the same component u . n = det [J; n] on both sides, so
        the branch crosses the facet the same way on both). On a smooth branch it changes
        sign at a branch point, where the secant orientation is the right one; it is used
        only where the tangent line turns by more than ``max_angle`` within one step (a
        corner: measured at an exact-geometry 2D drum with located Jenkins transitions,
        H = 5, 14.387 rad/s, a turn of 122 degrees within 1e-6 of arc, where the secant
        orientation sent every later prediction off the branch and the corrector stalled
        at a nonzero minimum of the residual, 1.4e-9 against tol = 1e-9, at every step).
        """
        return _orientation(_jacobian(self.F, y) if jac is None else jac, t)

    # -------------------------------------------------------------- step control
    def reject(self, rc):
        """Halve the step after a failed correction; past step_min restart or give up.

        Returns None to go on, or the final FrequencyResponse.
        """
        s = self.s
        self.stats["rejected"] += 1
        self.ds *= 0.5
        if self.ds < s.step_min and self.pass_corner():
            return None
        if self.ds < s.step_min:
            om = self.y[-1] * self.oscale
            why = rc.message if not rc.success else "tangent turned by more than max_angle"
            msg = (f"continuation stopped at Omega = {om:.6g} rad/s ({om * RPM:.2f} rpm): "
                   f"corrector failed with step < step_min = {s.step_min:g} ({why})")
            if not self.restart(msg):
                return self.finish(False, msg)
        return None

    def pass_corner(self, rel=(1e-5, 1e-4)) -> bool:
        """Step past a corner of the branch at a fixed speed just beyond the current point.

        Where the branch of a piecewise-smooth residual turns sharply at a facet (a Jenkins
        element starting or ending a slip), the pseudo-arc-length corrector can fail at every
        step size, while Newton at the fixed speed Omega_k (1 + delta) converges at once to
        the next piece (measured on the 3D drum with gravity, located transitions, H = 3:
        corners at 5.69 and 10.26 rad/s, each a gap before). Beyond means on the side the
        branch is traversed (Omega decreasing if it runs backwards). The point found
        is kept only if it is on a curve through the current one: its distance must scale
        with delta (checked at delta and 2 delta) and stay below ``step_max``; a solution on
        another sheet of the branch is at a finite distance. Returns whether it was kept
        (then the step restarts from it), False to fall back to a restart.
        """
        s, yk = self.s, self.y
        sign = -1.0 if self.t[-1] < 0 else 1.0  # the way the branch is traversed
        for d in rel:
            w1, w2 = yk[-1] * (1.0 + sign * d), yk[-1] * (1.0 + 2.0 * sign * d)
            if w2 > self.w_end or w2 < self.w_lo:
                return False
            r1 = self.fixed(yk[:-1], w1)
            if not r1.success:
                continue
            r2 = self.fixed(r1.x, w2)
            if not r2.success:
                continue
            y1, y2 = np.append(r1.x, w1), np.append(r2.x, w2)
            a, b = float(np.linalg.norm(y1 - yk)), float(np.linalg.norm(y2 - yk))
            if not (0.0 < a <= s.step_max and 1.5 <= b / a <= 2.5):
                continue
            t1 = self.tangent(y1, (y2 - y1) / max(np.linalg.norm(y2 - y1), 1e-300))
            if not np.all(np.isfinite(t1)):
                continue
            self.record_fold(yk, self.t, t1)
            self.y, self.t, self.J_last = y1, t1, None
            self.accept(y1, r1, t1)
            if y1[-1] > self.top["w"] * (1.0 + 1e-9):
                self.top.update(w=y1[-1], y=y1.copy(), since=0, arc=0.0)
            self.ds = min(s.step, max(a, 10 * s.step_min))
            self.stats["corners"] += 1
            return True
        return False

    def control_step(self, rc):
        """Next step from the corrector's effort (a Broyden step costs a residual, a
        fraction of a Newton step's Jacobian)."""
        s = self.s
        effort = rc.iterations - 0.75 * rc.broyden_steps
        ratio = s.target_iters / max(effort, 1)
        self.ds = float(min(s.step_max, self.ds * min(2.0, max(0.5, ratio))))
        if self.cap_left > 0:
            self.cap_left -= 1
            self.ds = min(self.ds, self.ds_cap)

    # ------------------------------------------------------------- retrace guard
    def _same_curve(self, i, j, sign=-1.0):
        """Old point i and new point j on one curve, traversed both ways (``sign`` -1, see
        ``retrace``) or the same way (+1: the branch closed on itself)?"""
        P, T = self.pts, self.tan
        yj, tj, yi = P[j], T[j], P[i]
        if sign * float(T[i] @ tj) < 0.5:
            return False
        d = float(np.linalg.norm(yi - yj))
        h = max(float(np.linalg.norm(P[i] - P[i - 1])) if i > 0 else 0.0,
                float(np.linalg.norm(P[i + 1] - P[i])))
        if d > 0.75 * h:
            return False
        arc = float(np.sum(np.linalg.norm(np.diff(self._P[i:j + 1], axis=0), axis=1)))
        if arc < 4.0 * max(d, h):
            return False  # the points in between: neighbours on one leg, not a return
        F = self.F

        def G(z):
            R, Jx, Jo = F(z)
            return np.append(R, tj @ (z - yj)), np.vstack([np.hstack([Jx, Jo[:, None]]), tj[None, :]])

        r = newton(G, yi, tol=self.s.tol, max_iters=self.s.max_iters, max_step=max(2.0 * d, 1e-12))
        return bool(r.success and np.linalg.norm(r.x - yj) <= 1e-3 * d + 1e-7)

    def retrace_check(self) -> bool:
        """Roll back if the newest point retraces the branch already followed; True if it did."""
        s, k = self.s, len(self.pts) - 1
        seg0 = self.gaps[-1].index if self.gaps else 0
        if k - seg0 < 6:
            return False
        # the accepted points as one array (grown by doubling, rows synced up to k)
        if self._P.shape[0] <= k:
            self._P = np.vstack([self._P[:self._P_n], np.zeros((max(k + 1, 2 * self._P.shape[0]) - self._P_n,
                                                                 self.n + 1))])
        for m in range(self._P_n, k + 1):
            self._P[m] = self.pts[m]
        self._P_n = k + 1
        old = self._P[seg0:k - 3]
        i = seg0 + int(np.argmin(np.linalg.norm(old - self.pts[k], axis=1)))
        if float(self.tan[i] @ self.tan[k]) > 0:
            if self._same_curve(i, k, 1.0):
                self.closed = i  # a closed curve (isola, or a loop reached by a jump): restart
            return False
        if self.stats["retraces"] >= s.retrace or not self._same_curve(i, k):
            return False
        # walk back over the new points while they lie on the old curve (old index rising)
        i_star, j = i, k - 1
        while j - 3 > i_star + 1:
            cand = self._P[i_star + 1:j - 3]
            ii = i_star + 1 + int(np.argmin(np.linalg.norm(cand - self.pts[j], axis=1)))
            if not self._same_curve(ii, j):
                break
            i_star, j = ii, j - 1
        # resume at the old point where the retrace begins, with a quarter of the step there
        h = min(float(np.linalg.norm(self.pts[i_star + 1] - self.pts[i_star])),
                float(np.linalg.norm(self.pts[i_star] - self.pts[i_star - 1])) if i_star > seg0 else math.inf)
        n_drop = k - i_star
        for lst in (self.pts, self.res, self.its, self.tw, self.seg, self.tan):
            del lst[i_star + 1:]
        self._P_n = min(self._P_n, len(self.pts))
        self.folds = [f for f in self.folds if f.index <= i_star]
        self.stats["retraces"] += 1
        self.y, self.t, self.J_last = self.pts[-1], self.tan[-1], None
        self.ds_cap = max(0.25 * h, 10 * s.step_min)
        self.ds, self.cap_left = self.ds_cap, 4 * n_drop
        seg_pts = self.pts[seg0:]
        iw = int(np.argmax([p[-1] for p in seg_pts]))
        self.top.update(w=seg_pts[iw][-1], y=seg_pts[iw].copy(), since=0, arc=0.0)
        return True

    def record_fold(self, yk, tk, tn):
        """A sign change of dw/ds across the step is a turning point; locate it."""
        if np.sign(tn[-1]) != np.sign(tk[-1]) and tk[-1] != 0:
            # dw/ds taken linear across the step locates the turning point
            a, b = tk[-1], tn[-1]
            sig = self.ds * a / (a - b)
            w_f = yk[-1] + a * sig + 0.5 * (b - a) / self.ds * sig * sig
            om_f = float(w_f * self.oscale)
            self.folds.append(Fold(len(self.pts), om_f, om_f * RPM, "turn back" if a > 0 else "turn forward"))

    # ------------------------------------------------------------------ main loop
    def run(self, x0) -> FrequencyResponse:
        s = self.s
        if self.start(x0) is None:
            return self.finish(False, self.message)
        while True:
            if len(self.pts) >= s.max_points:
                return self.finish(False, f"stopped after max_points = {s.max_points} at Omega = "
                                          f"{self.y[-1] * self.oscale:.4g} rad/s "
                                          f"({self.y[-1] * self.oscale * RPM:.1f} rpm)")
            top = self.top
            if top["since"] > s.stall_points and (top["arc"] < 0.25 * top["since"] * s.step_max or not s.retrace):
                om = top["w"] * self.oscale
                if self.restart(f"stalled: {s.stall_points} points without passing {om:.6g} rad/s"):
                    continue
                # no solution just beyond the highest speed: that was a genuine fold, keep following
                top["since"], top["arc"] = 0, 0.0
            what, yp = self.predict()
            if what == "done":
                return self.finish(True, f"reached omega_max = {s.omega_max:g} rad/s"
                                   + (f" with {len(self.gaps)} gap(s)" if self.gaps else ""))
            if what == "retry":
                if self.ds < s.step_min:
                    return self.finish(False, f"could not land on omega_max from Omega = "
                                              f"{self.y[-1] * self.oscale:.6g} rad/s")
                continue
            yk, tk = self.y, self.t
            ok, rc, yn, tn, jac_n = self.correct(yp)
            if not ok:
                done = self.reject(rc)
                if done is not None:
                    return done
                continue
            self.record_fold(yk, tk, tn)
            self.y, self.t = yn, tn
            self.J_last = np.array(jac_n[:self.n]) if jac_n is not None else None
            self.accept(yn, rc, tn)
            if self.retrace_check():
                continue
            if self.closed is not None:
                om = self.pts[self.closed][-1] * self.oscale
                self.closed = None
                msg = f"the branch closed on itself (back at its point at {om:.6g} rad/s)"
                if not self.restart(msg, closed=True):
                    return self.finish(False, msg)
                continue
            if yn[-1] > top["w"] * (1.0 + 1e-9):
                top.update(w=yn[-1], y=yn.copy(), since=0, arc=0.0)
            else:
                top["since"] += 1
                top["arc"] += float(np.linalg.norm(yn - yk))
            if yn[-1] < self.w_lo and tn[-1] < 0:
                msg = (f"branch turned back below omega_min = {s.omega_min:g} rad/s after reaching "
                       f"{top['w'] * self.oscale:.6g} rad/s")
                if not self.restart(msg):
                    return self.finish(False, msg)
                continue
            self.control_step(rc)
