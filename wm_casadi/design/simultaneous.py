"""The simultaneous NLP: design, epigraph and the HB coefficients at every grid speed in one IPOPT solve.

Formulation (simultaneous, on a speed grid)
-------------------------------------------
One NLP, solved by IPOPT (MUMPS) through ``casadi.nlpsol``, whose unknowns are
the free design parameters (normalised to [0, 1] within their bounds), an
epigraph variable t for the objective and the harmonic-balance coefficients
X_i at every speed Omega_i of a grid:

    min  t
    s.t. R(X_i, Omega_i, p) = 0                       HB equations at every grid speed
         F_total(X_i, Omega_i, p) <= t                 epigraph of the max over speed
         |q_j(tau_k; X_i)| <= limit_j                  displacement limits (samples, incl. the mean)

The simultaneous form was chosen over nesting ``rootfinder`` because the
gravity-free drum models have near-singular HB Jacobians (a mechanism,
MODEL.md section 1) and friction residuals with kinks: a nested Newton solve
can fail in the middle of a line search, whereas IPOPT only needs the
residual to vanish at its solution; the NLP stays sparse (one block per grid
speed, coupled only by p and t) and every derivative comes from CasADi's AD.

F_total = sqrt(sum_c A(F_c)^2) uses the amplitude A = max_tau |F - mean|,
which is not smooth. Two smooth surrogates: ``"harmonic"`` (first-harmonic
amplitude, exact for linear models with one harmonic) and ``"samples"``
(epigraph variables a_c >= +-(F_c(tau_k) - mean) on a fine uniform phase
grid, the sampled max; for Jenkins elements the force is re-marched there).

Dry friction: the Jenkins return map clip(z, -muN, muN) is non-smooth. Inside
the NLP it may be replaced by the smooth saturation
0.5 (sqrt((z + muN)^2 + d^2) - sqrt((z - muN)^2 + d^2)), d = eps muN, which
is exact for eps -> 0; the homotopy ``smoothing = [eps_1, ..., eps_n]`` solves
in that order, each warm-started from the previous, then (``exact_final``)
once more with the exact element. The verification always uses the exact one.

Fold sections (:mod:`wm_casadi.design.sections`) are NLP points of this problem
whose speed is a variable.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .. import interrupt
from ..continuation import RPM
from ..hb import HarmonicBalance, basis, quadrature
from ..jenkins import march, period_mean

if TYPE_CHECKING:
    from .problem import DesignProblem


def point_function(problem: DesignProblem, smooth: bool) -> ca.Function:
    """SX Function (X, Omega, p, eps) -> (R, qs, Fs): residual, limited-DOF samples, force surrogate data.

    ``Fs`` is the (n_c x 2) first-harmonic coefficients (``harmonic``) or the
    (n_c x n_s) deviations from the mean (``samples``).
    """
    key = bool(smooth)
    if key in problem._funcs:
        return problem._funcs[key]
    hb, m = problem.hb_nlp, problem.model
    x = ca.SX.sym("X", hb.n_x)
    om = ca.SX.sym("Omega")
    p = ca.SX.sym("p", hb.n_p)
    eps = ca.SX.sym("eps")
    weights = None if hb.settings.quadrature == "uniform" else hb.weights
    sig = _signals(hb, x, om, p, hb.tau, weights, eps if smooth else None)
    R = ca.vec(ca.mtimes(sig["r"], ca.DM(hb.projection()))) / ca.DM(hb.r_scale)
    if problem.n_s == hb.N and hb.settings.quadrature == "uniform":
        fine = sig  # the collocation samples themselves: no second march of the friction forces
    else:
        tau_s = quadrature(problem.n_s, "uniform")[0]
        fine = _signals(hb, x, om, p, tau_s, None, eps if smooth else None)
    rows = [m.dofs.index(d) for d in problem.settings.limits]
    qs = fine["q"][rows, :] if rows else ca.SX(0, problem.n_s)
    if problem.settings.surrogate == "harmonic":
        E0, _, _ = basis(1, hb.tau)
        w = hb.weights / np.pi
        P1 = np.vstack([E0[1] * w, E0[2] * w]).T  # (N x 2): s1, c1 projections
        Fs = ca.mtimes(sig["F"], ca.DM(P1))
    else:
        F = fine["F"]
        Fs = F - ca.repmat(ca.sum2(F) / problem.n_s, 1, problem.n_s)
    f = ca.Function("design_point", [x, om, p, eps], [R, qs, Fs], ["X", "Omega", "p", "eps"],
                    ["R", "q", "F"])
    problem._funcs[key] = f
    return f


def solve_nlp(problem: DesignProblem, grid, X0, design0, limits=None, t_scale=None, eps=None, sections=(),
              warm=None) -> dict:
    """One IPOPT solve on ``grid`` (rad/s) from coefficients ``X0`` and ``design0``.

    Parameters
    ----------
    eps : float or None
        Jenkins smoothing (fraction of muN); None: exact element.
    sections : list of Section
        Points whose speed is an NLP variable in [omega_min, omega_max], each held on
        its section hyperplane and warm-started from its ``y0``.
    warm : dict, optional
        ``sol["warm"]`` of a solve on the same grid (the previous smoothing stage):
        its primal point and multipliers start this solve with a small barrier
        parameter. Started from the default barrier (mu = 0.1) IPOPT first pushes the
        converged point away from its active bounds, which on the 4-DOF 3D model ran
        into a divergent restoration.

    Returns
    -------
    dict with design, t (N), X (fixed speeds), sections (warm starts updated to the
    solution), status, success, iterations, time, evaluations, active.
    """
    s = problem.settings
    limits = s.limits if limits is None else limits
    hb, m = problem.hb_nlp, problem.model
    sections = list(sections)
    ng, ns = len(grid), len(sections)
    npt = ng + ns
    nx, nf, nc = hb.n_x, len(problem.free), m.n_force
    F_ref = float(t_scale or 1.0)
    smooth = eps is not None and m.n_hyst > 0
    e = 0.0 if eps is None else float(eps)
    fp = problem.point_function(smooth)
    # one map over the fixed speeds (Omega a constant) and one over the sections (Omega a variable)
    fmap = fp.map(ng, "serial")
    smap = fp.map(ns, "serial") if ns else None
    oscale = np.array([c.omega_scale for c in sections])
    Om = ca.DM(np.asarray(grid, float)).T

    def points(Xf, Xs, Ws, pp):
        out = fmap(Xf, Om, pp, e)
        if not ns:
            return out
        return [ca.horzcat(a, b) for a, b in zip(out, smap(Xs, Ws * ca.DM(oscale).T, pp, e))]

    u = ca.MX.sym("u", nf)
    t = ca.MX.sym("t")
    X = ca.MX.sym("X", nx, ng)
    Xs = ca.MX.sym("Xs", nx, ns)
    Ws = ca.MX.sym("Ws", 1, ns)  # section speeds, in units of omega_scale
    samples = s.surrogate == "samples"
    A = ca.MX.sym("A", nc, npt) if samples else ca.MX(0, npt)
    Sel = np.zeros((hb.n_p, nf))
    for j, i in enumerate(problem.idx):
        Sel[i, j] = 1.0
    base = np.array(problem.model.param_values, float)
    base[problem.idx] = 0.0
    p = ca.DM(base) + ca.mtimes(ca.DM(Sel), ca.DM(problem.lo) + ca.DM(problem.hi - problem.lo) * u)
    R, Q, Fs = points(X, Xs, Ws, p)
    g, lbg, ubg, kinds = [], [], [], []

    def add(expr, lb, ub, kind):
        expr = ca.vec(expr)
        n = expr.numel()
        g.append(expr)
        lbg.append(np.broadcast_to(lb, n).astype(float) if np.ndim(lb) else np.full(n, lb, float))
        ubg.append(np.broadcast_to(ub, n).astype(float) if np.ndim(ub) else np.full(n, ub, float))
        kinds.append((kind, n))

    add(R, 0.0, 0.0, "hb")
    if ns:
        Nrm = ca.DM(np.array([c.n for c in sections]).T)  # (n_x + 1) x ns
        Z = ca.DM(np.array([c.z for c in sections]).T)
        add(ca.sum1(Nrm * (ca.vertcat(Xs, Ws) - Z)), 0.0, 0.0, "section")
    nl = len(limits)
    if nl:
        # sampled max underestimates a harmonic of order H by up to 1 - cos(pi H / n_s): tighten by it
        shrink = math.cos(math.pi * hb.H / problem.n_s)
        lim = np.array([limits[d] for d in limits]) * shrink
        Qr = ca.reshape(Q, nl, problem.n_s * npt)
        scaled = Qr / ca.repmat(ca.DM(lim), 1, problem.n_s * npt)
        add(scaled, -1.0, 1.0, "limit")
    if samples:
        Fr = ca.reshape(Fs, nc, problem.n_s * npt) / F_ref
        Arep = ca.kron(A, ca.DM.ones(1, problem.n_s))
        add(Arep - Fr, 0.0, np.inf, "amp")
        add(Arep + Fr, 0.0, np.inf, "amp")
        tot = ca.sum1(A ** 2)
    else:
        Fh = ca.reshape(Fs, nc * 2, npt) / F_ref
        tot = ca.sum1(Fh ** 2)
    add(t ** 2 - tot, 0.0, np.inf, "objective")
    w = ca.vertcat(u, t, ca.vec(A), ca.vec(X), ca.vec(Xs), ca.vec(Ws))
    nw = w.numel()
    lbw = np.full(nw, -np.inf)
    ubw = np.full(nw, np.inf)
    lbw[:nf], ubw[:nf] = 0.0, 1.0
    lbw[nf] = 0.0
    if ns:
        lbw[nw - ns:] = s.omega_min / oscale
        ubw[nw - ns:] = s.omega_max / oscale
    nlp = {"x": w, "f": t, "g": ca.vertcat(*g)}
    opts = {"ipopt.linear_solver": "mumps", "ipopt.tol": s.tol, "ipopt.max_iter": s.max_iter,
            "ipopt.print_level": s.print_level, "print_time": False, "ipopt.sb": "yes",
            "ipopt.hessian_approximation": s.hessian, "ipopt.mu_strategy": "adaptive",
            "ipopt.acceptable_tol": 1e-6, "ipopt.acceptable_iter": 10}
    nlbg = sum(len(v) for v in lbg)
    warm = warm if warm is not None and len(warm["w"]) == nw and len(warm["lam_g"]) == nlbg else None
    if warm is not None:
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                     "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_slack_bound_push": 1e-9,
                     "ipopt.warm_start_mult_bound_push": 1e-9})
    solver = ca.nlpsol("design", "ipopt", nlp, opts)
    # warm start: the surrogate at the start defines t and A
    Ys0 = np.array([c.y0 for c in sections]).T.reshape(nx + 1, ns)
    fs0 = [np.asarray(v) for v in points(X0, Ys0[:nx], Ys0[nx:], problem.p_of(design0))]
    if samples:
        A0 = _amp_from(fs0[2], nc, npt, problem.n_s) / F_ref
        t0v = float(np.sqrt(np.max(np.sum(A0 ** 2, axis=0))))
    else:
        Fh0 = fs0[2].reshape(nc * 2, npt, order="F") / F_ref
        A0 = np.zeros((0, npt))
        t0v = float(np.sqrt(np.max(np.sum(Fh0 ** 2, axis=0))))
    w0 = np.concatenate([problem.to_u(design0), [t0v * 1.001], A0.ravel(order="F"),
                         np.asarray(X0).ravel(order="F"), Ys0[:nx].ravel(order="F"), Ys0[nx]])
    args = {}
    if warm is not None:
        w0 = np.array(warm["w"], float)
        args = {"lam_x0": warm["lam_x"], "lam_g0": warm["lam_g"]}
    t_start = time.perf_counter()
    sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg), **args)
    interrupt.check()  # CasADi ends IPOPT on Ctrl-C/SIGTERM but swallows it: stop the command (issue 13)
    wall = time.perf_counter() - t_start
    st = solver.stats()
    wv = np.asarray(sol["x"]).ravel()
    gv = np.asarray(sol["g"]).ravel()
    design = problem.from_u(wv[:nf])
    calls = sum(int(st.get(k, 0) or 0) for k in ("n_call_nlp_g", "n_call_nlp_jac_g", "n_call_nlp_hess_l"))
    na = int(A.numel())
    Xo = wv[nf + 1 + na:nf + 1 + na + nx * ng].reshape(nx, ng, order="F")
    Xso = wv[nf + 1 + na + nx * ng:nw - ns].reshape(nx, ns, order="F")
    Wso = wv[nw - ns:]
    sections = [dataclasses.replace(c, y0=np.append(Xso[:, j], Wso[j])) for j, c in enumerate(sections)]
    omegas = np.concatenate([np.asarray(grid, float), Wso * oscale])
    # which constraints are active at the solution
    active = []
    for j, n in enumerate(problem.free):
        if wv[j] <= 1e-6:
            active.append(f"{n} at lower bound {problem.lo[j]:g}")
        elif wv[j] >= 1 - 1e-6:
            active.append(f"{n} at upper bound {problem.hi[j]:g}")

    def where(k):
        return f"{omegas[k] * RPM:.1f} rpm" + (" (section)" if k >= ng else "")

    off = 0
    for kind, n in kinds:
        if kind == "limit":
            vals = np.abs(gv[off:off + n]).reshape(nl, problem.n_s * npt, order="F")
            for r, d in enumerate(limits):
                if vals[r].max() >= 1 - 1e-4:
                    active.append(f"|{d}| <= {limits[d]:g} at {where(int(np.argmax(vals[r])) // problem.n_s)}")
        off += n
    tv = wv[nf] * F_ref
    # speeds where the epigraph is active (the peaks the design balances)
    if samples:
        Ft = np.sqrt(np.sum(wv[nf + 1:nf + 1 + na].reshape(nc, npt, order="F") ** 2, axis=0)) * F_ref
    else:
        Fh = np.asarray(points(Xo, Xso, Wso[None, :], problem.p_of(design))[2])
        Ft = np.sqrt(np.sum(Fh.reshape(nc * 2, npt, order="F") ** 2, axis=0))
    active += [f"F_total = max at {where(k)}" for k in np.where(Ft >= tv * (1 - 1e-4))[0]]
    status = st.get("return_status", "unknown")
    return {"design": design, "t": float(tv), "X": Xo, "sections": sections, "status": status,
            "success": bool(st.get("success")), "iterations": int(st.get("iter_count", 0)), "time_s": wall,
            "evaluations": int(calls) * npt, "active": active, "grid_points": ng, "section_points": ns,
            "F_total_grid": Ft, "omega_points": omegas, "eps": eps,
            "warm": {"w": wv, "lam_x": np.asarray(sol["lam_x"]).ravel(), "lam_g": np.asarray(sol["lam_g"]).ravel()}}


def _amp_from(Fs, nc, ng, ns):
    """max_k |F_c(tau_k) - mean| per component and grid point from the mapped output."""
    # map stacks each point's (nc x ns) block horizontally: column i ns + k
    F = np.asarray(Fs).reshape(nc, ng, ns)
    return np.max(np.abs(F), axis=2)


def _smooth_march_function(n: int, weights) -> ca.Function:
    """SX Function (s[N], kd, muN, eps) -> f[N]: the Jenkins return map with a smooth saturation.

    clip(z, -m, m) becomes smin(smax(z, -m), m) with smax(a, b) = (a + b + sqrt((a - b)^2 + d^2)) / 2,
    d = eps m: exact as eps -> 0, and C-infinity for eps > 0.
    """
    s = ca.SX.sym("s", n)
    kd, mu, eps = ca.SX.sym("kd"), ca.SX.sym("muN"), ca.SX.sym("eps")
    d2 = (eps * mu) ** 2
    smax = lambda a, b: 0.5 * (a + b + ca.sqrt((a - b) ** 2 + d2))  # noqa: E731
    smin = lambda a, b: 0.5 * (a + b - ca.sqrt((a - b) ** 2 + d2))  # noqa: E731
    mean = period_mean(s, n, weights)
    f = march([s[j] for j in range(n)], kd, mu, smin, smax, mean)
    return ca.Function("jenkins_march_smooth", [s, kd, mu, eps], [ca.vertcat(*f)])


def _signals(hb: HarmonicBalance, x, omega, p, tau, weights, eps):
    """Signals of :meth:`HarmonicBalance.signals`, with the smoothed Jenkins map when eps is given."""
    if eps is None:
        return hb.signals(x, omega, p, tau, weights)
    smooth = _smooth_march_function(len(tau), weights)
    return hb.signals(x, omega, p, tau, weights, march=lambda s, kd, mu: smooth(s, kd, mu, eps))
