"""Time-domain verification: Hill's multipliers against shooting monodromy matrices, HB
steady states against time integration from the HB state and from rest, run-up ramps
against the steady-state curve, and the verify / runup CLI."""
import json

import numpy as np
import pytest

from wm_casadi import ContinuationSettings, HarmonicBalance, HBSettings, build_model, frequency_response
from wm_casadi.cli import main
from wm_casadi.continuation import solve_fixed
from wm_casadi.io import read_csv
from wm_casadi.postprocess import amplitude
from wm_casadi.runup import RunupSettings, simulate_runup
from wm_casadi.stability import HillStability
from wm_casadi.timesim import TimeIntegrator, initial_state_from_hb
from wm_casadi.verify import (VerifySettings, hb_solutions_at, match_multipliers, periodic_orbit,
                              verify_point, _state_scale)

DUFFING = dict(m=1.0, k=1.0, c=0.05, k3=0.1, F=0.18)
CONFIGS = __import__("pathlib").Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def duffing():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=7, points=64))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0))
    assert fr.success
    return fr


def test_duffing_hill_equals_monodromy_multipliers(duffing):
    fr = duffing
    hb = fr.hb
    integ = TimeIntegrator(hb.model)
    hill = HillStability(hb)
    checked = unstable = 0
    for om in (0.7, 1.2, 1.6):
        for x in hb_solutions_at(fr, om):
            h = hill.analyse(x, om)
            st = initial_state_from_hb(hb, x, om)
            amp = amplitude(hb.sample(x, om, n_fine=256)["q"])
            mono = periodic_orbit(integ, om, st, _state_scale(hb.model, integ, st, om, amp),
                                  VerifySettings(rtol=1e-11))
            assert mono.success, mono.message
            err = match_multipliers(h.multipliers, mono.multipliers)
            assert err < 1e-4, (om, err)
            # the unstable middle solution has one multiplier outside the unit circle, in both
            assert (np.max(np.abs(mono.multipliers)) > 1.0) == (not h.stable)
            checked += 1
            unstable += not h.stable
    assert checked == 5 and unstable == 1


def test_duffing_time_integration_leaves_the_unstable_solution_only(duffing):
    fr = duffing
    s = VerifySettings(max_periods=600, tol=1e-7, from_rest=False, shooting_iters=1)
    sols = hb_solutions_at(fr, 1.2)
    assert len(sols) == 3
    res = [verify_point(fr.hb, 1.2, x, settings=s) for x in sols]
    for r in res:
        if r.hill.stable:
            assert r.from_hb.success and r.from_hb.orbit_error < 1e-6
        else:
            assert r.from_hb.orbit_error > 0.1  # it went to one of the stable solutions


def test_drum_2d_gravity_stays_on_and_converges_to_hb():
    _, model = build_model("2d", {}, {"damper": "viscous", "gravity": True})
    hb = HarmonicBalance(model, HBSettings(harmonics=4, points=32))
    om = 12.0  # 115 rpm: a single solution on the branch, stable
    fr = frequency_response(hb, ContinuationSettings(omega_min=1.0, omega_max=20.0))
    assert len(hb_solutions_at(fr, om)) == 1
    x = solve_fixed(hb, om).x
    vp = verify_point(hb, om, x, settings=VerifySettings(max_periods=400, tol=1e-6))
    assert vp.hill.stable
    assert vp.from_hb.success and vp.from_hb.orbit_error < 1e-3
    assert vp.from_rest.success and vp.from_rest.orbit_error < 1e-3
    assert np.all(vp.from_rest.amplitude_error < 1e-3) and vp.from_rest.F_total_error < 1e-3
    assert vp.multiplier_error < 1e-4


def test_drum_parametric_instability_confirmed_by_monodromy():
    _, model = build_model("2d", {}, {"damper": "viscous", "gravity": True})
    hb = HarmonicBalance(model, HBSettings(harmonics=3, points=32))
    om = 27.0
    x = solve_fixed(hb, om).x
    h = HillStability(hb).analyse(x, om)
    integ = TimeIntegrator(model)
    st = initial_state_from_hb(hb, x, om)
    amp = amplitude(hb.sample(x, om, n_fine=256)["q"])
    mono = periodic_orbit(integ, om, st, _state_scale(model, integ, st, om, amp), VerifySettings())
    assert mono.success
    assert not h.stable and np.max(np.abs(mono.multipliers)) > 1.005
    assert match_multipliers(h.multipliers, mono.multipliers) < 1e-4


def test_slower_runup_approaches_steady_state_envelope():
    _, model = build_model("2d-linear", {"c": 100.0}, {"damper": "viscous", "gravity": False})
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    errs = []
    for seconds in (5.0, 20.0, 80.0):
        r = simulate_runup(hb, RunupSettings(4.0, 16.0, seconds))
        assert r.success, r.message
        env = r.envelope
        ref = []
        for om in env["omega"]:
            x = solve_fixed(hb, om).x
            ref.append(np.sqrt(np.sum(amplitude(hb.sample(x, om, n_fine=128)["F"]) ** 2)))
        ref = np.array(ref)
        errs.append(np.max(np.abs(env["F_total"] - ref)) / ref.max())
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.12 and errs[0] > 0.3


def test_cli_verify_and_runup_write_outputs(tmp_path):
    out = tmp_path / "v"
    rc = main(["verify", str(CONFIGS / "duffing.toml"), "--rpm", "7", "--out", str(out),
               "--set", "hb.harmonics=3", "--set", "hb.points=16", "--no-rest"])
    assert rc == 0
    doc = json.loads((out / "verify.json").read_text())
    assert len(doc["points"]) == 1 and doc["points"][0]["hill"]["stable"]
    assert doc["points"][0]["multiplier_max_abs_difference"] < 1e-4
    assert (out / "verify.png").stat().st_size > 0
    out2 = tmp_path / "r"
    rc = main(["runup", str(CONFIGS / "2d_linear_viscous.toml"), "--to-rpm", "300", "--seconds", "3",
               "--out", str(out2), "--set", "model.gravity=false", "--set", "continuation.omega_max=40"])
    assert rc == 0
    env = read_csv(out2 / "runup.csv")
    assert len(env["rpm"]) > 5 and np.all(np.diff(env["rpm"]) > 0)
    assert {"stable", "F_total"} <= set(read_csv(out2 / "runup_hb.csv"))
    assert (out2 / "runup.png").exists() and (out2 / "runup.json").exists()


def test_cli_verify_rejects_speed_outside_range(tmp_path, capsys):
    out = tmp_path / "bad"
    rc = main(["verify", str(CONFIGS / "duffing.toml"), "--rpm", "1e5", "--out", str(out)])
    assert rc == 2 and not out.exists()
    assert "wm-casadi: error: --rpm" in capsys.readouterr().err


def test_run_writes_stable_column_and_bifurcations(tmp_path):
    from wm_casadi.config import load_config
    from wm_casadi.run import run, write_run

    cfg = load_config(CONFIGS / "duffing.toml", ["hb.harmonics=3", "hb.points=16"])
    res = run(cfg, progress=False)
    write_run(res, tmp_path, plots=True)
    t = read_csv(tmp_path / "frf.csv")
    s = json.loads((tmp_path / "summary.json").read_text())
    assert set(np.unique(t["stable"])) == {0.0, 1.0}
    assert [b["kind"] for b in s["bifurcations"]] == ["fold", "fold"]
    for b, f in zip(s["bifurcations"], s["folds"]):
        assert b["omega"] == pytest.approx(f["omega"], abs=1e-3)
