"""Peaks of a frequency response as smooth functions of the design parameters.

The design objective max over 0 < Omega <= Omega_max of F_total, and the
clearance constraints max over Omega of max_tau |q_j|, are attained at local
maxima along the response branch (resonance peaks, possibly on a fold) or at the
end of the speed range. Each such extreme is tracked here as an extended system:

    R(X, Omega, p) = 0,        t0 . (y - y0) = sigma,        y = (X, Omega / w_s),

the branch cut by a hyperplane normal to its tangent t0 at a reference point y0,
and the measured quantity M(y, p) maximised over the section offset sigma (a
bracketing search and regula falsi on the exact slope dM/dsigma, the HB equations
re-solved by Newton at every trial). The
hyperplane parameterises the branch whether or not it folds there. At the range
end the cut is Omega = Omega_max and there is nothing to maximise.

Derivative with respect to the design (envelope theorem + implicit function
theorem): at the maximum dM/dsigma = 0, so the total derivative of the peak value
is that at fixed sigma,

    dM*/dp = M_p - lambda^T [R_p; 0],     [R_y; t0^T]^T lambda = M_y,

one adjoint solve with the AD Jacobians of the HB equations (``HarmonicBalance``)
and a reverse-mode sweep of the sampled output signal. The measured quantities
are those of :mod:`wm_casadi.postprocess` (amplitudes on ``fine`` uniform phases,
the largest sample refined by a parabola), differentiated exactly as computed, so
a tracked peak equals the verified one.
"""
from __future__ import annotations

import copy
from collections import OrderedDict
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .continuation import bordered_tangent, newton
from .hb import HarmonicBalance, quadrature
from .postprocess import crossings

#: speed scale of the branch coordinates y = (X, Omega / OMEGA_SCALE), rad/s
OMEGA_SCALE = 10.0


def _refined_max_grad(b: np.ndarray):
    """Parabola-refined maximum of periodic samples ``b`` and its gradient d value / d b.

    The same value as :func:`wm_casadi.postprocess.refined_max` for one signal.
    """
    M = len(b)
    j = int(np.argmax(b))
    jm, jp = (j - 1) % M, (j + 1) % M
    ym, y0, yp = b[jm], b[j], b[jp]
    g = np.zeros(M)
    den = ym - 2 * y0 + yp
    D = yp - ym
    cap = max(abs(yp - y0), abs(ym - y0))
    if den < 0:
        corr = -D * D / (8 * den)
        if corr <= cap:
            g[j] += 1.0 + D * D / (8 * den * den) * (-2.0)
            g[jp] += -2 * D / (8 * den) + D * D / (8 * den * den)
            g[jm] += 2 * D / (8 * den) + D * D / (8 * den * den)
            return y0 + corr, g
        # the refinement is capped (a kink): the cap is |y_+- - y0|
        k = jp if abs(yp - y0) >= abs(ym - y0) else jm
        s = np.sign(b[k] - y0)
        g[j] += 1.0 - s
        g[k] += s
        return y0 + cap, g
    g[j] = 1.0
    return y0, g


@dataclass
class Measure:
    """Value and gradient of one output quantity at one HB solution.

    Attributes
    ----------
    value : float
        The quantity (N for ``F_total``, m or rad for ``max_<dof>``).
    grad_x, grad_omega, grad_p : np.ndarray / float
        Derivatives with respect to the scaled coefficients, Omega (rad/s) and the
        physical parameters.
    """

    value: float
    grad_x: np.ndarray
    grad_omega: float
    grad_p: np.ndarray


class OutputSensitivity:
    """``F_total`` and ``max_<dof>`` of a solution with exact gradients.

    Parameters
    ----------
    hb : HarmonicBalance
        Discretisation of the solutions.
    fine : int
        Uniform phases the signals are evaluated on (as ``[output] fine_points``).
    """

    def __init__(self, hb: HarmonicBalance, fine: int = 512):
        self.hb = hb
        self.fine = int(fine)
        m = hb.model
        x = ca.MX.sym("x", hb.n_x)
        om = ca.MX.sym("om")
        p = ca.MX.sym("p", hb.n_p)
        tau, _ = quadrature(self.fine, "uniform")
        sig = hb.signals(x, om, p, tau)
        Q, F, Fe = sig["q"], sig["F"], sig["F_eff"]
        nF = m.n_force
        WQ = ca.MX.sym("WQ", m.n_dof, self.fine)
        WF = ca.MX.sym("WF", nF, self.fine)
        WE = ca.MX.sym("WE", nF, self.fine)
        z = [x, om, p]
        obj = ca.sum1(ca.sum2(WQ * Q)) + (ca.sum1(ca.sum2(WF * F)) + ca.sum1(ca.sum2(WE * Fe)) if nF else 0)
        grads = [ca.gradient(obj, v) for v in z]
        empty = ca.DM.zeros(0, self.fine)
        self._sig = ca.Function("out_signals", z, [Q, F if nF else empty, Fe if nF else empty])
        self._grad = ca.Function("out_grad", z + [WQ, WF, WE], grads)
        # expanded to SX the reverse sweep is several times cheaper; its size grows with the fine grid
        try:
            self._sig = self._sig.expand()
            self._grad = self._grad.expand()
        except RuntimeError:
            pass
        # the slope along a branch needs one direction only: forward mode beside the signals costs
        # about half the signals again, the reverse sweep of the whole gradient seven times them
        # (3D drum, 512 phases, located Jenkins march: 7 ms signals, 48 ms gradient)
        sym = ca.SX if self._sig.is_a("SXFunction") else ca.MX
        zs, ps, vs = sym.sym("z", hb.n_x + 1), sym.sym("p", hb.n_p), sym.sym("v", hb.n_x + 1)
        sig_z = self._sig(zs[:hb.n_x], zs[hb.n_x], ps)
        self._jvp = ca.Function("out_jvp", [zs, ps, vs],
                                [*sig_z, *(ca.jtimes(e, zs, vs) if e.numel() else e for e in sig_z)])

    def __call__(self, x, omega: float, p, column: str, with_grad: bool = True) -> Measure:
        """Measure ``column`` (``F_total`` or ``max_<dof>``) at (x, omega, p)."""
        Q, F, Fe = (np.asarray(v) for v in self._sig(x, omega, p))
        val, WQ, WF, WE = self._weights(column, Q, F, Fe)
        if not with_grad:
            return Measure(val, None, None, None)
        gx, go, gp = (np.asarray(v).ravel() for v in self._grad(x, omega, p, WQ, WF, WE))
        return Measure(val, gx, float(go[0]), gp)

    def directional(self, x, omega: float, p, column: str, dx, domega: float) -> tuple:
        """``column`` at (x, omega, p) and its derivative along (dx, domega) at fixed p.

        Equal to ``grad_x . dx + grad_omega * domega`` of :meth:`__call__` (the same weights
        of the sampled signals), by one forward sweep instead of the reverse sweep of the
        whole gradient.
        """
        out = [np.asarray(v) for v in self._jvp(np.append(x, omega), p, np.append(dx, domega))]
        Q, F, Fe, dQ, dF, dFe = out
        val, WQ, WF, WE = self._weights(column, Q, F, Fe)
        slope = float(np.sum(WQ * dQ)) + (float(np.sum(WF * dF) + np.sum(WE * dFe)) if WF.size else 0.0)
        return val, slope

    def _weights(self, column: str, Q, F, Fe) -> tuple:
        """The value of ``column`` from the sampled signals and the weights (WQ, WF, WE) of the
        signals in its first-order change."""
        m = self.hb.model
        WQ = np.zeros((m.n_dof, self.fine))
        WF = np.zeros((m.n_force, self.fine))
        WE = np.zeros((m.n_force, self.fine))
        if column == "F_total":
            amps, gs, ge = [], [], []
            for c in range(m.n_force):
                a = F[c] - Fe[c].mean()
                sgn = np.sign(a)
                v, g = _refined_max_grad(np.abs(a))
                gs.append(sgn * g)
                ge.append(-np.sum(sgn * g) / self.fine * np.ones(self.fine))
                amps.append(v)
            amps = np.array(amps)
            val = float(np.sqrt(np.sum(amps ** 2)))
            for c in range(m.n_force):
                w = amps[c] / val if val > 0 else 0.0
                WF[c] = gs[c] * w
                WE[c] = ge[c] * w
        elif column.startswith("max_"):
            j = m.dofs.index(column[4:])
            v, g = _refined_max_grad(np.abs(Q[j]))
            val = float(v)
            WQ[j] = np.sign(Q[j]) * g
        else:
            raise ValueError(f"unknown output column {column!r}: allowed F_total or max_<dof>")
        return val, WQ, WF, WE


@dataclass
class TrackedPeak:
    """One extreme of an output quantity along the branch, followed as the design changes.

    Attributes
    ----------
    column : str
        ``F_total`` or ``max_<dof>``.
    y0 : np.ndarray
        Reference branch point (X scaled, Omega / OMEGA_SCALE).
    t0 : np.ndarray or None
        Unit branch tangent at y0 (the section normal); None at the range end.
    half_width : float
        Search interval of the section offset sigma (branch coordinates).
    end : bool
        A fixed speed rather than an interior peak: the range end Omega_max, or the lowest
        speed of a limit's range (``DesignSettings.limit_from``).
    value, omega : float
        Last value and its speed (rad/s).
    y : np.ndarray
        Last solution (branch coordinates).
    case : int or None
        Index of the load case whose branch it is on (None: the problem has no cases).
    jac : tuple or None
        ``(p, y, J)``: the HB Jacobian J = dR/dy (n x n+1) that the last section solve of the
        search ended with at its solution y, parameters p; the tangent and the gradient there
        reuse it instead of evaluating it again.
    """

    column: str
    y0: np.ndarray
    t0: np.ndarray | None
    half_width: float
    end: bool = False
    value: float = float("nan")
    omega: float = float("nan")
    y: np.ndarray | None = None
    case: int | None = None
    jac: tuple | None = None


def value_continues(old: float, new: float, change: float, jump_rel: float) -> bool:
    """Whether a peak's new value continues its old one: it lies within ``jump_rel`` times the
    old value plus half the first-order predicted ``change`` of the prediction old + change
    (values and change in N or m)."""
    return abs(new - (old + change)) <= jump_rel * abs(old) + 0.5 * abs(change)


class PeakTracker:
    """Evaluate tracked peaks at a parameter vector, with envelope-theorem gradients.

    Parameters
    ----------
    hb : HarmonicBalance
        HB discretisation (the verification's, so that the peaks equal the verified ones).
    fine : int
        Phases of the output signals.
    xtol : float
        Relative tolerance of the search along the branch.
    """

    #: HB evaluations kept for a repeat at the same inputs (:meth:`_evaluate`)
    MEMO = 64

    def __init__(self, hb: HarmonicBalance, fine: int = 512, xtol: float = 1e-6):
        self.hb = hb
        self.out = OutputSensitivity(hb, fine)
        self.xtol = xtol
        self.evaluations = 0  # HB residual-and-Jacobian evaluations (Newton iterations)
        self.reused = 0       # evaluations answered by the memo instead
        self._memo = OrderedDict()

    # ----------------------------------------------------------- branch pieces
    def _evaluate(self, x, omega, p):
        """(R, dR/dX, dR/dOmega) at (x, omega, p), each a fresh array.

        The last :data:`MEMO` evaluations are kept under the bits of their inputs: a solve
        that starts again where one started before (a walk's step cut after a failure, a
        section re-solved from the same guess) gets the same arrays without evaluating
        again, so nothing else changes. Only evaluations made count in ``evaluations``.
        """
        key = (np.asarray(x, float).tobytes(), np.float64(omega).tobytes(), np.asarray(p, float).tobytes())
        got = self._memo.get(key)
        if got is None:
            got = tuple(np.array(v, float) for v in self.hb.jacobian(x, omega, p))
            self.evaluations += 1
            self._memo[key] = got
            if len(self._memo) > self.MEMO:
                self._memo.popitem(last=False)
        else:
            self.reused += 1
            self._memo.move_to_end(key)
        return tuple(v.copy() for v in got)

    def _jac_y(self, y, p):
        R, Jx, Jo = self._evaluate(y[:-1], y[-1] * OMEGA_SCALE, p)
        return R, np.hstack([Jx, (Jo * OMEGA_SCALE)[:, None]])

    def _jac_at(self, pk: TrackedPeak | None, y, p) -> np.ndarray:
        """dR/dy at (y, p): the one that the last search of ``pk`` ended with at y, if it is there."""
        c = pk.jac if pk is not None else None
        if c is not None and c[1] is y and np.array_equal(c[0], p):
            return c[2]
        return self._jac_y(y, p)[1]

    def tangent(self, y, p, ref, pk: TrackedPeak | None = None) -> np.ndarray:
        """Unit branch tangent at y oriented along ``ref`` (``pk``: a peak whose Jacobian at y may be reused)."""
        return bordered_tangent(self._jac_at(pk, y, p), ref)

    def solve_section(self, y_start, p, y0, t0, sigma):
        """Newton on R = 0, t0 . (y - y0) = sigma; returns (y, success, bordered Jacobian at y)."""

        def fun(y):
            R, J = self._jac_y(y, p)
            return np.append(R, t0 @ (y - y0) - sigma), np.vstack([J, t0[None, :]])

        r = newton(fun, y_start, tol=1e-10, max_iters=15)
        return r.x, r.success, r.jac

    def solve_end(self, y_start, p, omega_end):
        def fun(x):
            R, J, _ = self._evaluate(x, omega_end, p)
            return R, J

        r = newton(fun, y_start[:-1], tol=1e-10, max_iters=15)
        return np.append(r.x, omega_end / OMEGA_SCALE), r.success

    def measure(self, y, p, column, with_grad=False) -> Measure:
        return self.out(y[:-1], y[-1] * OMEGA_SCALE, p, column, with_grad)

    # ------------------------------------------------------------ evaluation
    def _on_section(self, pk: TrackedPeak, p, sigma, y_guess):
        """Solution at section offset sigma, the value there and d value / d sigma (None if Newton fails)."""
        ys = y_guess + (sigma - pk.t0 @ (y_guess - pk.y0)) * pk.t0
        y, ok, A = self.solve_section(ys, p, pk.y0, pk.t0, sigma)
        if not ok or A is None:
            return None
        # branch tangent per unit sigma from the bordered Jacobian Newton ended with
        e = np.zeros(len(y))
        e[-1] = 1.0
        dy = np.linalg.solve(A, e)
        value, slope = self.out.directional(y[:-1], y[-1] * OMEGA_SCALE, p, pk.column, dy[:-1],
                                            dy[-1] * OMEGA_SCALE)
        return y, value, slope, A[:-1]

    def locate(self, pk: TrackedPeak, p, recentre: int = 6, max_trials: int = 40, reject=None) -> bool:
        """Find the maximum of ``pk.column`` along the branch near ``pk`` at parameters p.

        A bracketing search on the slope d value / d sigma (exact, from the AD Jacobian of the
        last Newton step and one reverse sweep of the output), then regula falsi (Illinois) on
        the slope inside the bracket: a smooth maximum is found in a handful of solves, one
        at a kink (a stick/slip corner of the response) by the bracket shrinking onto it.

        ``reject(value) -> bool``: a test, increasing in the value, that the maximum found
        will be put to (:meth:`follow`'s jump test). The search gives up (False) at the first
        solved point it rejects: the maximum is at least as high and would be rejected too.
        """
        if pk.end:
            y, ok = self.solve_end(pk.y if pk.y is not None else pk.y0, p, pk.y0[-1] * OMEGA_SCALE)
            if not ok:
                return False
            pk.y = y
            pk.value = self.measure(y, p, pk.column).value
            pk.omega = y[-1] * OMEGA_SCALE
            return True
        y_guess = pk.y if pk.y is not None else pk.y0
        tol = self.xtol * max(1.0, float(np.linalg.norm(pk.y0)))
        recut = False
        for _ in range(recentre):
            h = pk.half_width
            s0 = float(np.clip(pk.t0 @ (y_guess - pk.y0), -h, h))
            here = self._on_section(pk, p, s0, y_guess)
            if here is None and s0 != 0.0:
                s0, here = 0.0, self._on_section(pk, p, 0.0, pk.y0)
            if here is None:
                return False
            if reject is not None and reject(here[1]):
                return False
            best = (here[1], s0, here[0], here[3])
            a, (ya, _, ga, _) = s0, here
            d = 1.0 if ga > 0 else -1.0
            step = h / 8
            bracket = None
            trials = 0
            while bracket is None and trials < max_trials:
                b = float(np.clip(a + d * step, -h, h))
                if b == a:
                    break  # at the edge of the interval, still climbing
                at = self._on_section(pk, p, b, ya)
                trials += 1
                if at is None:
                    step *= 0.25
                    if step < tol:
                        break
                    continue
                yb, vb, gb, Jb = at
                if reject is not None and reject(vb):
                    return False
                if vb > best[0]:
                    best = (vb, b, yb, Jb)
                if gb * d <= 0:
                    bracket = (a, ga, ya, b, gb, yb)
                else:
                    a, ya, ga = b, yb, gb
                    step *= 2
            if bracket is None and abs(best[1]) < 0.9 * h:
                # the climb stopped inside the interval (Newton failed on the way): the section,
                # cut far back along a curved branch, may miss it near this point; cut it here
                # once and climb again, else this is not a maximum
                if recut:
                    return False
                recut = True
                y = best[2]
                pk.t0 = bordered_tangent(best[3], pk.t0)
                pk.y0 = y.copy()
                y_guess = y
                continue
            if bracket is not None:
                a, ga, ya, b, gb, yb = bracket
                side = 0
                while abs(b - a) > tol and trials < max_trials:
                    c = b - gb * (b - a) / (gb - ga) if gb != ga else 0.5 * (a + b)
                    lo, hi = min(a, b), max(a, b)
                    if not lo < c < hi:
                        c = 0.5 * (a + b)
                    at = self._on_section(pk, p, c, ya if abs(c - a) < abs(c - b) else yb)
                    trials += 1
                    if at is None:
                        c = 0.5 * (a + b)
                        at = self._on_section(pk, p, c, ya)
                        trials += 1
                        if at is None:
                            break
                    yc, vc, gc, Jc = at
                    if reject is not None and reject(vc):
                        return False
                    if vc > best[0]:
                        best = (vc, c, yc, Jc)
                    if gc * ga > 0:
                        a, ga, ya = c, gc, yc
                        if side == -1:
                            gb *= 0.5  # Illinois: keep the retained end from stalling the secant
                        side = -1
                    else:
                        b, gb, yb = c, gc, yc
                        if side == 1:
                            ga *= 0.5
                        side = 1
            v, sig, y, J = best
            if abs(sig) < 0.9 * h:
                pk.y, pk.value, pk.omega = y, v, y[-1] * OMEGA_SCALE
                pk.jac = (np.array(p, float), y, J)
                return True
            # the maximum sits at the edge of the search interval: re-cut the branch there
            pk.t0 = bordered_tangent(J, pk.t0)
            pk.y0 = y.copy()
            y_guess = y
        pk.y, pk.value, pk.omega = y, v, y[-1] * OMEGA_SCALE
        pk.jac = (np.array(p, float), y, J)
        return True

    def follow(self, pk: TrackedPeak, p_from, p_to, min_fraction: float = 1.0 / 64,
               jump_rel: float | None = None) -> bool:
        """Locate ``pk`` at ``p_to`` from its solution at ``p_from`` by a walk in the design.

        A homotopy in the parameters with step control: a long step (an IPOPT trial point)
        can move a sharp friction peak farther than Newton reaches from the old solution, so
        a failed step is cut to a quarter and a successful one doubled, each solve starting
        from the last peak found, its section re-cut there. ``pk`` is updated only when
        ``p_to`` is reached; the walk gives up below ``min_fraction`` of the whole step.

        With ``jump_rel`` a step is also failed when the located value departs from its
        first-order prediction (value + gradient . dp) by more than ``jump_rel`` of the
        value plus half the predicted change: on a folded stick/slip response the search
        on the re-cut section can land on a neighbouring tongue of the branch, a different
        maximum whose value jumps, and a value that jumps is no longer a smooth function
        of the design for the NLP.
        """
        p_from, p_to = np.asarray(p_from, float), np.asarray(p_to, float)
        cur = copy.copy(pk)
        p_cur = p_from
        g = self.gradient(cur, p_from) if jump_rel is not None and cur.y is not None else None
        t, h = 0.0, 1.0
        while t < 1.0:
            h = min(h, 1.0 - t)
            trial = copy.copy(cur)
            pt = p_to if t + h >= 1.0 else p_from + (t + h) * (p_to - p_from)
            reject = None
            if g is not None:
                old, change = cur.value, float(g @ (pt - p_cur))

                def reject(v):
                    # above the prediction and outside its band: so is every higher value
                    return v > old + change and not value_continues(old, v, change, jump_rel)
            ok = self.locate(trial, pt, reject=reject)
            if ok and g is not None:
                ok = value_continues(old, trial.value, change, jump_rel)
            if ok:
                t += h
                h *= 2.0
                if not trial.end:
                    # the next step (or the next call) starts from this peak: cut the branch there
                    trial.t0 = self.tangent(trial.y, pt, trial.t0, trial)
                    trial.y0 = trial.y.copy()
                cur, p_cur = trial, pt
                if g is not None and t < 1.0:
                    g = self.gradient(cur, pt)
            else:
                h *= 0.25
                if h < min_fraction:
                    return False
        pk.__dict__.update(cur.__dict__)
        return True

    def gradient(self, pk: TrackedPeak, p) -> np.ndarray:
        """d value / d p (physical parameters) at the located peak (envelope + adjoint)."""
        y = pk.y
        x, om = y[:-1], y[-1] * OMEGA_SCALE
        mz = self.out(x, om, p, pk.column, True)
        my = np.append(mz.grad_x, mz.grad_omega * OMEGA_SCALE)
        J = self._jac_at(pk, y, p)
        n = self.hb.n_x
        # the cut that parameterises the branch there: the section, or Omega fixed at the range end
        border = np.eye(n + 1)[-1] if pk.end else pk.t0
        A = np.vstack([J, border[None, :]])
        lam = np.linalg.solve(A.T, my)
        return mz.grad_p - self.hb.residual_vjp_p(x, om, p, lam[:n])


def peaks_from_branch(fr, table: dict, column: str, threshold: float, omega_end: float | None = None,
                      max_count: int = 4, omega_start: float | None = None) -> list:
    """Tracked peaks of ``column`` on a verified branch: interior local maxima >= threshold, the range end.

    Parameters
    ----------
    fr : FrequencyResponse
        Verified branch.
    table : dict
        Its output columns (``response_table``).
    threshold : float
        Smallest value worth tracking (column units).
    omega_end : float, optional
        The range end; tracked when the branch ends there above the threshold.
    omega_start : float, optional
        Lowest speed of the column's range (rad/s): maxima below it are dropped, and each
        crossing of this speed by the branch where the column is above the threshold is
        tracked as a fixed-speed point (the max over the range may lie on a flank there).
    """
    v = np.asarray(table[column], float)
    n = len(v)
    Y = np.hstack([fr.x, (fr.omega / OMEGA_SCALE)[:, None]])
    out = []
    lo = -np.inf if omega_start is None else omega_start
    idx = [i for i in range(1, n - 1) if v[i] >= v[i - 1] and v[i] > v[i + 1] and v[i] >= threshold
           and fr.omega[i] >= lo]
    if omega_start is not None:
        for i, w in crossings(fr.omega, lo):
            val = (1 - w) * v[i] + w * v[i + 1]
            if val >= threshold:
                y = (1 - w) * Y[i] + w * Y[i + 1]
                y[-1] = lo / OMEGA_SCALE
                out.append(TrackedPeak(column, y, None, 0.0, end=True, value=float(val), omega=float(lo)))
    kept = []
    for i in sorted(idx, key=lambda i: -v[i]):
        # a zigzag of the branch (stick/slip corners) repeats one peak at nearly one point
        if not any(abs(fr.omega[i] - fr.omega[j]) <= 1e-3 * fr.omega[j] and abs(v[i] - v[j]) <= 1e-3 * v[j]
                   for j in kept):
            kept.append(i)
    for i in kept[:max_count]:
        t = Y[i + 1] - Y[i - 1]
        t /= np.linalg.norm(t)
        hw = 1.5 * max(abs(t @ (Y[i + 1] - Y[i])), abs(t @ (Y[i] - Y[i - 1])))
        out.append(TrackedPeak(column, Y[i].copy(), t, hw, value=float(v[i]), omega=float(fr.omega[i])))
    if omega_end is not None and n and v[-1] >= threshold and abs(fr.omega[-1] - omega_end) < 1e-9 * omega_end:
        out.append(TrackedPeak(column, Y[-1].copy(), None, 0.0, end=True, value=float(v[-1]),
                               omega=float(fr.omega[-1])))
    return out
