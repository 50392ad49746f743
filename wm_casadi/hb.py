"""Harmonic balance by alternating frequency/time (AFT) on collocation points.

Turns any :class:`~wm_casadi.model.SymbolicModel` into CasADi Functions of the
scaled Fourier coefficients ``X`` (and of the speed Omega and the parameters p)
giving the Galerkin-projected residual ``R`` and its exact Jacobians by AD:

    q(tau) = X0 + sum_h (Xs_h sin h tau + Xc_h cos h tau),   tau = Omega t
    R0 = 1/(2 pi) int r dtau,  Rs_h = 1/pi int r sin h tau dtau,  Rc_h = 1/pi int r cos h tau dtau

The per-sample physics stays in SX (mapped over the samples); the IDFT and the
projection are constant matrices in an MX graph around it, the hybrid that
keeps memory low for large H and N. Small graphs are expanded to SX, which
evaluates faster.

Coefficient layout: ``X`` is the column-major flattening of the
(n_dof x n_harm) matrix whose columns are [0, s1, c1, s2, c2, ...]
(the column 0 is absent when ``mean = False``), so harmonic-major.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import casadi as ca
import numpy as np

from .compiled import check_policy, compiled, is_compiled, wanted
from .errors import ConfigError
from .jenkins import (jenkins_clip_function, jenkins_located_jacobian_matrix, jenkins_located_march_function,
                      jenkins_march_function)
from .jenkins_kernel import located_march, located_product
from .model import SymbolicModel

QUADRATURES = ("uniform", "gauss")


@dataclass
class HBSettings:
    """Harmonic-balance discretisation.

    Attributes
    ----------
    harmonics : int
        Highest harmonic H (>= 1); harmonics 0..H are balanced.
    points : int
        Collocation points N per period (>= 2H + 1); 0 picks ``max(64, 4 (2H + 1))``.
    quadrature : str
        ``"uniform"`` (trapezoidal rule on equispaced points; exact for
        trigonometric polynomials of degree < N) or ``"gauss"`` (N-point
        Gauss-Legendre on [0, 2 pi], the thesis's choice with 64 points).
    mean : bool
        Balance the zeroth harmonic (mean). ``False`` is non-physical: it hides
        the mean drift of mechanism-like suspensions; only for comparison with
        the thesis.
    graph : str
        ``"auto"`` (expand to SX when small), ``"sx"`` or ``"mx"``.
    jacobian : str
        ``"auto"`` (default): "chain" for models with several DOFs or H >= 4, else "ad".
        ``"chain"``: per-sample AD Jacobians of the equations of motion
        with respect to q, q', q'' (and the element elongations), contracted with
        the constant DFT matrices, plus the exact derivative of the Jenkins march
        from its saturation pattern; ``"ad"``: AD of the whole assembled residual.
        Both are exact; "chain" costs O(n_dof) instead of O(n_dof (2H+1))
        directional derivatives per sample.
    jenkins : str
        ``"sampled"`` (default): the Jenkins return map on the collocation points, every
        stick/slip transition on a sample (the force and the solution move in steps of
        one sample as the design changes); ``"located"``: reversals at the extremum of
        the cubic Hermite interpolant of the elongation and slip onsets located inside
        their sample interval, with the corner of the force added to the quadrature
        (:func:`wm_casadi.jenkins.jenkins_located_march_function`): continuous and
        piecewise smooth in the unknowns and parameters at a fixed N (uniform
        quadrature only). The chain Jacobian differentiates it from its saturation
        pattern (:func:`wm_casadi.jenkins.jenkins_located_jacobian_matrix`).
    compile : str
        ``"auto"`` (default): the graphs that are only evaluated (the residual, the chain
        Jacobian, the output sampler: their per-sample maps and Jenkins marches, as loops)
        when one residual evaluation runs at least :data:`wm_casadi.compiled.MIN_WORK` SX
        instructions, and large per-sample Functions (at least
        :data:`wm_casadi.compiled.MIN_INSTRUCTIONS`, e.g. the 3D drum's stability state
        function), are compiled to C by the system compiler and cached on disk
        (:mod:`wm_casadi.compiled`; the same operations, 1.5-18x faster; without a compiler
        they run in CasADi's virtual machine, with a warning); ``"always"``: all of them
        whatever their size; ``"never"``: none.
    """

    harmonics: int = 1
    points: int = 0
    quadrature: str = "uniform"
    mean: bool = True
    graph: str = "auto"
    jacobian: str = "auto"
    jenkins: str = "sampled"
    compile: str = "auto"

    def __post_init__(self):
        self.validate()

    def validate(self):
        H = self.harmonics
        if isinstance(H, bool) or not isinstance(H, int) or H < 1:
            raise ConfigError(f"hb.harmonics = {H!r}: must be an integer >= 1")
        if isinstance(self.points, bool) or not isinstance(self.points, int) or self.points < 0:
            raise ConfigError(f"hb.points = {self.points!r}: must be an integer >= {2 * H + 1} "
                              "(or 0 for automatic)")
        if self.points and self.points < 2 * H + 1:
            raise ConfigError(f"hb.points = {self.points}: must be >= 2*harmonics+1 = {2 * H + 1} "
                              "(or 0 for automatic)")
        if self.quadrature not in QUADRATURES:
            raise ConfigError(f"hb.quadrature = {self.quadrature!r}: must be one of "
                              + ", ".join(repr(q) for q in QUADRATURES))
        if not isinstance(self.mean, bool):
            raise ConfigError(f"hb.mean = {self.mean!r}: must be true or false")
        if self.graph not in ("auto", "sx", "mx"):
            raise ConfigError(f"hb.graph = {self.graph!r}: must be one of 'auto', 'sx', 'mx'")
        if self.jacobian not in ("auto", "chain", "ad"):
            raise ConfigError(f"hb.jacobian = {self.jacobian!r}: must be 'auto', 'chain' or 'ad'")
        if self.jenkins not in ("sampled", "located"):
            raise ConfigError(f"hb.jenkins = {self.jenkins!r}: must be 'sampled' or 'located'")
        if self.jenkins == "located" and self.quadrature != "uniform":
            raise ConfigError("hb.jenkins = 'located' needs hb.quadrature = 'uniform' (the located transitions "
                              "are integrated by the trapezoidal rule)")
        check_policy(self.compile)

    @property
    def n_points(self) -> int:
        return self.points or max(64, 4 * (2 * self.harmonics + 1))

    def jacobian_mode(self, n_dof: int) -> str:
        """The Jacobian ``jacobian`` stands for with ``n_dof`` DOFs: "chain" or "ad"."""
        if self.jacobian != "auto":
            return self.jacobian
        # the chain rule saves (2H+1)-fold directional derivatives but adds numpy work that pays
        # off beyond one DOF, and for one DOF from H = 4 (Duffing N = 64: H = 1 18 vs 35 us,
        # H = 3 35 vs 35 us, H = 7 93 vs 56 us; Jenkins N = 256: H = 3 231 vs 233, H = 5 393 vs 335)
        return "chain" if n_dof > 1 or self.harmonics >= 4 else "ad"

    def to_dict(self):
        return asdict(self)


def quadrature(n: int, kind: str = "uniform"):
    """Collocation phases and weights on [0, 2 pi).

    Returns
    -------
    tau, w : np.ndarray
        Phases (rad, increasing) and weights (summing to 2 pi).
    """
    if kind == "uniform":
        tau = 2.0 * np.pi * np.arange(n) / n
        w = np.full(n, 2.0 * np.pi / n)
    elif kind == "gauss":
        # scipy's Golub-Welsch is O(n^2); numpy's leggauss is O(n^3) and slow for large n
        from scipy.special import roots_legendre

        x, wx = roots_legendre(n)
        tau = np.pi * (x + 1.0)
        w = np.pi * wx
    else:
        raise ConfigError(f"hb.quadrature = {kind!r}: must be one of 'uniform', 'gauss'")
    return tau, w


def basis(H: int, tau: np.ndarray):
    """Trigonometric basis and its first two tau-derivatives.

    Returns
    -------
    E0, E1, E2 : np.ndarray, shape (2H+1, N)
        Rows [1, sin tau, cos tau, sin 2tau, cos 2tau, ...] and d/dtau, d2/dtau2.
    """
    n = len(tau)
    E0 = np.zeros((2 * H + 1, n))
    E1 = np.zeros_like(E0)
    E2 = np.zeros_like(E0)
    E0[0] = 1.0
    for h in range(1, H + 1):
        s, c = np.sin(h * tau), np.cos(h * tau)
        E0[2 * h - 1], E0[2 * h] = s, c
        E1[2 * h - 1], E1[2 * h] = h * c, -h * s
        E2[2 * h - 1], E2[2 * h] = -h * h * s, -h * h * c
    return E0, E1, E2


def product_factors(tau: np.ndarray, H: int, Zs):
    """Factor the Galerkin tensors of products of two order-H bases through the 2H lowest harmonics.

    ``Z[j, (h, k)] = P[j, h] E[k, j]`` (projection times basis, both of order H) is, on a uniform
    grid, a trigonometric polynomial of order 2H in the sample phase (sin a sin b =
    (cos(a - b) - cos(a + b)) / 2, ...), so ``Z = F C`` with ``F`` (N, 4H + 1) the basis of orders
    0..2H on the samples and a constant ``C`` (4H + 1, n_harm^2): a product ``X @ Z`` over N
    samples costs ``(X @ F) @ C``, (4H + 1)/N of the sample-side work.

    Returns
    -------
    (F, [C, ...]) or None
        None where the factorisation does not hold to round-off (Gauss points: the weights are not
        trigonometric) or does not pay (4H + 1 >= N / 2).
    """
    N = len(tau)
    if 4 * H + 1 >= N // 2:
        return None
    F = basis(2 * H, np.asarray(tau, float))[0].T
    Cs = []
    for Z in Zs:
        C = np.linalg.lstsq(F, Z, rcond=None)[0]
        if np.max(np.abs(F @ C - Z)) > 1e-12 * np.max(np.abs(Z)):
            return None
        Cs.append(C)
    return F, Cs


def harmonic_labels(H: int, mean: bool = True):
    """Names of the coefficient columns: ['0', 's1', 'c1', ...]."""
    lab = ["0"] + [f"{k}{h}" for h in range(1, H + 1) for k in ("s", "c")]
    return lab if mean else lab[1:]


class HarmonicBalance:
    """Frequency-domain equations of a model: R(X, Omega, p) = 0 with AD Jacobians.

    Parameters
    ----------
    model : SymbolicModel
        Per-sample equations of motion.
    settings : HBSettings
        Harmonics, points, quadrature.

    Attributes
    ----------
    n_x : int
        Number of (scaled) unknowns = n_dof * (2H + 1) (minus n_dof without the mean).
    x_scale : np.ndarray
        Physical size of one scaled unit of each unknown (m or rad).
    r_scale : np.ndarray
        Physical size of one scaled unit of each equation (N or N m).
    """

    def __init__(self, model: SymbolicModel, settings: HBSettings | None = None):
        self.model = model
        self.settings = settings or HBSettings()
        s = self.settings
        self.H = s.harmonics
        self.N = s.n_points
        self.n_dof = model.n_dof
        self.n_harm = 2 * self.H + 1 - (0 if s.mean else 1)
        self.n_x = self.n_dof * self.n_harm
        self.n_p = int(model.p.numel())
        self.tau, self.weights = quadrature(self.N, s.quadrature)
        dof_scale = np.ones(self.n_dof) if model.dof_scale is None else np.asarray(model.dof_scale, float)
        force_scale = np.ones(self.n_dof) if model.force_scale is None else np.asarray(model.force_scale, float)
        self.dof_scale = dof_scale
        self.force_scale = force_scale
        self.x_scale = np.tile(dof_scale, self.n_harm)
        self.r_scale = np.tile(force_scale, self.n_harm)
        self.labels = harmonic_labels(self.H, s.mean)
        f = model.sample_function()
        # the equations written term by term repeat subexpressions (rotation entries):
        # common-subexpression elimination takes ~20 % of the nodes every sample evaluates
        self._sample = ca.Function(f.name(), f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out(),
                                   {"cse": True}) if f.is_a("SXFunction") else f
        h = model.hysteresis_function()
        self._hyst = ca.Function(h.name(), h.sx_in(), h.call(h.sx_in()), h.name_in(), h.name_out(), {"cse": True})
        if model.n_hyst:
            qp = ca.SX.sym("qp", model.n_dof)
            # d s_h / d tau = (d s_h / d q) q': the located march needs the elongation's slope
            self._hyst_rate = ca.Function("hyst_rate", [model.q, qp, model.p], [ca.jtimes(model.s_h, model.q, qp)],
                                          {"cse": True})
        self._build()

    def _compiles(self, n: int) -> bool:
        """Whether the graphs on ``n`` phases that are only evaluated (the residual, the chain
        Jacobian, the output sampler) are compiled (``hb.compile``): for ``"auto"`` when one
        evaluation runs at least :data:`wm_casadi.compiled.MIN_WORK` SX instructions in the
        virtual machine (the per-sample physics and elongations and the Jenkins marches). The
        AD graphs keep the SX functions."""
        if not self._sample.is_a("SXFunction"):
            return False
        m = self.model
        per = self._sample.n_instructions()
        if m.n_hyst:
            march = (jenkins_located_march_function(16) if self.settings.jenkins == "located"
                     else jenkins_march_function(16))
            per += self._hyst.n_instructions() + m.n_hyst * march.n_instructions() / 16
        work = n * per
        if self.graph == "sx":
            # not compiled, the whole residual is expanded to SX, its transforms too (q, q', q'' from
            # the coefficients and the residual's projection: ~8 n n_harm n_dof instructions), which
            # is most of it for a small model at a high H (Duffing H = 7, N = 64: 45 us a residual
            # in the virtual machine, 12 us around the compiled physics)
            work += 8 * n * self.n_harm * self.n_dof
        return wanted(self._sample, self.settings.compile, work=work)

    def _map(self, f: ca.Function, n: int, reduce=(), compile: bool = False) -> ca.Function:
        """``f`` mapped over ``n`` columns, the inputs ``reduce`` shared by all columns; with
        ``compile``, compiled as one C loop (:func:`wm_casadi.compiled.compiled`).

        In the graphs that are only evaluated around compiled physics (MX graphs: the residual,
        the chain Jacobian, the output sampler) all maps are compiled: there the
        smaller per-sample functions cost as much as the physics in the virtual machine (the 3D
        drum's damper elongations, 198 instructions a sample with the rotations' sines: 94 us
        a residual at N = 128 in the virtual machine, 27 us mapped compiled, 15 us as one loop),
        and a loop in C saves the per-call cost of a mapped external (the physics: 71 -> 50 us).
        """
        if not compile:
            return f.map(n)
        return self._compiled_once(f, (int(n), tuple(reduce)),
                                   lambda: f.map(f"{f.name()}_{n}", "serial", int(n), list(reduce), []))

    def _companion(self, f: ca.Function, compile: bool) -> ca.Function:
        """``f`` (an SX Function of a whole period, e.g. the Jenkins march), compiled with
        ``compile`` (beside the compiled maps of :meth:`_map`)."""
        return self._compiled_once(f, (), lambda: f) if compile else f

    def _compiled_once(self, f: ca.Function, key: tuple, build) -> ca.Function:
        """The compiled ``build()`` (a Function made from ``f``), made once per ``f`` and ``key``."""
        done = self.__dict__.setdefault("_compiled_maps", {})
        k = (id(f), *key)
        if k not in done:
            # f kept in the entry: its id stays its own
            done[k] = (f, compiled(build(), "never" if self.settings.compile == "never" else "always"))
        return done[k][1]

    # ------------------------------------------------------------------ graph
    def coefficient_matrix(self, x):
        """Physical coefficients as (n_dof x (2H+1)) matrix (MX/SX/DM or numpy) from scaled x."""
        if isinstance(x, np.ndarray):
            Xm = (np.asarray(x, float) * self.x_scale).reshape((self.n_dof, self.n_harm), order="F")
            if not self.settings.mean:
                Xm = np.hstack([np.zeros((self.n_dof, 1)), Xm])
            return Xm
        Xm = ca.reshape(x * ca.DM(self.x_scale), self.n_dof, self.n_harm)
        if not self.settings.mean:
            Xm = ca.horzcat(ca.DM.zeros(self.n_dof, 1), Xm)
        return Xm

    def signals(self, x, omega, p, tau, weights=None, march=None, evaluate_only=False):
        """Symbolic signals on the phases ``tau`` (time order).

        ``march(s, kd, muN) -> f`` (columns of N samples) replaces the exact Jenkins
        return map, e.g. by a smoothed one inside an NLP. ``evaluate_only``: the per-sample
        physics may be compiled (:mod:`wm_casadi.compiled`), so the graph has no derivatives.

        Returns a dict with q, qd, qdd (n_dof x N), s_h, f_h (n_h x N),
        r (n_dof x N), F (n_c x N).
        """
        m = self.model
        n = len(tau)
        E0, E1, E2 = basis(self.H, np.asarray(tau, float))
        Xm = self.coefficient_matrix(x)
        Q = ca.mtimes(Xm, ca.DM(E0))
        Qd = omega * ca.mtimes(Xm, ca.DM(E1))
        Qdd = omega ** 2 * ca.mtimes(Xm, ca.DM(E2))
        nh = m.n_hyst
        FH_eff = None
        extra = {}
        ev = evaluate_only and self._compiles(n)
        if nh:
            S, KD, MU = self._map(self._hyst, n, [1], ev)(Q, p)
            extra = {"kd": KD[:, 0], "muN": MU[:, 0]}
            if march is None and self.settings.jenkins == "located":
                Sr = self._map(self._hyst_rate, n, [2], ev)(Q, ca.mtimes(Xm, ca.DM(E1)), p)
                # compiled: the loop form as one C loop (hand-written, else generated; the same bits)
                loc = located_march(n) if ev else jenkins_located_march_function(n)
                trip = [loc(ca.transpose(S[i, :]), ca.transpose(Sr[i, :]), KD[i, 0], MU[i, 0]) for i in range(nh)]
                FH = ca.vertcat(*[ca.transpose(a) for a, _, _ in trip])
                FH_eff = ca.vertcat(*[ca.transpose(b) for _, b, _ in trip])
                extra.update(s_rate=Sr, trace=ca.vertcat(*[ca.transpose(c) for _, _, c in trip]))
            else:
                if march is None:
                    march = self._companion(
                        jenkins_march_function(n, None if weights is None else tuple(float(v) for v in weights)), ev)
                rows = [ca.transpose(march(ca.transpose(S[i, :]), KD[i, 0], MU[i, 0])) for i in range(nh)]
                FH = ca.vertcat(*rows)
        else:
            S = FH = ca.DM.zeros(0, n)
        smp = self._map(self._sample, n, [4, 5], ev)
        taus = ca.DM(np.asarray(tau, float)).T
        if FH_eff is None:
            Rs, Fs = smp(Q, Qd, Qdd, taus, omega, p, FH)
            F_eff = Fs
        else:
            # balance the quadrature-equivalent forces; report the force values at the samples
            Rs, F_eff = smp(Q, Qd, Qdd, taus, omega, p, FH_eff)
            _, Fs = smp(Q, Qd, Qdd, taus, omega, p, FH)
        return {"q": Q, "qd": Qd, "qdd": Qdd, "s_h": S, "f_h": FH, "r": Rs, "F": Fs, "F_eff": F_eff,
                "f_h_eff": FH if FH_eff is None else FH_eff, **extra}

    def projection(self) -> np.ndarray:
        """(N x n_harm) matrix P: HB residual coefficients = (samples of the residual) @ P."""
        tau, w = self.tau, self.weights
        E0, _, _ = basis(self.H, tau)
        P = (E0 * w).T / np.pi
        P[:, 0] /= 2.0
        if not self.settings.mean:
            P = P[:, 1:]
        return P

    _projection = projection

    def _build(self):
        x = ca.MX.sym("X", self.n_x)
        om = ca.MX.sym("Omega")
        p = ca.MX.sym("p", self.n_p)
        wts = None if self.settings.quadrature == "uniform" else self.weights
        P = ca.DM(self._projection())
        sig = self.signals(x, om, p, self.tau, wts)
        R = ca.vec(ca.mtimes(sig["r"], P)) / ca.DM(self.r_scale)
        names = ["X", "Omega", "p"]
        graph = self.settings.graph
        if graph == "auto":
            graph = "sx" if self.N * (self.n_dof + self.model.n_hyst) <= 4096 else "mx"
        self.graph = graph
        # the signals of the graphs that are only evaluated (the residual, the chain Jacobian)
        self._sig_eval = sig
        if self._compiles(self.N):
            # evaluated only: the same residual around the compiled physics, an MX graph
            self._sig_eval = self.signals(x, om, p, self.tau, wts, evaluate_only=True)
            f_R = ca.Function("hb_residual", [x, om, p],
                              [ca.vec(ca.mtimes(self._sig_eval["r"], P)) / ca.DM(self.r_scale)], names, ["R"])
        else:
            f_R = ca.Function("hb_residual", [x, om, p], [R], names, ["R"])
            if graph == "sx":
                f_R = f_R.expand()
        self.f_residual = f_R
        self._R_mx = R
        self._sig_mx = sig
        self._sym = (x, om, p)
        self._buf_r = Buffered(f_R, [self.n_x, 1, self.n_p], [(self.n_x,)])
        self.jacobian_mode = self.settings.jacobian_mode(self.n_dof)
        if self.jacobian_mode == "chain":
            self._build_chain()

    def _ad(self, name):
        """The whole-graph AD Functions, built on first use."""
        if "_f_jacobian" not in self.__dict__:
            x, om, p = self._sym
            R = self._R_mx
            names = ["X", "Omega", "p"]
            f_J = ca.Function("hb_jacobian", [x, om, p],
                              [R, ca.densify(ca.jacobian(R, x)), ca.densify(ca.jacobian(R, om))],
                              names, ["R", "dR_dX", "dR_dOmega"])
            f_Jp = ca.Function("hb_jacobian_p", [x, om, p], [ca.densify(ca.jacobian(R, p))], names, ["dR_dp"])
            if self.graph == "sx":
                f_J, f_Jp = f_J.expand(), f_Jp.expand()
            self._f_jacobian, self._f_jacobian_p = f_J, f_Jp
            self._buf = Buffered(f_J, [self.n_x, 1, self.n_p],
                                  [(self.n_x,), (self.n_x, self.n_x), (self.n_x,)])
        return getattr(self, name)

    @property
    def f_jacobian(self) -> ca.Function:
        """CasADi Function (X, Omega, p) -> (R, dR/dX, dR/dOmega) by AD of the whole residual."""
        return self._ad("_f_jacobian")

    @property
    def f_jacobian_p(self) -> ca.Function:
        """CasADi Function (X, Omega, p) -> dR/dp by AD."""
        return self._ad("_f_jacobian_p")

    def _build_chain(self):
        """Per-sample AD Jacobians on the collocation grid, for the chain-rule assembly."""
        m = self.model
        n, ne, N = self.n_dof, m.n_hyst, self.N
        # the residual and its Jacobians share most subexpressions: with CSE one per-sample
        # function costs about 30 % fewer nodes than the residual and the Jacobians apart
        local = ca.Function(
            "hb_local_jac", m.sample_inputs(),
            [m.residual, ca.jacobian(m.residual, m.q), ca.jacobian(m.residual, m.qd),
             ca.jacobian(m.residual, m.qdd), ca.jacobian(m.residual, m.omega), ca.jacobian(m.residual, m.fh)],
            {"cse": True})
        hyst = ca.Function("hb_local_hyst", [m.q, m.p], [ca.jacobian(m.s_h, m.q)], {"cse": True})
        x, om, p = self._sym
        E0, E1, E2 = basis(self.H, self.tau)
        Xm = self.coefficient_matrix(x)
        Q, Qp, Qpp = (ca.mtimes(Xm, ca.DM(E)) for E in (E0, E1, E2))
        wts = None if self.settings.quadrature == "uniform" else self.weights
        # the residual's signals (the march): a second signals() graph would be evaluated
        # twice, expanding to SX does not merge duplicates
        sig = self._sig_eval
        # the chain is evaluated only: its maps are compiled where the physics is, or where the
        # per-sample Jacobians alone are large (the 3D drum's 5300 instructions a sample)
        cm = self._compiles(N) or wanted(local, self.settings.compile)
        f_local = self._map(local, N, [4, 5], cm)
        Rs, A, B, C, W, D = f_local(Q, om * Qp, om ** 2 * Qpp, ca.DM(self.tau).T, om, p, sig["f_h_eff"])
        R = ca.vec(ca.mtimes(Rs, ca.DM(self._projection()))) / ca.DM(self.r_scale)
        outs = [R, A, B, C, W, D, Qp, Qpp]
        shapes = [(self.n_x,), (n, n, N), (n, n, N), (n, n, N), (n, N), (n, ne, N), (n, N), (n, N)]
        self._located = bool(ne) and self.settings.jenkins == "located"
        if self._located:
            S = self._map(hyst, N, [1], cm)(Q, p)
            qp = ca.SX.sym("qp", n)
            rate_q = ca.Function("hb_local_rate", [m.q, qp, m.p], [ca.jacobian(ca.jtimes(m.s_h, m.q, qp), m.q)],
                                 {"cse": True})
            Sm = self._map(rate_q, N, [2], cm)(Q, Qp, p)
            outs += [S, Sm, sig["kd"], sig["muN"], sig["s_h"], sig["s_rate"], sig["f_h"], sig["trace"]]
            shapes += [(ne, n, N), (ne, n, N), (ne,), (ne,), (ne, N), (ne, N), (ne, N), (ne, 6 * N)]
        elif ne:
            S = self._map(hyst, N, [1], cm)(Q, p)
            KD, MU = sig["kd"], sig["muN"]
            wkey = None if wts is None else tuple(float(v) for v in wts)
            clip = self._companion(jenkins_clip_function(N, wkey), cm)
            flags = ca.horzcat(*[clip(ca.transpose(sig["s_h"][i, :]), KD[i], MU[i]) for i in range(ne)])
            outs += [S, flags, KD]
            shapes += [(ne, n, N), (2 * N, ne), (ne,)]
        # buffers receive the nonzeros only: every output must be dense
        f = ca.Function("hb_chain", [x, om, p], [ca.densify(o) for o in outs])
        # a compiled (external) local Function cannot be expanded: the graph around it stays MX
        if self.graph == "sx" and not is_compiled(f_local):
            f = f.expand()
        self.f_chain = f
        self._buf_chain = Buffered(f, [self.n_x, 1, self.n_p], shapes)
        # constant tensors of the assembly, harmonic rows in the layout of X
        rows = slice(0, None) if self.settings.mean else slice(1, None)
        self._P = self._projection()                         # (N, n_harm)
        self._E = [E[rows] for E in (E0, E1, E2)]            # (n_harm, N) each
        w = self.weights / self.weights.sum()
        self._wmean = w
        self._Z = [(self._P[:, :, None] * E.T[:, None, :]).reshape(N, -1) for E in self._E]
        # the same products through the 2H lowest harmonics (H = 12, N = 512: 6 instead of 35 MFlop)
        self._Zf = product_factors(self.tau, self.H, self._Z)
        self._scale_J = (1.0 / self.r_scale)[:, None] * self.x_scale[None, :]
        # structural nonzeros of the per-sample dr/dq, dr/dq', dr/dq'' (all pairs for the drums)
        pat = (ca.jacobian(m.residual, m.q).sparsity() + ca.jacobian(m.residual, m.qd).sparsity()
               + ca.jacobian(m.residual, m.qdd).sparsity())
        la, lb = (np.asarray(v, int) for v in pat.get_triplet())
        order = np.argsort(la * n + lb)
        la, lb = la[order], lb[order]
        npair = len(la)
        # the pairs' entries of the (F-ordered) per-sample outputs, gathered in one take each,
        # and the 0/1 matrix that sums the pairs' terms into their rows
        flat = (la + n * lb)[:, None] + n * n * np.arange(N)[None, :]
        rows_of = np.zeros((n, npair))
        rows_of[la, np.arange(npair)] = 1.0
        self._local_pattern = (la, lb, la * n + lb, flat, rows_of, npair == n * n)
        # the three products of a pair's dr/dq, dr/dq', dr/dq'' with Z_0, Z_1, Z_2 as one
        self._Zcat = (np.vstack(self._Z), None if self._Zf is None else np.vstack(self._Zf[1]))
        self._jenkins_elements = None
        if ne:
            # The Jenkins terms couple only the DOFs the elements act on (rows of dr/df_h) with the
            # DOFs their elongations read (columns of ds/dq): for a chain a few of n, for the drums
            # all. Assemble them on that (a, b) block alone; the pattern is structural, fixed.
            fr, fc = (np.asarray(v, int) for v in ca.jacobian(m.residual, m.fh).sparsity().get_triplet())
            sr, sc = (np.asarray(v, int) for v in ca.jacobian(m.s_h, m.q).sparsity().get_triplet())
            ia, ib = np.unique(fr), np.unique(sc)
            self._jenkins_block = (ia, ib, (ia[:, None] * n + ib[None, :]).ravel())
            rows_e = [np.unique(fr[fc == e]) for e in range(ne)]
            cols_e = [np.unique(sc[sr == e]) for e in range(ne)]
            slots = sum(len(r) * len(c) for r, c in zip(rows_e, cols_e))
            if 2 * slots <= len(ia) * len(ib) and all(len(r) and len(c) for r, c in zip(rows_e, cols_e)):
                # each element touches a few of the block's pairs (a chain: one DOF or two each):
                # assemble per element on its own rows and columns, then add the slots to their
                # pairs (chain of 16 masses, 8 Jenkins elements: 8 instead of 64 pairs)
                nr, nc = max(len(r) for r in rows_e), max(len(c) for c in cols_e)
                rp = np.array([np.pad(r, (0, nr - len(r)), mode="edge") for r in rows_e])
                cp = np.array([np.pad(c, (0, nc - len(c)), mode="edge") for c in cols_e])
                pair = (rp[:, :, None] * n + cp[:, None, :]).ravel()          # slot (e, r, c) -> a n + b
                real = ((np.arange(nr)[None, :] < np.array([len(r) for r in rows_e])[:, None])[:, :, None]
                        & (np.arange(nc)[None, :] < np.array([len(c) for c in cols_e])[:, None])[:, None, :]).ravel()
                upairs = np.unique(pair[real])
                to_pairs = np.zeros((len(upairs), len(pair)))
                to_pairs[np.searchsorted(upairs, pair[real]), np.nonzero(real)[0]] = 1.0
                self._jenkins_elements = (rp, cp, upairs, to_pairs)

    def _galerkin(self, X, t: int) -> np.ndarray:
        """``X @ Z_t`` (rows of per-sample values times the Galerkin tensor of basis derivative
        ``t``), through the 2H lowest harmonics where :func:`product_factors` holds."""
        if self._Zf is None:
            return X @ self._Z[t]
        F, Cs = self._Zf
        return (X @ F) @ Cs[t]

    def _jacobian_chain(self, x, omega, p):
        out = self._buf_chain(x, omega, p)
        R, _, _, _, W, D, Qp, Qpp = out[:8]     # dr/dq, dr/dq', dr/dq'' are read from the flat buffers
        n, nh, N = self.n_dof, self.n_harm, self.N
        P = self._P
        # J[h,a,k,b] = sum_j P[j,h] (A_j E0[k,j] + Omega B_j E1[k,j] + Omega^2 C_j E2[k,j])[a,b],
        # as BLAS products of the (a,b)-by-j local Jacobians with constant (j)-by-(h,k) tensors,
        # on the structurally nonzero (a, b) pairs only (a chain: 3n - 2 of n^2)
        la, lb, lrows, flat, rows_of, dense = self._local_pattern
        flats = self._buf_chain.outs
        Al, Bl, Cl = flats[1][flat], flats[2][flat], flats[3][flat]            # (pairs, N)
        v = rows_of @ (Bl * Qp[lb] + (2.0 * omega) * (Cl * Qpp[lb])) + W
        X3 = np.concatenate([Al, omega * Bl, (omega * omega) * Cl], axis=1)    # (pairs, 3N)
        if self._Zf is None:
            Mp = X3 @ self._Zcat[0]
        else:
            Mp = (X3.reshape(-1, N) @ self._Zf[0]).reshape(len(la), -1) @ self._Zcat[1]
        if dense:
            M = Mp
        else:
            M = np.zeros((n * n, nh * nh))
            M[lrows] = Mp
        # with located transitions the march's part is added in the final layout below
        if self.model.n_hyst and not self._located:
            # The kept pass of the march has d f_j / d s = kd (e_j - e_c), c the last saturated
            # step (or kd (e_j - mean) if none), and zero where step j saturates itself.
            # All elements at once (a Python loop over them costs more than the arithmetic).
            S, flags, KD = out[8:]                                # (ne, n, N), (2N, ne), (ne,)
            seq = np.arange(2 * N)[:, None]
            last = np.maximum.accumulate(np.where(flags > 0.5, seq, -1), axis=0)[N:]   # (N, ne)
            moving = last != seq[N:]
            if self._jenkins_elements is not None:
                upairs, Me = self._jenkins_per_element(D, S, KD, last, moving)
                M[upairs] += Me
            else:
                M[self._jenkins_block[2]] += self._jenkins_on_block(D, S, KD, last, moving)
        J = M.reshape(n, n, nh, nh).transpose(2, 0, 3, 1).reshape(nh * n, nh * n)
        if self._located:
            J += self._located_march_jacobian(out[8:], D)
        J *= self._scale_J
        Jo = (v @ P).T.reshape(nh * n) / self.r_scale
        return R, J, Jo

    def _jenkins_on_block(self, D, S, KD, last, moving):
        """The march's part of M on the (a, b) block of all elements' rows and columns
        (the drums: every element reads and loads all DOFs), summed over the elements first."""
        ia, ib, rows = self._jenkins_block
        na, nb, N, nh, ne = len(ia), len(ib), self.N, self.n_harm, self.model.n_hyst
        P, E0, g = self._P, self._E[0], self._galerkin
        D, S = D[ia], S[:, ib, :]                                 # (na, ne, N), (ne, nb, N)
        kD = KD[:, None, None] * D.transpose(1, 0, 2) * moving.T[:, None, :]    # (ne, na, N)
        # sum_e kD[e, a, j] S[e, b, j] as one product per sample
        Y = np.matmul(kD.transpose(2, 1, 0), S.transpose(2, 0, 1))             # (N, na, nb)
        Mb = g(Y.reshape(N, na * nb).T, 0)
        held = moving & (last >= 0)                               # (N, ne)
        if held.any():
            # - sum over the held (j, e) of kD_e[a, j] S_e[b, c] P[j, h] E0[k, c], c = c(j, e):
            # first over the elements at each j (into W[j, ab, k]), then over j with P
            # (12 instead of 27 MFlop at H = 12, N = 512, and no (pairs x n_harm^2) temporary)
            c = np.where(held, last % N, 0)
            Uj = (kD.transpose(2, 0, 1)[:, :, :, None] * S[np.arange(ne)[None, :], :, c][:, :, None, :]
                  * held[:, :, None, None]).reshape(N, ne, na * nb)
            Wc = np.matmul(Uj.transpose(0, 2, 1), E0[:, c].transpose(1, 2, 0))           # (N, ab, k)
            Mb -= (P.T @ Wc.reshape(N, -1)).reshape(nh, na * nb, nh).transpose(1, 0, 2).reshape(na * nb, -1)
        mean = moving & (last < 0)
        if mean.any():
            # elements that do not slip in the period: d f_j / d s = kd (e_j - mean), all at once
            PD = np.matmul(kD * mean.T[:, None, :], P)                          # (ne, na, nh) [e, a, h]
            SW = np.matmul(S * self._wmean, E0.T)                               # (ne, nb, nh) [e, b, k]
            Mb -= np.tensordot(PD, SW, axes=(0, 0)).transpose(0, 2, 1, 3).reshape(na * nb, nh * nh)
        return Mb

    def _jenkins_per_element(self, D, S, KD, last, moving):
        """The march's part of M per element on its own rows and columns (slots (e, r, c)),
        added into the pairs it touches: (pairs, M rows)."""
        rp, cp, upairs, to_pairs = self._jenkins_elements
        N, nh, ne = self.N, self.n_harm, self.model.n_hyst
        nr, nc = rp.shape[1], cp.shape[1]
        P, E0 = self._P, self._E[0]
        er = np.arange(ne)[:, None]
        De, Se = D[rp, er, :], S[er, cp, :]                                     # (ne, nr, N), (ne, nc, N)
        kDe = KD[:, None, None] * De * moving.T[:, None, :]
        Me = self._galerkin((kDe[:, :, None, :] * Se[:, None, :, :]).reshape(ne * nr * nc, N), 0)
        held = moving & (last >= 0)
        mean = moving & (last < 0)
        hm = held | mean
        if hm.any():
            # - sum_j P[j, h] kd D_e[r, j] (S_e[c, c_j] E0[k, c_j] held, or the weighted mean of
            # S_e[c, .] E0[k, .] where the element does not slip in the period): one product per element
            cj = np.where(held, last % N, 0)                                      # (N, ne)
            V = Se[er.T, :, cj][:, :, :, None] * E0[:, cj].transpose(1, 2, 0)[:, :, None, :]   # (N, ne, nc, nh)
            V *= held[:, :, None, None]
            if mean.any():
                V += mean[:, :, None, None] * np.matmul(Se * self._wmean, E0.T)[None]
            Ut = (P.T[None, :, None, :] * (kDe * hm.T[:, None, :])[:, None, :, :]).reshape(ne, nh * nr, N)
            M2 = np.matmul(Ut, V.transpose(1, 0, 2, 3).reshape(ne, N, nc * nh))  # (ne, nh nr, nc nh)
            Me -= M2.reshape(ne, nh, nr, nc, nh).transpose(0, 2, 3, 1, 4).reshape(ne * nr * nc, nh * nh)
        return upairs, to_pairs @ Me

    def _located_march_jacobian(self, outs, D):
        """d R / d X (unscaled, layout of J) through the located Jenkins march, structured per
        element (all elements in one block-diagonal product)."""
        S, Sm, KD, MU, s_v, m_v, f_v, trace = outs
        n, nh, N, ne = self.n_dof, self.n_harm, self.N, self.model.n_hyst
        nx = nh * n
        w = self._located_work()
        # d s_k / d X[h n + b] = S_k[b] E0[h, k];  d m_k / d X = Sm_k[b] E0[h, k] + S_k[b] E1[h, k].
        # Reordered (large N n_x), the broadcast products run with the harmonics innermost, the
        # columns in (b, h) order (H = 12, N = 512: 0.6 instead of 3.9 ms); J's are put back at the end
        St, Smt = S.transpose(0, 2, 1), Sm.transpose(0, 2, 1)                               # (ne, N, n)
        St, Smt = (St[:, :, :, None], Smt[:, :, :, None]) if w["bh"] else (St[:, :, None, :], Smt[:, :, None, :])
        Ws, Wm, tmp = w["Ws"], w["Wm"], w["tmp"]
        np.multiply(St, w["e0"], out=Ws)
        np.multiply(Smt, w["e0"], out=Wm)
        np.multiply(St, w["e1"], out=tmp)
        Wm += tmp
        Ws, Wm = Ws.reshape(ne, N, nx), Wm.reshape(ne, N, nx)
        # G [Ws; Wm] (ne N, n_x): in C where it builds, else by the sparse G (the same bits)
        got = located_product(s_v, f_v, trace, KD, MU, Ws, Wm, self.settings.compile)
        if got is not None:
            dF, g_mean = got
        else:
            G, g_mean = jenkins_located_jacobian_matrix(s_v, m_v, f_v, trace, KD, MU)   # (ne N, 2 ne N), (ne, N)
            dF = G @ np.concatenate([Ws, Wm], axis=1).reshape(2 * ne * N, nx)
        if not w["bh"]:
            dF += (g_mean[:, :, None] * Ws.mean(axis=1)[:, None, :]).reshape(ne * N, nx)
            # T[e j, h n + a] = P[j, h] D[a, e, j]: one product T^T dF (the bits of the paths
            # recorded before the reordering, kept where it gains nothing)
            T = (self._P[None, :, :, None] * D.transpose(1, 2, 0)[:, :, None, :]).reshape(ne * N, nx)
            return T.T @ dF
        # sum_j P[j, h] sum_e D[a, e, j] dF[e, j, :]: over the elements at each sample first, then
        # one product with P (H = 12, N = 512: 23 instead of 92 MFlop, and no (ne N, n_x) T array)
        Y = np.matmul(D.transpose(2, 0, 1), dF.reshape(ne, N, nx).transpose(1, 0, 2))        # (N, n, n_x)
        Jm = w["PT"] @ Y.reshape(N, n * nx)                                                   # [h, a, (b, h')]
        # the elements' mean terms, g_mean[e, j] times the mean over the samples of d s_e / dX, are
        # rank one per element: sum_e (sum_j P[j, h] D[a, e, j] g_mean[e, j]) mean_e[(b, h')], with
        # mean_e = S_e E0^T / N, instead of adding them into dF (H = 12, N = 512: 1.0 -> 0.05 ms)
        mean = np.matmul(S, self._E[0].T).reshape(ne, nx) / N                                  # (ne, (b, h'))
        Q = w["PT"] @ (D * g_mean[None, :, :]).transpose(2, 0, 1).reshape(N, n * ne)           # [h, (a, e)]
        Jm += (Q.reshape(nh * n, ne) @ mean).reshape(nh, n * nx)
        return Jm.reshape(nx, n, nh).transpose(0, 2, 1).reshape(nx, nx)

    #: N n_x from which :meth:`_located_march_jacobian` is reordered (3D drum: H >= 5 at N = 256;
    #: below it the reordering gains < 10 % and the old order keeps the recorded paths' bits)
    REORDER_MIN = 16384

    def _located_work(self) -> dict:
        """Reused arrays of :meth:`_located_march_jacobian` (one set per HB, made on first use);
        ``bh``: reordered (columns of d[s; m]/dX in (b, h) order, the elements summed first)."""
        w = self.__dict__.get("_located_arrays")
        if w is None:
            n, nh, N, ne = self.n_dof, self.n_harm, self.N, self.model.n_hyst
            bh = nh > n and N * nh * n >= self.REORDER_MIN
            E0t, E1t = np.ascontiguousarray(self._E[0].T), np.ascontiguousarray(self._E[1].T)   # (N, nh)
            shape = (ne, N, n, nh) if bh else (ne, N, nh, n)
            e = (lambda a: a[None, :, None, :]) if bh else (lambda a: a[None, :, :, None])
            w = {"bh": bh, "Ws": np.empty(shape), "Wm": np.empty(shape), "tmp": np.empty(shape),
                 "e0": e(E0t), "e1": e(E1t), "PT": np.ascontiguousarray(self._P.T)}
            self._located_arrays = w
        return w

    # --------------------------------------------------------------- numerics
    def residual(self, x, omega, p=None) -> np.ndarray:
        """Scaled residual R (n_x,) at scaled coefficients x and speed omega (rad/s)."""
        p = self.model.param_values if p is None else p
        return np.asarray(self.f_residual(x, omega, p)).ravel()

    def jacobian(self, x, omega, p=None):
        """(R, dR/dX, dR/dOmega) as numpy arrays (scaled), via a zero-copy buffer.

        The returned arrays are reused by the next call; copy them to keep them.
        """
        p = self.model.param_values if p is None else p
        if self.jacobian_mode == "chain":
            return self._jacobian_chain(x, omega, p)
        self._ad("_buf")
        return self._buf(x, omega, p)

    def residual_fast(self, x, omega, p=None) -> np.ndarray:
        """Scaled residual through a zero-copy buffer (the array is reused by the next call)."""
        p = self.model.param_values if p is None else p
        return self._buf_r(x, omega, p)[0]

    def jacobian_p(self, x, omega, p=None) -> np.ndarray:
        """dR/dp (n_x x n_p), scaled residual per physical parameter unit."""
        p = self.model.param_values if p is None else p
        return np.asarray(self.f_jacobian_p(x, omega, p))

    def residual_vjp_p(self, x, omega, p, lam) -> np.ndarray:
        """lam^T dR/dp (n_p,): one reverse-mode sweep of the scaled residual (adjoint sensitivities).

        Costs a few residual evaluations whatever the number of parameters, unlike
        :meth:`jacobian_p`, whose forward sweep grows with n_p.
        """
        if "_f_vjp_p" not in self.__dict__:
            xs, om, ps = self._sym
            lam_s = ca.MX.sym("lam", self.n_x)
            f = ca.Function("hb_vjp_p", [xs, om, ps, lam_s], [ca.gradient(ca.dot(lam_s, self._R_mx), ps)])
            if self.graph == "sx":
                f = f.expand()
            self._f_vjp_p = f
        return np.asarray(self._f_vjp_p(x, omega, p, lam)).ravel()

    def scale(self, X_phys: np.ndarray) -> np.ndarray:
        """Scaled unknowns from physical coefficients (flattened, same layout)."""
        return np.asarray(X_phys, float) / self.x_scale

    def unscale(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, float) * self.x_scale

    def zero(self) -> np.ndarray:
        return np.zeros(self.n_x)

    def index(self, dof: int, label: str) -> int:
        """Position in X of coefficient ``label`` ('0', 's1', 'c1', ...) of DOF index ``dof``."""
        return self.labels.index(label) * self.n_dof + dof

    def sampler(self, n_fine: int = 512):
        """Function (X, Omega, p) -> q, qd, s_h, f_h, F on ``n_fine`` uniform phases.

        Used for output quantities: the hysteretic forces are re-marched on the
        fine grid so amplitudes and peaks are not limited by the collocation grid.
        """
        key = int(n_fine)
        cache = self.__dict__.setdefault("_samplers", {})
        if key not in cache:
            x, om, p = self._sym
            tau, _ = quadrature(key, "uniform")
            sig = self.signals(x, om, p, tau, evaluate_only=True)
            outs = ["q", "qd", "s_h", "f_h", "F", "F_eff"]
            cache[key] = ca.Function("hb_sampler", [x, om, p], [sig[k] for k in outs],
                                     ["X", "Omega", "p"], outs)
        return cache[key]

    def output_sampler(self, n_fine: int = 512):
        """Function (X, Omega, p) -> q, F, F_eff on ``n_fine`` uniform phases: the outputs of
        :meth:`sampler` that the output quantities read (at every branch point and every trial
        of a located maximum), with its compiled maps and marches (the same bits as in the
        virtual machine; 2D friction drum at 512 phases 0.68 -> 0.25 ms a point, 3D located
        ~10x faster than the whole graph in the virtual machine)."""
        key = int(n_fine)
        cache = self.__dict__.setdefault("_output_samplers", {})
        if key not in cache:
            outs = ["q", "F", "F_eff"]
            f = self.sampler(key)
            args = f.mx_in()
            res = dict(zip(f.name_out(), f.call(args)))
            cache[key] = ca.Function("hb_output_sampler", args, [ca.densify(res[k]) for k in outs],
                                     ["X", "Omega", "p"], outs)
        return cache[key]

    def sample(self, x, omega, p=None, n_fine: int = 512) -> dict:
        """Numeric signals over one period on ``n_fine`` uniform phases (dict of arrays)."""
        p = self.model.param_values if p is None else p
        f = self.sampler(n_fine)
        res = f(x, omega, p)
        out = {k: np.asarray(v) for k, v in zip(f.name_out(), res)}
        out["tau"] = quadrature(n_fine, "uniform")[0]
        return out


class Buffered:
    """Evaluate a CasADi Function into preallocated numpy arrays (about 1 us overhead).

    Parameters
    ----------
    f : casadi.Function
    in_sizes : list of int
        Number of entries of each input (filled from ``np.ravel`` of the argument).
    out_shapes : list of tuple
        Shape of each output; the call returns column-major views of reused buffers.
    """

    def __init__(self, f: ca.Function, in_sizes, out_shapes):
        self.f = f
        self.buf, self.trigger = f.buffer()
        self.args = [np.zeros(n) for n in in_sizes]
        self.outs = [np.zeros(int(np.prod(s))) for s in out_shapes]
        self.views = [o.reshape(s, order="F") for o, s in zip(self.outs, out_shapes)]
        for i, a in enumerate(self.args):
            self.buf.set_arg(i, memoryview(a))
        for i, o in enumerate(self.outs):
            self.buf.set_res(i, memoryview(o))

    def __call__(self, *args):
        for a, v in zip(self.args, args):
            try:
                a[:] = v              # a vector or a number: no np.ravel (~1 us each, 3 a call)
            except ValueError:
                a[:] = np.ravel(v)    # a matrix
        self.trigger()
        return self.views


class MappedBuffered(Buffered):
    """A CasADi Function mapped over ``L`` columns, evaluated into preallocated numpy arrays.

    ``reduce``: inputs that are the same at every column (passed once). Mapped inputs are
    given as ``(rows, l)`` arrays with ``l <= L`` columns (the rest is padded with the last
    one); the outputs are ``(rows, cols * L)`` views, reused by the next call.
    """

    def __init__(self, f: ca.Function, L: int, reduce=()):
        fm = f.map(f"{f.name()}_{L}", "serial", L, list(reduce), [])
        for i in range(fm.n_out()):
            assert fm.nnz_out(i) == fm.numel_out(i), "outputs must be dense"
        super().__init__(fm, [fm.nnz_in(i) for i in range(fm.n_in())], [fm.size_out(i) for i in range(fm.n_out())])
        self.L = L
        self.reduce = set(reduce)
        self.views_in = [a.reshape((f.size1_in(i), -1), order="F") if i not in self.reduce else a
                         for i, a in enumerate(self.args)]

    def __call__(self, *args):
        for i, (a, v) in enumerate(zip(self.views_in, args)):
            if i in self.reduce:
                a[:] = np.ravel(v)
            else:
                v = np.asarray(v, float)
                l = v.shape[1]
                a[:, :l] = v
                a[:, l:] = v[:, -1:]
        self.trigger()
        return self.views
