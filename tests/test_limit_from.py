"""Limits applied over part of the speed range (``[design.limit_from]``), against closed forms.

The linear viscous drum of ``opt_2d_linear_viscous.toml`` (45 deg elements: x and y decouple,
each M x'' + c x' + k x = m2 e W^2 sin Wt) has the closed-form amplitude X(W; c); above the
resonance X falls with W, so a limit that applies from W_f above it binds at W_f alone.
"""
import copy
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from wm_casadi.config import from_dict
from wm_casadi.continuation import frequency_response
from wm_casadi.design import DesignProblem, load_design_config, parse_design, solve_reduced
from wm_casadi.errors import ConfigError
from wm_casadi.peaks import peaks_from_branch
from wm_casadi.postprocess import range_max, response_table
from test_design import _closed_form_max

LIN = Path(__file__).resolve().parents[1] / "configs" / "opt_2d_linear_viscous.toml"
K, M_T, M2E = 6000.0, 46.0, 0.6
W_F = 13.0  # rad/s, above the resonance sqrt(k / M) = 11.4 rad/s


def _X(w, c):
    return M2E * w ** 2 / np.sqrt((K - M_T * w ** 2) ** 2 + (c * w) ** 2)


def _doc(**design):
    doc = copy.deepcopy(load_design_config(LIN).raw)
    doc["design"].update(design)
    return doc


def test_limit_from_validation_names_the_field():
    cases = [({"limit_from": {"y": 13.0}, "limits": {"x": 0.03}}, "design.limit_from.y: 'y' has no limit"),
             ({"limit_from": {"x": 0.5}}, r"design.limit_from.x = 0.5: must be in \[omega_min, omega_max\)"),
             ({"limit_from": {"x": 150.0}}, r"design.limit_from.x = 150: must be in"),
             ({"limit_from": {"x": "fast"}}, "design.limit_from.x = 'fast': must be a number"),
             ({"limit_from": {"x": 13.0}, "formulation": "simultaneous"}, "not available with formulation")]
    for patch, msg in cases:
        with pytest.raises(ConfigError, match=msg):
            parse_design(from_dict(_doc(**patch)))


@pytest.fixture(scope="module")
def branch():
    prob = DesignProblem(from_dict(_doc(limit_from={"x": W_F})))
    fr = frequency_response(prob.hb, prob.cont, p=prob.p_of({"k": K, "c": 150.0}))
    return prob, fr, response_table(fr, prob.fine)


def test_range_max_is_the_closed_form_value_at_the_lowest_speed(branch):
    prob, fr, tab = branch
    assert fr.success
    whole, e0 = range_max(fr, tab, "max_x")
    assert e0 == 0 and whole == pytest.approx(np.max(tab["max_x"]))
    val, evals = range_max(fr, tab, "max_x", W_F, prob.fine)
    assert evals > 0  # solved at 13 rad/s, not read off the nearest branch point
    assert val == pytest.approx(_X(W_F, 150.0), rel=1e-6)
    assert val < 0.9 * whole  # the resonance below 13 rad/s is excluded


def test_peaks_from_branch_drops_maxima_below_the_range_and_tracks_its_lowest_speed(branch):
    prob, fr, tab = branch
    all_pk = peaks_from_branch(fr, tab, "max_x", 0.0)
    assert any(pk.omega < W_F for pk in all_pk)
    pks = peaks_from_branch(fr, tab, "max_x", 0.0, omega_start=W_F)
    assert all(pk.omega >= W_F for pk in pks)
    start = [pk for pk in pks if pk.end]
    assert len(start) == 1 and start[0].omega == W_F
    assert start[0].value == pytest.approx(_X(W_F, 150.0), rel=1e-3)  # linear between two points


def test_reduced_nlp_with_a_limit_from_a_speed_equals_the_closed_form_optimum():
    """min over c of max F_total s.t. max_{W >= 13} |x| <= 30 mm, k fixed: the limit binds at
    13 rad/s, so c solves X(13; c) = 0.03 (above c* = 145.4, where F rises with c); with the
    limit over the whole range the optimum would be another c (the resonance peak binds)."""
    L = 0.03
    doc = _doc(limit_from={"x": W_F})
    doc["design"]["free"] = {"c": [10.0, 1000.0]}
    doc["design"]["limits"] = {"x": L, "y": 0.06}
    doc["params"]["k"] = K
    prob = DesignProblem(from_dict(doc))
    res = solve_reduced(prob, {"c": 300.0})
    c_L = brentq(lambda c: _X(W_F, c) - L, 146.0, 1000.0, xtol=1e-10)
    assert res.success, res.message
    assert res.design["c"] == pytest.approx(c_L, rel=2e-3)
    ver = res.verification
    assert ver.feasible and ver.max_displacement["x"] == pytest.approx(L, rel=2e-3)
    assert ver.max_total_force_N == pytest.approx(_closed_form_max(c_L), rel=2e-3)
    # the whole-range resonance of x is above the limit: it is the window that makes c_L feasible
    assert float(np.max(ver.table["max_x"])) > 1.02 * L
