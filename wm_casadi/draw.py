"""Geometry drawings of a drum config (thesis Figures 4.1 and 4.22).

``draw_config(config, path)`` draws the drum at rest as the config describes it:

* 3D (kind ``"3d"``): isometric view of the tub (cylinder of radius R between
  the element planes u1 = +-Lr, a little longer), the cabinet attachment points
  (at radius R + L), the four springs (zig-zag lines) and four dampers (straight
  double strokes with a piston mark), the unbalance position (e1 along the axis,
  e_d radially) and the gasket (point (Lg, 0, 0) with its three springs) when
  any kg is positive; frame axes u1, u2, u3 drawn at the drum centre.
* 2D (kinds ``"2d"``, ``"2d-linear"``): the drum plane (x right, y up) with the
  drum circle, the four elements at their angles and the cabinet points.

The picture uses only the config's parameters (no solve); it is written
atomically with :func:`wm_casadi.io.save_figure`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError

#: colours of the element kinds
SPRING_COLOR = "tab:blue"
DAMPER_COLOR = "tab:red"
GASKET_COLOR = "tab:green"


@dataclass
class Drawing:
    """Result of :func:`draw_config`.

    Attributes
    ----------
    path : Path
        PNG written.
    kind : str
        Model kind drawn ("3d", "3d-linear", "2d", "2d-linear").
    elements : dict
        label -> (kind, drum point, cabinet point) in m (3-vectors in 3D, 2-vectors in 2D).
    """

    path: Path
    kind: str
    elements: dict


def _iso(P):
    """Isometric projection of F0 points (..., 3) to the page (..., 2).

    u1 (drum axis) runs toward the lower left, u2 toward the lower right, u3 up,
    as in the thesis's isometric view.
    """
    P = np.asarray(P, float)
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    X = -c * P[..., 0] + c * P[..., 1]
    Y = -s * P[..., 0] - s * P[..., 1] + P[..., 2]
    return np.stack([X, Y], axis=-1)


def _zigzag(a, b, turns=8, width=0.025):
    """Points of a zig-zag spring between a and b (2D page points), width in m."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    L = np.linalg.norm(d)
    if L == 0.0:
        return np.array([a, b])
    t = d / L
    nrm = np.array([-t[1], t[0]])
    lead = 0.15
    u = np.linspace(lead, 1.0 - lead, 2 * turns + 1)
    off = np.zeros_like(u)
    off[1:-1:2] = width
    off[2:-1:2] = -width
    pts = [a] + [a + d * ui + nrm * oi for ui, oi in zip(u, off)] + [b]
    return np.array(pts)


def _damper(ax, a, b, color, width=0.02, lw=1.4):
    """Draw a dashpot between page points a and b: rod, cylinder, piston."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    L = np.linalg.norm(d)
    if L == 0.0:
        return
    t = d / L
    nrm = np.array([-t[1], t[0]])
    m0, m1 = a + 0.35 * d, a + 0.65 * d
    ax.plot(*np.array([a, a + 0.5 * d]).T, color=color, lw=lw)
    ax.plot(*np.array([m1, b]).T, color=color, lw=lw)
    # cylinder (open toward a) and the piston plate inside it
    cyl = np.array([m0 + nrm * width, m1 + nrm * width, m1 - nrm * width, m0 - nrm * width])
    ax.plot(*cyl.T, color=color, lw=lw)
    pist = a + 0.5 * d
    ax.plot(*np.array([pist + nrm * 0.8 * width, pist - nrm * 0.8 * width]).T, color=color, lw=lw + 0.6)


def _elements_3d(v):
    from .models.drum3d import DAMPERS, Drum3D

    deg = math.pi / 180.0
    pts = Drum3D.attachment_points(v["R"], v["L"], v["Lr"], v["theta_k"] * deg, v["theta_c"] * deg)
    return {lab: ("damper" if lab in DAMPERS else "spring",
                  np.asarray(s, float).ravel(), np.asarray(Q, float).ravel()) for lab, (s, Q) in pts.items()}


def _elements_2d(v):
    R, L = v["R"], v["L"]
    tk, tc = math.radians(v["theta_k"]), math.radians(v["theta_c"])
    phis = {"1": ("spring", tk), "2": ("spring", math.pi - tk),
            "3": ("damper", math.pi + tc), "4": ("damper", -tc)}
    out = {}
    for lab, (kind, ph) in phis.items():
        e = np.array([math.cos(ph), math.sin(ph)])
        out[lab] = (kind, R * e, (R + L) * e)
    return out


def _draw_3d(ax, v, opts, elements):
    R, Lr = v["R"], v["Lr"]
    half = 1.25 * Lr  # the tub reaches a little beyond the element planes
    th = np.linspace(0.0, 2.0 * math.pi, 181)
    for x0, style in ((-half, "-"), (half, "-")):
        ring = np.stack([np.full_like(th, x0), R * np.cos(th), R * np.sin(th)], axis=1)
        ax.plot(*_iso(ring).T, "k" + style, lw=1.2)
    # silhouette generators: where the ring's page-tangent is parallel to the axis
    ax_dir = _iso(np.array([1.0, 0.0, 0.0]))
    ring = np.stack([np.zeros_like(th), R * np.cos(th), R * np.sin(th)], axis=1)
    pr = _iso(ring)
    nrm = np.array([-ax_dir[1], ax_dir[0]])
    proj = pr @ nrm
    for j in (int(np.argmax(proj)), int(np.argmin(proj))):
        a = ring[j].copy(); b = ring[j].copy()
        a[0], b[0] = -half, half
        ax.plot(*_iso(np.array([a, b])).T, "k-", lw=1.2)
    # element-plane rings (thin) and the drum axis
    for x0 in (-Lr, Lr):
        rr = np.stack([np.full_like(th, x0), R * np.cos(th), R * np.sin(th)], axis=1)
        ax.plot(*_iso(rr).T, color="0.6", lw=0.6, ls=":")
    ax.plot(*_iso(np.array([[-1.6 * half, 0, 0], [1.6 * half, 0, 0]])).T, color="0.5", lw=0.7, ls="-.")

    for lab, (kind, s, Q) in elements.items():
        a, b = _iso(s), _iso(Q)
        if kind == "spring":
            ax.plot(*_zigzag(a, b).T, color=SPRING_COLOR, lw=1.3)
        else:
            _damper(ax, a, b, DAMPER_COLOR)
        ax.plot(*a, "o", color="k", ms=3)
        ax.plot(*b, "s", color="0.2", ms=5)
        # cabinet mount: a short hatched base perpendicular to the element
        ax.annotate(lab, b, textcoords="offset points", xytext=(4, 4), fontsize=8)

    # unbalance at rest (Omega t = 0): drum-frame (e1, 0, e_d)
    su = np.array([v["e1"], 0.0, v["e_d"]])
    ax.plot(*_iso(su), "*", color="tab:purple", ms=12, label=f"unbalance m2 = {v['m2']:g} kg")
    ax.plot(*_iso(np.array([[v["e1"], 0, 0], su])).T, color="tab:purple", lw=0.8)

    kg = (v["kg1"], v["kg2"], v["kg3"])
    if any(k > 0.0 for k in kg):
        G = np.array([v["Lg"], 0.0, 0.0])
        ax.plot(*_iso(G), "D", color=GASKET_COLOR, ms=7)
        for i, k in enumerate(kg):
            if k <= 0.0:
                continue
            e = np.zeros(3); e[i] = 0.22
            ax.plot(*_zigzag(_iso(G), _iso(G + e), turns=5, width=0.012).T, color=GASKET_COLOR, lw=1.2)
        ax.plot([], [], color=GASKET_COLOR, label="gasket kg = (" + ", ".join(f"{k:g}" for k in kg) + ") N/m")

    # frame axes u1, u2, u3 at the drum centre
    for i, name in enumerate(("u1", "u2", "u3")):
        e = np.zeros(3); e[i] = 0.18
        a, b = _iso(np.zeros(3)), _iso(e)
        ax.annotate("", b, a, arrowprops=dict(arrowstyle="->", color="k", lw=1.0))
        ax.annotate(name, b, textcoords="offset points", xytext=(3, 3), fontsize=8)
    damper = opts.get("damper", "viscous")
    return (f"k = {v['k']:g} N/m" + (f", c = {v['c']:g} N s/m" if damper in ("viscous", "both") else "")
            + (f", kd = {v['kd']:g} N/m, muN = {v['muN']:g} N" if damper in ("jenkins", "both") else ""))


def _draw_2d(ax, v, opts, elements):
    R = v["R"]
    th = np.linspace(0.0, 2.0 * math.pi, 181)
    ax.plot(R * np.cos(th), R * np.sin(th), "k-", lw=1.4)
    ax.plot(0, 0, "k+", ms=8)
    for lab, (kind, s, Q) in elements.items():
        if kind == "spring":
            ax.plot(*_zigzag(s, Q).T, color=SPRING_COLOR, lw=1.3)
        else:
            _damper(ax, s, Q, DAMPER_COLOR)
        ax.plot(*s, "o", color="k", ms=3)
        ax.plot(*Q, "s", color="0.2", ms=5)
        ax.annotate(lab, Q, textcoords="offset points", xytext=(4, 4), fontsize=8)
    # unbalance at Omega t = 0 (sin, cos) = (0, 1): straight up
    ax.plot(0.0, v["e"], "*", color="tab:purple", ms=12, label=f"unbalance m2 = {v['m2']:g} kg")
    for name, e in (("x", (0.15, 0)), ("y", (0, 0.15))):
        ax.annotate("", e, (0, 0), arrowprops=dict(arrowstyle="->", color="k", lw=1.0))
        ax.annotate(name, e, textcoords="offset points", xytext=(3, 3), fontsize=8)
    damper = opts.get("damper", "viscous")
    return (f"k = {v['k']:g} N/m" + (f", c = {v['c']:g} N s/m" if damper in ("viscous", "both") else "")
            + (f", kd = {v['kd']:g} N/m, muN = {v['muN']:g} N" if damper in ("jenkins", "both") else ""))


def draw_config(config, path, title: str | None = None) -> Drawing:
    """Draw the geometry that ``config`` describes and write it as a PNG.

    Parameters
    ----------
    config : RunConfig
        A validated run configuration of kind "3d", "3d-linear", "2d" or "2d-linear".
    path : str or Path
        PNG file to write (atomically).
    title : str, optional
        Figure title (default: kind, damper and gravity option).

    Returns
    -------
    Drawing
        The path written and the element geometry drawn (m).

    Raises
    ------
    ConfigError
        For a model kind without a geometry (e.g. the oscillator).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import save_figure

    definition, _ = config.build()
    v = dict(definition.values)
    opts = dict(definition.opts)
    kind = config.kind
    if kind in ("3d", "3d-linear"):
        elements = _elements_3d(v)
        drawer = _draw_3d
    elif kind in ("2d", "2d-linear"):
        elements = _elements_2d(v)
        drawer = _draw_2d
    else:
        raise ConfigError(f"model.kind = {kind!r}: draw supports the drum models '3d', '3d-linear', '2d' and '2d-linear'")

    fig, ax = plt.subplots(figsize=(7.5, 7.0))
    params_text = drawer(ax, v, opts, elements)
    ax.plot([], [], color=SPRING_COLOR, label="spring (zig-zag)")
    ax.plot([], [], color=DAMPER_COLOR, label=f"damper ({opts.get('damper', 'viscous')})")
    ax.plot([], [], "s", color="0.2", label="cabinet attachment")
    ax.set_aspect("equal")
    ax.axis("off")
    ax.legend(loc="lower left", fontsize=8, frameon=False)
    grav = "gravity on" if opts.get("gravity", False) else "gravity off"
    view = "isometric view" if kind.startswith("3d") else "drum plane"
    ax.set_title(title or f"{kind} drum, {view}, {grav}\nR = {v['R']:g} m, L = {v['L']:g} m"
                 + (f", Lr = {v['Lr']:g} m" if kind.startswith("3d") else "")
                 + f", theta_k = {v['theta_k']:g} deg, theta_c = {v['theta_c']:g} deg\n{params_text}",
                 fontsize=9)
    out = save_figure(fig, Path(path))
    plt.close(fig)
    return Drawing(path=Path(out), kind=kind, elements=elements)
