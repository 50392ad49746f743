"""Frequency-response plots (amplitude, mean offset and transmitted force against speed).

The interesting part of a drum's response, its resonance, lies below a few
hundred rpm while the speed range reaches ~1400 rpm; given the linearised
model's natural frequencies the figures therefore show the resonance region
(0 to 2.5 times the highest natural frequency) beside the full range.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .io import atomic_write_bytes, figure_png, save_figure  # noqa: E402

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
    """One line per stability style: the runs of a style joined by NaN breaks (a friction branch
    has hundreds of runs; an artist each made the plots cost more than the computation)."""
    label = kw.pop("label", None)
    color = kw.pop("color", None)
    runs = {}
    for xs, ys, st in _segments(x, y, stable):
        runs.setdefault(st, []).append((xs, ys))
    first = True
    for st in sorted(runs, key=lambda k: (k != 1, k)):
        parts = runs[st]
        xs = np.concatenate([np.append(np.asarray(a, float), np.nan) for a, _ in parts])[:-1]
        ys = np.concatenate([np.append(np.asarray(b, float), np.nan) for _, b in parts])[:-1]
        (ln,) = ax.plot(xs, ys, STABILITY_STYLE.get(st, "-"), color=color, label=label if first else None, **kw)
        color = ln.get_color()
        first = False
    return color


#: marker style and legend text of each bifurcation kind (wm_casadi.stability)
BIF_STYLE = {"fold": ("D", "tab:blue", "fold"), "period-doubling": ("s", "tab:green", "period doubling"),
             "neimark-sacker": ("o", "tab:purple", "Neimark-Sacker")}

#: the resonance panel spans 0 .. RESONANCE_FACTOR x the highest natural frequency
RESONANCE_FACTOR = 2.5
#: ... and is drawn only if that is at most this fraction of the full speed range (else it adds nothing)
RESONANCE_MAX_SHARE = 0.6
#: markers closer than this (fraction of the panel's width and height) are drawn as one, with a count
CLUSTER_DIST = 0.025
RPM = 30.0 / np.pi


def resonance_window(natural, x_max, factor: float = RESONANCE_FACTOR,
                     max_share: float = RESONANCE_MAX_SHARE):
    """Speed range of the resonance panel, or None when the full range already shows it.

    Parameters
    ----------
    natural : sequence of float
        Natural frequencies in the plot's speed unit (rpm or rad/s).
    x_max : float
        Highest speed of the response, same unit.
    factor : float
        The panel spans 0 .. ``factor`` x the highest natural frequency.
    max_share : float
        No separate panel if that span exceeds this fraction of ``x_max``.

    Returns
    -------
    tuple of float or None
        ``(0, factor * max(natural))``.
    """
    nat = [float(f) for f in natural if f is not None and np.isfinite(f) and f > 0]
    if not nat or not np.isfinite(x_max) or x_max <= 0:
        return None
    hi = factor * max(nat)
    if hi > max_share * x_max:
        return None
    return (0.0, hi)


def _natural_list(natural, xkey):
    """Flat list of natural frequencies (given in rad/s) in the plot's speed unit."""
    if not natural:
        return [], []
    if isinstance(natural, dict):
        springs, stuck = natural.get("springs", []), natural.get("jenkins_stuck", [])
    else:
        springs, stuck = list(natural), []
    conv = RPM if xkey == "rpm" else 1.0
    return [f * conv for f in springs], [f * conv for f in stuck]


def _draw_natural(ax, springs, stuck, legend=True):
    """Dotted verticals at the linearised model's natural frequencies."""
    for i, f in enumerate(springs):
        ax.axvline(f, color="0.45", ls=":", lw=1.0, zorder=0,
                   label="natural frequency (springs)" if (i == 0 and legend) else None)
    for i, f in enumerate(stuck):
        ax.axvline(f, color="tab:brown", ls=(0, (1, 3)), lw=1.0, zorder=0,
                   label="natural frequency (Jenkins stuck)" if (i == 0 and legend) else None)


def cluster_points(xy, tol):
    """Group 2D points (axis-normalised) closer than ``tol``; single linkage.

    Parameters
    ----------
    xy : array_like, shape (n, 2)
        Points in axis-fraction coordinates.
    tol : float
        Linking distance.

    Returns
    -------
    list of list of int
        Indices of each cluster, in order of their first point.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    label = -np.ones(len(xy), int)
    clusters = []
    for i in range(len(xy)):
        if label[i] >= 0:
            continue
        label[i] = len(clusters)
        members, k = [i], 0
        while k < len(members):  # grow the cluster by its members' neighbours
            d = np.hypot(*(xy - xy[members[k]]).T)
            for j in np.nonzero((d <= tol) & (label < 0))[0]:
                label[j] = label[i]
                members.append(int(j))
            k += 1
        clusters.append(sorted(members))
    return clusters


def _marker_points(cols, key, events, xkey):
    """(x, y) on the curve of each event (dict with index and optional fraction)."""
    n = len(cols[xkey])
    pts = []
    for b in events or ():
        if n == 0:
            break
        i = min(max(int(b["index"]), 0), n - 1)
        if "fraction" in b and i >= 1:
            a = float(b.get("fraction", 0.5))
            x = (1 - a) * cols[xkey][i - 1] + a * cols[xkey][i]
            y = (1 - a) * cols[key][i - 1] + a * cols[key][i]
        else:
            x, y = cols[xkey][i], cols[key][i]
        if np.isfinite(x) and np.isfinite(y):
            pts.append((float(x), float(y)))
    return pts


def _draw_clustered(ax, pts, marker, color, label, filled=False, ms=7):
    """Markers for points on ``ax`` (after its limits are set); near ones merged with a count.

    Returns the largest cluster size drawn (0 if none is in view).
    """
    if not pts:
        return 0
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    P = np.array(pts)
    inside = (P[:, 0] >= x0) & (P[:, 0] <= x1)
    P = P[inside]
    if not len(P):
        return 0
    norm = _axis_fraction(ax, P)
    biggest, tops = 0, []
    for cl in cluster_points(norm, CLUSTER_DIST):
        c = P[cl]
        j = int(np.argmax(c[:, 1]))  # the topmost member stands for the cluster
        tops.append(c[j])
        if len(cl) > 1:
            ax.annotate(f"\u00d7{len(cl)}", (c[j, 0], c[j, 1]), xytext=(5, 4), textcoords="offset points",
                        fontsize=7, color=color, zorder=6)
        biggest = max(biggest, len(cl))
    # one artist for all of them (an artist each cost ~1 ms: 130 on the main job's figures)
    T = np.array(tops)
    ax.plot(T[:, 0], T[:, 1], marker, ls="none", mfc=color if filled else "none", mec=color, ms=ms,
            mew=1.3, label=label, zorder=5)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    return biggest


def _mark_folds(ax, cols, key, folds, xkey="rpm", legend=True):
    """Continuation folds (dicts with index) as black crosses, clustered."""
    return _draw_clustered(ax, _marker_points(cols, key, folds, xkey), "x", "k",
                           "fold (continuation)" if legend else None, ms=6)


def _mark_bifurcations(ax, cols, key, bifurcations, xkey="rpm", legend=True, folds=()):
    """Markers at located bifurcations (dicts with kind, index, fraction), clustered per kind.

    A fold that coincides (within the clustering distance) with one of the
    continuation's ``folds`` is the same turning point found twice; it is
    marked once, by :func:`_mark_folds`.
    """
    by_kind = {}
    for b in bifurcations or ():
        if b.get("detected_by") == "continuation":
            continue  # plain continuation folds are marked by _mark_folds
        by_kind.setdefault(b["kind"], []).append(b)
    seen = _axis_fraction(ax, _marker_points(cols, key, folds, xkey))
    for kind, bs in by_kind.items():
        mk, col, lab = BIF_STYLE.get(kind, ("*", "k", kind))
        pts = _marker_points(cols, key, bs, xkey)
        if kind == "fold" and len(seen) and pts:
            d = np.min(np.hypot(*(_axis_fraction(ax, pts)[:, None, :] - seen[None, :, :]).transpose(2, 0, 1)),
                       axis=1)
            pts = [p for p, di in zip(pts, d) if di > CLUSTER_DIST]
        _draw_clustered(ax, pts, mk, col, lab if legend else None)


def _axis_fraction(ax, pts):
    """Points in the axis-fraction coordinates of ``ax``'s current limits, shape (n, 2)."""
    if not len(pts):
        return np.zeros((0, 2))
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    P = np.asarray(pts, float)
    return np.column_stack([(P[:, 0] - x0) / (x1 - x0), (P[:, 1] - y0) / max(y1 - y0, 1e-300)])


def _panels(nrow, window, width=8.0, height=3.0):
    """Figure with one column (full range) or two (resonance window | full range), rows sharing y."""
    if window is None:
        fig, axes = plt.subplots(nrow, 1, figsize=(width, height * nrow), squeeze=False)
        return fig, axes
    fig, axes = plt.subplots(nrow, 2, figsize=(width * 1.6, height * nrow), squeeze=False, sharey="row",
                             gridspec_kw={"width_ratios": [3, 2]})
    return fig, axes


def _finish_columns(axes, window, x, xlabel, springs, stuck):
    """Limits, natural-frequency lines, the window's shading and the x labels of every column."""
    lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
    pad = 0.02 * (hi - lo if hi > lo else 1.0)
    full = (min(0.0, lo - pad), hi + pad)
    nat = springs + stuck
    if window is None and nat and max(nat) > full[1]:
        # a natural frequency above the computed speeds: show where it lies rather than hide it
        full = (full[0], 1.05 * max(nat))
    for r in range(axes.shape[0]):
        for c in range(axes.shape[1]):
            ax = axes[r, c]
            resonance = window is not None and c == 0
            ax.set_xlim(*(window if resonance else full))
            if resonance or window is None:
                _draw_natural(ax, springs, stuck, legend=(r == 0))
            else:
                ax.axvspan(*window, color="0.5", alpha=0.08, lw=0)
            ax.grid(alpha=0.3)
    for c in range(axes.shape[1]):
        what = "resonance region" if (window is not None and c == 0) else "full range"
        axes[-1, c].set_xlabel(f"{xlabel} ({what})" if window is not None else xlabel)


#: margins of the response figures in inches: (left, right with a right-hand axis, right without,
#: bottom, top with a title, top without, gap between rows, gap between columns). They hold
#: what ``tight_layout`` chose for every shipped model kind (left 0.67-0.88, right 0.67-0.85 or
#: 0.15, bottom 0.59, top 0.63-0.68, row gap 0.37-0.56, column gap 0.02-0.03) with room to spare:
#: ``tight_layout`` measures every tick label by laying the figure out once more, a third of
#: the drawing's cost (the worker's figures are the end of the main job)
MARGINS_IN = (0.95, 0.9, 0.2, 0.6, 0.72, 0.3, 0.5, 0.12)


def _fixed_layout(fig, right_axis: bool = False, title: bool = True):
    """Lay out ``fig``'s grid of panels with the fixed margins :data:`MARGINS_IN` (inches)."""
    left, right_ax, right, bottom, top_t, top, gap_r, gap_c = MARGINS_IN
    w, h = fig.get_size_inches()
    gs = fig.axes[0].get_subplotspec().get_gridspec()
    nrow, ncol = gs.get_geometry()
    r = right_ax if right_axis else right
    t = top_t if title else top
    ax_w = (w - left - r - (ncol - 1) * gap_c) / ncol
    ax_h = (h - bottom - t - (nrow - 1) * gap_r) / nrow
    # (wspace and hspace are fractions of the mean panel width and height)
    fig.subplots_adjust(left=left / w, right=1.0 - r / w, bottom=bottom / h, top=1.0 - t / h,
                        wspace=gap_c / ax_w if ncol > 1 else 0.2, hspace=gap_r / ax_h if nrow > 1 else 0.2)


def plot_response(cols: dict, dofs, units, force_components=(), folds=(), title="", stable=None,
                  note=None, bifurcations=(), natural=None):
    """Figure of amplitudes, mean offsets and (if any) transmitted forces against speed.

    With the linearised model's natural frequencies (``natural``, rad/s) the
    figure has two columns: the resonance region (0 to 2.5 times the highest
    natural frequency, with those frequencies marked) beside the full speed
    range, rows sharing their y axis. Unstable parts (``stable`` = 0) are
    dashed, neutral ones (2) dotted; folds and ``bifurcations`` (see
    :class:`wm_casadi.stability.Bifurcation`, as dicts) are marked, markers
    closer than a few per cent of the panel merged into one with a count.
    """
    has_force = bool(force_components)
    # drum speeds read naturally in rpm; textbook oscillators in rad/s
    xk = "rpm" if has_force else "omega"
    nrow = 3 if has_force else 2
    springs, stuck = _natural_list(natural, xk)
    x = np.asarray(cols[xk], float)
    window = resonance_window(springs + stuck, float(np.nanmax(x)) if len(x) else np.nan)
    fig, axes = _panels(nrow, window)
    lin = [d for d, u in zip(dofs, units) if u != "rad"]
    ang = [d for d, u in zip(dofs, units) if u == "rad"]
    ncol = axes.shape[1]
    twins = []
    for c in range(ncol):
        legend = c == 0
        ax = axes[0, c]
        for d in lin:
            _curve(ax, cols[xk], cols[f"amp_{d}"], stable, label=f"{d}" if legend else None)
        if ang and lin:
            ax2 = ax.twinx()
            if twins:
                ax2.sharey(twins[0])
            twins.append(ax2)
            for d in ang:
                _curve(ax2, cols[xk], cols[f"amp_{d}"], stable, label=f"{d} (right)" if legend else None,
                       color="0.5", lw=0.8)
            if c == ncol - 1:
                ax2.set_ylabel("angle amplitude [rad]")
            else:  # the right column carries the angle scale
                ax2.tick_params(right=False, labelright=False)
        elif ang:
            for d in ang:
                _curve(ax, cols[xk], cols[f"amp_{d}"], stable, label=f"{d}" if legend else None)
        ax = axes[1, c]
        for d, u in zip(dofs, units):
            _curve(ax, cols[xk], cols[f"mean_{d}"], stable, label=f"mean {d} [{u}]" if legend else None)
        if has_force:
            ax = axes[2, c]
            for comp in force_components:
                _curve(ax, cols[xk], cols[comp], stable, label=f"{comp} amplitude" if legend else None, lw=0.9)
            _curve(ax, cols[xk], cols["F_total"], stable, label="F_total" if legend else None, color="k", lw=1.6)
            _curve(ax, cols[xk], cols["F_peak"], stable, label="peak |F|" if legend else None,
                   color="tab:red", lw=0.8)
    axes[0, 0].set_ylabel("amplitude [m]" if lin else "amplitude [rad]")
    axes[1, 0].set_ylabel("mean offset [m or rad]")
    if has_force:
        axes[2, 0].set_ylabel("transmitted force [N]")
    _finish_columns(axes, window, x, "drum speed [rpm]" if has_force else "excitation frequency [rad/s]",
                    springs, stuck)
    for c in range(ncol):
        legend = c == 0
        # markers last: their clustering needs the final limits of each panel
        marked = lin[:1] if lin else ang[:1]
        for d in marked:
            _mark_folds(axes[0, c], cols, f"amp_{d}", folds, xk, legend=legend)
            _mark_bifurcations(axes[0, c], cols, f"amp_{d}", bifurcations, xk, legend=legend, folds=folds)
        if has_force:
            _mark_folds(axes[2, c], cols, "F_total", folds, xk, legend=False)
            _mark_bifurcations(axes[2, c], cols, "F_total", bifurcations, xk, legend=False, folds=folds)
    axes[0, 0].legend(loc="upper left", fontsize=7)
    if twins:
        twins[0].legend(loc="upper right", fontsize=7)
    axes[1, 0].legend(fontsize=7)
    if has_force:
        axes[2, 0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    _fixed_layout(fig, right_axis=bool(twins), title=bool(title))
    if note:
        # wrapped to the figure's width (a one-line list of warnings would widen the saved PNG)
        import textwrap

        w_in = fig.get_size_inches()[0]
        lines = textwrap.wrap(note, width=int(w_in * 17))
        fig.subplots_adjust(bottom=fig.subplotpars.bottom + 0.012 * len(lines))
        fig.text(0.01, 0.005, "\n".join(lines), fontsize=7, color="tab:red", ha="left", va="bottom")
    fig.resonance_window = window  # for callers and tests: the left panel's speed range
    return fig


def plot_force(cols: dict, folds=(), title="", stable=None, bifurcations=(), natural=None):
    """Total transmitted force against rpm: resonance region beside the full range."""
    springs, stuck = _natural_list(natural, "rpm")
    x = np.asarray(cols["rpm"], float)
    window = resonance_window(springs + stuck, float(np.nanmax(x)) if len(x) else np.nan)
    fig, axes = _panels(1, window, width=7.0, height=4.2)
    for c in range(axes.shape[1]):
        _curve(axes[0, c], cols["rpm"], cols["F_total"], stable, label="F_total" if c == 0 else None, color="k")
    axes[0, 0].set_ylabel("total transmitted force [N]")
    _finish_columns(axes, window, x, "drum speed [rpm]", springs, stuck)
    for c in range(axes.shape[1]):
        _mark_folds(axes[0, c], cols, "F_total", folds, legend=c == 0)
        _mark_bifurcations(axes[0, c], cols, "F_total", bifurcations, legend=c == 0, folds=folds)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    _fixed_layout(fig, title=bool(title))
    fig.resonance_window = window
    return fig


def render_response_plots(cols, dofs, units, force_components=(), folds=(), title="", stable=None, note=None,
                          bifurcations=(), natural=None) -> dict:
    """The figures of :func:`save_response_plots` as PNG bytes: ``{"response.png": ..., "force.png": ...}``.

    Nothing is written, so a background process can draw them (:mod:`wm_casadi.worker`).
    """
    out = {}
    # both figures are laid out by _fixed_layout: rendered uncropped, without another layout pass
    fig = plot_response(cols, dofs, units, force_components, folds, title, stable, note, bifurcations, natural)
    out["response.png"] = figure_png(fig, crop=False)
    plt.close(fig)
    if force_components:
        fig = plot_force(cols, folds, title, stable, bifurcations, natural)
        out["force.png"] = figure_png(fig, crop=False)
        plt.close(fig)
    return out


def save_response_plots(out_dir, cols, dofs, units, force_components=(), folds=(), title="",
                        stable=None, note=None, bifurcations=(), natural=None):
    """Write ``response.png`` (and ``force.png`` for drum models) into ``out_dir``.

    ``natural``: natural frequencies of the linearised model in rad/s (a list,
    or the dict of :func:`wm_casadi.eom.natural_frequencies`); with them the
    figures get a resonance panel.
    """
    pngs = render_response_plots(cols, dofs, units, force_components, folds, title, stable, note,
                                 bifurcations, natural)
    return [atomic_write_bytes(f"{out_dir}/{name}", data) for name, data in pngs.items()]
