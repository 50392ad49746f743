"""Maxima located between continuation points (postprocess.locate_maxima): two equivalent
models whose continuations put their points differently report the same maxima."""
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.config import load_config
from wm_casadi.run import run

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def pair():
    # the 3D drum with e1 = 0 moves in the u2-u3 plane and is the 2D drum with doubled
    # elements and preloads (MODEL.md section 2); gravity on (no mechanism, one branch)
    common = ["continuation.omega_min=1", "continuation.omega_max=18"]
    r3 = run(load_config(CONFIGS / "3d_viscous.toml", ["params.e1=0", "model.gravity=true"] + common),
             progress=False, stability=False)
    r2 = run(load_config(CONFIGS / "2d_viscous.toml", common), progress=False, stability=False)
    assert r3.success and r2.success
    return r3, r2


def test_3d_with_e1_zero_and_2d_report_the_same_located_maxima(pair):
    r3, r2 = pair
    p3, p2 = r3.summary["peaks"], r2.summary["peaks"]
    # different point sets: the largest rows differ by more than the located values do
    assert len(r3.table["rpm"]) != len(r2.table["rpm"])
    for k in ("F_total", "F_peak"):
        assert p3[k]["located"] and p2[k]["located"]
        assert p3[k]["value"] == pytest.approx(p2[k]["value"], rel=1e-4)
        assert p3[k]["omega"] == pytest.approx(p2[k]["omega"], rel=1e-4)
        for p, r in ((p3, r3), (p2, r2)):
            # located between points: at least the largest row, and a genuine maximum nearby
            assert p[k]["value"] >= p[k]["table_value"] == pytest.approx(np.max(r.table[k]))
            assert p[k]["value"] <= p[k]["table_value"] * 1.01
    # the in-plane DOFs: 2D (x, y, theta) = 3D (-u2, u3, -theta1)
    for d2, d3 in (("x", "y"), ("y", "z"), ("theta", "theta1")):
        for q in ("amp", "max"):
            assert p3[f"{q}_{d3}"]["value"] == pytest.approx(p2[f"{q}_{d2}"]["value"], rel=1e-4)
    assert "points" not in r2.summary["solver"]
    assert r2.summary["solver"]["collocation_points"] == 64
    assert r2.summary["solver"]["branch_points"] == len(r2.table["rpm"])


def test_located_maximum_is_the_maximum_of_a_fine_speed_grid(pair):
    # independent reference: fixed-speed HB solves on a grid of 201 speeds around the peak
    from wm_casadi.continuation import solve_fixed
    from wm_casadi.postprocess import point_columns

    _, r2 = pair
    fr, pk = r2.response, r2.summary["peaks"]["F_total"]
    i = int(np.argmax(r2.table["F_total"]))
    x = fr.x[i]
    vals = []
    for om in pk["omega"] + np.linspace(-0.02, 0.02, 201):
        sol = solve_fixed(fr.hb, float(om), x, fr.p)
        assert sol.success
        x = sol.x
        vals.append(point_columns(fr.hb, x, float(om), fr.p)["F_total"])
    ref = max(vals)
    assert int(np.argmax(vals)) not in (0, 200)                # an interior maximum
    assert pk["value"] >= ref * (1 - 1e-9) and (pk["value"] - ref) / ref < 1e-6
