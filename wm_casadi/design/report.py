"""Plots of a design run: verified responses (:func:`plot_design`) and the Pareto front (:func:`plot_pareto`)."""
from __future__ import annotations


def plot_design(path, curves, limits, dofs, title=""):
    """Displacement maxima and F_total vs rpm for labelled verifications ``curves``: [(label, Verification)]."""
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
        if d in limits:
            a.axhline(limits[d] * 1e3, color="k", lw=0.8, label="limit")
        a.set_xlabel("speed, rpm")
        a.set_ylabel(f"max |{d}|, mm")
        a.legend(fontsize=7)
    axes[-1].set_xlabel("speed, rpm")
    axes[-1].set_ylabel("F_total, N")
    axes[-1].legend(fontsize=7)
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
