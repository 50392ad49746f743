"""Plots of a design run: verified responses (:func:`plot_design`) and the Pareto front (:func:`plot_pareto`)."""
from __future__ import annotations

from ..continuation import RPM


def plot_design(path, curves, limits, dofs, title="", limit_from=None):
    """Displacement maxima and F_total vs rpm for labelled verifications ``curves``: [(label, Verification)].

    ``limit_from`` (DOF -> rad/s): a limit is drawn from that speed on, the speeds below shaded.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure

    lim_dofs = [d for d in dofs if d in limits] or list(dofs[:2])
    fig, axes = plt.subplots(1, len(lim_dofs) + 1, figsize=(4.2 * (len(lim_dofs) + 1), 3.8))
    styles = ["-", "--", ":", "-."]
    for k, (label, v) in enumerate(curves):
        if v is None or v.table is None or not len(v.table["omega"]):
            continue
        tab = v.table
        for a, d in zip(axes[:-1], lim_dofs):
            a.plot(tab["rpm"], tab[f"max_{d}"] * 1e3, styles[k % 4], label=label)
        axes[-1].plot(tab["rpm"], tab["F_total"], styles[k % 4],
                      label=f"{label}: max {v.max_total_force_N:.1f} N")
    for a, d in zip(axes[:-1], lim_dofs):
        if d in limits and d in (limit_from or {}):
            lo = limit_from[d] * RPM
            a.axvspan(a.get_xlim()[0], lo, color="0.9", zorder=0, label=f"limit applied from {lo:.0f} rpm")
            a.hlines(limits[d] * 1e3, lo, a.get_xlim()[1], color="k", lw=0.8, label="limit")
        elif d in limits:
            a.axhline(limits[d] * 1e3, color="k", lw=0.8, label="limit")
        a.set_xlabel("speed, rpm")
        a.set_ylabel(f"max |{d}|, mm")
        a.legend(fontsize=7)
    axes[-1].set_xlabel("speed, rpm")
    axes[-1].set_ylabel("F_total, N")
    axes[-1].legend(fontsize=7)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.suptitle(title, fontsize=9)
    p = save_figure(fig, path)
    plt.close(fig)
    return p


def plot_pareto(path, points, title=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.8))
    L = [p["clearance_m"] * 1e3 for p in points]
    F = [p["max_total_force_N"] for p in points]
    ax.plot(L, F, "o-")
    for p, x, y in zip(points, L, F):
        if not p["feasible"]:
            ax.plot(x, y, "rx", ms=10)
    ax.set_xlabel("clearance limit, mm")
    ax.set_ylabel("verified min max F_total, N")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    pth = save_figure(fig, path)
    plt.close(fig)
    return pth


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)


def plot_cases(out_dir, optimum, start, limits, dofs, title="", limit_from=None) -> list:
    """Per load case: ``design_<case>.png``, start vs optimum (F_total and the limited displacements
    against rpm, limits drawn); and ``design_cases.png``, F_total of every case on one axis.

    ``optimum``, ``start``: worst-case Verifications whose ``cases`` hold the per-case ones.
    Returns the paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pathlib import Path

    from ..io import save_figure

    out = Path(out_dir)
    paths = []
    for vo, vs in zip(optimum.cases, start.cases):
        worst = " (worst case)" if vo.case == optimum.case else ""
        paths.append(plot_design(out / f"design_{_slug(vo.case)}.png", [("optimum", vo), ("start", vs)], limits,
                                 dofs, f"{title}: load case {vo.case}{worst}, verified responses", limit_from))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k, (vo, vs) in enumerate(zip(optimum.cases, start.cases)):
        col = f"C{k % 10}"
        for v, style, lab in ((vo, "-", "optimum"), (vs, ":", "start")):
            if v.table is not None and len(v.table["omega"]):
                ax.plot(v.table["rpm"], v.table["F_total"], style, color=col,
                        label=f"{v.case} {lab}: max {v.max_total_force_N:.1f} N")
    ax.axhline(optimum.max_total_force_N, color="k", lw=0.6, ls="--", label="worst-case optimum")
    ax.set_xlabel("speed, rpm")
    ax.set_ylabel("F_total, N")
    ax.legend(fontsize=7)
    ax.set_title(f"{title}: F_total of every load case", fontsize=9)
    paths.append(save_figure(fig, out / "design_cases.png"))
    plt.close(fig)
    return paths


def designer_summary(problem, res) -> dict:
    """What a designer reads in design.json: per load case the verified start and optimum, which
    case and which constraint is active, and the multipliers as sensitivities.

    Returns ``{"cases": [...] (only with load cases), "active": {...}, "sensitivities": {...}}``.
    Sensitivities are those of the IPOPT solve of the reduced NLP whose solution is the returned
    design (:meth:`DesignResult.source`; first-order, at its solution): d(optimal worst-case max
    F_total) / d(bound) in N per unit of the parameter, and / d(limit) in N per m (or rad) of the
    clearance, per case and summed over the cases.
    """
    limits = res.limits
    opt, st = res.verified, res.start
    k_src, last = res.source()
    tracked = last.get("tracked") or []

    def at_limit(v):
        return [d for d, lim in limits.items() if v.max_displacement[d] >= lim * (1 - 1e-3)]

    out = {}
    names = [c["name"] for c in problem.cases]
    if problem.cases:
        rows = []
        for k, c in enumerate(problem.cases):
            vo = opt.cases[k] if opt.cases else None
            vs = st.cases[k] if st.cases else None
            mine = [t for t in tracked if t.get("case") == c["name"]]
            rows.append({
                "name": c["name"], "params": dict(c["params"]),
                "worst_case": c["name"] == opt.case,
                "start": vs.summary(limits) if vs is not None else None,
                "optimum": vo.summary(limits) if vo is not None else None,
                "max_total_force_N": vo.max_total_force_N if vo is not None else None,
                "limits_at_bound": at_limit(vo) if vo is not None else [],
                "objective_weight": sum(t["multiplier"] for t in mine if t["column"] == "F_total") if mine else None,
                "active_constraints": [f"{t['column']} at {t['rpm']:.1f} rpm" for t in mine if t["active"]],
                "limit_sensitivity_N_per_unit": {d: sum(t["multiplier"] for t in mine if t["column"] == f"max_{d}")
                                                 for d in limits} if mine else None,
            })
        out["cases"] = rows
    active = {"objective_case": opt.case, "objective_rpm": opt.max_total_force_rpm,
              "limits_at_bound": at_limit(opt) if opt.complete else [],
              "constraints": list(last.get("active", []))}
    span = problem.hi - problem.lo
    bounds = {}
    for i, n in enumerate(problem.free):
        v = res.design[n]
        where = ("lower" if abs(v - problem.lo[i]) <= 1e-6 * max(span[i], 1e-300) else
                 "upper" if abs(v - problem.hi[i]) <= 1e-6 * max(span[i], 1e-300) else "interior")
        bounds[n] = {"value": v, "bounds": [float(problem.lo[i]), float(problem.hi[i])], "at": where,
                     "N_per_unit": (last.get("bound_sensitivity") or {}).get(n)}
    active["bounds"] = [f"{n} at its {b['at']} bound" for n, b in bounds.items() if b["at"] != "interior"]
    out["active"] = active
    if tracked:
        lim_total = {d: sum(t["multiplier"] for t in tracked if t["column"] == f"max_{d}") for d in limits}
        out["sensitivities"] = {
            "meaning": ("first-order change of the optimal (worst-case) verified max F_total per unit increase "
                        "of a bound or a limit, "
                        + ((f"from IPOPT's multipliers at solve {k_src + 1} of the reduced NLP, whose solution is "
                            "the returned design" if k_src is not None else
                            "from IPOPT's multipliers at the last solve of the reduced NLP (the returned design "
                            "is not a solve's solution: found on the way, so these are approximate)")
                           if res.solves else
                           "from multipliers fitted by non-negative least squares to the KKT conditions at the "
                           "search's optimum (envelope gradients of its active peaks; relative stationarity "
                           f"residual {last.get('kkt_residual', float('nan')):.1e})")
                        + "; a bound or limit that is not active has ~0"),
            "bounds_N_per_unit": bounds,
            "limits_N_per_unit": {d: {"limit": limits[d], "N_per_unit": lim_total[d],
                                      "unit": "N/rad" if problem.model.dof_units[problem.model.dofs.index(d)] == "rad"
                                      else "N/m"} for d in limits},
        }
    else:
        out["sensitivities"] = {"bounds_N_per_unit": bounds, "limits_N_per_unit": None,
                                "meaning": f"no multipliers: formulation {res.formulation or 'simultaneous'!r} "
                                           "(only the reduced NLP reports them)" if not res.solves else
                                           "the last solve reports no tracked multipliers"}
    return out
