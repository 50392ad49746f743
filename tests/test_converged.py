"""The converged verification of a design (wm_casadi.design.verification.converged_verification).

Its levels must be what an independent verification at each discretisation gives, a windowed
level (the branch followed only over the stretch that holds the peaks near the max) must give
the full branch's max at that level, and the check must stop where the value stops moving.
"""
import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.config import from_dict
from wm_casadi.design import DesignProblem, converged_verification, load_design_config, parse_design
from wm_casadi.design.verification import lift, peak_window
from wm_casadi.errors import ConfigError
from wm_casadi.hb import HarmonicBalance
from test_design import _closed_form_max

ROOT = Path(__file__).resolve().parents[1]
LIN = ROOT / "configs" / "opt_2d_linear_viscous.toml"
FRIC = ROOT / "configs" / "opt_2d_friction.toml"
DESIGN = {"k": 6000.0, "muN": 83.0, "kd": 200000.0}


def _full(prob, design, H, N):
    hb = HarmonicBalance(prob.model, dataclasses.replace(prob.hb.settings, harmonics=H, points=N))
    return prob.verify(design, hb=hb)


def test_a_linear_design_is_converged_at_the_first_raise_and_equals_the_closed_form():
    # the linear drum's steady state is one harmonic: raising H and N changes nothing
    prob = DesignProblem(load_design_config(LIN))
    c = converged_verification(prob, {"k": 6000.0, "c": 300.0}, max_harmonics=5, max_points=64)
    assert c.converged and len(c.levels) == 2 and (c.harmonics, c.points) == (3, 32)
    assert c.levels[1]["change"] < 1e-6
    assert c.max_total_force_N == pytest.approx(_closed_form_max(300.0), rel=2e-4)


def test_levels_are_full_verifications_and_a_window_gives_the_full_branch_max():
    prob = DesignProblem(load_design_config(FRIC, ["hb.harmonics=1", "hb.points=32"]))
    full3 = _full(prob, DESIGN, 3, 64)
    # H = 1 -> 3 as a full continuation
    c = converged_verification(prob, DESIGN, rel=1e-12, max_harmonics=3, max_points=64)
    assert [(lv["harmonics"], lv["points"]) for lv in c.levels] == [(1, 32), (3, 64)]
    assert "window_rpm" not in c.levels[1] and not c.converged
    assert c.levels[1]["max_total_force_N"] == pytest.approx(full3.max_total_force_N, rel=1e-12)
    # friction at H = 1 is far from converged: the check must see it
    assert c.levels[1]["change"] > 0.01
    # the same level on the peaks' stretch only, from the H = 1 branch lifted
    w = converged_verification(prob, DESIGN, rel=1e-12, max_harmonics=1, max_points=32,
                               window_harmonics=3, window_points=64)
    lv = w.levels[1]
    assert lv["complete"] and lv["window_rpm"][0] < full3.max_total_force_rpm < lv["window_rpm"][1]
    assert lv["window_rpm"][1] - lv["window_rpm"][0] < 0.5 * 150.0 * 30 / np.pi  # a window, not the range
    assert lv["max_total_force_N"] == pytest.approx(full3.max_total_force_N, rel=1e-8)
    assert lv["rpm"] == pytest.approx(full3.max_total_force_rpm, rel=1e-3)


def test_the_window_holds_every_point_near_the_max_and_starts_below_it():
    prob = DesignProblem(load_design_config(FRIC, ["hb.harmonics=1", "hb.points=32"]))
    v = prob.verify(DESIGN)
    i_s, w_end = peak_window(v)
    om, F = v.response.omega, v.table["F_total"]
    near = np.flatnonzero(F >= 0.9 * v.max_total_force_N)
    assert om[i_s] < om[near].min() / 1.15 + 1e-12 and w_end >= om[near].max() * 1.15 - 1e-12
    assert i_s < near.min()


def test_lifting_keeps_the_coefficients_and_zeroes_the_new_harmonics():
    prob = DesignProblem(load_design_config(FRIC, ["hb.harmonics=1", "hb.points=32"]))
    hb1 = prob.hb
    hb3 = HarmonicBalance(prob.model, dataclasses.replace(hb1.settings, harmonics=3, points=64))
    x1 = np.arange(1.0, hb1.n_x + 1)
    X3 = hb3.coefficient_matrix(lift(x1, hb1, hb3))
    assert np.array_equal(X3[:, :3], hb1.coefficient_matrix(x1)) and not X3[:, 3:].any()
    assert np.allclose(hb1.coefficient_matrix(lift(lift(x1, hb1, hb3), hb3, hb1)), hb1.coefficient_matrix(x1))


@pytest.mark.parametrize("key", ["converged_window_harmonics", "converged_window_points"])
def test_a_negative_window_bound_names_the_field(key):
    doc = copy.deepcopy(load_design_config(FRIC).raw)
    doc["design"][key] = -1
    with pytest.raises(ConfigError, match=f"design.{key} = -1: must be >= 0"):
        parse_design(from_dict(doc))
