"""The contract between a mechanical model and the harmonic-balance layer.

A model describes its equations of motion *per time sample* as CasADi SX
expressions: the residual ``r(q, q', q'', tau; Omega, p, f_h)`` ("forces minus
inertia", N or N m per DOF) and, for elements whose force depends on the whole
history (Jenkins dry-friction dampers), the element input ``s_h(q, p)``
(elongation, m) together with the element constants ``kd`` and ``muN``. The
HB layer samples the period, marches the hysteretic elements over the samples
and feeds their forces ``f_h`` back into the residual.

Time derivatives are physical: ``qd = dq/dt`` and ``qdd = d2q/dt2``; the HB
layer substitutes ``qd = Omega q'(tau)``, ``qdd = Omega**2 q''(tau)`` with
``tau = Omega t``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from .errors import ConfigError


#: magnitude bounds of a non-zero numeric parameter (see :meth:`ParamSpec.check`)
PARAM_MIN_MAGNITUDE = 1e-12
PARAM_MAX_MAGNITUDE = 1e12

@dataclass(frozen=True)
class ParamSpec:
    """A numeric model parameter with its physical range.

    Attributes
    ----------
    name : str
        Key in the config's ``[params]`` section.
    default : float
        Value used when the config does not set it.
    unit : str
        Physical unit, shown in errors and in ``eom`` output.
    doc : str
        One-line description.
    lower, upper : float
        Allowed range.
    lower_open, upper_open : bool
        Whether the bound itself is excluded.
    """

    name: str
    default: float
    unit: str = ""
    doc: str = ""
    lower: float = -math.inf
    upper: float = math.inf
    lower_open: bool = False
    upper_open: bool = False

    def range_text(self) -> str:
        # an infinite bound is never allowed (values must be finite): show it open
        lo = "(" if self.lower_open or math.isinf(self.lower) else "["
        hi = ")" if self.upper_open or math.isinf(self.upper) else "]"
        return f"{lo}{self.lower:g}, {self.upper:g}{hi}" + (f" {self.unit}" if self.unit else "")

    def check(self, value: Any, where: str = "params") -> float:
        """Return ``value`` as float or raise :class:`ConfigError` naming the key and range."""
        key = f"{where}.{self.name}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r}: must be a number in {self.range_text()}")
        v = float(value)
        if not math.isfinite(v):
            raise ConfigError(f"{key} = {value!r}: must be a finite number in {self.range_text()}")
        bad_lo = v <= self.lower if self.lower_open else v < self.lower
        bad_hi = v >= self.upper if self.upper_open else v > self.upper
        if bad_lo or bad_hi:
            raise ConfigError(f"{key} = {v:g}: must be in {self.range_text()}")
        # beyond these magnitudes the products in the equations of motion and in their
        # Jacobians overflow or underflow double precision (a mass of 1e307 gave inf in
        # the Floquet matrices): no physical drum needs them
        if v != 0 and not (PARAM_MIN_MAGNITUDE <= abs(v) <= PARAM_MAX_MAGNITUDE):
            raise ConfigError(f"{key} = {v:g}: must be in {self.range_text()} with a magnitude between "
                              f"{PARAM_MIN_MAGNITUDE:g} and {PARAM_MAX_MAGNITUDE:g} (or 0)")
        return v


@dataclass(frozen=True)
class OptionSpec:
    """A non-numeric model option in the config's ``[model]`` section (e.g. ``damper``).

    Attributes
    ----------
    name : str
        Key in ``[model]``.
    default : Any
        Value used when the config does not set it.
    choices : tuple or None
        Allowed values for a string option; None for a boolean option.
    doc : str
        One-line description.
    """

    name: str
    default: Any
    choices: tuple | None = None
    doc: str = ""

    def check(self, value: Any) -> Any:
        key = f"model.{self.name}"
        if self.choices is None:
            if not isinstance(value, bool):
                raise ConfigError(f"{key} = {value!r}: must be true or false")
            return value
        if value not in self.choices:
            allowed = ", ".join(repr(c) for c in self.choices)
            raise ConfigError(f"{key} = {value!r}: must be one of {allowed}")
        return value


@dataclass
class SymbolicModel:
    """Per-sample symbolic equations of motion of one model instance.

    All expressions are CasADi SX. ``residual``, ``cabinet_force`` may depend on
    ``q, qd, qdd, tau, omega, p, fh``; ``s_h``, ``kd``, ``muN`` on ``q, p`` only.

    Attributes
    ----------
    name : str
        Human-readable model name.
    dofs : tuple of str
        DOF names, e.g. ``("x", "y", "theta")``.
    dof_units : tuple of str
        Unit of each DOF ("m" or "rad").
    q, qd, qdd : ca.SX
        Symbols (n_dof x 1) for displacement, velocity (1/s), acceleration (1/s^2).
    tau : ca.SX
        Scalar symbol for the phase Omega t (rad).
    omega : ca.SX
        Scalar symbol for the excitation (drum) speed Omega (rad/s).
    p : ca.SX
        Parameter symbols (n_p x 1), in the order of ``param_names``.
    param_names : tuple of str
        Names of the entries of ``p`` (as in the config's ``[params]``).
    param_values : np.ndarray
        Numeric values of ``p`` for this instance.
    residual : ca.SX
        Equations of motion r = forces - inertia (n_dof x 1), N or N m.
    fh : ca.SX
        Symbols (n_h x 1) of the hysteretic element forces (tension positive), N.
    s_h : ca.SX
        Hysteretic element inputs (n_h x 1): elongation, m.
    kd, muN : ca.SX
        Jenkins stiffness (N/m) and slip load (N) of each hysteretic element (n_h x 1).
    force_components : tuple of str
        Names of the cabinet force components, e.g. ``("F_x", "F_y")``; empty if none.
    cabinet_force : ca.SX
        Force transmitted to the cabinet (n_c x 1), N.
    dof_scale : np.ndarray
        Typical amplitude of each DOF (m or rad) used to scale the HB unknowns.
    force_scale : np.ndarray
        Typical size of each residual (N or N m) used to scale the HB equations.
    info : dict
        Free-form facts about the instance (preloads, warnings) for summaries.
    readable : dict
        Optional readable form of the equations for ``eom`` output, as SX in
        terms of named intermediate quantities:
        ``{"definitions": [(name, symbol, expression), ...],
        "equations": [(dof, inertia, forces), ...],
        "hysteretic": [(force_symbol_name, elongation_name), ...]}``; each
        definition's expression uses only earlier names and the model's own
        symbols, and substituting them all back gives ``residual`` (forces
        minus inertia). Empty if the model gives none (``eom`` then prints the
        residual itself).
    """

    name: str
    dofs: tuple
    dof_units: tuple
    q: ca.SX
    qd: ca.SX
    qdd: ca.SX
    tau: ca.SX
    omega: ca.SX
    p: ca.SX
    param_names: tuple
    param_values: np.ndarray
    residual: ca.SX
    fh: ca.SX
    s_h: ca.SX
    kd: ca.SX
    muN: ca.SX
    force_components: tuple = ()
    cabinet_force: ca.SX = field(default_factory=lambda: ca.SX(0, 1))
    dof_scale: np.ndarray = None
    force_scale: np.ndarray = None
    info: dict = field(default_factory=dict)
    readable: dict = field(default_factory=dict)

    @property
    def n_dof(self) -> int:
        return len(self.dofs)

    @property
    def mechanism(self) -> bool:
        """Whether the instance has zero-stiffness directions (its ``info`` warning says so: the
        gravity-free nonlinear drums, MODEL.md section 1), so that nothing holds its mean."""
        return "mechanism" in str(self.info.get("warning", ""))

    @property
    def n_hyst(self) -> int:
        return int(self.fh.numel())

    @property
    def n_force(self) -> int:
        return len(self.force_components)

    def sample_inputs(self):
        """Symbols in the order used by the per-sample functions."""
        return [self.q, self.qd, self.qdd, self.tau, self.omega, self.p, self.fh]

    def sample_function(self, name: str = "sample") -> ca.Function:
        """SX Function (q, qd, qdd, tau, omega, p, fh) -> (residual, cabinet_force)."""
        return ca.Function(
            name,
            self.sample_inputs(),
            [self.residual, self.cabinet_force],
            ["q", "qd", "qdd", "tau", "omega", "p", "fh"],
            ["r", "F"],
        )

    def hysteresis_function(self, name: str = "hyst_in") -> ca.Function:
        """SX Function (q, p) -> (s_h, kd, muN)."""
        return ca.Function(name, [self.q, self.p], [self.s_h, self.kd, self.muN],
                           ["q", "p"], ["s", "kd", "muN"])

    def mass_matrix(self) -> ca.SX:
        """M(q) = -d r / d qdd (the residual is forces minus inertia)."""
        return -ca.jacobian(self.residual, self.qdd)

    def param_index(self, name: str) -> int:
        try:
            return self.param_names.index(name)
        except ValueError:
            raise KeyError(f"model {self.name!r} has no parameter {name!r}") from None

    def with_params(self, **values) -> np.ndarray:
        """Copy of ``param_values`` with some entries replaced by name."""
        p = np.array(self.param_values, dtype=float)
        for k, v in values.items():
            p[self.param_index(k)] = v
        return p


class Model:
    """Base class of model definitions (one per ``[model] kind``).

    Subclasses set ``kind``, ``params`` (name -> :class:`ParamSpec`),
    ``options`` (name -> :class:`OptionSpec`) and implement :meth:`build`.
    """

    kind: str = ""
    description: str = ""
    params: Mapping[str, ParamSpec] = {}
    options: Mapping[str, OptionSpec] = {}
    #: default continuation range (rad/s) when the config does not give one
    default_omega: tuple = (0.1, 3.0)

    def __init__(self, params: Mapping[str, Any] | None = None,
                 options: Mapping[str, Any] | None = None):
        params = dict(params or {})
        options = dict(options or {})
        unknown = sorted(set(params) - set(self.params))
        if unknown:
            raise ConfigError(
                f"params.{unknown[0]}: unknown parameter for model kind {self.kind!r}; "
                f"allowed: {', '.join(self.params)}")
        unknown = sorted(set(options) - set(self.options) - {"kind"})
        if unknown:
            raise ConfigError(
                f"model.{unknown[0]}: unknown model option for kind {self.kind!r}; "
                f"allowed: kind, {', '.join(self.options)}")
        self.values = {n: s.check(params.get(n, s.default)) for n, s in self.params.items()}
        self.opts = {n: s.check(options.get(n, s.default)) for n, s in self.options.items()}
        self.validate()

    def validate(self) -> None:
        """Cross-field checks; raise :class:`ConfigError`. Override as needed."""

    def build(self) -> SymbolicModel:
        raise NotImplementedError

    # helpers for subclasses
    def _symbols(self, dofs: Sequence[str]):
        """Named SX symbols: q, qd, qdd (one per DOF), tau, Omega and one per parameter.

        Returns ``(q, qd, qdd, tau, omega, p, names, values, sym)`` where ``sym``
        maps a parameter name to its SX symbol.
        """
        q = ca.vertcat(*[ca.SX.sym(d) for d in dofs])
        qd = ca.vertcat(*[ca.SX.sym(f"{d}_dot") for d in dofs])
        qdd = ca.vertcat(*[ca.SX.sym(f"{d}_ddot") for d in dofs])
        tau = ca.SX.sym("tau")
        omega = ca.SX.sym("Omega")
        names = tuple(self.params)
        p = ca.vertcat(*[ca.SX.sym(n) for n in names])
        sym = {n: p[i] for i, n in enumerate(names)}
        values = np.array([self.values[n] for n in names], dtype=float)
        return q, qd, qdd, tau, omega, p, names, values, sym
