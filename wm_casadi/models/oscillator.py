"""Single-DOF textbook oscillator: Duffing spring and an optional Jenkins element.

    m q'' + c q' + k q + k3 q^3 + f_J(q) = F cos(Omega t)

f_J is a Jenkins element (spring kd in series with a slider of slip load muN)
whose elongation is q; ``kd = 0`` means no element.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import ConfigError
from ..model import Model, ParamSpec, SymbolicModel


class Oscillator(Model):
    kind = "oscillator"
    description = "m q'' + c q' + k q + k3 q^3 + f_J(q) = F cos(Omega t)"
    params = {
        "m": ParamSpec("m", 1.0, "kg", "mass", lower=0.0, lower_open=True),
        "c": ParamSpec("c", 0.05, "N s/m", "viscous damping", lower=0.0),
        "k": ParamSpec("k", 1.0, "N/m", "linear stiffness", lower=0.0),
        "k3": ParamSpec("k3", 0.0, "N/m^3", "cubic stiffness"),
        "kd": ParamSpec("kd", 0.0, "N/m", "Jenkins series stiffness (0 = no element)", lower=0.0),
        "muN": ParamSpec("muN", 0.0, "N", "Jenkins slip load", lower=0.0),
        "F": ParamSpec("F", 1.0, "N", "force amplitude", lower=0.0),
    }
    options = {}
    default_omega = (0.1, 3.0)

    def validate(self):
        v = self.values
        if v["k"] == 0.0 and v["kd"] == 0.0:
            raise ConfigError("params.k = 0 with params.kd = 0: the oscillator needs k > 0 or kd > 0")

    def build(self) -> SymbolicModel:
        q, qd, qdd, tau, om, p, names, values, P = self._symbols(("q",))
        has_j = self.values["kd"] > 0.0
        fh = ca.SX.sym("f_J", 1 if has_j else 0)
        fj = fh[0] if has_j else 0
        restoring = P["c"] * qd[0] + P["k"] * q[0] + P["k3"] * q[0] ** 3 + fj
        r = P["F"] * ca.cos(tau) - P["m"] * qdd[0] - restoring
        v = self.values
        k_eff = v["k"] + v["kd"]
        x_ref = max(v["F"], 1e-12) / k_eff
        if has_j:
            s_h, kd, mu = q[0], P["kd"], P["muN"]
        else:
            s_h = kd = mu = ca.SX(0, 1)
        return SymbolicModel(
            name="oscillator", dofs=("q",), dof_units=("m",),
            q=q, qd=qd, qdd=qdd, tau=tau, omega=om, p=p,
            param_names=names, param_values=values,
            residual=ca.vertcat(r), fh=fh, s_h=ca.vertcat(s_h), kd=ca.vertcat(kd), muN=ca.vertcat(mu),
            force_components=(), cabinet_force=ca.SX(0, 1),
            dof_scale=np.array([x_ref]), force_scale=np.array([max(v["F"], 1e-12)]),
            info={"natural_frequency_rad_s": math.sqrt(k_eff / v["m"])},
        )
