"""Nonlinear modes by the extended periodic motion concept (EPMC; Krack 2015, MODEL.md section 9).

For a mode of the unforced suspension the artificial negative damping term
``-2 D omega M qdot`` is added to the equations of motion, so that the damped free
vibration becomes periodic with the modal frequency ``omega``:

    M qdd + (forces of springs, dampers, gravity) - 2 D omega M qd = 0

Its harmonic-balance equations (the HB core of :mod:`wm_casadi.hb` on the model with
the unbalance removed, plus the EPMC term) are solved for the Fourier coefficients
(mean included), ``omega`` and ``D`` together with two more equations:

* amplitude normalisation: the cosine coefficient of the first harmonic of the modal
  DOF (the DOF with the largest kinetic-energy share of the linear mode) equals the
  modal amplitude ``a``;
* phase condition: the sine coefficient of the first harmonic of the modal DOF is zero.

``a`` is continued in log a from a small amplitude, where the start is the linear
mode, up to the requested amplitude; where the backbone turns back in amplitude it is
followed by pseudo-arc-length past the fold. ``D`` is the damping ratio a linear viscous mode with the
same energy dissipated per cycle would have: the energy the EPMC term feeds in per
cycle, ``E = 2 D omega^2 int_0^{2 pi} q'^T M q' dtau``, is the energy the suspension
dissipates. ``M`` is the constant mass matrix at the static equilibrium.

For a linear suspension at H = 1, ``omega^2 (1 + 2 i D)`` is an eigenvalue ``mu`` of
``(K + i omega C) phi = mu M phi`` (:func:`linear_epmc`); with classical (modal)
damping this is the undamped natural frequency and the modal damping ratio, otherwise
it differs from the state-space eigenvalues by the modal coupling of the damping.

Single-nonlinear-mode theory (:func:`predict_peak`) predicts the forced resonance
under the unbalance from a backbone: the modal force (the unbalance projected on the
first-harmonic mode shape) balances the modal damping, ``2 D sqrt(1 - D^2) omega^2 a
m_mod = |phi^H F(Omega)|`` at the peak (for a force growing as Omega^2).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .continuation import RPM, newton
from .errors import ConfigError
from .hb import HarmonicBalance, HBSettings, basis
from .linearize import dof_motions, linearize, modes as linear_modes, static_equilibrium
from .model import SymbolicModel

#: motion names of the 2D models' DOFs (the 2D kinds carry none; eom names modes by DOFs there)
MOTIONS_2D = {"x": "lateral", "y": "bounce", "theta": "rocking"}

_N_TAU = 16  # phases for the period mean of the state-independent forcing (exact for degree < 16)


@dataclass
class ModeSettings:
    """Settings of the EPMC continuation in amplitude.

    Attributes
    ----------
    amplitude_min : float
        Smallest modal amplitude (first-harmonic amplitude of the modal DOF), m or rad
        (> 0); the start from the linear mode is made here. 0: ``1e-2 amplitude_max``.
    amplitude_max : float
        Largest modal amplitude, m or rad; 0: the clearance for a translational modal DOF
        (``clearance``), the angle that moves the radius of gyration by the clearance for
        a rotational one.
    points : int
        Number of amplitude steps the step control aims at over the range (>= 4); the
        largest step in log(amplitude) is ``log(amax/amin) / points``.
    max_points : int
        Accepted points per mode before giving up (>= points).
    tol : float
        Newton tolerance on the scaled residual, relative to the size of the scaled
        unknowns ``a / dof_scale`` (> 0).
    max_iters : int
        Newton iterations per point before the step is halved (>= 2).
    min_step : float
        Smallest step in log(amplitude) before the continuation stops (> 0).
    clearance : float
        Clearance used for the default ``amplitude_max``, m (> 0).
    fine_points : int
        Uniform phases per period used for the amplitude max|q - mean| of the output (>= 16).
    max_damping_step : float
        Largest change of D between consecutive points (> 0): resolves the slip onset,
        where D rises from zero over a short amplitude range.
    max_frequency_step : float
        Largest relative change of omega between consecutive points (> 0).
    """

    amplitude_min: float = 0.0
    amplitude_max: float = 0.0
    points: int = 40
    max_points: int = 2000
    tol: float = 1e-10
    max_iters: int = 12
    min_step: float = 1e-4
    clearance: float = 0.06
    fine_points: int = 512
    max_damping_step: float = 0.005
    max_frequency_step: float = 0.005

    def __post_init__(self):
        def num(name, lo, lo_open=True, integer=False):
            v = getattr(self, name)
            ok = isinstance(v, int) if integer else isinstance(v, (int, float))
            if isinstance(v, bool) or not ok or not math.isfinite(v) or (v <= lo if lo_open else v < lo):
                raise ConfigError(f"modes.{name} = {v!r}: must be {'an integer' if integer else 'a number'} "
                                  f"{'>' if lo_open else '>='} {lo:g}")

        num("amplitude_min", 0.0, lo_open=False)
        num("amplitude_max", 0.0, lo_open=False)
        if self.amplitude_max and self.amplitude_min and self.amplitude_min >= self.amplitude_max:
            raise ConfigError(f"modes amplitudes {self.amplitude_min:g} .. {self.amplitude_max:g}: "
                              "the lower must be below the upper")
        num("points", 4, lo_open=False, integer=True)
        num("max_points", self.points, lo_open=False, integer=True)
        num("tol", 0.0)
        num("max_iters", 2, lo_open=False, integer=True)
        num("min_step", 0.0)
        num("clearance", 0.0)
        num("fine_points", 16, lo_open=False, integer=True)
        num("max_damping_step", 0.0)
        num("max_frequency_step", 0.0)


# ----------------------------------------------------------------------------- model
def autonomous_model(model: SymbolicModel) -> SymbolicModel:
    """The model with its excitation removed (unbalance, external force).

    The drum models' unbalance grows with the speed (m2 e Omega^2), so the speed input
    is set to zero; a periodic force that remains at zero speed (the oscillator's
    ``F cos tau``) must be independent of the state and is removed by subtracting its
    phase-dependent part at rest (constant loads such as the weight stay).

    Raises
    ------
    ConfigError
        If the remaining residual still depends on the phase (a state-dependent forcing
        that cannot be separated).
    """
    n, nh = model.n_dof, model.n_hyst
    r0 = ca.substitute(model.residual, model.omega, ca.SX(0.0))
    F0 = ca.substitute(model.cabinet_force, model.omega, ca.SX(0.0)) if model.n_force else model.cabinet_force
    if ca.depends_on(r0, model.tau):
        rest = ca.substitute(r0, ca.vertcat(model.q, model.qd, model.qdd, model.fh), ca.SX.zeros(3 * n + nh))
        taus = 2 * np.pi * np.arange(_N_TAU) / _N_TAU
        mean = sum(ca.substitute(rest, model.tau, ca.SX(float(t))) for t in taus) / _N_TAU
        r0 = r0 - rest + mean
    f = ca.Function("auto", [model.q, model.qd, model.qdd, model.tau, model.p, model.fh], [r0])
    rng = np.random.default_rng(0)
    scale = np.ones(n) if model.dof_scale is None else np.asarray(model.dof_scale, float)
    for _ in range(3):
        z = [rng.standard_normal(n) * scale for _ in range(3)]
        fh = rng.standard_normal(nh)
        vals = [np.asarray(f(*z, t, model.param_values, fh)).ravel() for t in (0.3, 1.9, 4.1)]
        ref = max(np.max(np.abs(vals[0])), 1e-300)
        if max(np.max(np.abs(v - vals[0])) for v in vals[1:]) > 1e-9 * ref:
            raise ConfigError(f"model {model.name!r}: its excitation depends on the state at zero speed; "
                              "the unforced system for the nonlinear modes cannot be formed")
    return dataclasses.replace(model, residual=r0, cabinet_force=F0)


def linear_epmc(M, C, K, omega0: float, shape0=None, tol: float = 1e-14, max_iter: int = 200):
    """The linear EPMC mode that continues the undamped mode (``omega0`` rad/s, ``shape0``).

    Solves ``(K + i omega C) phi = omega^2 (1 + 2 i D) M phi`` by the fixed point
    omega^2 = Re mu(omega), following the eigenvector most M-correlated with the previous
    one (with heavy damping the closest eigenvalue may belong to another mode).

    Returns
    -------
    omega : float
        Modal frequency, rad/s.
    D : float
        Modal damping ratio (EPMC definition).
    phi : np.ndarray (complex)
        Mode shape, q = Re(phi e^{i omega t}), unnormalised.
    """
    M, C, K = (np.asarray(A, float) for A in (M, C, K))
    Minv = np.linalg.inv(M)
    om = float(omega0)
    if shape0 is None:
        lam, V0 = np.linalg.eig(Minv @ K)
        shape0 = V0[:, int(np.argmin(np.abs(lam - om * om)))]
    ref = np.asarray(shape0, complex)
    mu_i, v = om * om, ref
    for _ in range(max_iter):
        mu, V = np.linalg.eig(Minv @ (K + 1j * om * C))
        mac = np.abs(ref.conj() @ M @ V) ** 2 / np.real(np.einsum("ij,ik,kj->j", V.conj(), M, V))
        i = int(np.argmax(mac))
        mu_i, v = mu[i], V[:, i]
        ref = v
        om_new = math.sqrt(max(mu_i.real, 0.0))
        done = abs(om_new - om) <= tol * max(om, 1e-300)
        om = om_new
        if done:
            break
    return om, float(mu_i.imag / (2.0 * mu_i.real)), v


def state_space_damping(M, C, K):
    """Natural frequencies |lambda| (rad/s) and damping ratios -Re(lambda)/|lambda| of M qdd + C qd + K q = 0.

    One entry per complex-conjugate pair (upper half plane), sorted by frequency.
    """
    M, C, K = (np.asarray(A, float) for A in (M, C, K))
    n = len(M)
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag > 0]
    lam = lam[np.argsort(np.abs(lam))]
    return np.abs(lam), -lam.real / np.abs(lam)


# ----------------------------------------------------------------------------- EPMC
class EPMC:
    """The EPMC equations G(y; a) = 0 of one mode, y = (X scaled, omega / omega_ref, D).

    Parameters
    ----------
    model : SymbolicModel
        The original (forced) model; its excitation is removed (:func:`autonomous_model`).
    settings : HBSettings
        Harmonic-balance discretisation.
    p : np.ndarray, optional
        Model parameters.
    auto : SymbolicModel, optional
        A prebuilt :func:`autonomous_model` (several modes share one HB).
    hb : HarmonicBalance, optional
        A prebuilt HB of ``auto``.

    Attributes
    ----------
    hb : HarmonicBalance
        HB equations of the unforced model.
    M : np.ndarray
        Constant mass matrix of the EPMC term (at the static equilibrium).
    L : np.ndarray
        Scaled linear map X -> projected M q'(tau): the EPMC term is ``2 D omega^2 L X``.
    """

    def __init__(self, model: SymbolicModel, settings: HBSettings, p=None, auto=None, hb=None):
        self.model = model
        self.p = np.asarray(model.param_values if p is None else p, float)
        self.auto = auto if auto is not None else autonomous_model(model)
        self.hb = hb if hb is not None else HarmonicBalance(self.auto, settings)
        hb = self.hb
        eq = static_equilibrium(self.auto, self.p)
        self.equilibrium = eq
        self.lin = linearize(self.auto, q0=eq.q, p=self.p)
        self.M = self.lin.M
        # the EPMC term goes through the same quadrature as the HB residual
        E0, E1, _ = basis(hb.H, hb.tau)
        P = (E0 * hb.weights).T / np.pi
        P[:, 0] /= 2.0
        if not hb.settings.mean:
            E1, P = E1[1:], P[:, 1:]
        G = E1 @ P                                          # (n_harm, n_harm): coefficient k -> equation h
        self.L = (np.kron(G.T, self.M) * hb.x_scale[None, :]) / hb.r_scale[:, None]

    def residual(self, x, omega, D):
        """Scaled EPMC residual R(X, omega) + 2 D omega^2 L X."""
        return self.hb.residual(x, omega, self.p) + 2.0 * D * omega ** 2 * (self.L @ x)

    def jacobian(self, x, omega, D):
        """(R, dR/dX, dR/domega, dR/dD) of the EPMC residual (copies)."""
        R, Jx, Jo = (np.array(v) for v in self.hb.jacobian(x, omega, self.p))
        Lx = self.L @ x
        R += 2.0 * D * omega ** 2 * Lx
        Jx += 2.0 * D * omega ** 2 * self.L
        Jo += 4.0 * D * omega * Lx
        return R, Jx, Jo, 2.0 * omega ** 2 * Lx

    def energy_per_cycle(self, x, omega, D) -> float:
        """Energy the EPMC term feeds in per cycle = energy dissipated, J."""
        Xm = self.hb.coefficient_matrix(np.asarray(x, float))
        tot = 0.0
        for h in range(1, self.hb.H + 1):
            s, c = Xm[:, 2 * h - 1], Xm[:, 2 * h]
            tot += h * h * (s @ self.M @ s + c @ self.M @ c)
        return float(2.0 * D * omega ** 2 * math.pi * tot)


@dataclass
class LinearMode:
    """A mode of the linearised suspension at the static equilibrium (Jenkins elements stuck).

    Attributes
    ----------
    index : int
        Position in eom's mode list (0-based; eom prints index + 1).
    name : str
        eom's name (dominant DOFs or motions, e.g. ``x+theta``, ``pitch+axial``).
    motion : str
        Motion of the dominant DOF (``lateral``, ``bounce``, ``rocking``, ``pitch``, ...).
    modal_dof : int
        Index of the DOF with the largest kinetic-energy share (amplitude and phase DOF).
    omega_undamped : float
        Undamped natural frequency, rad/s (eom's value).
    omega : float
        Linear EPMC frequency, rad/s (:func:`linear_epmc`).
    D : float
        Linear EPMC damping ratio.
    shape : np.ndarray (complex)
        First-harmonic mode shape with modal-DOF component 1.
    status : str
        ``stiff``, ``zero`` or ``negative`` (eom's status).
    """

    index: int
    name: str
    motion: str
    modal_dof: int
    omega_undamped: float
    omega: float
    D: float
    shape: np.ndarray
    status: str


def linear_mode_list(epmc: EPMC, epmc_values: bool = True) -> list:
    """The modes of the linearisation of ``epmc`` (stuck stiffness), in eom's order.

    ``epmc_values = False`` skips the linear EPMC frequencies, damping ratios and shapes
    (names and statuses only, e.g. to validate a mode selector).
    """
    return _mode_list(epmc.auto, epmc.lin, epmc_values)


def _mode_list(m: SymbolicModel, lin, epmc_values: bool = True) -> list:
    motions = dof_motions(m)
    md = linear_modes(lin.M, lin.K_stuck, m.dofs, motions=motions)
    alias = motions or (MOTIONS_2D if set(m.dofs) <= set(MOTIONS_2D) else {})
    out = []
    for i in range(len(md.eigenvalues)):
        j = int(np.argmax(md.energy_share[:, i]))
        if md.status[i] == "stiff" and epmc_values:
            om, D, phi = linear_epmc(lin.M, lin.C, lin.K_stuck, float(md.omega[i]), md.shapes[:, i])
            phi = phi / phi[j]
        else:
            om, D, phi = 0.0, float("nan"), md.shapes[:, i].astype(complex)
        out.append(LinearMode(i, md.names[i], alias.get(m.dofs[j], m.dofs[j]), j, float(md.omega[i]),
                              float(om), float(D), phi, md.status[i]))
    # two modes dominated by the same DOF (the gasket drum's two roll modes): number the later ones
    seen = {}
    for md_ in out:
        seen[md_.motion] = seen.get(md_.motion, 0) + 1
        if seen[md_.motion] > 1:
            md_.motion = f"{md_.motion}-{seen[md_.motion]}"
    return out


def select_modes(mlist: list, selectors=None, where: str = "--mode") -> list:
    """Modes picked by 1-based index, eom name or motion name (all stiff modes if none given).

    Raises
    ------
    ConfigError
        For an unknown selector or a zero-stiffness (mechanism) mode.
    """
    if not selectors:
        return [m for m in mlist if m.status == "stiff"]
    out = []
    for sel in selectors:
        s = str(sel).strip()
        hit = None
        if s.isdigit():
            k = int(s)
            if not 1 <= k <= len(mlist):
                raise ConfigError(f"{where} {s}: must be 1..{len(mlist)}")
            hit = mlist[k - 1]
        else:
            for m in mlist:
                if s.lower() in (m.name.lower(), m.motion.lower()):
                    hit = m
                    break
        if hit is None:
            names = ", ".join(f"{m.index + 1} = {m.motion} ({m.name})" for m in mlist)
            raise ConfigError(f"{where} {s!r}: no such mode; modes: {names}")
        if hit.status != "stiff":
            raise ConfigError(f"{where} {s!r}: mode {hit.index + 1} ({hit.name}) has {hit.status} stiffness "
                              "(a mechanism): it has no vibration mode")
        if hit not in out:
            out.append(hit)
    return out


@dataclass
class Backbone:
    """One nonlinear mode: frequency and damping against amplitude.

    Attributes
    ----------
    mode : LinearMode
        The linear mode it starts from.
    amplitude : np.ndarray
        Modal DOF's max|q - mean| over a period, m or rad.
    amplitude_h1 : np.ndarray
        First-harmonic amplitude of the modal DOF (the continuation parameter), m or rad.
    omega : np.ndarray
        Modal frequency, rad/s.
    damping : np.ndarray
        Modal damping ratio D (-).
    energy : np.ndarray
        Energy dissipated per cycle, J.
    x : np.ndarray
        Scaled HB coefficients of each point (rows), layout of :class:`HarmonicBalance`.
    residual : np.ndarray
        Final scaled residual norm of each point.
    newton_iters : np.ndarray
        Newton iterations of each point.
    success : bool
        Whether the amplitude range was covered.
    message : str
        How the continuation ended.
    wall_time : float
        Seconds spent.
    evaluations : int
        HB residual-and-Jacobian evaluations.
    dof_amplitudes : np.ndarray
        max|q - mean| of every DOF at every point (points x DOFs), m or rad.
    """

    mode: LinearMode
    amplitude: np.ndarray
    amplitude_h1: np.ndarray
    omega: np.ndarray
    damping: np.ndarray
    energy: np.ndarray
    x: np.ndarray
    residual: np.ndarray
    newton_iters: np.ndarray
    success: bool
    message: str
    wall_time: float = 0.0
    evaluations: int = 0
    dof_amplitudes: np.ndarray | None = None

    @property
    def rpm(self) -> np.ndarray:
        return self.omega * RPM

    def __len__(self):
        return len(self.omega)

    def _leading(self):
        """Points up to the first turning point in amplitude (the backbone is single-valued there)."""
        a = self.amplitude_h1
        back = np.nonzero(np.diff(a) <= 0)[0]
        k = int(back[0]) + 1 if len(back) else len(a)
        am = self.amplitude[:k]
        order = np.argsort(am)
        return am[order], order

    def damping_at(self, amplitude: float) -> float:
        """D interpolated (linearly in log amplitude) at a max|q - mean| amplitude, on the backbone up to its
        first turning point in amplitude; NaN outside that range."""
        a, order = self._leading()
        if not len(a) or amplitude < a[0] or amplitude > a[-1]:
            return float("nan")
        return float(np.interp(math.log(amplitude), np.log(a), self.damping[order]))

    def omega_at(self, amplitude: float) -> float:
        """omega (rad/s) interpolated like :meth:`damping_at`; NaN outside the range."""
        a, order = self._leading()
        if not len(a) or amplitude < a[0] or amplitude > a[-1]:
            return float("nan")
        return float(np.interp(math.log(amplitude), np.log(a), self.omega[order]))


@dataclass
class NonlinearModes:
    """Backbones of several modes of one model.

    Attributes
    ----------
    backbones : list of Backbone
    modes : list of LinearMode
        Every linear mode (eom's list), including those not continued.
    epmc : EPMC
        The equations (HB of the unforced model, mass matrix).
    settings : ModeSettings
    wall_time : float
        Seconds for all backbones (after the HB was built).
    build_time : float
        Seconds to build the HB of the unforced model.
    """

    backbones: list
    modes: list
    epmc: EPMC
    settings: ModeSettings
    wall_time: float = 0.0
    build_time: float = 0.0

    @property
    def success(self) -> bool:
        return all(b.success for b in self.backbones)

    def table(self) -> dict:
        """Columns of modes.csv (one row per backbone point, modes one after the other)."""
        hb = self.epmc.hb
        dofs = self.epmc.model.dofs
        cols = {k: [] for k in ("mode", "name", "motion", "modal_dof", "amplitude", "amplitude_h1",
                                "omega", "rpm", "damping_ratio", "energy_per_cycle")}
        for d in dofs:
            cols[f"mean_{d}"] = []
            cols[f"amp_{d}"] = []
        for h in range(1, hb.H + 1):
            cols[f"harmonic_{h}"] = []
        cols["residual"] = []
        cols["newton_iters"] = []
        for b in self.backbones:
            md = b.mode
            for i in range(len(b)):
                cols["mode"].append(md.index + 1)
                cols["name"].append(md.name)
                cols["motion"].append(md.motion)
                cols["modal_dof"].append(dofs[md.modal_dof])
                cols["amplitude"].append(b.amplitude[i])
                cols["amplitude_h1"].append(b.amplitude_h1[i])
                cols["omega"].append(b.omega[i])
                cols["rpm"].append(b.omega[i] * RPM)
                cols["damping_ratio"].append(b.damping[i])
                cols["energy_per_cycle"].append(b.energy[i])
                Xm = hb.coefficient_matrix(b.x[i])
                amps = b.dof_amplitudes[i]
                for j, d in enumerate(dofs):
                    cols[f"mean_{d}"].append(Xm[j, 0])
                    cols[f"amp_{d}"].append(amps[j])
                for h in range(1, hb.H + 1):
                    cols[f"harmonic_{h}"].append(math.hypot(Xm[md.modal_dof, 2 * h - 1], Xm[md.modal_dof, 2 * h]))
                cols["residual"].append(b.residual[i])
                cols["newton_iters"].append(int(b.newton_iters[i]))
        return {k: (np.array(v) if k not in ("name", "motion", "modal_dof") else v) for k, v in cols.items()}

    def summary(self) -> dict:
        """JSON-serialisable facts per mode (linear values, range, extremes of D)."""
        dofs = self.epmc.model.dofs
        out = []
        for b in self.backbones:
            md = b.mode
            rec = {"mode": md.index + 1, "name": md.name, "motion": md.motion, "modal_dof": dofs[md.modal_dof],
                   "omega_undamped": md.omega_undamped, "omega_linear_epmc": md.omega, "damping_linear_epmc": md.D,
                   "points": len(b), "success": b.success, "message": b.message, "wall_time_s": b.wall_time,
                   "evaluations": b.evaluations}
            if len(b):
                i = int(np.argmax(b.damping))
                rec.update(amplitude_range=[float(b.amplitude.min()), float(b.amplitude.max())],
                           omega_range=[float(b.omega.min()), float(b.omega.max())],
                           max_damping={"damping_ratio": float(b.damping[i]), "amplitude": float(b.amplitude[i]),
                                        "omega": float(b.omega[i]), "rpm": float(b.omega[i] * RPM)})
            out.append(rec)
        return {"modes": out, "skipped": [{"mode": m.index + 1, "name": m.name, "status": m.status}
                                          for m in self.modes if m.status != "stiff"],
                "wall_time_s": self.wall_time, "build_time_s": self.build_time,
                "harmonics": self.epmc.hb.H, "points": self.epmc.hb.N,
                "damping_definition": "EPMC: -2 D omega M qdot added to the equations of motion (M constant, "
                                      "at the static equilibrium); D = energy dissipated per cycle / "
                                      "(2 omega^2 int q'^T M q' dtau)",
                "amplitude_definition": "modal DOF's max|q - mean| (amplitude); the continuation parameter is "
                                        "its first-harmonic amplitude (amplitude_h1)"}


def _dof_amplitudes(epmc: EPMC, x, omega, n_fine) -> np.ndarray:
    """max|q_j - mean_j| of every DOF (m or rad) at one point (``x`` 1-D) or many (``x`` rows, ``omega`` array).

    The signals come from the HB's fine-grid sampler, mapped over the points in one call.
    """
    from .postprocess import amplitude

    x = np.atleast_2d(np.asarray(x, float))
    om = np.atleast_1d(np.asarray(omega, float))
    npt = len(om)
    if npt == 0:
        return np.zeros((0, epmc.hb.n_dof))
    f = epmc.hb.sampler(n_fine)
    q = np.asarray(f.map(npt)(x.T, om[None, :], epmc.p)[0]).reshape(epmc.hb.n_dof, npt, n_fine)
    X0 = np.array([epmc.hb.coefficient_matrix(x[i])[:, 0] for i in range(npt)])      # (npt, n_dof)
    A = np.stack([amplitude(q[j], X0[:, j]) for j in range(epmc.hb.n_dof)], axis=1)  # (npt, n_dof)
    return A[0] if np.ndim(omega) == 0 else A


def default_amplitudes(epmc: EPMC, mode: LinearMode, settings: ModeSettings):
    """(amin, amax) of a mode: the settings' values or the defaults described in :class:`ModeSettings`."""
    amax = settings.amplitude_max
    if not amax:
        j = mode.modal_dof
        unit = epmc.model.dof_units[j]
        if unit == "rad":
            Md = np.diag(epmc.M)
            trans = [Md[k] for k, u in enumerate(epmc.model.dof_units) if u != "rad"]
            r_g = math.sqrt(Md[j] / max(trans)) if trans else 1.0
            amax = settings.clearance / r_g
        else:
            amax = settings.clearance
    amin = settings.amplitude_min or 1e-2 * amax
    if amin >= amax:
        raise ConfigError(f"modes amplitudes {amin:g} .. {amax:g}: the lower must be below the upper")
    return float(amin), float(amax)


class _ModeSolver:
    """Fixed-amplitude EPMC solves of one mode (the continuation's corrector)."""

    def __init__(self, epmc: EPMC, mode: LinearMode, settings: ModeSettings):
        self.e, self.md, self.s = epmc, mode, settings
        hb = epmc.hb
        j = mode.modal_dof
        self.i_s = hb.index(j, "s1")
        self.i_c = hb.index(j, "c1")
        self.xs = hb.x_scale[self.i_c]
        self.w_ref = mode.omega
        self.n = hb.n_x
        self.evals = 0

    def G(self, y, a):
        x, om, D = y[:-2], y[-2] * self.w_ref, y[-1]
        R, Jx, Jo, JD = self.e.jacobian(x, om, D)
        self.evals += 1
        n = self.n
        G = np.concatenate([R, [x[self.i_s], x[self.i_c] - a / self.xs]])
        J = np.zeros((n + 2, n + 2))
        J[:n, :n] = Jx
        J[:n, n] = Jo * self.w_ref
        J[:n, n + 1] = JD
        J[n, self.i_s] = 1.0
        J[n + 1, self.i_c] = 1.0
        return G, J

    def start(self, a):
        """Linear mode at amplitude a: the mean at the static equilibrium, first harmonic a phi."""
        hb = self.e.hb
        X = np.zeros((hb.n_dof, hb.n_harm))
        k = 0
        if hb.settings.mean:
            X[:, 0] = self.e.equilibrium.q
            k = 1
        X[:, k] = -a * self.md.shape.imag    # q = Re(a phi e^{i tau}) = a (Re phi cos - Im phi sin)
        X[:, k + 1] = a * self.md.shape.real
        x = X.ravel(order="F") / hb.x_scale
        return np.concatenate([x, [self.md.omega / self.w_ref, self.md.D]])

    def solve(self, y0, a):
        tol = self.s.tol * max(a / self.xs, 1e-300)
        return newton(lambda y: self.G(y, a), y0, tol=tol, max_iters=self.s.max_iters)


def backbone(epmc: EPMC, mode: LinearMode, settings: ModeSettings | None = None) -> Backbone:
    """Continue one nonlinear mode in amplitude from the linear mode (see the module docstring).

    The step in log(amplitude) adapts to the Newton iteration count; the predictor is
    the tangent dy/dlog(a) from the converged point's Jacobian.

    Returns
    -------
    Backbone
        Every accepted point; ``success`` False with a message if the corrector failed
        before ``amplitude_max`` was reached.
    """
    s = settings or ModeSettings()
    if mode.status != "stiff":
        raise ConfigError(f"mode {mode.index + 1} ({mode.name}) has {mode.status} stiffness: no vibration mode")
    t0 = time.perf_counter()
    amin, amax = default_amplitudes(epmc, mode, s)
    sol = _ModeSolver(epmc, mode, s)
    n = sol.n
    pts, amps, res, its = [], [], [], []

    def finish(ok, msg):
        Y = np.array(pts) if pts else np.zeros((0, n + 2))
        x = Y[:, :n]
        om = Y[:, n] * sol.w_ref
        D = Y[:, n + 1]
        dof_amp = _dof_amplitudes(epmc, x, om, s.fine_points)
        amp = dof_amp[:, mode.modal_dof] if len(Y) else np.zeros(0)
        E = np.array([epmc.energy_per_cycle(x[i], om[i], D[i]) for i in range(len(Y))])
        return Backbone(mode, amp, np.array(amps), om, D, E, x, np.array(res), np.array(its, int), ok, msg,
                        time.perf_counter() - t0, sol.evals, dof_amp)

    la, l_end = math.log(amin), math.log(amax)
    h_max = (l_end - la) / s.points
    r = sol.solve(sol.start(amin), amin)
    if not r.success:
        return finish(False, f"no EPMC solution at the start amplitude {amin:g}: {r.message}")
    y, J = r.x, r.jac
    pts.append(y); amps.append(amin); res.append(r.residual); its.append(r.iterations)
    h = h_max / 4.0
    while la < l_end - 1e-12:
        if len(pts) >= s.max_points:
            return finish(False, f"stopped after max_points = {s.max_points} at amplitude {math.exp(la):.4g}")
        ln = min(la + h, l_end)
        a_new = math.exp(ln)
        # tangent: dG/dlog(a) is -a/xs in the amplitude row
        b = np.zeros(n + 2)
        b[-1] = math.exp(la) / sol.xs
        try:
            dy = np.linalg.solve(J, b)
        except np.linalg.LinAlgError:
            dy = np.linalg.lstsq(J, b, rcond=None)[0]
        yp = y + (ln - la) * dy if np.all(np.isfinite(dy)) else y
        r = sol.solve(yp, a_new)
        if not r.success or r.jac is None:
            h *= 0.5
            if h < 16 * s.min_step and _turning(pts, amps, n, sol.w_ref) and len(pts) < s.max_points:
                # the backbone turns back in amplitude: follow it by pseudo-arc-length in (y, log a)
                return _past_fold(epmc, mode, s, sol, pts, amps, res, its, y, J, la, l_end, h_max, finish)
            if h < s.min_step:
                why = f"corrector failed at amplitude {a_new:.6g} with a step below min_step = {s.min_step:g}"
                if len(pts) >= 6:
                    # d omega / d log(a) blowing up means the backbone turns back in amplitude there
                    # (a fold of the nonlinear mode, e.g. a mean shift or a modal interaction); the
                    # natural-parameter continuation in amplitude does not follow it
                    Yp = np.array(pts)
                    slope = np.abs(np.diff(Yp[:, n]) / np.diff(np.log(amps))) * sol.w_ref
                    ref = float(np.median(slope[:-3]))
                    if slope[-1] > 10.0 * max(ref, 1e-12):
                        why += (f"; the backbone turns back in amplitude here (|d omega/d log a| = "
                                f"{slope[-1]:.3g} rad/s, median before {ref:.3g}): a fold of the mode, not followed")
                return finish(False, f"{why} ({r.message})")
            continue
        # resolution: a step that changes D or omega by more than twice the limit is redone shorter
        change = max(abs(r.x[-1] - y[-1]) / s.max_damping_step,
                     abs(r.x[-2] - y[-2]) / max(abs(y[-2]), 1e-300) / s.max_frequency_step)
        if change > 2.0 and h > 4 * s.min_step:
            h *= 0.5
            continue
        y, J, la = r.x, r.jac, ln
        pts.append(y); amps.append(a_new); res.append(r.residual); its.append(r.iterations)
        grow = 1.5 if r.iterations <= 3 else (1.0 if r.iterations <= 6 else 0.5)
        h = min(h_max, h * min(grow, max(0.5, 1.0 / max(change, 1e-12))))
    return finish(True, f"reached amplitude {amax:g}")


def _turning(pts, amps, n, w_ref) -> bool:
    """Whether |d omega / d log a| of the last step is 10x its median before: the backbone is folding."""
    if len(pts) < 6:
        return False
    Yp = np.array(pts)
    slope = np.abs(np.diff(Yp[:, n]) / np.diff(np.log(amps))) * w_ref
    return bool(slope[-1] > 10.0 * max(float(np.median(slope[:-3])), 1e-12))


def _past_fold(epmc, mode, s, sol, pts, amps, res, its, y, J, la, l_end, h_max, finish):
    """Pseudo-arc-length continuation of a backbone in z = (X, omega, D, log a) from a fold in amplitude.

    Coordinates are scaled per step (the coefficients by the current amplitude, D by 0.1)
    so the arc length measures relative changes like the log-amplitude steps before; the
    tangent is the continuation's bordered null vector (``continuation.bordered_tangent``).
    Stops at ``amplitude_max`` (landed on by a fixed-amplitude solve), when the backbone
    returns below its start amplitude, or when the step falls below ``min_step``.
    """
    from .continuation import bordered_tangent

    n = sol.n
    la0 = math.log(amps[0])
    n_folds = 0

    def Gz(z):
        a = math.exp(z[-1])
        G, Jy = sol.G(z[:-1], a)
        col = np.zeros(n + 2)
        col[-1] = -a / sol.xs
        return G, np.hstack([Jy, col[:, None]])

    z = np.append(y, la)
    b = np.zeros(n + 2)
    b[-1] = amps[-1] / sol.xs
    dy = np.linalg.lstsq(J, b, rcond=None)[0]

    def scales(zk):
        return np.concatenate([np.full(n, math.exp(zk[-1]) / sol.xs), [1.0, 0.1, 1.0]])

    sc = scales(z)
    t = np.append(dy, 1.0) / sc
    t /= np.linalg.norm(t)
    _, Jz = Gz(z)
    t = bordered_tangent(Jz * sc[None, :], t)
    if t[-1] < 0:
        t = -t
    ds = h_max / 4.0
    while True:
        if len(pts) >= s.max_points:
            return finish(False, f"stopped after max_points = {s.max_points} at amplitude {math.exp(z[-1]):.4g} "
                                 f"past {n_folds} fold(s) in amplitude")
        uk, tk = z / sc, t

        def H(u, uk=uk, tk=tk, sc=sc):
            G, Jzz = Gz(u * sc)
            return np.append(G, tk @ (u - uk) - ds), np.vstack([Jzz * sc[None, :], tk[None, :]])

        tol = s.tol * max(math.exp(z[-1]) / sol.xs, 1e-300)
        r = newton(H, uk + ds * tk, tol=tol, max_iters=s.max_iters, max_step=2.0 * ds)
        zn = r.x * sc if r.success else None
        ok = r.success and r.jac is not None
        if ok:
            change = max(abs(zn[-2] - z[-2]) / s.max_damping_step,
                         abs(zn[-3] - z[-3]) / max(abs(z[-3]), 1e-300) / s.max_frequency_step)
            if change > 2.0 and ds > 4 * s.min_step:
                ok = False
        if not ok:
            ds *= 0.5
            if ds < s.min_step:
                return finish(False, f"arc-length corrector failed at amplitude {math.exp(z[-1]):.6g} past "
                                     f"{n_folds} fold(s) in amplitude ({r.message})")
            continue
        if zn[-1] >= l_end:
            # land on amplitude_max between the last two points
            f = (l_end - z[-1]) / (zn[-1] - z[-1])
            rl = sol.solve(z[:-1] + f * (zn[:-1] - z[:-1]), math.exp(l_end))
            if rl.success:
                pts.append(rl.x); amps.append(math.exp(l_end)); res.append(rl.residual); its.append(rl.iterations)
                return finish(True, f"reached amplitude {math.exp(l_end):g} past {n_folds} fold(s) in amplitude")
            ds *= 0.5
            continue
        tn = bordered_tangent(r.jac[:n + 2], tk)      # the corrector's Jacobian at the new point (scaled)
        if np.sign(tn[-1]) != np.sign(tk[-1]):
            n_folds += 1
        z = zn
        pts.append(z[:-1].copy()); amps.append(math.exp(z[-1])); res.append(r.residual); its.append(r.iterations)
        if z[-1] < la0:
            return finish(False, f"the backbone returned below the start amplitude after {n_folds} fold(s) "
                                 "in amplitude")
        # re-scale the coordinates to the new amplitude; the tangent follows
        sc_new = scales(z)
        t = tn * sc / sc_new
        t /= np.linalg.norm(t)
        sc = sc_new
        grow = 1.5 if r.iterations <= 3 else (1.0 if r.iterations <= 6 else 0.5)
        ds = min(h_max, ds * grow)


def damping_peak(epmc: EPMC, bb: Backbone, settings: ModeSettings | None = None, xtol: float = 1e-10) -> dict:
    """The largest modal damping ratio of a backbone, located between its points.

    A bounded scalar search (Brent) in the first-harmonic amplitude between the
    neighbours of the largest D, every trial amplitude solved from the backbone
    interpolated there.

    Returns
    -------
    dict
        ``amplitude_h1``, ``amplitude`` (max|q - mean|, m or rad), ``omega`` (rad/s),
        ``damping_ratio``; empty if the largest D is at an end of the backbone.
    """
    from scipy.optimize import minimize_scalar

    s = settings or ModeSettings()
    i = int(np.argmax(bb.damping)) if len(bb) else -1
    if i <= 0 or i >= len(bb) - 1:
        return {}
    sol = _ModeSolver(epmc, bb.mode, s)
    la = np.log(bb.amplitude_h1[i - 1:i + 2])
    Y = np.column_stack([bb.x[i - 1:i + 2], bb.omega[i - 1:i + 2] / sol.w_ref, bb.damping[i - 1:i + 2]])
    best = {}

    def f(l):
        y0 = np.array([np.interp(l, la, Y[:, k]) for k in range(Y.shape[1])])
        r = sol.solve(y0, math.exp(l))
        if not r.success:
            return np.inf
        if -r.x[-1] < best.get("f", np.inf):
            best.update(f=-r.x[-1], y=r.x.copy(), l=l)
        return -r.x[-1]

    minimize_scalar(f, bounds=(la[0], la[2]), method="bounded", options={"xatol": xtol})
    if "y" not in best:
        return {}
    y = best["y"]
    om = y[-2] * sol.w_ref
    amp = _dof_amplitudes(epmc, y[:-2], float(om), s.fine_points)[bb.mode.modal_dof]
    return {"amplitude_h1": math.exp(best["l"]), "amplitude": float(amp), "omega": float(om),
            "damping_ratio": float(y[-1])}


def forcing_harmonic(epmc: EPMC, omegas) -> np.ndarray:
    """First harmonic of the excitation the autonomous model dropped, at speeds ``omegas`` (rad/s).

    The excitation is the original residual minus the unforced one at the static
    equilibrium at rest, f(tau) ~ Re(F e^{i tau}); F = (1/pi) int f (cos tau - i sin tau) dtau
    on 64 phases.

    Returns
    -------
    np.ndarray (complex), shape (len(omegas), n_dof)
        N or N m.
    """
    m, a = epmc.model, epmc.auto
    n, nh = m.n_dof, m.n_hyst
    if "_forcing_fn" not in epmc.__dict__:
        args = [m.q, m.qd, m.qdd, m.tau, m.omega, m.p, m.fh]
        # a prebuilt unforced model may carry its own symbols: express it in the model's
        f_ex = m.residual - ca.substitute(a.residual, ca.vertcat(a.q, a.qd, a.qdd, a.tau, a.p, a.fh),
                                          ca.vertcat(m.q, m.qd, m.qdd, m.tau, m.p, m.fh))
        epmc._forcing_fn = ca.Function("forcing", args, [f_ex])
    f = epmc._forcing_fn
    tau = 2 * np.pi * np.arange(64) / 64
    fmap = f.map(len(tau))
    out = []
    for om in np.atleast_1d(np.asarray(omegas, float)):
        F = np.asarray(fmap(np.tile(epmc.equilibrium.q[:, None], len(tau)), np.zeros((n, len(tau))),
                            np.zeros((n, len(tau))), tau[None, :], om, epmc.p, np.zeros((nh, len(tau)))))
        out.append((F @ np.cos(tau) - 1j * (F @ np.sin(tau))) / 32.0)   # (1/pi) * (2 pi / 64) = 1/32
    return np.array(out)


def predict_peak(epmc: EPMC, bb: Backbone, n_omega: int = 801) -> dict:
    """Forced resonance peak under the model's excitation by single-nonlinear-mode theory.

    With the first-harmonic shape phi(a) of the mode (modal-DOF component 1, complex),
    the modal mass m(a) = phi^H M phi and the modal force F(Omega) = phi^H F_ex(Omega),
    a forced response of modal amplitude a at speed Omega exists where

        a m(a) |omega(a)^2 - Omega^2 + 2 i D(a) omega(a) Omega| = |F(Omega)|.

    The peak is the largest amplitude reached from the small-amplitude end: the first
    amplitude where min over Omega of the left side over the right side exceeds 1 (for a
    force growing as Omega^2, at Omega = omega / sqrt(1 - 2 D^2)).

    Returns
    -------
    dict
        ``amplitude_h1``, ``amplitude`` (modal DOF's max|q - mean|, m or rad), ``omega``
        and ``rpm`` of the peak, ``damping_ratio`` and ``modal_frequency`` there,
        ``within_range`` (False: the backbone ends before the peak; the values are at its
        end), ``ratio`` (the min-ratio at every backbone point).
    """
    if len(bb) < 2:
        return {}
    hb = epmc.hb
    j = bb.mode.modal_dof
    om_lo, om_hi = 0.5 * float(bb.omega.min()), 1.6 * float(bb.omega.max())
    grid = np.linspace(om_lo, om_hi, n_omega)
    Fg = forcing_harmonic(epmc, grid)                                     # (n_omega, n_dof)
    ratio = np.zeros(len(bb))
    w_at = np.zeros(len(bb))
    for i in range(len(bb)):
        Xm = hb.coefficient_matrix(bb.x[i])
        a = bb.amplitude_h1[i]
        phi = (Xm[:, 2] - 1j * Xm[:, 1]) / a                             # q1 = Re(a phi e^{i tau})
        mm = float(np.real(phi.conj() @ epmc.M @ phi))
        w, D = bb.omega[i], bb.damping[i]
        lhs = a * mm * np.abs(w * w - grid ** 2 + 2j * D * w * grid)
        rhs = np.abs(Fg @ phi.conj())
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(rhs > 0, lhs / rhs, np.inf)
        k = min(max(int(np.argmin(g)), 1), n_omega - 2)
        # parabola through the three grid values around the minimum
        g0, g1, g2 = g[k - 1], g[k], g[k + 1]
        den = g0 - 2 * g1 + g2
        dk = 0.5 * (g0 - g2) / den if np.isfinite(den) and den > 0 else 0.0
        dk = min(max(dk, -1.0), 1.0)
        ratio[i] = g1 - 0.25 * (g0 - g2) * dk
        w_at[i] = grid[k] + dk * (grid[1] - grid[0])
    above = np.nonzero(ratio > 1.0)[0]
    if not len(above) or above[0] == 0:
        i = len(bb) - 1 if not len(above) else 0
        return {"amplitude_h1": float(bb.amplitude_h1[i]), "amplitude": float(bb.amplitude[i]),
                "omega": float(w_at[i]), "rpm": float(w_at[i] * RPM), "damping_ratio": float(bb.damping[i]),
                "modal_frequency": float(bb.omega[i]), "within_range": False, "ratio": ratio}
    i = int(above[0])
    # log(ratio) is smooth in log(amplitude) (and linear for a linear mode): interpolate its crossing of 0
    la = np.log(bb.amplitude_h1[i - 1:i + 1])
    lr = np.log(ratio[i - 1:i + 1])
    t = (0.0 - lr[0]) / (lr[1] - lr[0]) if np.all(ratio[i - 1:i + 1] > 0) else \
        (1.0 - ratio[i - 1]) / (ratio[i] - ratio[i - 1])

    def lerp(v):
        return float(v[i - 1] + t * (v[i] - v[i - 1]))

    return {"amplitude_h1": float(math.exp(la[0] + t * (la[1] - la[0]))),
            "amplitude": float(math.exp(lerp(np.log(bb.amplitude)))), "omega": lerp(w_at),
            "rpm": lerp(w_at) * RPM, "damping_ratio": lerp(bb.damping), "modal_frequency": lerp(bb.omega),
            "within_range": True, "ratio": ratio}


def nonlinear_modes(model: SymbolicModel, hb_settings: HBSettings, selectors=None,
                    settings: ModeSettings | None = None, p=None) -> NonlinearModes:
    """Backbones of the selected modes of ``model`` (all stiff modes by default).

    Parameters
    ----------
    model : SymbolicModel
        The model as built from a config (its unbalance is removed here).
    hb_settings : HBSettings
        Harmonics, points, quadrature of the EPMC's HB.
    selectors : list of str, optional
        Modes by 1-based index, eom name or motion name (:func:`select_modes`).
    settings : ModeSettings, optional
    p : np.ndarray, optional
        Model parameters.
    """
    s = settings or ModeSettings()
    t0 = time.perf_counter()
    epmc = EPMC(model, hb_settings, p)
    t1 = time.perf_counter()
    mlist = linear_mode_list(epmc)
    chosen = select_modes(mlist, selectors)
    bbs = [backbone(epmc, m, s) for m in chosen]
    return NonlinearModes(bbs, mlist, epmc, s, wall_time=time.perf_counter() - t1, build_time=t1 - t0)


# ----------------------------------------------------------------------------- output
def plot_modes(nm: NonlinearModes, title: str = ""):
    """Figure: modal frequency and damping ratio against amplitude, one colour per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drum = bool(nm.epmc.model.n_force)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    units = nm.epmc.model.dof_units
    dofs = nm.epmc.model.dofs
    for k, b in enumerate(nm.backbones):
        if not len(b):
            continue
        j = b.mode.modal_dof
        col = f"C{k % 10}"
        ls = "--" if units[j] == "rad" else "-"
        lab = f"{b.mode.index + 1}: {b.mode.motion} ({b.mode.name}; {dofs[j]} [{units[j]}])"
        axes[0].plot(b.amplitude, b.rpm if drum else b.omega, ls, color=col, label=lab)
        # D of a mode whose dampers stick is zero to round-off: draw it as zero, not as 1e-16 noise
        axes[1].plot(b.amplitude, np.where(np.abs(b.damping) < 1e-12, 0.0, b.damping), ls, color=col, label=lab)
    lo, hi = axes[1].get_ylim()
    axes[1].set_ylim(min(lo, -0.002), max(hi, 0.02))
    axes[0].set_ylabel("modal frequency [rpm]" if drum else "modal frequency [rad/s]")
    axes[1].set_ylabel("modal damping ratio D [-]")
    axes[1].set_xlabel("modal amplitude max|q - mean| of the modal DOF [m, dashed: rad]")
    for ax in axes:
        ax.set_xscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def write_modes(nm: NonlinearModes, out_dir, plots: bool = True, title: str = "", extra: dict | None = None) -> list:
    """Write modes.csv, modes.json (summary) and modes.png into ``out_dir`` (each atomically)."""
    from pathlib import Path

    from .io import save_figure, write_csv, write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_csv(out / "modes.csv", nm.table())]
    if plots and any(len(b) for b in nm.backbones):
        import matplotlib.pyplot as plt

        fig = plot_modes(nm, title)
        paths.append(save_figure(fig, out / "modes.png"))
        plt.close(fig)
    doc = nm.summary()
    if extra:
        doc.update(extra)
    paths.append(write_json(out / "modes.json", doc))
    return paths


# ----------------------------------------------------------------------------- run integration
def check_mode_selector(model: SymbolicModel, selector: str, p=None) -> None:
    """Raise :class:`ConfigError` before any computation if ``selector`` names no stiff mode of ``model``.

    Uses the linearisation only (no HB build): the same modes, names and statuses as
    :func:`linear_mode_list`.
    """
    auto = autonomous_model(model)
    pv = np.asarray(model.param_values if p is None else p, float)
    lin = linearize(auto, q0=static_equilibrium(auto, pv).q, p=pv)
    mlist = _mode_list(auto, lin, epmc_values=False)
    select_modes(mlist, [selector] if selector else None, where="output.damping_mode =")


def modal_damping(epmc: EPMC, amplitude: float, selector: str = "", settings: ModeSettings | None = None,
                  mlist: list | None = None) -> dict:
    """Damping ratio of one mode at a stated modal amplitude (the design quantity of issue 15).

    Parameters
    ----------
    epmc : EPMC
    amplitude : float
        Modal DOF's max|q - mean|, m or rad (> 0).
    selector : str
        The mode (eom number, name or motion); empty: the lowest stiff mode.
    settings : ModeSettings, optional
        Step control; the amplitude range is set here (1e-2 .. 1.05 x ``amplitude``).

    Returns
    -------
    dict
        ``mode``, ``name``, ``motion``, ``modal_dof``, ``amplitude``, ``damping_ratio``,
        ``omega`` (rad/s), ``rpm``, ``success``, ``message``; NaN values if the backbone did
        not reach the amplitude.
    """
    mlist = mlist if mlist is not None else linear_mode_list(epmc)
    md = select_modes(mlist, [selector] if selector else None, where="output.damping_mode =")[0]
    s = dataclasses.replace(settings or ModeSettings(), amplitude_min=1e-2 * amplitude, amplitude_max=1.05 * amplitude)
    bb = backbone(epmc, md, s)
    D, om = bb.damping_at(amplitude), bb.omega_at(amplitude)
    return {"mode": md.index + 1, "name": md.name, "motion": md.motion, "modal_dof": epmc.model.dofs[md.modal_dof],
            "amplitude": float(amplitude), "damping_ratio": D, "omega": om, "rpm": om * RPM,
            "success": bool(bb.success and math.isfinite(D)), "message": bb.message, "wall_time_s": bb.wall_time}


def _frf_peak_near(table: dict, column: str, omega: float) -> dict:
    """The FRF local maximum of ``column`` closest in speed to ``omega`` (rad/s)."""
    from .postprocess import local_maxima

    cands = local_maxima(table, column, min_rel=0.0)
    if not cands:
        return {}
    # the resonance, not a ripple next to it: the largest maximum within 15 % in speed
    near = [c for c in cands if abs(c["omega"] - omega) <= 0.15 * omega]
    best = max(near, key=lambda c: c["value"]) if near else min(cands, key=lambda c: abs(c["omega"] - omega))
    return {"value": best["value"], "omega": best["omega"], "rpm": best["rpm"]}


def response_modes(config, model: SymbolicModel, table: dict, p=None, hb_settings: HBSettings | None = None) -> dict:
    """Nonlinear modes beside a frequency response (``[output] backbone`` / ``damping_amplitude``).

    With ``backbone``: every stiff mode continued up to twice the largest FRF amplitude of
    its modal DOF (at least to the clearance), and its single-nonlinear-mode peak prediction
    reported beside the FRF local maximum of that DOF nearest in speed. With
    ``damping_amplitude``: :func:`modal_damping` of ``damping_mode`` at that amplitude.

    Returns
    -------
    dict
        ``nonlinear_modes`` (list of per-mode dicts, for summary.json), ``modal_damping``
        (dict or absent), ``modes`` (:class:`NonlinearModes` or None, for the plot),
        ``time_s``.
    """
    out_cfg = config.output
    t0 = time.perf_counter()
    epmc = EPMC(model, hb_settings or config.hb, p)
    mlist = linear_mode_list(epmc)
    base = ModeSettings(clearance=out_cfg.clearance, fine_points=out_cfg.fine_points)
    res = {"modes": None}
    if out_cfg.backbone:
        bbs, recs = [], []
        for md in select_modes(mlist):
            d = model.dofs[md.modal_dof]
            a_frf = float(np.max(table[f"amp_{d}"])) if len(table.get(f"amp_{d}", ())) else 0.0
            amin, amax = default_amplitudes(epmc, md, base)
            amax = max(amax, 2.0 * a_frf)
            bb = backbone(epmc, md, dataclasses.replace(base, amplitude_min=1e-2 * amax, amplitude_max=amax))
            bbs.append(bb)
            pk = predict_peak(epmc, bb)
            pk.pop("ratio", None)
            frf = _frf_peak_near(table, f"amp_{d}", pk["omega"]) if pk else {}
            rec = {"mode": md.index + 1, "name": md.name, "motion": md.motion, "modal_dof": d,
                   "omega_linear": md.omega, "damping_linear": md.D, "backbone_points": len(bb),
                   "backbone_success": bb.success, "backbone_message": bb.message,
                   "predicted_peak": pk, "frf_peak": frf}
            if pk and frf:
                rec["difference"] = {"amplitude_rel": pk["amplitude"] / frf["value"] - 1.0,
                                     "omega_rel": pk["omega"] / frf["omega"] - 1.0}
            recs.append(rec)
        res["modes"] = NonlinearModes(bbs, mlist, epmc, base, wall_time=time.perf_counter() - t0)
        res["nonlinear_modes"] = recs
    if out_cfg.damping_amplitude:
        res["modal_damping"] = modal_damping(epmc, out_cfg.damping_amplitude, out_cfg.damping_mode, base, mlist)
    res["time_s"] = time.perf_counter() - t0
    return res


def plot_backbones(table: dict, nm: NonlinearModes, recs: list, title: str = ""):
    """FRF amplitude of each mode's modal DOF against speed with the backbones (omega(a)) overlaid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = nm.epmc.model
    drum = bool(m.n_force)
    xk, scale = ("rpm", RPM) if drum else ("omega", 1.0)
    units = sorted({m.dof_units[b.mode.modal_dof] for b in nm.backbones})
    fig, axes = plt.subplots(len(units), 1, figsize=(8, 3.6 * len(units)), squeeze=False)
    for ax, u in zip(axes[:, 0], units):
        shown = set()
        for k, (b, rec) in enumerate(zip(nm.backbones, recs)):
            j = b.mode.modal_dof
            if m.dof_units[j] != u:
                continue
            d = m.dofs[j]
            col = f"C{k % 10}"
            if d not in shown:
                ax.plot(table[xk], table[f"amp_{d}"], "-", color="0.55", lw=0.9)
                ax.text(table[xk][int(np.argmax(table[f"amp_{d}"]))], float(np.max(table[f"amp_{d}"])),
                        f" FRF {d}", fontsize=7, color="0.35")
                shown.add(d)
            ax.plot(b.omega * scale, b.amplitude, "--", color=col, lw=1.4,
                    label=f"{b.mode.index + 1}: {b.mode.motion} ({b.mode.name}) backbone")
            pk = rec.get("predicted_peak") or {}
            if pk:
                ax.plot(pk["omega"] * scale, pk["amplitude"], "o", mfc="none", mec=col, ms=7,
                        label=f"predicted peak {d}: {pk['amplitude']:.4g} {u}")
            fr = rec.get("frf_peak") or {}
            if fr:
                ax.plot(fr["omega"] * scale, fr["value"], "x", color=col, ms=7)
        lo, hi = np.min(table[xk]), np.max(table[xk])
        ax.set_xlim(lo, hi)
        ax.set_ylabel(f"amplitude of the modal DOF [{u}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("drum speed [rpm]" if drum else "frequency [rad/s]")
    fig.suptitle((title + "\n" if title else "") + "FRF (grey), backbones (dashed), predicted (o) and FRF (x) peaks",
                 fontsize=9)
    fig.tight_layout()
    return fig


#: per-process cache for sweeps: id of the forced HB -> (forced HB, unforced model, its HB)
_EPMC_CACHE: dict = {}


def modal_damping_case(hb: HarmonicBalance, p, output) -> dict:
    """:func:`modal_damping` for one sweep case on a cached forced HB (its unforced HB built once per process).

    ``output`` is the case's :class:`~wm_casadi.config.OutputSettings` (``damping_amplitude``,
    ``damping_mode``, ``clearance``, ``fine_points``).
    """
    key = id(hb)
    hit = _EPMC_CACHE.get(key)
    if hit is None or hit[0] is not hb:
        auto = autonomous_model(hb.model)
        hit = (hb, auto, HarmonicBalance(auto, hb.settings))
        _EPMC_CACHE[key] = hit
    epmc = EPMC(hb.model, hb.settings, p, auto=hit[1], hb=hit[2])
    base = ModeSettings(clearance=output.clearance, fine_points=output.fine_points)
    return modal_damping(epmc, output.damping_amplitude, output.damping_mode, base)
