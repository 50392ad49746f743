"""Through the stick/slip peak of a friction-damped drum with gravity at any H (issue 18, item 5).

The gravity-on thesis friction design (``configs/opt_2d_friction_gravity.toml`` with
muN = 116.4 N, kd = 194569 N/m) has 30 genuine folds between 14.19 and 16.34 rad/s (the
same list at H = 9 and 15, N = 256 and 1024, sampled and located transitions). Two legs of
a narrow loop there pass 0.011 apart (scaled) while the step is 0.08-0.2: before the
retrace check of the continuation a step converged on the other leg, the branch walked
back along itself and turned back below omega_min (H = 9: a gap 15.42-15.91 rad/s; H = 15:
the run ended at 15.42 rad/s). These tests fail on that code (H = 9, N = 256 on the range
below: "branch turned back below omega_min = 13.9 rad/s after reaching 15.419 rad/s").

H = 9 and 15 are followed over 13.9-16.8 rad/s, which holds all the folds and the peak
(below 13.9 and above 16.8 the branch is single valued), with the arc-length speed scale of
the whole 1-150 rad/s range so the steps are those of the full run; H = 3 over the whole
range. Peaks: H = 9 414.97 N, H = 15 415.32 N (N = 256; N = 1024: 414.85 / 415.17 N), H = 3
/ N = 64 457.06 N.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wm_casadi.config import load_config
from wm_casadi.continuation import frequency_response
from wm_casadi.hb import HarmonicBalance
from wm_casadi.postprocess import response_table

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "opt_2d_friction_gravity.toml"
# the transitions on the samples, as in the issue these tests come from (the config locates them)
THESIS = ["params.muN=116.4", "params.kd=194569", "hb.jenkins='sampled'"]
PEAK_RANGE = ["continuation.omega_min=13.9", "continuation.omega_max=16.8", "continuation.omega_scale=149"]

CASES = {
    3: ["hb.harmonics=3", "hb.points=64"],
    9: ["hb.harmonics=9", "hb.points=256"] + PEAK_RANGE,
    15: ["hb.harmonics=15", "hb.points=256"] + PEAK_RANGE,
}

_cache: dict = {}


def branch(H):
    if H not in _cache:
        cfg = load_config(CONFIG, THESIS + CASES[H])
        _, model = cfg.build()
        hb = HarmonicBalance(model, cfg.hb)
        fr = frequency_response(hb, cfg.continuation)
        _cache[H] = (cfg, fr, np.asarray(response_table(fr)["F_total"]))
    return _cache[H]


@pytest.mark.parametrize("H", [3, 9, 15])
def test_branch_passes_the_stick_slip_peak_without_gap(H):
    cfg, fr, F = branch(H)
    c = cfg.continuation
    assert fr.success, fr.message
    assert not fr.gaps, [(g.omega_from, g.omega_to, g.reason) for g in fr.gaps]
    assert fr.omega[0] == pytest.approx(c.omega_min) and fr.omega[-1] == pytest.approx(c.omega_max)
    assert np.all(fr.omega >= c.omega_min * (1 - 1e-9))  # never turned back below omega_min
    assert np.all(fr.residual < 1e-8)
    folds = np.array([f.omega for f in fr.folds])
    if H >= 9:
        # the converged fold list (30 folds from 14.19 to 16.34 rad/s at N = 1024 and with
        # located transitions); quantisation at N = 256 adds a few pairs
        assert 30 <= len(folds) <= 40, folds
        for w in (14.19, 14.73, 15.42, 14.88, 15.58, 16.34, 16.12):
            assert np.min(np.abs(folds - w)) < 0.02, (w, folds)
    else:
        assert np.min(np.abs(folds - 16.43)) < 0.02, folds  # H = 3: its peak's fold


def test_peak_converges_in_H():
    peaks = {H: branch(H)[2].max() for H in (3, 9, 15)}
    where = {H: branch(H)[1].omega[np.argmax(branch(H)[2])] for H in (9, 15)}
    assert peaks[15] == pytest.approx(peaks[9], rel=5e-3), peaks
    assert where[15] == pytest.approx(where[9], abs=0.05), where
    # H = 3 is not converged here (one harmonic too few at the stick/slip peak) but close
    assert 400.0 < peaks[9] < 430.0 and peaks[9] < peaks[3] < 1.15 * peaks[9], peaks


def test_branch_passes_a_corner_that_turns_it_by_more_than_90_degrees():
    """muN = 122 N, kd = 2e5 N/m, H = 5 / N = 128 with located transitions: at 14.387 rad/s,
    inside the loops of the stick/slip peak, a switch turns the branch by 122 degrees within
    1e-6 of (scaled) arc. The continuation crept up to the corner in halving steps; the kink
    step there skipped the one-sided direction onward as the way back, and a point that then
    landed just past the corner had its tangent oriented backwards by the secant. Every
    prediction from it left the branch; the corrector stalled at a nonzero residual minimum
    ("Levenberg-Marquardt too slow", residual 1.5e-9 to 1.7e-9 against tol = 1e-9) down to step_min,
    and on this range the branch ended there (the full range restarted at 17.2 rad/s, a gap).
    The range holds the loops (14.36-15.29 rad/s), with the speed scale of the full run."""
    cfg = load_config(CONFIG, ["params.muN=122", "params.kd=200000", "params.k=6000", "hb.harmonics=5",
                               "hb.points=128", "hb.jenkins=located", "continuation.omega_min=14.0",
                               "continuation.omega_max=15.5", "continuation.omega_scale=149"])
    _, model = cfg.build()
    fr = frequency_response(HarmonicBalance(model, cfg.hb), cfg.continuation)
    c = cfg.continuation
    assert fr.success, fr.message
    assert not fr.gaps, [(g.omega_from, g.omega_to, g.reason) for g in fr.gaps]
    assert fr.omega[0] == pytest.approx(c.omega_min) and fr.omega[-1] == pytest.approx(c.omega_max)
    assert np.all(fr.residual <= c.tol)
