"""Time-domain verification of harmonic-balance points: steady state and Floquet multipliers.

For each requested speed every HB solution on the continuation branch at that
speed (several inside a fold region) is checked against the *same* symbolic
equations integrated in time by :mod:`wm_casadi.timesim` (DOP853 on the smooth
segments, stick/slip transitions of Jenkins elements located as events, so the
friction logic is exact to the integration tolerance):

1. **from the HB solution**: integrate period by period from the HB state at
   tau = 0 until periodic (:func:`~wm_casadi.timesim.steady_state`); at a stable
   point it must stay on the HB orbit, at an unstable one it leaves it;
2. **from rest**: the same from q = qd = 0 (elements stuck, unloaded); where the
   branch has a single solution it must converge to it;
3. **shooting and monodromy**: Newton on ``phi_T(y0) = y0`` started from the HB
   state finds the time-domain periodic orbit (also an unstable one) and the
   monodromy matrix ``Phi = d phi_T / d y0`` by central finite differences of
   one-period integrations (state y = (q, qd, f_h), every coordinate perturbed by
   ``eps`` times its scale). Its eigenvalues are the Floquet multipliers, compared
   with Hill's (:mod:`wm_casadi.stability`).

Jenkins elements: the state includes the element forces; an element slipping at
tau = 0 has no force degree of freedom (its force is ``+-muN``, a perturbation is
erased), so its column of Phi is zero (a zero multiplier). Finite differences
through the event-driven integration include the event-time shifts (the saltation
of the stick/slip switches) as long as the perturbation does not change the
sequence of transitions. The monodromy therefore has ``2 n + n_h`` multipliers,
Hill's ``2 n`` (the AFT Jacobian ignores the slider state): for friction models
the two sets are reported side by side and agree only approximately; for smooth
models they must agree to the HB truncation and finite-difference error.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .continuation import RPM, FrequencyResponse, solve_fixed
from .hb import HarmonicBalance
from .model import SymbolicModel
from .postprocess import amplitude
from .stability import HillResult, HillStability, StabilitySettings
from .timesim import SimState, TimeIntegrator, initial_state_from_hb, steady_state

__all__ = ["VerifySettings", "MonodromyResult", "TimeCheck", "VerifyPoint", "VerifyResult",
           "monodromy", "periodic_orbit", "force_function", "verify_point", "hb_solutions_at",
           "verify_branch", "match_multipliers"]


@dataclass
class VerifySettings:
    """Time-integration settings of ``verify``.

    Attributes
    ----------
    rtol : float
        Relative tolerance of the integration.
    tol : float
        Steady-state tolerance (scaled period-to-period change, see
        :func:`~wm_casadi.timesim.steady_state`).
    max_periods : int
        Periods allowed to reach the steady state (each start).
    n_samples : int
        Phase samples of the compared period.
    eps : float
        Relative finite-difference step of the monodromy matrix.
    shooting_iters : int
        Newton iterations of the shooting refinement (0 = use the HB state as is).
    shooting_tol : float
        Converged when the scaled return error ``|phi_T(y0) - y0|`` is below this.
    from_rest : bool
        Also integrate from rest.
    """

    rtol: float = 1e-11
    tol: float = 1e-7
    max_periods: int = 3000
    n_samples: int = 512
    eps: float = 1e-5
    shooting_iters: int = 4
    shooting_tol: float = 1e-9
    from_rest: bool = True


@dataclass
class MonodromyResult:
    """Periodic orbit by shooting and its monodromy matrix.

    Attributes
    ----------
    multipliers : np.ndarray of complex
        Eigenvalues of Phi, sorted by decreasing modulus.
    matrix : np.ndarray
        Phi in state scaled units (y / scale).
    state : SimState
        State at tau = 0 on the periodic orbit.
    scale : np.ndarray
        Scale of each state coordinate (m, m/s, N, ...).
    return_error : float
        Scaled infinity norm of ``phi_T(y0) - y0`` at the final state.
    iterations : int
        Shooting Newton iterations taken.
    periods : int
        One-period integrations used.
    success : bool
    message : str
    """

    multipliers: np.ndarray
    matrix: np.ndarray
    state: SimState
    scale: np.ndarray
    return_error: float
    iterations: int
    periods: int
    success: bool
    message: str


@dataclass
class TimeCheck:
    """A time-integrated steady state compared with an HB solution.

    Attributes
    ----------
    start : str
        ``"hb"`` or ``"rest"``.
    success : bool
        The integration became periodic.
    periods : int
        Periods integrated.
    message : str
    amplitude : np.ndarray
        Time-domain amplitude per DOF, m or rad.
    mean : np.ndarray
        Time-domain mean per DOF.
    F_total : float
        Time-domain total transmitted force, N (nan without cabinet forces).
    amplitude_error : np.ndarray
        ``|A_time - A_hb| / A_hb`` per DOF.
    F_total_error : float
        Relative error of F_total.
    orbit_error : float
        ``max_tau |q_time - q_hb| / max_j A_hb`` (phase-aligned orbits).
    """

    start: str
    success: bool
    periods: int
    message: str
    amplitude: np.ndarray
    mean: np.ndarray
    F_total: float
    amplitude_error: np.ndarray
    F_total_error: float
    orbit_error: float
    q: np.ndarray | None = None
    F: np.ndarray | None = None


@dataclass
class VerifyPoint:
    """Verification of one HB solution.

    Attributes
    ----------
    omega, rpm : float
        Speed.
    x : np.ndarray
        Scaled HB unknowns.
    hb_amplitude, hb_mean : np.ndarray
        HB amplitude and mean per DOF.
    hb_F_total : float
        HB total transmitted force, N.
    hill : HillResult
    from_hb, from_rest : TimeCheck or None
    monodromy : MonodromyResult or None
    multiplier_error : float
        Largest distance between Hill's multipliers and the matched monodromy ones.
    tau : np.ndarray
        Phases of the HB samples, rad.
    hb_q, hb_F : np.ndarray
        HB signals (n_dof x n), (n_c x n).
    time_s : float
        Seconds spent.
    """

    omega: float
    rpm: float
    x: np.ndarray
    hb_amplitude: np.ndarray
    hb_mean: np.ndarray
    hb_F_total: float
    hill: HillResult
    from_hb: TimeCheck | None
    from_rest: TimeCheck | None
    monodromy: MonodromyResult | None
    multiplier_error: float
    tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    hb_q: np.ndarray | None = None
    hb_F: np.ndarray | None = None
    time_s: float = 0.0

    def to_dict(self, dofs=()) -> dict:
        def tc(c: TimeCheck | None):
            if c is None:
                return None
            return {"start": c.start, "success": c.success, "periods": c.periods, "message": c.message,
                    "amplitude": dict(zip(dofs, c.amplitude.tolist())),
                    "mean": dict(zip(dofs, c.mean.tolist())), "F_total": c.F_total,
                    "amplitude_rel_error": dict(zip(dofs, c.amplitude_error.tolist())),
                    "F_total_rel_error": c.F_total_error, "orbit_rel_error": c.orbit_error}

        def cplx(a):
            return [[float(v.real), float(v.imag)] for v in np.asarray(a)]

        mono = None
        if self.monodromy is not None:
            m = self.monodromy
            mono = {"multipliers": cplx(m.multipliers), "abs": np.abs(m.multipliers).tolist(),
                    "return_error": m.return_error, "shooting_iterations": m.iterations,
                    "periods": m.periods, "success": m.success, "message": m.message}
        return {
            "omega": self.omega, "rpm": self.rpm,
            "hb": {"amplitude": dict(zip(dofs, self.hb_amplitude.tolist())),
                   "mean": dict(zip(dofs, self.hb_mean.tolist())), "F_total": self.hb_F_total},
            "hill": {"stable": self.hill.stable, "growth": self.hill.growth,
                     "exponents": cplx(self.hill.exponents), "multipliers": cplx(self.hill.multipliers),
                     "abs": np.abs(self.hill.multipliers).tolist(), "n_neutral": self.hill.n_neutral},
            "from_hb": tc(self.from_hb), "from_rest": tc(self.from_rest), "monodromy": mono,
            "multiplier_max_abs_difference": self.multiplier_error, "time_s": self.time_s,
        }


@dataclass
class VerifyResult:
    """All verified points.

    Attributes
    ----------
    points : list of VerifyPoint
    success : bool
        Every requested speed had an HB solution and every integration succeeded.
    message : str
    hb_time_s : float
        Seconds spent on the HB continuation.
    verify_time_s : float
        Seconds spent on the time-domain checks.
    """

    points: list
    success: bool
    message: str
    hb_time_s: float = 0.0
    verify_time_s: float = 0.0


# --------------------------------------------------------------------------- helpers
def force_function(model: SymbolicModel) -> ca.Function:
    """Function (q, qd, tau, Omega, p, fh) -> cabinet force (n_c), with qdd from the EOM."""
    F = model.cabinet_force
    if ca.depends_on(F, model.qdd):
        M = model.mass_matrix()
        r0 = ca.substitute(model.residual, model.qdd, ca.SX.zeros(model.n_dof))
        F = ca.substitute(F, model.qdd, ca.solve(M, r0))
    return ca.Function("cabinet_force_t", [model.q, model.qd, model.tau, model.omega, model.p, model.fh],
                       [ca.densify(F)])


def _state_vec(st: SimState) -> np.ndarray:
    return np.concatenate([np.ravel(st.q), np.ravel(st.qd), np.ravel(st.f_h)])


def _state_from_vec(y, n, t=0.0, tau=0.0) -> SimState:
    return SimState(t, y[:n].copy(), y[n:2 * n].copy(), y[2 * n:].copy(), None, tau)


def match_multipliers(a, b) -> float:
    """Largest |a_i - b_j| over a greedy nearest matching of the (fewer) entries of ``a`` into ``b``."""
    a = list(np.asarray(a, complex))
    b = list(np.asarray(b, complex))
    worst = 0.0
    # match the entries with the clearest partner first
    while a and b:
        D = np.abs(np.subtract.outer(np.array(a), np.array(b)))
        i, j = np.unravel_index(np.argmin(D), D.shape)
        worst = max(worst, float(D[i, j]))
        a.pop(i)
        b.pop(j)
    return worst


def monodromy(integ: TimeIntegrator, omega: float, state: SimState, scale: np.ndarray,
              eps: float = 1e-5, rtol: float = 1e-11):
    """phi_T(y0) and the monodromy matrix by central differences (scaled units).

    Returns
    -------
    (y_end, Phi, periods) : (np.ndarray, np.ndarray, int)
    """
    n, nh = integ.n_dof, integ.n_h
    T = 2.0 * math.pi / omega
    y0 = _state_vec(state)
    m = y0.size

    def flow(y):
        r = integ.run(_state_from_vec(y, n), T, omega, t_eval=np.array([T]), rtol=rtol)
        if not r.success:
            raise RuntimeError(r.message)
        return _state_vec(r.state)

    y_end = flow(y0)
    periods = 1
    # slipping elements at tau = 0 have no force degree of freedom
    mode, _ = integ.initial_modes(state.q, state.qd, state.f_h, 0.0, omega)
    Phi = np.zeros((m, m))
    for j in range(m):
        if j >= 2 * n and mode[j - 2 * n] != 0:
            continue
        h = eps * scale[j]
        yp = y0.copy()
        ym = y0.copy()
        yp[j] += h
        ym[j] -= h
        Phi[:, j] = (flow(yp) - flow(ym)) / (2.0 * eps) / scale
        periods += 2
    return y_end, Phi, periods


def _state_scale(model: SymbolicModel, integ: TimeIntegrator, state: SimState, omega: float,
                 amp: np.ndarray) -> np.ndarray:
    dsc = np.ones(model.n_dof) if model.dof_scale is None else np.asarray(model.dof_scale, float)
    qs = np.maximum(np.maximum(amp, np.abs(state.q)), 1e-3 * dsc)
    qs = np.where(qs > 0, qs, 1.0)
    _, _, mu = integ.element_constants(state.q)
    fs = np.where(mu > 0, mu, 1.0) if model.n_hyst else np.zeros(0)
    return np.concatenate([qs, qs * omega, fs])


def periodic_orbit(integ: TimeIntegrator, omega: float, state: SimState, scale: np.ndarray,
                   settings: VerifySettings | None = None) -> MonodromyResult:
    """Shooting Newton for the periodic orbit through (near) ``state``, and its monodromy."""
    s = settings or VerifySettings()
    n = integ.n_dof
    y = _state_vec(state)
    periods = 0
    err = math.inf
    it = 0
    msg = ""
    try:
        for it in range(s.shooting_iters + 1):
            y_end, Phi, k = monodromy(integ, omega, _state_from_vec(y, n), scale, s.eps, s.rtol)
            periods += k
            g = (y_end - y) / scale
            err = float(np.max(np.abs(g)))
            if err <= s.shooting_tol or it == s.shooting_iters:
                break
            A = Phi - np.eye(len(y))
            try:
                dy = np.linalg.solve(A, -g)
            except np.linalg.LinAlgError:
                dy = np.linalg.lstsq(A, -g, rcond=None)[0]
            y = y + dy * scale
    except RuntimeError as exc:
        return MonodromyResult(np.zeros(0, complex), np.zeros((0, 0)), _state_from_vec(y, n), scale,
                               err, it, periods, False, f"integration failed: {exc}")
    ok = err <= max(s.shooting_tol, 1e3 * s.rtol)
    msg = (f"periodic orbit found (return error {err:.2e} after {it} shooting iterations)" if ok
           else f"shooting did not converge: return error {err:.2e}")
    mu = np.linalg.eigvals(Phi)
    mu = mu[np.argsort(-np.abs(mu), kind="stable")]
    return MonodromyResult(mu, Phi, _state_from_vec(y, n), scale, err, it, periods, ok, msg)


def _time_check(start, ss, hb_q, hb_amp, hb_Ft, dofs_q_fn, model) -> TimeCheck:
    q = ss.q
    amp = amplitude(ss.q, ss.mean)
    F, Ft = dofs_q_fn(ss)
    den = np.where(hb_amp > 0, hb_amp, 1.0)
    orbit = float(np.max(np.abs(q - hb_q)) / max(float(np.max(hb_amp)), 1e-300))
    return TimeCheck(start=start, success=ss.success, periods=ss.periods, message=ss.message,
                     amplitude=amp, mean=ss.mean.copy(), F_total=Ft,
                     amplitude_error=np.abs(amp - hb_amp) / den,
                     F_total_error=abs(Ft - hb_Ft) / hb_Ft if hb_Ft and math.isfinite(hb_Ft) else math.nan,
                     orbit_error=orbit, q=q, F=F)


def verify_point(hb: HarmonicBalance, omega: float, x, p=None, settings: VerifySettings | None = None,
                 hill: HillStability | None = None, integrator: TimeIntegrator | None = None,
                 rest: TimeCheck | None = None) -> VerifyPoint:
    """Check one HB solution in the time domain (see the module docstring).

    Parameters
    ----------
    hb : HarmonicBalance
    omega : float
        Speed, rad/s.
    x : array_like
        Scaled HB unknowns of a solution at ``omega``.
    p : array_like, optional
    settings : VerifySettings, optional
    hill : HillStability, optional
    integrator : TimeIntegrator, optional
    rest : TimeCheck, optional
        A from-rest result already computed at this speed (re-compared with this
        solution instead of integrating again); None integrates if requested.
    """
    t0 = time.perf_counter()
    s = settings or VerifySettings()
    model = hb.model
    p = np.asarray(model.param_values if p is None else p, float)
    x = np.asarray(x, float)
    integ = integrator or TimeIntegrator(model, p)
    hill = hill or HillStability(hb)
    hres = hill.analyse(x, omega, p)
    n_s = s.n_samples
    smp = hb.sample(x, omega, p, n_fine=n_s)
    hb_q = np.asarray(smp["q"])
    X0 = hb.coefficient_matrix(x)[:, 0]
    hb_amp = amplitude(hb_q, X0)
    fF = force_function(model)
    if model.n_force:
        hb_F = np.asarray(smp["F"])
        hb_Ft = float(np.sqrt(np.sum(amplitude(hb_F) ** 2)))
    else:
        hb_F, hb_Ft = np.zeros((0, n_s)), math.nan
    tau = smp["tau"]

    def forces(ss):
        if not model.n_force:
            return np.zeros((0, n_s)), math.nan
        F = np.asarray(fF.map(n_s)(ss.q, ss.qd, ss.tau[None, :], omega, p, ss.f_h))
        return F, float(np.sqrt(np.sum(amplitude(F) ** 2)))

    kw = dict(p=p, n_periods=s.max_periods, tol=s.tol, n_samples=n_s, rtol=s.rtol, integrator=integ)
    ss_hb = steady_state(model, omega, x, hb=hb, **kw)
    from_hb = _time_check("hb", ss_hb, hb_q, hb_amp, hb_Ft, forces, model)
    from_rest = None
    if rest is not None:
        from_rest = _recompare(rest, hb_q, hb_amp, hb_Ft)
    elif s.from_rest:
        ss_r = steady_state(model, omega, **kw)
        from_rest = _time_check("rest", ss_r, hb_q, hb_amp, hb_Ft, forces, model)
    st = initial_state_from_hb(hb, x, omega, p)
    scale = _state_scale(model, integ, st, omega, hb_amp)
    mono = periodic_orbit(integ, omega, st, scale, s)
    err = match_multipliers(hres.multipliers, mono.multipliers) if mono.success else math.nan
    return VerifyPoint(omega=float(omega), rpm=float(omega) * RPM, x=x.copy(), hb_amplitude=hb_amp,
                       hb_mean=np.asarray(X0, float).copy(), hb_F_total=hb_Ft, hill=hres, from_hb=from_hb,
                       from_rest=from_rest, monodromy=mono, multiplier_error=err, tau=tau, hb_q=hb_q,
                       hb_F=hb_F, time_s=time.perf_counter() - t0)


def _recompare(c: TimeCheck, hb_q, hb_amp, hb_Ft) -> TimeCheck:
    den = np.where(hb_amp > 0, hb_amp, 1.0)
    return TimeCheck(start=c.start, success=c.success, periods=c.periods, message=c.message,
                     amplitude=c.amplitude, mean=c.mean, F_total=c.F_total,
                     amplitude_error=np.abs(c.amplitude - hb_amp) / den,
                     F_total_error=abs(c.F_total - hb_Ft) / hb_Ft if hb_Ft and math.isfinite(hb_Ft) else math.nan,
                     orbit_error=float(np.max(np.abs(c.q - hb_q)) / max(float(np.max(hb_amp)), 1e-300)),
                     q=c.q, F=c.F)


def hb_solutions_at(fr: FrequencyResponse, omega: float, tol: float | None = None) -> list:
    """All HB solutions of a branch at speed ``omega`` (rad/s): scaled unknowns, refined by Newton.

    Every branch segment that crosses ``omega`` gives a start (linear interpolation)
    refined by :func:`~wm_casadi.continuation.solve_fixed`; duplicates are dropped.
    """
    hb = fr.hb
    tol = tol or (fr.settings.tol if fr.settings is not None else 1e-9)
    out = []
    om = fr.omega
    for i in range(len(om)):
        cands = []
        if om[i] == omega:
            cands.append(fr.x[i])
        if i + 1 < len(om) and (om[i] - omega) * (om[i + 1] - omega) < 0:
            a = (omega - om[i]) / (om[i + 1] - om[i])
            cands.append(fr.x[i] + a * (fr.x[i + 1] - fr.x[i]))
        for x0 in cands:
            r = solve_fixed(hb, omega, x0, fr.p, tol=tol)
            if not r.success:
                continue
            if all(np.linalg.norm(r.x - y) > 1e-6 * (1.0 + np.linalg.norm(y)) for y in out):
                out.append(r.x)
    return out


def verify_branch(fr: FrequencyResponse, omegas, settings: VerifySettings | None = None,
                  stability: StabilitySettings | None = None) -> VerifyResult:
    """Verify every HB solution of ``fr`` at each speed in ``omegas`` (rad/s)."""
    t0 = time.perf_counter()
    s = settings or VerifySettings()
    hb = fr.hb
    integ = TimeIntegrator(hb.model, fr.p)
    hill = HillStability(hb, stability)
    points = []
    problems = []
    for om in omegas:
        sols = hb_solutions_at(fr, float(om))
        if not sols:
            problems.append(f"no HB solution on the branch at {om:g} rad/s ({om * RPM:.1f} rpm)")
            continue
        rest = None
        for x in sols:
            vp = verify_point(hb, float(om), x, fr.p, s, hill, integ, rest)
            rest = vp.from_rest
            points.append(vp)
            for c in (vp.from_hb, vp.from_rest):
                if c is not None and not c.success and vp.hill.stable:
                    problems.append(f"{om:g} rad/s from {c.start}: {c.message}")
            if vp.monodromy is not None and not vp.monodromy.success:
                problems.append(f"{om:g} rad/s monodromy: {vp.monodromy.message}")
    ok = not problems
    return VerifyResult(points=points, success=ok, message="all checks ran" if ok else "; ".join(problems),
                        hb_time_s=fr.wall_time, verify_time_s=time.perf_counter() - t0)


def plot_verify(result: VerifyResult, model: SymbolicModel, path, title: str = ""):
    """One row per verified point: HB orbit (lines) against time integration (dots)."""
    from .io import save_figure
    from .plotting import plt

    pts = result.points
    ncol = 2 if model.n_force else 1
    fig, axes = plt.subplots(max(len(pts), 1), ncol, figsize=(5.5 * ncol, 2.6 * max(len(pts), 1)),
                             squeeze=False)
    for row, vp in zip(axes, pts):
        ax = row[0]
        deg = np.degrees(vp.tau)
        for j, d in enumerate(model.dofs):
            sc = 1.0
            (ln,) = ax.plot(deg, vp.hb_q[j] * sc, lw=1.2, label=f"{d} HB")
            for c, mk in ((vp.from_hb, "o"), (vp.from_rest, "x")):
                if c is not None and c.q is not None:
                    k = max(1, len(deg) // 24)
                    ax.plot(deg[::k], c.q[j, ::k] * sc, mk, ms=3, color=ln.get_color(),
                            label=f"{d} time ({c.start})" if j == 0 else None)
        st = "stable" if vp.hill.stable else "UNSTABLE"
        ax.set_title(f"{vp.rpm:.1f} rpm ({vp.omega:.4g} rad/s), Hill: {st}, "
                     f"|dmu| = {vp.multiplier_error:.1e}", fontsize=8)
        ax.set_xlabel("phase [deg]")
        ax.set_ylabel("q [m or rad]")
        ax.legend(fontsize=6, ncol=2)
        ax.grid(alpha=0.3)
        if ncol == 2:
            ax = row[1]
            for j, c_name in enumerate(model.force_components):
                (ln,) = ax.plot(deg, vp.hb_F[j], lw=1.2, label=f"{c_name} HB")
                c = vp.from_hb
                if c is not None and c.F is not None:
                    k = max(1, len(deg) // 24)
                    ax.plot(deg[::k], c.F[j, ::k], "o", ms=3, color=ln.get_color(), label=f"{c_name} time")
            ax.set_xlabel("phase [deg]")
            ax.set_ylabel("cabinet force [N]")
            ax.legend(fontsize=6)
            ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    p = save_figure(fig, path)
    plt.close(fig)
    return p
