"""Human-readable equations of motion, static equilibrium and linear modes of a model.

``eom_report(model)`` collects, for one model instance:

* the equations of motion per DOF, "inertia = forces", with parameter *symbols*
  (not numbers); models that name their intermediate quantities
  (``SymbolicModel.readable``) print in terms of them, others as one CasADi
  expression per DOF;
* the static equilibrium (Newton from q = 0 at Omega = 0) and the model's
  preload facts;
* M, C, K (and K with the Jenkins elements stuck) there, by AD;
* undamped natural frequencies (rad/s and rpm) with mode shapes, and the
  zero-stiffness (mechanism) modes named by their dominant DOFs.

The report is a JSON-serialisable dict (for ``--format json``);
``format_eom(report)`` renders it as text.
"""
from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from .linearize import Modes, dof_motions, linearize, modes, static_equilibrium
from .model import Model, SymbolicModel


def _jsonable(v: Any):
    """Plain Python (float/int/str/list/dict) copy of ``v``; non-finite floats become None."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if v is None or isinstance(v, str):
        return v
    return str(v)


def _param_specs(model: SymbolicModel, definition: Model | None):
    if definition is not None:
        return definition.params
    try:  # the registry knows the units of models built from a config kind
        from .models import model_class
        return model_class(model.name).params
    except Exception:  # noqa: BLE001 - units are cosmetic; an unknown model simply has none
        return {}


def _generic_equations(model: SymbolicModel):
    """[dof, inertia, forces] strings straight from the residual (CasADi's shared-subexpression print)."""
    inertia = ca.mtimes(model.mass_matrix(), model.qdd)
    # the residual is affine in the accelerations: its forces are the residual at qdd = 0
    forces = ca.substitute(model.residual, model.qdd, ca.SX.zeros(model.n_dof))
    out = []
    for i, d in enumerate(model.dofs):
        out.append([d, str(ca.simplify(inertia[i])), str(ca.simplify(forces[i]))])
    return out


def _modes_dict(md: Modes) -> dict:
    rows = []
    for i in range(len(md.eigenvalues)):
        rows.append({
            "index": i,
            "name": md.names[i],
            "status": md.status[i],
            "eigenvalue_1_s2": float(md.eigenvalues[i]),
            "omega_rad_s": float(md.omega[i]),
            "rpm": float(md.rpm[i]),
            "shape": {d: float(md.shapes[j, i]) for j, d in enumerate(md.dofs)},
            "energy_share": {d: float(md.energy_share[j, i]) for j, d in enumerate(md.dofs)},
        })
    return {"modes": rows,
            "zero_stiffness": [{"index": z.index, "name": z.name,
                                "shape": {d: float(z.shape[j]) for j, d in enumerate(md.dofs)},
                                "eigenvalue_1_s2": z.eigenvalue} for z in md.zero_modes]}


def eom_report(model, definition: Model | None = None, p=None) -> dict:
    """Equations of motion, static equilibrium, linearisation and modes as a dict.

    Parameters
    ----------
    model : SymbolicModel or Model
        The built model, or a model definition (then it is built here).
    definition : Model, optional
        The definition the model was built from (for parameter units and options).
    p : array_like, optional
        Parameter values (default ``model.param_values``).

    Returns
    -------
    dict
        JSON-serialisable report; see :func:`format_eom`. Matrices are lists of
        rows in SI units (M in kg / kg m^2, C in N s/m, K in N/m, N/rad, N m/rad),
        frequencies in rad/s and rpm.
    """
    if isinstance(model, Model):
        definition = model
        model = model.build()
    pv = np.asarray(model.param_values if p is None else p, float)
    specs = _param_specs(model, definition)
    params = []
    for i, n in enumerate(model.param_names):
        s = specs.get(n)
        params.append({"name": n, "value": float(pv[i]),
                       "unit": s.unit if s is not None else "", "doc": s.doc if s is not None else ""})

    if model.readable:
        equations = [list(e) for e in model.readable.get("equations", [])]
        definitions = [list(d) for d in model.readable.get("definitions", [])]
    else:
        equations, definitions = _generic_equations(model), []

    named = dict(model.readable.get("hysteretic", [])) if model.readable else {}
    hyst = [{"force": str(model.fh[i]),
             "elongation": named.get(str(model.fh[i])) or str(ca.simplify(model.s_h[i])),
             "kd": str(model.kd[i]), "muN": str(model.muN[i])} for i in range(model.n_hyst)]

    eq = static_equilibrium(model, pv)
    lin = linearize(model, q0=eq.q, p=pv)
    motions = dof_motions(model)  # 3D: pitch/yaw/roll/bounce/lateral/axial
    md = modes(lin.M, lin.K, model.dofs, motions=motions)
    report = {
        "model": model.name,
        "dofs": list(model.dofs),
        "dof_units": list(model.dof_units),
        "options": dict(definition.opts) if definition is not None else {},
        "params": params,
        "equations": [{"dof": d, "lhs": lhs, "rhs": rhs} for d, lhs, rhs in equations],
        "definitions": definitions,
        "residual_convention": "equations read inertia = forces; the HB residual is forces - inertia",
        "hysteretic_elements": hyst,
        "force_components": list(model.force_components),
        "static_equilibrium": {
            "q": {d: float(eq.q[i]) for i, d in enumerate(model.dofs)},
            "residual_norm": eq.residual_norm,
            "iterations": eq.iterations,
            "converged": eq.converged,
            "cabinet_force": {c: float(eq.cabinet_force[i]) for i, c in enumerate(model.force_components)},
        },
        "info": model.info,
        "linearization": {"q0": lin.q0, "M": lin.M, "C": lin.C, "K": lin.K},
        "modes": {"springs": _modes_dict(md)},
        "dof_motions": motions or {},
    }
    if model.n_hyst:
        report["linearization"]["K_stuck"] = lin.K_stuck
        report["modes"]["jenkins_stuck"] = _modes_dict(modes(lin.M, lin.K_stuck, model.dofs, motions=motions))
    zero = []
    for key, m in report["modes"].items():
        for z in m["zero_stiffness"]:
            zero.append(dict(z, stiffness=key))
    report["zero_stiffness_modes"] = zero
    notes = []
    if zero:
        notes.append("zero-stiffness modes present: the suspension is a mechanism at first "
                     "order; the mean (zeroth harmonic) must be part of every HB solution")
    if not eq.converged:
        notes.append(f"static equilibrium not converged (residual {eq.residual_norm:.3g})")
    report["notes"] = notes
    return _jsonable(report)


def _matrix_text(name, A, dofs, unit_note=""):
    A = np.asarray(A, float)
    # entries at round-off level (e.g. k (l - L) ~ 1e-13 N at rest) print as 0
    A = np.where(np.abs(A) <= 1e-12 * max(np.max(np.abs(A), initial=0.0), 1e-300), 0.0, A)
    w = max(13, max((len(d) for d in dofs), default=0) + 2)
    lines = [f"{name}{unit_note}:", " " * 10 + "".join(f"{d:>{w}}" for d in dofs)]
    for d, row in zip(dofs, A):
        lines.append(f"{d:>10}" + "".join(f" {v:>{w - 1}.6g}" for v in row))
    return lines


def _modes_text(title, m, dofs):
    lines = [f"{title}:"]
    for r in m["modes"]:
        shape = ", ".join(f"{d}={(v if abs(v) > 1e-12 else 0.0):+.4g}"
                          for d, v in ((d, r["shape"][d]) for d in dofs))
        if r["status"] == "stiff":
            freq = f"{r['omega_rad_s']:10.5g} rad/s = {r['rpm']:9.5g} rpm"
        else:
            freq = f"{r['status']:>10} (lambda = {r['eigenvalue_1_s2']:.3g} 1/s^2)"
        lines.append(f"  mode {r['index'] + 1}: {freq}  [{r['name']}]  shape ({shape})")
    return lines


def format_eom(report: dict) -> str:
    """Text rendering of :func:`eom_report`'s dict."""
    dofs = report["dofs"]
    L = [f"model {report['model']}: DOFs " + ", ".join(
        f"{d} [{u}]" for d, u in zip(dofs, report["dof_units"]))]
    # the chain's [[elements]] list is shown by the parameters and definitions below
    opts = {k: v for k, v in report.get("options", {}).items() if k != "elements"}
    if opts:
        L.append("options: " + ", ".join(f"{k} = {v}" for k, v in opts.items()))
    L.append("")
    L.append("parameters:")
    for prm in report["params"]:
        unit = f" {prm['unit']}" if prm["unit"] else ""
        doc = f"  ({prm['doc']})" if prm["doc"] else ""
        L.append(f"  {prm['name']:>8} = {prm['value']:.6g}{unit}{doc}")
    L.append("")
    if report["definitions"]:
        L.append("definitions:")
        for name, text in report["definitions"]:
            L.append(f"  {name} = {text}")
        L.append("")
    L.append("equations of motion (inertia = forces):")
    for e in report["equations"]:
        L.append(f"  [{e['dof']}]  {e['lhs']} = {e['rhs']}")
    if report["hysteretic_elements"]:
        L.append("")
        L.append("Jenkins elements (force symbol: elongation, kd, muN):")
        for h in report["hysteretic_elements"]:
            L.append(f"  {h['force']}: s = {h['elongation']}, kd = {h['kd']}, muN = {h['muN']}")
    L.append("")
    se = report["static_equilibrium"]
    L.append("static equilibrium (Omega = 0): "
             + ", ".join(f"{d} = {v:.6g}" for d, v in se["q"].items())
             + f"  (residual {se['residual_norm']:.3g}, {se['iterations']} Newton iterations"
             + ("" if se["converged"] else ", NOT converged") + ")")
    if se["cabinet_force"]:
        L.append("  static cabinet force: " + ", ".join(f"{k} = {v:.6g} N" for k, v in se["cabinet_force"].items()))
    info = report.get("info", {})
    for key in ("spring_preload_N", "spring_free_length_m"):
        if key in info:
            L.append(f"  {key} = {info[key]:.6g}")
    L.append("")
    lin = report["linearization"]
    L += _matrix_text("M", lin["M"], dofs)
    L += _matrix_text("C", lin["C"], dofs)
    L += _matrix_text("K", lin["K"], dofs, " (Jenkins elements free)" if "K_stuck" in lin else "")
    if "K_stuck" in lin:
        L += _matrix_text("K_stuck", lin["K_stuck"], dofs, " (Jenkins elements stuck)")
    L.append("")
    L += _modes_text("undamped modes, springs only", report["modes"]["springs"], dofs)
    if "jenkins_stuck" in report["modes"]:
        L += _modes_text("undamped modes, Jenkins elements stuck", report["modes"]["jenkins_stuck"], dofs)
    L.append("")
    zero = report["zero_stiffness_modes"]
    if zero:
        L.append("zero-stiffness modes: " + "; ".join(
            f"{z['name']} ({z['stiffness']})" for z in zero))
    else:
        L.append("zero-stiffness modes: none (every mode is stiff)")
    for n in report.get("notes", []):
        L.append(f"note: {n}")
    if "warning" in info:
        L.append(f"warning: {info['warning']}")
    return "\n".join(L)
