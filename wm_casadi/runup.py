"""Spin run-up: a linear speed ramp through resonance, integrated in time, over the HB curve.

The drum speed rises linearly, ``Omega(t) = Omega_0 + (Omega_1 - Omega_0) t / t_ramp``,
and the same symbolic equations as the HB model are integrated in time
(:mod:`wm_casadi.timesim`; the phase ``tau = int Omega dt`` is a state). The run
starts on the steady state at ``Omega_0`` (the HB solution there, so no start-up
transient) or from rest. Terms in ``dOmega/dt`` (the tangential unbalance force
``m2 e dOmega/dt``) are not part of the model contract and are absent; for the
ramps of interest (about 15 rad/s^2) they are small against the centrifugal
force ``m2 e Omega^2`` except at the lowest speeds.

The transient is summarised per revolution of the excitation (``tau`` from
``2 pi k`` to ``2 pi (k+1)``) with the steady-state definitions of MODEL.md
section 6 applied to that revolution: amplitude ``max |q - mean|`` per DOF,
per-component force amplitude, ``F_total = sqrt(sum_c A(F_c)^2)`` and the peak
resultant ``max |F|``, at the revolution's mean speed. A slow ramp gives the HB
curve; a fast one passes the resonance before it builds up and rings after it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .continuation import RPM, solve_fixed
from .hb import HarmonicBalance
from .model import SymbolicModel
from .timesim import SimState, TimeIntegrator, initial_state_from_hb
from .verify import force_function

__all__ = ["RunupSettings", "RunupResult", "simulate_runup", "revolution_envelope", "plot_runup"]


@dataclass
class RunupSettings:
    """A linear speed ramp.

    Attributes
    ----------
    omega_start : float
        Speed at t = 0, rad/s (> 0).
    omega_end : float
        Speed at the end of the ramp, rad/s (> omega_start).
    seconds : float
        Ramp duration, s (> 0).
    start : str
        ``"hb"`` (steady state at ``omega_start``) or ``"rest"``.
    rtol : float
        Integration tolerance.
    samples_per_rev : int
        Output samples per revolution at the top speed (the envelope resolution).
    """

    omega_start: float
    omega_end: float
    seconds: float
    start: str = "hb"
    rtol: float = 1e-8
    samples_per_rev: int = 64

    def __post_init__(self):
        from .errors import ConfigError

        if not (self.omega_start > 0):
            raise ConfigError(f"runup: start speed = {self.omega_start:g} rad/s: must be > 0")
        if not (self.omega_end > self.omega_start):
            raise ConfigError(f"runup: end speed {self.omega_end:g} rad/s must be above the start "
                              f"speed {self.omega_start:g} rad/s")
        if not (self.seconds > 0 and math.isfinite(self.seconds)):
            raise ConfigError(f"runup: seconds = {self.seconds!r}: must be a finite number > 0")
        if self.start not in ("hb", "rest"):
            raise ConfigError(f"runup: start = {self.start!r}: must be 'hb' or 'rest'")

    def omega(self, t):
        return self.omega_start + (self.omega_end - self.omega_start) * np.clip(t / self.seconds, 0.0, 1.0)


@dataclass
class RunupResult:
    """Run-up transient.

    Attributes
    ----------
    t, omega, tau : np.ndarray
        Output times (s), speeds (rad/s) and phases (rad).
    q : np.ndarray, shape (n_dof, nt)
        Displacements.
    F : np.ndarray, shape (n_c, nt)
        Cabinet force components, N.
    envelope : dict of str -> np.ndarray
        Per revolution: ``t``, ``omega``, ``rpm``, ``mean_<d>``, ``amp_<d>``, ``<F_c>``,
        ``F_total``, ``F_peak``.
    success : bool
    message : str
    time_s : float
        Wall time of the integration.
    settings : RunupSettings
    """

    t: np.ndarray
    omega: np.ndarray
    tau: np.ndarray
    q: np.ndarray
    F: np.ndarray
    envelope: dict
    success: bool
    message: str
    time_s: float
    settings: RunupSettings = None
    events: int = 0


def revolution_envelope(t, omega, tau, q, F, dofs, force_components) -> dict:
    """Per-revolution amplitudes and forces of a transient (see the module docstring)."""
    k = np.floor(tau / (2 * math.pi)).astype(int)
    out = {"t": [], "omega": [], "rpm": []}
    for d in dofs:
        out[f"mean_{d}"], out[f"amp_{d}"] = [], []
    for c in force_components:
        out[c] = []
    if len(force_components):
        out["F_total"], out["F_peak"] = [], []
    if not len(k):
        return {a: np.array(b) for a, b in out.items()}
    first = k[0] if abs(math.remainder(float(tau[0]), 2 * math.pi)) < 1e-9 else k[0] + 1
    for rev in range(first, k[-1]):  # complete revolutions only
        sel = k == rev
        if np.count_nonzero(sel) < 8:
            continue
        out["t"].append(float(np.mean(t[sel])))
        om = float(np.mean(omega[sel]))
        out["omega"].append(om)
        out["rpm"].append(om * RPM)
        for j, d in enumerate(dofs):
            m = float(np.mean(q[j, sel]))
            out[f"mean_{d}"].append(m)
            out[f"amp_{d}"].append(float(np.max(np.abs(q[j, sel] - m))))
        if len(force_components):
            amps = []
            for j, c in enumerate(force_components):
                a = float(np.max(np.abs(F[j, sel] - np.mean(F[j, sel]))))
                out[c].append(a)
                amps.append(a)
            out["F_total"].append(math.sqrt(sum(a * a for a in amps)))
            out["F_peak"].append(float(np.max(np.sqrt(np.sum(F[:, sel] ** 2, axis=0)))))
    return {a: np.array(b) for a, b in out.items()}


def simulate_runup(hb: HarmonicBalance, settings: RunupSettings, p=None,
                   integrator: TimeIntegrator | None = None) -> RunupResult:
    """Integrate the speed ramp of ``settings`` for the model of ``hb``.

    Parameters
    ----------
    hb : HarmonicBalance
        Gives the model and (for ``start = "hb"``) the steady state at the start speed.
    settings : RunupSettings
    p : array_like, optional
        Parameters.
    integrator : TimeIntegrator, optional
        Reuse compiled functions.
    """
    t0 = time.perf_counter()
    s = settings
    model: SymbolicModel = hb.model
    p = np.asarray(model.param_values if p is None else p, float)
    integ = integrator or TimeIntegrator(model, p)
    n, nh = model.n_dof, model.n_hyst
    msg_start = "from rest"
    if s.start == "hb":
        r = solve_fixed(hb, s.omega_start, None, p)
        if r.success:
            state = initial_state_from_hb(hb, r.x, s.omega_start, p)
            msg_start = f"from the HB steady state at {s.omega_start:g} rad/s"
        else:
            state = SimState(0.0, np.zeros(n), np.zeros(n), np.zeros(nh), None, 0.0)
            msg_start = f"from rest (no HB solution at {s.omega_start:g} rad/s: {r.message})"
    else:
        state = SimState(0.0, np.zeros(n), np.zeros(n), np.zeros(nh), None, 0.0)
    dt = 2 * math.pi / s.omega_end / s.samples_per_rev
    t_eval = np.arange(0.0, s.seconds + 0.5 * dt, dt)
    t_eval = t_eval[t_eval <= s.seconds]
    resp = integ.run(state, s.seconds, s.omega, t_eval=t_eval, rtol=s.rtol)
    fF = force_function(model)
    nt = resp.t.size
    if model.n_force and nt:
        F = np.asarray(fF.map(nt)(resp.q, resp.qd, resp.tau[None, :], resp.omega[None, :], p, resp.f_h))
    else:
        F = np.zeros((0, nt))
    env = revolution_envelope(resp.t, resp.omega, resp.tau, resp.q, F, model.dofs, model.force_components)
    msg = f"ramp {s.omega_start:g} -> {s.omega_end:g} rad/s in {s.seconds:g} s {msg_start}: {resp.message}"
    return RunupResult(t=resp.t, omega=resp.omega, tau=resp.tau, q=resp.q, F=F, envelope=env,
                       success=resp.success, message=msg, time_s=time.perf_counter() - t0, settings=s,
                       events=len(resp.events))


def plot_runup(res: RunupResult, model: SymbolicModel, hb_table: dict | None, path, title: str = ""):
    """Transient amplitude and transmitted force per revolution over the steady-state HB curve."""
    from .io import save_figure
    from .plotting import _curve, plt

    env = res.envelope
    has_f = bool(model.n_force)
    fig, axes = plt.subplots(2 if has_f else 1, 1, figsize=(8, 6.5 if has_f else 3.5), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    xk = "rpm"
    stable = None if hb_table is None else hb_table.get("stable")
    ax = axes[0]
    lin = [d for d, u in zip(model.dofs, model.dof_units) if u != "rad"] or list(model.dofs)
    rpm_t = res.omega * RPM
    for j, d in enumerate(model.dofs):
        if d not in lin:
            continue
        col = None
        if hb_table is not None and len(hb_table["rpm"]):
            col = _curve(ax, hb_table[xk], hb_table[f"amp_{d}"], stable, label=f"{d} HB steady state", lw=1.0)
        # the raw signal about its per-revolution mean shows the envelope between the revolutions
        if len(env["t"]) > 1:
            mean_t = np.interp(res.t, env["t"], env[f"mean_{d}"])
            ax.plot(rpm_t, np.abs(res.q[j] - mean_t), lw=0.3, alpha=0.35, color=col)
        ax.plot(env[xk], env[f"amp_{d}"], ".", ms=3, color=col, label=f"{d} run-up (per revolution)")
    ax.set_ylabel("amplitude [m]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if has_f:
        ax = axes[1]
        if hb_table is not None and len(hb_table["rpm"]):
            _curve(ax, hb_table[xk], hb_table["F_total"], stable, label="F_total HB steady state",
                   color="k", lw=1.2)
        if res.F.size:
            ax.plot(rpm_t, np.sqrt(np.sum(res.F ** 2, axis=0)), lw=0.3, alpha=0.3, color="tab:red")
        ax.plot(env[xk], env["F_total"], ".", ms=3, color="tab:orange", label="F_total run-up (per revolution)")
        ax.plot(env[xk], env["F_peak"], ".", ms=1.5, color="tab:red", alpha=0.5, label="peak |F| run-up")
        ax.set_ylabel("transmitted force [N]")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("drum speed [rpm]")
    fig.suptitle(title or res.message, fontsize=9)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close(fig)
    return out
