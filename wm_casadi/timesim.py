"""Time integration of a model's symbolic equations of motion, with exact stick/slip.

The same :class:`~wm_casadi.model.SymbolicModel` that the harmonic-balance layer
balances is integrated in time, so HB results can be checked against an
independent solution of the *same* equations:

    M(q) qdd = r(q, qd, 0, tau, Omega, p, f_h)        (r is forces minus inertia,
                                                        linear in qdd: M = -dr/dqdd)

State: ``y = (q, qd, f_h)`` (plus the phase ``tau`` when the speed is a function
of time), and one discrete mode per Jenkins element: stuck (0) or slipping at
``f = +muN`` (+1) or ``f = -muN`` (-1).

* stuck:      df/dt = kd ds/dt  (+ (dkd/dt / kd) f if kd depends on q, so that
              f = kd (s - w) holds with the slider position w frozen)
* slipping:   f = sigma muN, i.e. df/dt = sigma dmuN/dt (zero for constant muN)

Transitions are located as events:

* stick -> slip when ``sigma f - muN`` crosses zero upwards (in practice
  ``muN (1 + 1e-13)``, see ``LIMIT_MARGIN``: a just-stuck element sits exactly on its
  limit); the element slips only if ``sigma ds/dt > 0`` then (a tangential touch
  keeps it stuck);
* slip -> stick when ``sigma ds/dt`` crosses zero downwards (the elongation rate
  turns against the slip direction).

Scheme, and why: scipy ``solve_ivp`` (default ``DOP853``, an explicit 8th-order
Runge-Kutta with 7th-order dense output) on each smooth segment, stopped by
terminal events and restarted in the new mode. Between events the right-hand
side is smooth, so the high-order method keeps its order; the event times are
roots of the dense-output interpolant, accurate to about the integration
tolerance. Regularised friction (tanh) or fixed-step return maps would instead
smear the transitions and cap the accuracy at first order in the step, which is
too crude to verify HB to 1e-3 and better. For stiff models pass
``method="Radau"`` (events work the same way).

Speed: ``omega`` is a number (rad/s; phase tau = tau0 + Omega t) or a callable
``omega(t)`` (run-up; the phase tau = tau0 + int Omega dt is then integrated as an
extra state). The model's residual receives tau and Omega separately; terms in
dOmega/dt (tangential unbalance force) are not part of the model contract and
are therefore absent.

Numerical functions are CasADi SX Functions evaluated through a preallocated
buffer (about a microsecond per call); the mass matrix is solved with numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from .model import SymbolicModel
from .hb import Buffered

__all__ = [
    "JenkinsEvent", "SimState", "TimeResponse", "SteadyStateResult", "TimeIntegrator",
    "simulate", "steady_state", "initial_state_from_hb",
]

#: event kinds
SLIP_POS, SLIP_NEG, STICK = "slip+", "slip-", "stick"
#: relative amount by which |f| must exceed muN to trigger stick -> slip (round-off level)
LIMIT_MARGIN = 1e-13


# ----------------------------------------------------------------------------- results
@dataclass
class JenkinsEvent:
    """One stick/slip transition of a Jenkins element.

    Attributes
    ----------
    t : float
        Time of the transition, s.
    element : int
        Index of the hysteretic element.
    kind : str
        ``"slip+"`` / ``"slip-"`` (stick -> slip at f = +muN / -muN) or ``"stick"``.
    s : float
        Element elongation at the transition, m.
    f : float
        Element force at the transition, N.
    """

    t: float
    element: int
    kind: str
    s: float
    f: float


@dataclass
class SimState:
    """Complete state of the time integration at one instant (restartable).

    Attributes
    ----------
    t : float
        Time, s.
    q, qd : np.ndarray, shape (n_dof,)
        Displacements (m or rad) and velocities (m/s or rad/s).
    f_h : np.ndarray, shape (n_h,)
        Jenkins element forces, N.
    mode : np.ndarray of int, shape (n_h,) or None
        0 stuck, +1 / -1 slipping at +muN / -muN; None lets the integrator decide
        from f_h and the elongation rate.
    tau : float
        Phase of the excitation, rad.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    f_h: np.ndarray
    mode: np.ndarray | None = None
    tau: float = 0.0


@dataclass
class TimeResponse:
    """Result of :func:`simulate`.

    Attributes
    ----------
    t : np.ndarray, shape (nt,)
        Output times, s.
    tau : np.ndarray, shape (nt,)
        Phase of the excitation at the output times, rad.
    omega : np.ndarray, shape (nt,)
        Speed at the output times, rad/s.
    q, qd : np.ndarray, shape (n_dof, nt)
        Displacements and velocities.
    f_h, s_h : np.ndarray, shape (n_h, nt)
        Jenkins forces (N) and elongations (m).
    mode : np.ndarray of int8, shape (n_h, nt)
        Element modes (0 stuck, +-1 slipping).
    events : list of JenkinsEvent
        All stick/slip transitions in time order.
    state : SimState
        State at the end of the run (restart from it to continue).
    success : bool
        True if the whole interval was integrated.
    message : str
        Why the run stopped.
    n_rhs : int
        Right-hand-side evaluations.
    n_segments : int
        Number of smooth segments (events + 1).
    """

    t: np.ndarray
    tau: np.ndarray
    omega: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    f_h: np.ndarray
    s_h: np.ndarray
    mode: np.ndarray
    events: list
    state: SimState
    success: bool
    message: str
    n_rhs: int = 0
    n_segments: int = 0


@dataclass
class SteadyStateResult:
    """Result of :func:`steady_state`: the last period on a uniform phase grid.

    Attributes
    ----------
    omega : float
        Speed, rad/s.
    tau : np.ndarray, shape (n,)
        Phases 2 pi j / n, rad (the same grid as ``HarmonicBalance.sample``).
    t : np.ndarray, shape (n,)
        Times of the samples, s.
    q, qd : np.ndarray, shape (n_dof, n)
        Displacements and velocities over the period.
    f_h, s_h : np.ndarray, shape (n_h, n)
        Jenkins forces (N) and elongations (m).
    mean : np.ndarray, shape (n_dof,)
        Period mean of q.
    amplitude : np.ndarray, shape (n_dof,)
        max |q - mean| on the grid (MODEL.md section 6).
    periods : int
        Periods integrated in total.
    change : float
        Last period-to-period change of the state at the period start (scaled
        infinity norm: q and qd by their amplitudes, f_h by muN).
    contraction : float
        Estimated decay factor rho of the change per period (how fast the
        transient decays), from the maxima of two consecutive windows of periods.
    error_estimate : float
        Estimated distance to the periodic orbit, dmax * rho / (1 - rho) with dmax
        the largest change in the last window and rho capped at 0.999.
    events : list of JenkinsEvent
        Transitions during the last period.
    state : SimState
        State at the end of the last period.
    success : bool
        True if the tolerance was met.
    message : str
        Explanation.
    history : list of float
        Period-to-period changes, one per period.
    """

    omega: float
    tau: np.ndarray
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    f_h: np.ndarray
    s_h: np.ndarray
    mean: np.ndarray
    amplitude: np.ndarray
    periods: int
    change: float
    contraction: float
    error_estimate: float
    events: list
    state: SimState
    success: bool
    message: str
    history: list = field(default_factory=list)


# ------------------------------------------------------------------------- integrator
def _Buffer(f: ca.Function) -> Buffered:
    """Zero-copy evaluation of ``f`` with flat numpy inputs and outputs."""
    return Buffered(f, [f.nnz_in(i) for i in range(f.n_in())], [(f.nnz_out(i),) for i in range(f.n_out())])


class TimeIntegrator:
    """Compiled right-hand side and event logic of one model (reuse it across runs).

    Parameters
    ----------
    model : SymbolicModel
        The equations of motion.
    p : array_like, optional
        Parameter values (model order); ``model.param_values`` if omitted.
    """

    def __init__(self, model: SymbolicModel, p=None):
        self.model = model
        self.p = np.asarray(model.param_values if p is None else p, dtype=float).ravel()
        n, nh = model.n_dof, model.n_hyst
        self.n_dof, self.n_h = n, nh
        q, qd, qdd = model.q, model.qd, model.qdd
        r = model.residual
        M = model.mass_matrix()
        if ca.depends_on(M, qdd):
            raise ValueError(f"model {model.name!r}: residual is not linear in qdd")
        # r = r0 - M qdd exactly because r is linear in qdd
        r0 = ca.substitute(r, qdd, ca.SX.zeros(n))
        empty = ca.SX(0, 1)
        if nh:
            s = model.s_h
            sd = ca.jtimes(s, q, qd)
            kd, mu = model.kd, model.muN
            kd_dot = ca.jtimes(kd, q, qd)
            mu_dot = ca.jtimes(mu, q, qd)
        else:
            s = sd = kd = mu = kd_dot = mu_dot = empty
        ins = [q, qd, model.tau, model.omega, model.p, model.fh]
        self._f = ca.Function("timesim_rhs", ins,
                              [ca.densify(M), ca.densify(r0), ca.densify(s), ca.densify(sd),
                               ca.densify(kd), ca.densify(mu), ca.densify(kd_dot),
                               ca.densify(mu_dot)],
                              ["q", "qd", "tau", "omega", "p", "fh"],
                              ["M", "r0", "s", "sd", "kd", "muN", "kd_dot", "muN_dot"])
        self._buf = _Buffer(self._f)
        self._hyst = ca.Function("timesim_hyst", [q, model.p], [ca.densify(s), ca.densify(kd),
                                                                 ca.densify(mu)])
        self._last_key = None
        self._last = None
        self.n_rhs = 0

    # ---- evaluation
    def _eval(self, q, qd, tau, om, fh):
        key = (tau, om, q.tobytes(), qd.tobytes(), fh.tobytes())
        if key == self._last_key:
            return self._last
        M, r0, s, sd, kd, mu, kdd, mud = self._buf(q, qd, tau, om, self.p, fh)
        n = self.n_dof
        if n == 1:
            qdd = r0 / M[0]
        else:
            qdd = np.linalg.solve(M.reshape((n, n), order="F"), r0)
        out = (qdd, s.copy(), sd.copy(), kd.copy(), mu.copy(), kdd.copy(), mud.copy())
        self._last_key, self._last = key, out
        return out

    def element_constants(self, q):
        """(s_h, kd, muN) at displacement q, as numpy arrays."""
        s, kd, mu = self._hyst(np.asarray(q, float), self.p)
        return (np.asarray(s).ravel(), np.asarray(kd).ravel(), np.asarray(mu).ravel())

    def initial_modes(self, q, qd, fh, tau=0.0, omega=0.0):
        """Modes and clipped forces consistent with a state: slipping where |f| = muN
        and the elongation rate pushes further, stuck otherwise."""
        fh = np.array(fh, dtype=float)
        if not self.n_h:
            return np.zeros(0, dtype=np.int8), fh
        _, _, sd, kd, mu, _, _ = self._eval(np.asarray(q, float), np.asarray(qd, float),
                                            float(tau), float(omega), fh)
        mode = np.zeros(self.n_h, dtype=np.int8)
        active = (kd > 0) & (mu > 0)
        fh = np.where(active, np.clip(fh, -mu, mu), 0.0)
        for i in np.nonzero(active)[0]:
            sig = 1 if fh[i] > 0 else -1
            if abs(fh[i]) >= mu[i] * (1 - 1e-12) and sig * sd[i] > 0:
                mode[i] = sig
                fh[i] = sig * mu[i]
        return mode, fh

    # ---- integration
    def run(self, state: SimState, t_end: float, omega, *, t_eval=None, rtol=1e-10, atol=None,
            method="DOP853", max_step=math.inf, max_events=100000) -> TimeResponse:
        """Integrate from ``state`` to ``t_end``; see :func:`simulate`."""
        n, nh = self.n_dof, self.n_h
        n_rhs0 = self.n_rhs
        ramp = callable(omega)
        om_fn = omega if ramp else None
        om_c = None if ramp else float(omega)
        t0 = float(state.t)
        tau_ref = float(state.tau)  # phase at t0 (constant speed: tau = tau_ref + Omega (t - t0))
        iq, iv, iff = slice(0, n), slice(n, 2 * n), slice(2 * n, 2 * n + nh)
        y = np.concatenate([np.asarray(state.q, float).ravel(), np.asarray(state.qd, float).ravel(),
                            np.asarray(state.f_h, float).ravel()] + ([np.array([tau_ref])] if ramp else []))
        if y.size != 2 * n + nh + (1 if ramp else 0):
            raise ValueError(f"state has {y.size} entries, expected {2 * n + nh} (q, qd, f_h)")

        def speed_phase(t, yy):
            if ramp:
                return float(yy[-1]), float(om_fn(t))
            return tau_ref + om_c * (t - t0), om_c

        if state.mode is None:
            tau_s, om_s = speed_phase(t0, y)
            mode, fh0 = self.initial_modes(y[iq], y[iv], y[iff], tau_s, om_s)
            y[iff] = fh0
        else:
            mode = np.array(state.mode, dtype=np.int8).copy()
        _, kd0, mu0 = self.element_constants(y[iq])
        active = (kd0 > 0) & (mu0 > 0)
        if nh:
            y[iff] = np.where(active, y[iff], 0.0)

        if atol is None:
            # absolute scales: the model's typical amplitude, or the initial state if larger
            # (a model scaled by its forcing has a vanishing dof_scale in free vibration)
            dsc = np.ones(n) if self.model.dof_scale is None else np.asarray(self.model.dof_scale, float)
            om_ref = max(abs(om_c) if om_c is not None else abs(float(om_fn(t0))), 1.0)
            qsc = np.maximum.reduce([dsc, np.abs(y[iq]), np.abs(y[iv]) / om_ref])
            fsc = np.where(mu0 > 0, mu0, 1.0) if nh else np.zeros(0)
            atol = rtol * np.concatenate([qsc, qsc * om_ref, fsc] + ([np.ones(1)] if ramp else []))

        def rhs(t, yy):
            self.n_rhs += 1
            tau, om = speed_phase(t, yy)
            qdd, s, sd, kd, mu, kdd, mud = self._eval(yy[iq], yy[iv], tau, om, yy[iff])
            out = np.empty_like(yy)
            out[iq] = yy[iv]
            out[iv] = qdd
            if nh:
                f = yy[iff]
                with np.errstate(divide="ignore", invalid="ignore"):
                    stuck = kd * sd + np.where(kd > 0, kdd / kd, 0.0) * f
                out[iff] = np.where(active, np.where(mode == 0, stuck, mode * mud), 0.0)
            if ramp:
                out[-1] = om
            return out

        def make_events():
            evs, tags = [], []
            for i in np.nonzero(active)[0]:
                fi = 2 * n + i
                if mode[i] == 0:
                    for sig in (1, -1):
                        def g(t, yy, i=i, fi=fi, sig=sig):
                            tau, om = speed_phase(t, yy)
                            mu = self._eval(yy[iq], yy[iv], tau, om, yy[iff])[4]
                            # sig f - muN, offset by LIMIT_MARGIN: a just-stuck element
                            # sits exactly on its limit, and solve_ivp counts a 0 -> 0
                            # event value as a crossing
                            return sig * yy[fi] - mu[i] * (1.0 + LIMIT_MARGIN)
                        g.terminal, g.direction = True, 1.0
                        evs.append(g)
                        tags.append((i, SLIP_POS if sig > 0 else SLIP_NEG))
                else:
                    def g(t, yy, i=i, sig=int(mode[i])):
                        tau, om = speed_phase(t, yy)
                        sd = self._eval(yy[iq], yy[iv], tau, om, yy[iff])[2]
                        return sig * sd[i]
                    g.terminal, g.direction = True, -1.0
                    evs.append(g)
                    tags.append((i, STICK))
            return evs, tags

        te_all = None if t_eval is None else np.asarray(t_eval, float)
        T, Y, MODE = [], [], []
        events: list = []
        t = t0
        success, message = True, "reached t_end"
        n_seg, stalls = 0, 0
        while t < t_end:
            evs, tags = make_events()
            te_seg = None
            if te_all is not None:
                te_seg = te_all[(te_all >= t) & (te_all <= t_end)]
                # t_end is always evaluated so the final state exists even when no requested
                # sample falls in this segment; it is dropped from the output below
                extra_end = not (te_seg.size and te_seg[-1] == t_end)
                if extra_end:
                    te_seg = np.append(te_seg, t_end)
            sol = solve_ivp(rhs, (t, t_end), y, method=method, t_eval=te_seg, events=evs or None,
                            rtol=rtol, atol=atol, max_step=max_step)
            n_seg += 1
            sol_t, sol_y = np.asarray(sol.t, float), np.asarray(sol.y, float).reshape(y.size, -1)
            y_last = sol_y[:, -1].copy() if sol_t.size else None
            if te_all is not None and extra_end and sol_t.size and sol_t[-1] == t_end:
                sol_t, sol_y = sol_t[:-1], sol_y[:, :-1]
            if te_all is not None:
                if sol_t.size:
                    T.append(sol_t)
                    Y.append(sol_y)
                    MODE.append(np.repeat(mode[:, None], sol_t.size, axis=1))
            else:
                k0 = 1 if T else 0  # the junction point is the last point of the previous segment
                T.append(sol_t[k0:])
                Y.append(sol_y[:, k0:])
                MODE.append(np.repeat(mode[:, None], sol_t.size - k0, axis=1))
            if sol.status == -1:
                success, message = False, f"solve_ivp failed: {sol.message}"
                if y_last is not None:
                    y = y_last
                break
            if sol.status == 0:
                y = y_last if y_last is not None else y
                t = t_end
                break
            # terminal event: exactly one event list entry holds the stopping root
            k = max((j for j in range(len(evs)) if len(sol.t_events[j])), key=lambda j: sol.t_events[j][-1])
            t_new = float(sol.t_events[k][-1])
            y = np.array(sol.y_events[k][-1], dtype=float)
            if te_all is not None:
                te_all = te_all[te_all > t_new]
            stalls = stalls + 1 if t_new - t <= 1e-13 * max(1.0, abs(t)) else 0
            if stalls > 50:
                success, message = False, f"stick/slip chattering at t = {t_new:.9g}"
                t = t_new
                break
            t = t_new
            i, kind = tags[k]
            tau, om = speed_phase(t, y)
            _, s, sd, kd, mu, _, _ = self._eval(y[iq], y[iv], tau, om, y[iff])
            if kind == STICK:
                y[2 * n + i] = mode[i] * mu[i]
                mode[i] = 0
                events.append(JenkinsEvent(t, int(i), STICK, float(s[i]), float(y[2 * n + i])))
            else:
                sig = 1 if kind == SLIP_POS else -1
                y[2 * n + i] = sig * mu[i]
                if sig * sd[i] > 0:  # a tangential touch of the limit does not start slip
                    mode[i] = sig
                    events.append(JenkinsEvent(t, int(i), kind, float(s[i]), float(y[2 * n + i])))
            if len(events) > max_events:
                success, message = False, f"more than {max_events} stick/slip events"
                break

        if T:
            tt = np.concatenate(T)
            yy = np.concatenate(Y, axis=1)
            mm = np.concatenate(MODE, axis=1) if nh else np.zeros((0, tt.size), dtype=np.int8)
        else:
            tt = np.zeros(0)
            yy = np.zeros((y.size, 0))
            mm = np.zeros((nh, 0), dtype=np.int8)
        if ramp:
            tau_out = yy[-1].copy()
            om_out = np.array([float(om_fn(ti)) for ti in tt])
        else:
            tau_out = tau_ref + om_c * (tt - t0)
            om_out = np.full(tt.size, om_c)
        s_out = np.zeros((nh, tt.size))
        if nh and tt.size:
            s_out = np.asarray(self._hyst.map(tt.size)(yy[iq], self.p)[0]).reshape(nh, tt.size)
        tau_end, _ = speed_phase(t, y)
        end = SimState(t=t, q=y[iq].copy(), qd=y[iv].copy(), f_h=y[iff].copy(),
                       mode=mode.copy(), tau=float(tau_end))
        return TimeResponse(t=tt, tau=tau_out, omega=om_out, q=yy[iq], qd=yy[iv], f_h=yy[iff],
                            s_h=s_out, mode=mm.astype(np.int8), events=events, state=end,
                            success=success, message=message, n_rhs=self.n_rhs - n_rhs0,
                            n_segments=n_seg)


# --------------------------------------------------------------------------- helpers
def _as_state(model: SymbolicModel, y0, t0: float, tau0: float) -> SimState:
    n, nh = model.n_dof, model.n_hyst
    if y0 is None:
        return SimState(t0, np.zeros(n), np.zeros(n), np.zeros(nh), None, tau0)
    if isinstance(y0, SimState):
        return y0
    if isinstance(y0, (tuple, list)) and len(y0) in (2, 3) and not np.isscalar(y0[0]):
        q = np.asarray(y0[0], float).ravel()
        qd = np.asarray(y0[1], float).ravel()
        fh = np.asarray(y0[2], float).ravel() if len(y0) == 3 else np.zeros(nh)
    else:
        v = np.asarray(y0, float).ravel()
        if v.size not in (2 * n, 2 * n + nh):
            raise ValueError(f"y0 has {v.size} entries; expected {2 * n} (q, qd) or {2 * n + nh} (q, qd, f_h)")
        q, qd = v[:n], v[n:2 * n]
        fh = v[2 * n:] if v.size > 2 * n else np.zeros(nh)
    if q.size != n or qd.size != n or fh.size != nh:
        raise ValueError(f"y0: expected q, qd of size {n} and f_h of size {nh}")
    return SimState(t0, q, qd, fh, None, tau0)


def simulate(model: SymbolicModel, omega, t_span=None, n_periods=None, y0=None, p=None, *,
             t_eval=None, samples_per_period: int | None = None, rtol: float = 1e-10,
             atol=None, method: str = "DOP853", max_step: float = math.inf, tau0: float = 0.0,
             integrator: TimeIntegrator | None = None) -> TimeResponse:
    """Integrate the equations of motion of ``model`` in time.

    Parameters
    ----------
    model : SymbolicModel
        The model (any number of DOFs and Jenkins elements).
    omega : float or callable
        Excitation speed Omega, rad/s, or a function ``omega(t)`` (run-up).
    t_span : (float, float), optional
        Start and end time, s.
    n_periods : float, optional
        Alternative to ``t_span``: integrate ``n_periods * 2 pi / omega`` from t = 0
        (constant omega only).
    y0 : SimState, tuple (q, qd[, f_h]) or array, optional
        Initial state; rest (zeros, elements stuck) if omitted. Without explicit
        modes the modes follow from f_h and the elongation rate.
    p : array_like, optional
        Parameter values; ``model.param_values`` if omitted.
    t_eval : array_like, optional
        Output times; otherwise the solver's own steps (or ``samples_per_period``).
    samples_per_period : int, optional
        Output on a uniform phase grid with this many points per period
        (constant omega only).
    rtol, atol : float
        Integration tolerances; ``atol`` defaults to ``rtol`` times the model's
        ``dof_scale`` (q), ``dof_scale * max(Omega, 1)`` (qd) and ``muN`` (f_h).
    method : str
        ``solve_ivp`` method (``"DOP853"``, ``"RK45"``, ``"Radau"``, ...).
    max_step : float
        Largest step, s.
    tau0 : float
        Phase at the start time, rad.
    integrator : TimeIntegrator, optional
        Reuse compiled functions (must belong to ``model`` and ``p``).

    Returns
    -------
    TimeResponse
    """
    if t_span is None:
        if n_periods is None:
            raise ValueError("simulate: give t_span or n_periods")
        if callable(omega):
            raise ValueError("simulate: n_periods needs a constant omega; give t_span for a run-up")
        t_span = (0.0, float(n_periods) * 2.0 * math.pi / float(omega))
    t0, t1 = float(t_span[0]), float(t_span[1])
    if not t1 > t0:
        raise ValueError(f"simulate: t_span = {t_span}: end must be after start")
    if not callable(omega) and not float(omega) > 0:
        raise ValueError(f"simulate: omega = {omega}: must be > 0 rad/s")
    if samples_per_period:
        if callable(omega):
            raise ValueError("simulate: samples_per_period needs a constant omega")
        dt = 2.0 * math.pi / float(omega) / int(samples_per_period)
        t_eval = t0 + dt * np.arange(int(math.floor((t1 - t0) / dt * (1 + 1e-12))) + 1)
    integ = integrator or TimeIntegrator(model, p)
    state = _as_state(model, y0, t0, tau0)
    if state.t != t0:
        state = SimState(t0, state.q, state.qd, state.f_h, state.mode, state.tau)
    return integ.run(state, t1, omega, t_eval=t_eval, rtol=rtol, atol=atol, method=method,
                     max_step=max_step)


def initial_state_from_hb(hb, x, omega: float, p=None, n_fine: int = 4096) -> SimState:
    """State at tau = 0 (t = 0) of an HB solution, to start a time integration on it.

    Parameters
    ----------
    hb : HarmonicBalance
        The HB discretisation that produced ``x``.
    x : array_like
        Scaled HB unknowns.
    omega : float
        Speed, rad/s.
    p : array_like, optional
        Parameters; ``hb.model.param_values`` if omitted.
    n_fine : int
        Phase samples used to re-march the Jenkins forces (their value at tau = 0
        comes from the steady-state return map on this grid).

    Returns
    -------
    SimState
        q, qd from the Fourier series at tau = 0, f_h from ``hb.sample``; modes
        left to the integrator.
    """
    Xm = hb.coefficient_matrix(np.asarray(x, float))
    H = hb.H
    q = Xm[:, 0].copy()
    qd = np.zeros(hb.n_dof)
    for h in range(1, H + 1):
        q += Xm[:, 2 * h]                 # cos(0) = 1
        qd += omega * h * Xm[:, 2 * h - 1]  # d/dt sin(h Omega t) = h Omega at t = 0
    if hb.model.n_hyst:
        fh = np.asarray(hb.sample(x, omega, p, n_fine=n_fine)["f_h"])[:, 0].copy()
    else:
        fh = np.zeros(0)
    return SimState(0.0, q, qd, fh, None, 0.0)


def _contraction(history, window):
    """Decay rate per period of the period-to-period change and the remaining error.

    The transient of a lightly damped system decays in an oscillating way (complex
    Floquet multipliers), so successive ratios are noisy; the ratio of the maxima of
    two consecutive windows of ``window`` periods estimates the modulus of the
    dominant multiplier. Returns (rho, error estimate change * rho / (1 - rho)),
    rho capped at 0.999; (nan, inf) while fewer than 2 windows are available.
    """
    if len(history) < 2 * window:
        return math.nan, math.inf
    a = max(history[-window:])
    b = max(history[-2 * window:-window])
    if b <= 0:
        return 0.0, 0.0
    rho = min((a / b) ** (1.0 / window), 0.999)
    return float(rho), float(a * rho / (1.0 - rho))


def steady_state(model: SymbolicModel, omega: float, x0_from_hb=None, *, hb=None, y0=None,
                 p=None, n_periods: int = 2000, min_periods: int = 3, tol: float = 1e-7,
                 n_samples: int = 1024, rtol: float = 1e-10, atol=None, method: str = "DOP853",
                 integrator: TimeIntegrator | None = None, window: int = 4) -> SteadyStateResult:
    """Integrate period by period until the response is periodic; return the last period.

    Parameters
    ----------
    model : SymbolicModel
        The model.
    omega : float
        Constant speed, rad/s.
    x0_from_hb : array_like or (HarmonicBalance, array_like), optional
        Start on an HB solution (scaled unknowns); pass ``hb=`` with a bare array.
    hb : HarmonicBalance, optional
        The discretisation of ``x0_from_hb``.
    y0 : SimState or tuple, optional
        Explicit state at tau = 0 (used when ``x0_from_hb`` is None; rest if both None).
    p : array_like, optional
        Parameters.
    n_periods : int
        Largest number of periods to integrate.
    min_periods : int
        Smallest number of periods (at least 2, so that a change can be measured).
    tol : float
        Tolerance on the scaled period-to-period change of the state at the period
        start and on the extrapolated remaining error (see
        :class:`SteadyStateResult`). Near the integration noise floor the
        contraction estimate tends to 1 (capped at 0.999), so ``tol`` should stay
        above about ``1e3 * rtol``.
    n_samples : int
        Points of the uniform phase grid of the returned period.
    rtol, atol, method :
        Integration settings, see :func:`simulate`.
    integrator : TimeIntegrator, optional
        Reuse compiled functions.
    window : int
        Periods per window for the contraction estimate (see ``_contraction``).

    Returns
    -------
    SteadyStateResult
    """
    omega = float(omega)
    if not omega > 0:
        raise ValueError(f"steady_state: omega = {omega}: must be > 0 rad/s")
    if x0_from_hb is not None:
        if isinstance(x0_from_hb, tuple):
            hb, x0_from_hb = x0_from_hb
        if hb is None:
            raise ValueError("steady_state: x0_from_hb needs hb= (or pass (hb, x))")
        state = initial_state_from_hb(hb, x0_from_hb, omega, p)
    else:
        state = _as_state(model, y0, 0.0, 0.0)
    integ = integrator or TimeIntegrator(model, p)
    T = 2.0 * math.pi / omega
    n, nh = model.n_dof, model.n_hyst
    t_grid = T * np.arange(n_samples + 1) / n_samples
    _, _, mu = integ.element_constants(state.q)
    fsc = np.where(mu > 0, mu, 1.0) if nh else np.zeros(0)
    history: list = []
    rho = math.nan
    est = math.inf
    success, message = False, f"not periodic to tol = {tol:g} after {n_periods} periods"
    # Phase continuity: every period starts at tau = 0 mod 2 pi, i.e. t = k T.
    k = 0
    resp = None
    while k < n_periods:
        t0 = k * T
        st = SimState(t0, state.q, state.qd, state.f_h, state.mode, 0.0)
        resp = integ.run(st, t0 + T, omega, t_eval=t0 + t_grid, rtol=rtol, atol=atol, method=method)
        k += 1
        if not resp.success:
            success, message = False, f"period {k}: {resp.message}"
            break
        new = resp.state
        qa = np.max(np.abs(resp.q - resp.q.mean(axis=1, keepdims=True)), axis=1)
        va = np.max(np.abs(resp.qd), axis=1)
        dsc = np.ones(n) if model.dof_scale is None else np.asarray(model.dof_scale, float)
        qs = np.maximum(qa, 1e-9 * dsc)
        vs = np.maximum(va, 1e-9 * dsc * omega)
        d = np.concatenate([np.abs(new.q - state.q) / qs, np.abs(new.qd - state.qd) / vs,
                            np.abs(new.f_h - state.f_h) / fsc])
        change = float(d.max()) if d.size else 0.0
        history.append(change)
        state = new
        rho, est = _contraction(history, window)
        if k >= max(min_periods, 2):
            if est < tol and change < tol:
                success = True
                message = (f"periodic after {k} periods: change {change:.2e}, "
                           f"estimated error {est:.2e} (contraction {rho:.3f} per period)")
                break
    if resp is None:
        raise ValueError("steady_state: n_periods must be >= 1")
    if not success and resp.success:
        message += f" (last change {history[-1]:.2e}, estimated error {est:.2e})"
    sel = slice(0, n_samples)  # drop the duplicated end point t0 + T
    q = resp.q[:, sel]
    mean = q.mean(axis=1)
    amp = np.max(np.abs(q - mean[:, None]), axis=1)
    return SteadyStateResult(
        omega=omega, tau=2.0 * math.pi * np.arange(n_samples) / n_samples, t=resp.t[sel],
        q=q, qd=resp.qd[:, sel], f_h=resp.f_h[:, sel], s_h=resp.s_h[:, sel], mean=mean,
        amplitude=amp, periods=k, change=history[-1] if history else math.nan,
        contraction=rho, error_estimate=est, events=resp.events, state=resp.state,
        success=success, message=message, history=history)
