"""Static equilibrium, linearisation and undamped modes of any SymbolicModel.

Everything is derived from the model's residual ``r(q, qd, qdd, tau; Omega, p, fh)``
by CasADi's algorithmic differentiation:

    M = -dr/dqdd,   C = -dr/dqd,   K = -dr/dq,
    K_stuck = K - dr/dfh . diag(kd) . ds_h/dq     (Jenkins elements stuck)

The static problem is the period mean of the residual at rest (``qd = qdd = 0``,
``fh = 0``) at speed Omega (default 0): averaging over the phase tau removes
any periodic forcing (e.g. the oscillator's ``F cos tau``, which does not vanish
at Omega = 0) while keeping constant loads such as the weight. Jenkins forces are
zero in the static problem because the element carries no mean load (the slider
offset is taken as zero, MODEL.md section 3).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg

from .errors import ConvergenceError
from .model import SymbolicModel

#: phases used for the period mean of the static residual (exact for trig degree < 16)
_N_MEAN = 16


@dataclass
class StaticEquilibrium:
    """Result of :func:`static_equilibrium`.

    Attributes
    ----------
    q : np.ndarray
        Equilibrium displacement per DOF (m or rad).
    residual : np.ndarray
        Static residual (forces) left at ``q``, N or N m.
    residual_norm : float
        Max-norm of ``residual`` (N or N m).
    iterations : int
        Newton iterations taken.
    converged : bool
        Whether ``residual_norm`` reached the tolerance.
    cabinet_force : np.ndarray
        Static force on the cabinet at ``q`` (N), per ``force_components``.
    dofs : tuple of str
        DOF names.
    """

    q: np.ndarray
    residual: np.ndarray
    residual_norm: float
    iterations: int
    converged: bool
    cabinet_force: np.ndarray
    dofs: tuple = ()


@dataclass
class Linearization:
    """Linearised equations M qdd + C qd + K q = forcing about ``q0``.

    Attributes
    ----------
    M : np.ndarray
        Mass matrix (kg, kg m^2).
    C : np.ndarray
        Viscous damping matrix (N s/m, N m s/rad, mixed).
    K : np.ndarray
        Stiffness matrix with the hysteretic (Jenkins) elements free (N/m, N m/rad, mixed).
    K_stuck : np.ndarray
        Stiffness with every Jenkins element stuck (its spring kd in series with a locked slider).
    q0 : np.ndarray
        Linearisation point (m or rad).
    omega : float
        Speed (rad/s) at which the residual was linearised.
    dofs, dof_units : tuple of str
        DOF names and units.
    equilibrium : StaticEquilibrium or None
        The static solution used for ``q0`` when it was not given.
    """

    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    K_stuck: np.ndarray
    q0: np.ndarray
    omega: float
    dofs: tuple
    dof_units: tuple
    equilibrium: StaticEquilibrium | None = None

    @property
    def has_hysteresis(self) -> bool:
        return not np.array_equal(self.K, self.K_stuck)


@dataclass
class ZeroMode:
    """A zero-stiffness (mechanism) mode of K.

    Attributes
    ----------
    index : int
        Position in the sorted mode list.
    name : str
        Dominant DOF(s), e.g. ``"theta"`` or ``"x+theta"`` (motions such as
        ``"roll"`` when :func:`modes` got a motion map).
    shape : np.ndarray
        Mode shape (largest component +1, physical units per DOF).
    eigenvalue : float
        K-over-M eigenvalue, 1/s^2 (|value| below the zero tolerance).
    """

    index: int
    name: str
    shape: np.ndarray
    eigenvalue: float


@dataclass
class Modes:
    """Undamped modes of (M, K), sorted by eigenvalue.

    Attributes
    ----------
    eigenvalues : np.ndarray
        Generalized eigenvalues lambda of K phi = lambda M phi, 1/s^2.
    omega : np.ndarray
        Natural frequencies sqrt(max(lambda, 0)), rad/s (0 for zero/negative modes).
    rpm : np.ndarray
        The same in rev/min.
    shapes : np.ndarray
        Mode shapes as columns (n_dof x n_dof), each scaled so its largest
        component is +1 (components in the DOF units).
    energy_share : np.ndarray
        Kinetic-energy fraction M_jj phi_j^2 / phi^T M phi of each DOF per mode (columns).
    names : list of str
        Dominant DOF(s) of each mode.
    status : list of str
        ``"stiff"``, ``"zero"`` (mechanism) or ``"negative"`` (statically unstable).
    zero_modes : list of ZeroMode
        The zero-stiffness modes.
    dofs : tuple of str
        DOF names.
    """

    eigenvalues: np.ndarray
    omega: np.ndarray
    rpm: np.ndarray
    shapes: np.ndarray
    energy_share: np.ndarray
    names: list
    status: list
    zero_modes: list = field(default_factory=list)
    dofs: tuple = ()


def _param(model: SymbolicModel, p):
    return np.asarray(model.param_values if p is None else p, dtype=float).ravel()


def _static_functions(model: SymbolicModel, omega: float):
    """Function (q, p) -> (mean static residual, its Jacobian, cabinet force)."""
    q, p = model.q, model.p
    n = model.n_dof
    zero = ca.DM.zeros(n)
    fh0 = ca.DM.zeros(model.n_hyst)
    f = model.sample_function()
    taus = 2 * np.pi * np.arange(_N_MEAN) / _N_MEAN
    rs, Fs = [], []
    for t in taus:
        r_j, F_j = f(q, zero, zero, t, omega, p, fh0)
        rs.append(r_j)
        Fs.append(F_j)
    r = sum(rs[1:], rs[0]) / _N_MEAN
    F = sum(Fs[1:], Fs[0]) / _N_MEAN if model.n_force else ca.SX(0, 1)
    return ca.Function("static", [q, p], [r, ca.jacobian(r, q), F], ["q", "p"], ["r", "dr_dq", "F"])


def static_equilibrium(model: SymbolicModel, p=None, q0=None, omega: float = 0.0,
                       tol: float = 1e-10, max_iter: int = 50,
                       raise_on_failure: bool = False) -> StaticEquilibrium:
    """Static equilibrium by Newton's method from ``q0`` (default q = 0).

    Parameters
    ----------
    model : SymbolicModel
        The model.
    p : array_like, optional
        Parameter values (default ``model.param_values``).
    q0 : array_like, optional
        Starting point, m or rad (default zeros).
    omega : float
        Speed, rad/s, at which the (phase-averaged) static residual is taken; default 0.
    tol : float
        Convergence tolerance on the residual, relative to the model's ``force_scale``
        (so absolute N for a force scale of 1 N).
    max_iter : int
        Iteration limit.
    raise_on_failure : bool
        Raise :class:`ConvergenceError` instead of returning ``converged = False``.

    Notes
    -----
    Steps use a least-squares solve, so a singular Jacobian (a mechanism, e.g.
    the gravity-free drum) still gives the minimum-norm correction; a backtracking
    line search keeps the residual decreasing.
    """
    pv = _param(model, p)
    f = _static_functions(model, omega)
    scale = np.ones(model.n_dof) if model.force_scale is None else np.asarray(model.force_scale, float)
    q = np.zeros(model.n_dof) if q0 is None else np.asarray(q0, float).ravel().copy()

    def evaluate(qq):
        r, J, F = f(qq, pv)
        return np.asarray(r).ravel(), np.asarray(J), np.asarray(F).ravel()

    r, J, F = evaluate(q)
    it = 0
    while np.max(np.abs(r / scale), initial=0.0) > tol and it < max_iter:
        dq = np.linalg.lstsq(J, -r, rcond=None)[0]
        norm0 = np.linalg.norm(r / scale)
        step = 1.0
        while True:
            q_new = q + step * dq
            r_new, J_new, F_new = evaluate(q_new)
            if np.linalg.norm(r_new / scale) < norm0 or step < 1e-4:
                break
            step *= 0.5
        q, r, J, F = q_new, r_new, J_new, F_new
        it += 1
    res_norm = float(np.max(np.abs(r), initial=0.0))
    converged = bool(np.max(np.abs(r / scale), initial=0.0) <= tol)
    out = StaticEquilibrium(q=q, residual=r, residual_norm=res_norm, iterations=it,
                            converged=converged, cabinet_force=F, dofs=tuple(model.dofs))
    if raise_on_failure and not converged:
        raise ConvergenceError(f"static equilibrium not found: residual {res_norm:.3g} "
                               f"after {it} iterations", partial=out)
    return out


def linearize(model: SymbolicModel, q0=None, p=None, omega: float = 0.0) -> Linearization:
    """Mass, damping and stiffness matrices about ``q0`` by AD.

    Parameters
    ----------
    model : SymbolicModel
        The model.
    q0 : array_like, optional
        Linearisation point, m or rad; default the static equilibrium
        (:func:`static_equilibrium`, Newton from q = 0).
    p : array_like, optional
        Parameter values (default ``model.param_values``).
    omega : float
        Speed, rad/s; 0 (default) gives the structural matrices.

    Returns
    -------
    Linearization
        M, C, K and K_stuck (phase means over one period), with the point used.
    """
    pv = _param(model, p)
    eq = None
    if q0 is None:
        eq = static_equilibrium(model, pv, omega=omega)
        q0 = eq.q
    q0 = np.asarray(q0, float).ravel()
    r = model.residual
    Mx = -ca.jacobian(r, model.qdd)
    Cx = -ca.jacobian(r, model.qd)
    Kx = -ca.jacobian(r, model.q)
    if model.n_hyst:
        # stuck element: f_h = kd (s_h - s_h0), so dr = dr/dfh kd ds_h/dq dq
        Kh = -ca.mtimes(ca.jacobian(r, model.fh),
                        ca.mtimes(ca.diag(model.kd), ca.jacobian(model.s_h, model.q)))
    else:
        Kh = ca.SX.zeros(model.n_dof, model.n_dof)
    f = ca.Function("lin", model.sample_inputs(), [Mx, Cx, Kx, Kh])
    zero = np.zeros(model.n_dof)
    fh0 = np.zeros(model.n_hyst)
    acc = [np.zeros((model.n_dof, model.n_dof)) for _ in range(4)]
    for t in 2 * np.pi * np.arange(_N_MEAN) / _N_MEAN:
        for a, v in zip(acc, f(q0, zero, zero, t, omega, pv, fh0)):
            a += np.asarray(v) / _N_MEAN
    M, C, K, Kh = acc
    return Linearization(M=M, C=C, K=K, K_stuck=K + Kh, q0=q0, omega=float(omega),
                         dofs=tuple(model.dofs), dof_units=tuple(model.dof_units), equilibrium=eq)


#: physical motion along/about each DOF of a model kind, used to name modes
#: (3D: x along the drum axis u1, y lateral u2, z vertical u3; theta1..3 about u1..u3)
DOF_MOTIONS = {
    "3d": {"x": "axial", "y": "lateral", "z": "bounce",
           "theta1": "roll", "theta2": "pitch", "theta3": "yaw"},
}


def dof_motions(model: SymbolicModel) -> dict | None:
    """DOF -> motion name (e.g. ``theta2 -> pitch``) for ``model``, or None if it has none.

    A model may carry its own map in ``info["dof_motions"]``; otherwise
    :data:`DOF_MOTIONS` is looked up by the model name.
    """
    m = model.info.get("dof_motions") if isinstance(model.info, dict) else None
    return dict(m) if m else DOF_MOTIONS.get(model.name)


def _canonical_clusters(lam, V, ref, rel_tol=1e-8):
    """Rotate the basis of each (near-)repeated eigenvalue so its vectors align with DOFs.

    Within a repeated eigenvalue any basis is an eigenbasis, and LAPACK returns an
    arbitrary one (for the symmetric drum y and z mix at 45 degrees). Each cluster's
    basis is replaced by the one whose vector i has a unit entry on pivot DOF i and
    zeros on the other pivots (pivots from a column-pivoted QR of the cluster), then
    re-orthonormalised with respect to M by the caller's normalisation.
    """
    n = len(lam)
    i = 0
    V = V.copy()
    while i < n:
        j = i + 1
        while j < n and abs(lam[j] - lam[i]) <= rel_tol * ref:
            j += 1
        if j - i > 1:
            B = V[:, i:j]
            _, _, piv = scipy.linalg.qr(B.T, pivoting=True)
            piv = piv[: j - i]
            V[:, i:j] = B @ np.linalg.inv(B[piv, :])
        i = j
    return V


def modes(M, K, dofs=None, zero_tol: float = 1e-9, share_min: float = 0.05,
          motions: dict | None = None) -> Modes:
    """Undamped natural frequencies and mode shapes of K phi = lambda M phi.

    Parameters
    ----------
    M, K : array_like
        Symmetric mass (positive definite) and stiffness matrices.
    dofs : sequence of str, optional
        DOF names used to name the modes (default ``q0, q1, ...``).
    zero_tol : float
        An eigenvalue counts as zero if |lambda| <= zero_tol * max|lambda| (1/s^2).
    share_min : float
        Minimum kinetic-energy share for a DOF to appear in a mode's name.
    motions : dict, optional
        DOF -> motion name (e.g. :data:`DOF_MOTIONS` ``["3d"]``); the modes are then
        named by motions ("pitch+axial") instead of DOFs ("theta2+x").

    Returns
    -------
    Modes
        Frequencies in rad/s and rpm, shapes, names and the zero-stiffness modes.
        Repeated eigenvalues get the DOF-aligned basis of :func:`_canonical_clusters`.
    """
    M = np.asarray(M, float)
    K = np.asarray(K, float)
    n = M.shape[0]
    dofs = tuple(dofs) if dofs is not None else tuple(f"q{i}" for i in range(n))
    Ks = 0.5 * (K + K.T)  # the static stiffness of a conservative suspension is symmetric
    lam, V = scipy.linalg.eigh(Ks, 0.5 * (M + M.T))
    ref = max(np.max(np.abs(lam), initial=0.0), np.finfo(float).tiny)
    V = _canonical_clusters(lam, V, ref)
    labels = tuple(motions.get(d, d) for d in dofs) if motions else dofs
    shapes = np.zeros_like(V)
    share = np.zeros_like(V)
    names, status, zero_modes = [], [], []
    for i in range(n):
        v = V[:, i]
        j = int(np.argmax(np.abs(v)))
        v = v / v[j]
        shapes[:, i] = v
        e = np.diag(M) * v ** 2
        share[:, i] = e / e.sum()
        order = np.argsort(-share[:, i])
        name = "+".join(labels[k] for k in order if share[k, i] >= share_min)
        names.append(name)
        if abs(lam[i]) <= zero_tol * ref:
            status.append("zero")
            zero_modes.append(ZeroMode(i, name, v.copy(), float(lam[i])))
        elif lam[i] < 0:
            status.append("negative")
        else:
            status.append("stiff")
    om = np.sqrt(np.where(np.array(status) == "stiff", lam, 0.0))
    return Modes(eigenvalues=lam, omega=om, rpm=om * 30.0 / np.pi, shapes=shapes,
                 energy_share=share, names=names, status=status, zero_modes=zero_modes,
                 dofs=dofs)
