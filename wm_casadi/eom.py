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
import re
from typing import Any

import casadi as ca
import numpy as np

from . import notation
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


def _generic_readable(model: SymbolicModel) -> dict:
    """Readable form straight from the residual: "M(q) q'' = forces" per DOF, nothing named."""
    inertia = ca.mtimes(model.mass_matrix(), model.qdd)
    # the residual is affine in the accelerations: its forces are the residual at qdd = 0
    forces = ca.substitute(model.residual, model.qdd, ca.SX.zeros(model.n_dof))
    return {"definitions": [],
            "equations": [(d, inertia[i], forces[i]) for i, d in enumerate(model.dofs)],
            "hysteretic": [(model.fh[i].name() if model.fh[i].is_symbolic() else str(model.fh[i]),
                            None) for i in range(model.n_hyst)]}


def _definition_rows(definitions):
    """[(group name, [(component name, scalar SX)])] of the model's named quantities."""
    rows = []
    for name, sym, expr in definitions:
        sv, ev = ca.vec(sym), ca.vec(expr)
        rows.append((name, [(sv[i].name(), ev[i]) for i in range(sv.numel()) if sv[i].is_symbolic()]))
    return rows


def _readable_report(model: SymbolicModel) -> dict:
    """Text and LaTeX forms of the definitions and equations (JSON-ready strings)."""
    rd = model.readable
    # a readable form given as strings (the contract before SX expressions) cannot be typeset:
    # print the residual itself then
    if not rd or any(isinstance(e[1], str) or isinstance(e[2], str) for e in rd.get("equations", [])):
        rd = _generic_readable(model)
    text_defs, tex_defs = [], []
    shape = {n: sym for n, sym, _ in rd["definitions"]}
    for name, comps in _definition_rows(rd["definitions"]):
        texts = [notation.to_text(e) for _, e in comps]
        if len(comps) == 1:
            text_defs.append([name, texts[0]])
        elif len(comps) == ca.SX(shape[name]).numel() and ca.SX(shape[name]).size2() == 1 \
                and sum(len(t) for t in texts) < 110:
            # a short vector reads best as a tuple (components are <name>_x, _y, ...)
            text_defs.append([name, "(" + ", ".join(texts) + ")"])
        else:
            text_defs += [[cn, t] for (cn, _), t in zip(comps, texts)]
        for cn, e in comps:
            tex_defs.append({"name": cn, "symbol": notation.latex_symbol(cn),
                             "terms": notation.latex_terms(e)})
    equations, tex_eqs = [], []
    for d, lhs, rhs in rd["equations"]:
        equations.append({"dof": d, "lhs": notation.to_text(lhs), "rhs": notation.to_text(rhs)})
        tex_eqs.append({"dof": d, "lhs": notation.latex_terms(lhs), "rhs": notation.latex_terms(rhs)})
    hyst = []
    for i, (force, elong) in enumerate(rd.get("hysteretic", [])):
        s_text = elong or notation.to_text(model.s_h[i])
        hyst.append({"force": force, "elongation": s_text,
                     "kd": notation.to_text(model.kd[i]), "muN": notation.to_text(model.muN[i]),
                     "latex": {"force": notation.latex_symbol(force),
                               "elongation": (notation.latex_symbol(elong) if elong
                                              else notation.to_latex(model.s_h[i])),
                               "kd": notation.to_latex(model.kd[i]), "muN": notation.to_latex(model.muN[i])}})
    return {"definitions": text_defs, "equations": equations, "hysteretic_elements": hyst,
            "latex": {"definitions": tex_defs, "equations": tex_eqs}}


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


def natural_frequencies(model: SymbolicModel, p=None) -> dict:
    """Undamped natural frequencies of the model linearised about its static equilibrium.

    The resonance region a response plot should show: one set with the
    springs only (Jenkins elements slipping freely) and, for models with
    Jenkins elements, one with them stuck (their stiffness kd added), because
    a friction-damped resonance lies between the two.

    Parameters
    ----------
    model : SymbolicModel
    p : array_like, optional
        Parameter values (default ``model.param_values``).

    Returns
    -------
    dict
        ``{"springs": [rad/s, ...], "jenkins_stuck": [...]}`` of the stiff
        modes (zero-stiffness and unstable modes have no frequency), ascending;
        ``"jenkins_stuck"`` only for models with Jenkins elements.
    """
    pv = np.asarray(model.param_values if p is None else p, float)
    eq = static_equilibrium(model, pv)
    lin = linearize(model, q0=eq.q, p=pv)
    out = {}
    for key, K in (("springs", lin.K), ("jenkins_stuck", lin.K_stuck if model.n_hyst else None)):
        if K is None:
            continue
        md = modes(lin.M, K, model.dofs)
        out[key] = sorted(float(w) for w, st in zip(md.omega, md.status) if st == "stiff")
    return out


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

    readable = _readable_report(model)
    for prm in params:
        prm["latex"] = notation.latex_symbol(prm["name"])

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
        "dof_latex": [notation.latex_symbol(d) for d in model.dofs],
        "equations": readable["equations"],
        "definitions": readable["definitions"],
        "residual_convention": "equations read inertia = forces; the HB residual is forces - inertia",
        "hysteretic_elements": readable["hysteretic_elements"],
        "latex": readable["latex"],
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
        L.append("definitions (in order; a vector v = (a, b, ...) has components v_x, v_y, v_z, "
                 "a matrix A entries A_ij):")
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


# ------------------------------------------------------------ LaTeX / markdown
def _tex_width(s: str) -> int:
    """Rough printed width of LaTeX math, for breaking long equations over lines."""
    s = re.sub(r"\\(frac|sqrt|left|right|mathrm|dot|ddot)", "", s)
    s = re.sub(r"\\[A-Za-z]+", "x", s)  # a Greek letter or function name is ~1-3 characters
    return len(re.sub(r"[{}_^\\,]", "", s))


def _tex_lines(terms, width: int, first_width: int | None = None) -> list:
    """Group signed LaTeX terms into lines of at most ~``width`` printed characters."""
    lines, cur, w = [], [], 0
    limit = first_width if first_width is not None else width
    for sign, t in terms:
        tw = _tex_width(t) + 3
        if cur and w + tw > limit:
            lines.append(cur)
            cur, w, limit = [], 0, width
        cur.append((sign, t))
        w += tw
    lines.append(cur)
    out = []
    for i, ln in enumerate(lines):
        s = notation.join_terms(ln)
        if i > 0:  # a continuation line starts with its operator
            s = s if s.startswith("-") else "+ " + s
            s = s.replace("-", "- ", 1) if s.startswith("-") and not s.startswith("- ") else s
        out.append(s)
    return out


def _align_rows(lhs: str, rhs_terms, total: int = 92, lhs_col: int | None = None) -> list:
    """Rows of an ``align*`` environment: ``lhs &= ...`` then ``&\\quad + ...``.

    ``total`` is the printed width of a row and ``lhs_col`` the width of the
    block's widest left-hand side (the column every right-hand side starts at).
    """
    col = max(lhs_col if lhs_col is not None else _tex_width(lhs), _tex_width(lhs))
    lines = _tex_lines(rhs_terms, max(total - col - 4, 24))
    rows = [f"{lhs} &= {lines[0]}"]
    rows += [rf"&\quad {ln}" for ln in lines[1:]]
    return rows


def _tex_number(v: float, digits: int = 6) -> str:
    if v is None:
        return r"\text{--}"
    s = f"{v:.{digits}g}"
    if "e" in s:
        mant, ex = s.split("e")
        return rf"{mant} \cdot 10^{{{int(ex)}}}"
    return s


def _tex_matrix(A) -> str:
    A = np.asarray(A, float)
    # entries at round-off level (e.g. k (l - L) ~ 1e-13 N at rest) print as 0
    A = np.where(np.abs(A) <= 1e-12 * max(np.max(np.abs(A), initial=0.0), 1e-300), 0.0, A)
    rows = [" & ".join(_tex_number(v) for v in row) for row in A]
    return r"\begin{bmatrix}" + r" \\ ".join(rows) + r"\end{bmatrix}"


def _tex_escape(s: str) -> str:
    """Plain text for LaTeX (units, descriptions, config keys)."""
    rep = {"\\": r"\textbackslash{}", "_": r"\_", "%": r"\%", "&": r"\&", "#": r"\#", "$": r"\$",
           "{": r"\{", "}": r"\}", "^": r"\^{}", "~": r"\~{}"}
    return "".join(rep.get(c, c) for c in s)


def _sections(report: dict, md: bool) -> list:
    """(title, body) pairs shared by the LaTeX and markdown renderings."""
    lx = report["latex"]
    dofs = report["dofs"]
    dof_tex = dict(zip(dofs, report["dof_latex"]))

    def math(m):
        return f"${m}$"

    def display(rows):
        body = " \\\\\n".join(rows)
        if md:
            return "$$\n\\begin{aligned}\n" + body + "\n\\end{aligned}\n$$"
        return "\\begin{align*}\n" + body + "\n\\end{align*}"

    def table(header, rows):
        if md:
            out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            out += ["| " + " | ".join(r) + " |" for r in rows]
            return "\n".join(out)
        out = [r"\begin{longtable}{" + "l" * len(header) + "}", " & ".join(header) + r" \\ \hline"]
        out += [" & ".join(r) + r" \\" for r in rows]
        return "\n".join(out + [r"\end{longtable}"])

    def text(s):
        if md:
            return s.replace("^2", "²").replace("^3", "³")
        # units such as "kg m^2", "m/s^2": the exponent as math, the rest as escaped text
        parts = re.split(r"\^(-?\d+)|²", s)
        out = _tex_escape(parts[0])
        for i in range(1, len(parts), 2):
            out += f"$^{{{parts[i] or 2}}}$" + _tex_escape(parts[i + 1] or "")
        return out

    def key(s):
        return f"`{s}`" if md else r"\texttt{" + _tex_escape(s) + "}"

    out = []
    opts = ", ".join(f"{k} = {v}" for k, v in report.get("options", {}).items())
    intro = (f"Model {key(report['model'])}" + (f" ({text(opts)})" if opts else "") + ". Generalised coordinates "
             + ", ".join(math(f"{dof_tex[d]}") + f" [{text(u)}]" for d, u in zip(dofs, report["dof_units"]))
             + "; a dot is a time derivative, $\\Omega$ the drum speed, $\\tau = \\Omega t$ its phase.")
    out.append(("Model", intro))
    out.append(("Parameters", table(
        ["symbol", "key", "value", "unit", "meaning"],
        [[math(p["latex"]), key(p["name"]), f"{p['value']:.6g}", text(p["unit"]), text(p["doc"])]
         for p in report["params"]])))
    if lx["definitions"]:
        col = max(_tex_width(d["symbol"]) for d in lx["definitions"])
        rows = [r for d in lx["definitions"] for r in _align_rows(d["symbol"], d["terms"], lhs_col=col)]
        out.append(("Definitions", text("Element and kinematic quantities, each in terms of the ones before "
                                        "it (the subscripts x, y, z are vector components in the inertial frame, "
                                        "ij matrix entries). Element forces are tension positive and act on the "
                                        "drum along the unit vector n from the drum point to the cabinet point.")
                    + "\n\n" + display(rows)))
    rows = []
    col = max(_tex_width(notation.join_terms(e["lhs"])) for e in lx["equations"])
    for e in lx["equations"]:
        rows += _align_rows(notation.join_terms(e["lhs"]), e["rhs"], lhs_col=col)
    out.append(("Equations of motion", text("Per DOF: mass (and gyroscopic) terms = element forces + "
                                            "unbalance + gravity.") + "\n\n" + display(rows)))
    if report["hysteretic_elements"]:
        lines = []
        for h in report["hysteretic_elements"]:
            t = h["latex"]
            lines.append(math(t["force"]) + text(": Jenkins element on the elongation ")
                         + math(t["elongation"]) + text(", stiffness ") + math(t["kd"])
                         + text(", slip load ") + math(t["muN"]))
        law = (text("Each Jenkins force follows ") + math(r"f = k_d\,(s - w)") + text(" with ")
               + math(r"|f| \le \mu N") + text("; the slider position ") + math("w")
               + text(" moves only while ") + math(r"|f| = \mu N") + text(", in the direction of ")
               + math("f") + text("."))
        out.append(("Jenkins elements", law + "\n\n" + ("\n".join(f"- {ln}" for ln in lines) if md else
                                                       "\\begin{itemize}\n" + "\n".join(
                                                           rf"\item {ln}" for ln in lines) + "\n\\end{itemize}")))
    se = report["static_equilibrium"]
    eq = ", ".join(f"{dof_tex[d]} = {_tex_number(v)}" for d, v in se["q"].items())
    body = (text("At ") + math(r"\Omega = 0") + ": " + math(eq)
            + text(f" (residual {se['residual_norm']:.3g} after {se['iterations']} Newton iterations"
                   + ("" if se["converged"] else ", NOT converged") + ")."))
    info = report.get("info", {})
    if info.get("spring_preload_N"):
        body += " " + text("Spring preload ") + math(f"T = {_tex_number(info['spring_preload_N'])}") \
            + text(f" N, free length {info['spring_free_length_m']:.6g} m.")
    out.append(("Static equilibrium", body))
    lin = report["linearization"]
    mats = [("M", lin["M"], "mass"), ("C", lin["C"], "damping"), ("K", lin["K"], "stiffness, Jenkins elements free" if "K_stuck" in lin else "stiffness")]
    if "K_stuck" in lin:
        mats.append((r"K_\mathrm{stuck}", lin["K_stuck"], "stiffness, Jenkins elements stuck"))
    qv = r"\begin{bmatrix}" + r" & ".join(dof_tex[d] for d in dofs) + r"\end{bmatrix}^T"
    body = text("About the static equilibrium, ") + math(r"M \ddot{q} + C \dot{q} + K q = F(t)") \
        + text(" with ") + math(f"q = {qv}") + text(" (SI units: kg, kg m^2, N s/m, N/m, N/rad, N m/rad).")
    for name, A, what in mats:
        m = f"{name} = {_tex_matrix(A)}"
        body += "\n\n" + text(what[0].upper() + what[1:] + ":") + "\n\n" + ("$$\n" + m + "\n$$" if md else "\\[\n" + m + "\n\\]")
    out.append(("Linearisation", body))
    rows = []
    for key_, title in (("springs", "springs only"), ("jenkins_stuck", "Jenkins elements stuck")):
        if key_ not in report["modes"]:
            continue
        for r in report["modes"][key_]["modes"]:
            if r["status"] == "stiff":
                rows.append([text(title), str(r["index"] + 1), f"{r['omega_rad_s']:.5g}", f"{r['rpm']:.5g}",
                             text(r["name"])])
            else:
                rows.append([text(title), str(r["index"] + 1), text(r["status"]), "", text(r["name"])])
    out.append(("Undamped natural frequencies", table(["stiffness", "mode", "rad/s", "rpm", "dominant DOFs"], rows)
                + ("\n\n" + text("Zero-stiffness modes: " + "; ".join(
                    f"{z['name']} ({z['stiffness']})" for z in report["zero_stiffness_modes"]) + ".")
                   if report["zero_stiffness_modes"] else "")))
    return out


def format_latex(report: dict) -> str:
    """Stand-alone LaTeX document of :func:`eom_report`'s dict (compiles with pdflatex).

    Uses only ``amsmath``, ``geometry`` and ``longtable`` (all in a minimal
    TeX Live). Long sums are broken over lines at their top-level terms.
    """
    head = [r"\documentclass[10pt]{article}", r"\usepackage[a4paper,margin=2cm]{geometry}",
            r"\usepackage{amsmath}", r"\usepackage{longtable}", r"\allowdisplaybreaks",
            r"\setlength{\parindent}{0pt}", r"\begin{document}",
            r"\section*{Equations of motion: model \texttt{" + _tex_escape(report["model"]) + "}}"]
    body = []
    for title, text in _sections(report, md=False):
        body += [r"\subsection*{" + title + "}", text, ""]
    return "\n".join(head + body + [r"\end{document}", ""])


def format_markdown(report: dict, png: str | None = "eom.png") -> str:
    """Markdown rendering (``$...$`` and ``$$...$$`` math) of :func:`eom_report`'s dict."""
    out = [f"# Equations of motion: model `{report['model']}`", ""]
    for title, text in _sections(report, md=True):
        out += [f"## {title}", "", text, ""]
        if title == "Equations of motion" and png:
            out += [f"![equations of motion]({png})", ""]
    return "\n".join(out)


def plot_equations(report: dict, path, width: int = 78):
    """Write the per-DOF equations of motion as a PNG (matplotlib mathtext).

    Parameters
    ----------
    report : dict
        From :func:`eom_report`.
    path : str or Path
        PNG file (written atomically).
    width : int
        Printed characters per line before a sum is broken.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import save_figure

    lines = []
    for e in report["latex"]["equations"]:
        lhs = notation.join_terms(e["lhs"])
        parts = _tex_lines(e["rhs"], width, max(width - _tex_width(lhs), 20))
        lines.append((e["dof"], f"{lhs} = {parts[0]}"))
        lines += [(None, rf"\quad {p}") for p in parts[1:]]
    h = 0.42 * len(lines) + 0.9
    fig = plt.figure(figsize=(11, h))
    fig.text(0.01, 1 - 0.3 / h, f"Equations of motion, model {report['model']} "
             "(mass terms = element forces + unbalance + gravity)", fontsize=11, va="top", weight="bold")
    for i, (dof, ln) in enumerate(lines):
        y = 1 - (0.75 + 0.42 * i) / h
        if dof is not None:
            fig.text(0.01, y, f"[{dof}]", fontsize=10, va="center", color="0.35")
        # the printer emits only what mathtext renders (\\frac, \\sqrt, \\dot, Greek, \\left( \\right))
        fig.text(0.08, y, f"${ln}$", fontsize=12, va="center")
    p = save_figure(fig, path)
    plt.close(fig)
    return p
