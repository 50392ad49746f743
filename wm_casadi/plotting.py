"""Frequency-response plots (amplitude, mean offset and transmitted force against speed)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .io import save_figure  # noqa: E402

UNIT = {"m": "m", "rad": "rad"}


#: line style of each ``stable`` code (wm_casadi.stability.LABEL_CODE): stable solid, unstable
#: dashed, neutral (multipliers on the unit circle, e.g. every damper stuck) dotted
STABILITY_STYLE = {1: "-", 0: "--", 2: ":"}


def _segments(x, y, stable):
    """Split a curve into runs of equal stability code (1 stable, 0 unstable, 2 neutral)."""
    if stable is None:
        yield x, y, 1
        return
    start = 0
    for i in range(1, len(x) + 1):
        if i == len(x) or stable[i] != stable[start]:
            hi = min(i + 1, len(x))
            yield x[start:hi], y[start:hi], int(stable[start])
            start = i


def _curve(ax, x, y, stable=None, **kw):
    label = kw.pop("label", None)
    color = kw.pop("color", None)
    first = True
    for xs, ys, st in _segments(x, y, stable):
        (ln,) = ax.plot(xs, ys, STABILITY_STYLE.get(st, "-"), color=color, label=label if first else None, **kw)
        color = ln.get_color()
        first = False
    return color


def _mark_folds(ax, cols, key, folds, xkey="rpm"):
    for f in folds or ():
        i = min(f["index"], len(cols[xkey]) - 1)
        ax.plot(cols[xkey][i], cols[key][i], "kx", ms=5)


#: marker style and legend text of each bifurcation kind (wm_casadi.stability)
BIF_STYLE = {"fold": ("D", "tab:blue", "fold"), "period-doubling": ("s", "tab:green", "period doubling"),
             "neimark-sacker": ("o", "tab:purple", "Neimark-Sacker")}


def _mark_bifurcations(ax, cols, key, bifurcations, xkey="rpm", legend=True):
    """Markers at located bifurcations (dicts with kind, index, fraction), interpolated on the curve."""
    seen = set()
    n = len(cols[xkey])
    for b in bifurcations or ():
        if b.get("detected_by") == "continuation" or n < 2:
            continue  # plain continuation folds are marked by _mark_folds
        i = min(max(int(b["index"]), 1), n - 1)
        a = float(b.get("fraction", 0.5))
        x = (1 - a) * cols[xkey][i - 1] + a * cols[xkey][i]
        y = (1 - a) * cols[key][i - 1] + a * cols[key][i]
        mk, col, lab = BIF_STYLE.get(b["kind"], ("*", "k", b["kind"]))
        ax.plot(x, y, mk, mfc="none", mec=col, ms=7, mew=1.3,
                label=None if (lab in seen or not legend) else lab)
        seen.add(lab)


def plot_response(cols: dict, dofs, units, force_components=(), folds=(), title="", stable=None,
                  note=None, bifurcations=()):
    """Figure of amplitudes, mean offsets and (if any) transmitted forces against rpm.

    Unstable parts (``stable`` = 0) are dashed, neutral ones (2) dotted; ``bifurcations`` (see
    :class:`wm_casadi.stability.Bifurcation`, as dicts) are marked.
    """
    has_force = bool(force_components)
    # drum speeds read naturally in rpm; textbook oscillators in rad/s
    xk = "rpm" if has_force else "omega"
    nrow = 3 if has_force else 2
    fig, axes = plt.subplots(nrow, 1, figsize=(8, 3.0 * nrow), sharex=True)
    ax = axes[0]
    lin = [d for d, u in zip(dofs, units) if u != "rad"]
    ang = [d for d, u in zip(dofs, units) if u == "rad"]
    for d in lin:
        _curve(ax, cols[xk], cols[f"amp_{d}"], stable, label=f"{d}")
        _mark_folds(ax, cols, f"amp_{d}", folds, xk)
        _mark_bifurcations(ax, cols, f"amp_{d}", bifurcations, xk, legend=d == lin[0])
    ax.set_ylabel("amplitude [m]" if lin else "amplitude [rad]")
    if ang and lin:
        ax2 = ax.twinx()
        for d in ang:
            _curve(ax2, cols[xk], cols[f"amp_{d}"], stable, label=f"{d} (right)", color="0.5", lw=0.8)
        ax2.set_ylabel("angle amplitude [rad]")
        ax2.legend(loc="upper right", fontsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for d, u in zip(dofs, units):
        _curve(ax, cols[xk], cols[f"mean_{d}"], stable, label=f"mean {d} [{u}]")
    ax.set_ylabel("mean offset [m or rad]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if has_force:
        ax = axes[2]
        for c in force_components:
            _curve(ax, cols[xk], cols[c], stable, label=f"{c} amplitude", lw=0.9)
        _curve(ax, cols[xk], cols["F_total"], stable, label="F_total", color="k", lw=1.6)
        _mark_folds(ax, cols, "F_total", folds, xk)
        _mark_bifurcations(ax, cols, "F_total", bifurcations, xk)
        _curve(ax, cols[xk], cols["F_peak"], stable, label="peak |F|", color="tab:red", lw=0.8)
        ax.set_ylabel("transmitted force [N]")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("drum speed [rpm]" if has_force else "excitation frequency [rad/s]")
    if title:
        fig.suptitle(title, fontsize=10)
    if note:
        fig.text(0.01, 0.005, note, fontsize=7, color="tab:red", ha="left", va="bottom")
    fig.tight_layout()
    return fig


def save_response_plots(out_dir, cols, dofs, units, force_components=(), folds=(), title="",
                        stable=None, note=None, bifurcations=()):
    """Write ``response.png`` (and ``force.png`` for drum models) into ``out_dir``."""
    paths = []
    fig = plot_response(cols, dofs, units, force_components, folds, title, stable, note, bifurcations)
    paths.append(save_figure(fig, f"{out_dir}/response.png"))
    plt.close(fig)
    if force_components:
        fig, ax = plt.subplots(figsize=(7, 4))
        _curve(ax, cols["rpm"], cols["F_total"], stable, label="F_total", color="k")
        _mark_folds(ax, cols, "F_total", folds)
        _mark_bifurcations(ax, cols, "F_total", bifurcations)
        ax.set_xlabel("drum speed [rpm]")
        ax.set_ylabel("total transmitted force [N]")
        ax.grid(alpha=0.3)
        ax.legend()
        if title:
            ax.set_title(title, fontsize=9)
        paths.append(save_figure(fig, f"{out_dir}/force.png"))
        plt.close(fig)
    return paths
