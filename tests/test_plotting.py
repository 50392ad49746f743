"""Response plots: the resonance panel covers the linearised natural frequencies; markers cluster."""
from __future__ import annotations

import math

import numpy as np
import pytest

from wm_casadi.config import load_config
from wm_casadi.eom import eom_report, natural_frequencies
from wm_casadi.models import build_model
from wm_casadi.plotting import cluster_points, plot_force, plot_response, plt, resonance_window
from wm_casadi.run import run

RPM = 30.0 / math.pi


def _frequencies_from_printed_matrices(report):
    """Natural frequencies (rad/s) as eigenvalues of M^-1 K of the eom report, a route of its own."""
    lin = report["linearization"]
    out = []
    for key in ("K", "K_stuck"):
        if key in lin:
            lam = np.linalg.eigvals(np.linalg.solve(np.array(lin["M"]), np.array(lin[key]))).real
            scale = np.max(np.abs(lam))
            out += [math.sqrt(v) for v in lam if v > 1e-9 * scale]
    return out


def _synthetic_table(dofs, force, rpm_max=1432.4, n=400):
    """A response table over 0..rpm_max (only its speed range matters to the panel layout)."""
    rpm = np.linspace(10.0, rpm_max, n)
    cols = {"rpm": rpm, "omega": rpm / RPM}
    bump = 1.0 / (1.0 + ((rpm - 150.0) / 30.0) ** 2)
    for d in dofs:
        cols[f"amp_{d}"] = 0.01 * bump
        cols[f"mean_{d}"] = 0.0 * rpm
    for c in force:
        cols[c] = 300.0 * bump
    if force:
        cols["F_total"] = 400.0 * bump
        cols["F_peak"] = 450.0 * bump
    return cols


@pytest.mark.parametrize("kind,opts", [("2d", {"gravity": True, "damper": "jenkins"}),
                                       ("2d", {"gravity": False, "damper": "viscous"}),
                                       ("3d", {"gravity": True, "damper": "both"}),
                                       ("3d", {"gravity": False, "damper": "jenkins"})])
def test_resonance_panel_contains_every_natural_frequency(kind, opts):
    d, m = build_model(kind, {}, opts)
    freqs = _frequencies_from_printed_matrices(eom_report(m, d))
    assert freqs
    nat = natural_frequencies(m)
    cols = _synthetic_table(m.dofs, m.force_components)
    for fig in (plot_response(cols, m.dofs, m.dof_units, m.force_components, natural=nat),
                plot_force(cols, natural=nat)):
        lo, hi = fig.axes[0].get_xlim()
        assert fig.resonance_window == (lo, hi)
        rpm = np.array(freqs) * RPM
        assert lo <= rpm.min() and rpm.max() <= hi
        assert hi == pytest.approx(2.5 * rpm.max(), rel=1e-9)
        # the full-range panel beside it reaches the end of the speed range
        assert fig.axes[1].get_xlim()[1] >= cols["rpm"][-1]
        plt.close(fig)


def test_resonance_panel_of_a_real_run():
    cfg = load_config("configs/2d_linear_viscous.toml", ["output.fine_points=64"])
    res = run(cfg, progress=False, stability=False)
    nat = res.summary["natural_frequencies_rad_s"]
    m = res.response.hb.model
    fig = plot_response(res.table, m.dofs, m.dof_units, m.force_components, res.summary["folds"], natural=nat)
    lo, hi = fig.axes[0].get_xlim()
    rpm = np.array(nat["springs"]) * RPM
    assert lo <= rpm.min() and rpm.max() <= hi
    # the peak of the transmitted force is inside the resonance panel
    assert lo <= res.summary["peaks"]["F_total"]["rpm"] <= hi
    plt.close(fig)


def test_no_resonance_panel_when_the_range_is_short():
    assert resonance_window([1.0], 3.0) is None  # 2.5 rad/s of 3: the full range is the resonance
    assert resonance_window([], 100.0) is None
    assert resonance_window([10.0, 20.0], 1000.0) == (0.0, 50.0)
    cols = _synthetic_table(("q",), (), rpm_max=30.0)
    fig = plot_response(cols, ("q",), ("m",), natural=[1.0])
    assert fig.resonance_window is None and len(fig.axes) == 2  # one column: amplitude, mean
    plt.close(fig)


def test_single_panel_still_shows_a_natural_frequency_above_the_range():
    cols = _synthetic_table(("q",), (), rpm_max=30.0)
    fig = plot_response(cols, ("q",), ("m",), natural=[4.0])  # 4 rad/s above the 30/RPM = 3.1 rad/s
    assert fig.resonance_window is None
    assert fig.axes[0].get_xlim()[1] >= 4.0
    plt.close(fig)


def test_cluster_points():
    pts = [(0.5, 0.5), (0.51, 0.5), (0.52, 0.51), (0.9, 0.1), (0.5, 0.9)]
    assert cluster_points(pts, 0.025) == [[0, 1, 2], [3], [4]]


def test_folds_on_one_peak_become_one_marker_with_a_count():
    cols = _synthetic_table(("x", "y"), ("F_x", "F_y"))
    i = int(np.argmax(cols["F_total"]))
    folds = [{"index": i + k % 2} for k in range(14)] + [{"index": 350}]
    fig = plot_force(cols, folds=folds, natural=[10.0])
    ax = fig.axes[0]  # resonance panel: the 14 folds at the peak and not the one at 1250 rpm
    def crosses(ax):  # markers drawn (one artist holds all of a kind)
        return sum(len(ln.get_xdata()) for ln in ax.lines if ln.get_marker() == "x")

    assert crosses(ax) == 1
    assert [t.get_text() for t in ax.texts] == ["\u00d714"]
    ax = fig.axes[1]  # full range: the peak's cluster and the single fold far away
    assert crosses(ax) == 2
    plt.close(fig)
