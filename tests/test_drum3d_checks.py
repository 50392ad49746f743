"""3D drum checks: mode names, HB against time integration, mechanism drift warning, draw.

References are independent of the HB layer: time integration of the same symbolic
EOM with exact stick/slip events (wm_casadi.timesim), the Table 4.1 geometry for
the modes, and the run's own mean columns for the drift warning.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.cli import main
from wm_casadi.config import load_config
from wm_casadi.continuation import solve_fixed
from wm_casadi.eom import eom_report
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.models import build_model
from wm_casadi.run import run
from wm_casadi.timesim import TimeIntegrator, steady_state

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


# ------------------------------------------------------------------- modes
def _modes(report, key="springs"):
    return report["modes"][key]["modes"]


def test_eom_3d_gravity_off_names_axial_and_roll_zero_modes():
    _, m = build_model("3d", {}, {"damper": "viscous", "gravity": False})
    rep = eom_report(m)
    zero = sorted(z["name"] for z in rep["zero_stiffness_modes"])
    assert zero == ["axial", "roll"]
    rows = {r["name"]: r for r in _modes(rep)}
    # symmetric 45 degree layout: pitch = yaw and lateral = bounce (repeated pairs split per DOF)
    assert set(rows) == {"axial", "roll", "pitch", "yaw", "lateral", "bounce"}
    # closed forms (gravity off, springs only, rest directions at 45 degrees):
    # translation: 4 springs, k cos^2 45 each -> K = 2k; pitch/yaw: 4 k (Lr^2 sin^2 45) about the centre
    # (lever arm Lr along u1; the element points at the axis, so only its u3/u2 component acts)
    Mt, k, Lr = 46.0, 2000.0, 0.3
    J2 = 14.0 + 6.0 * 0.1 ** 2
    assert rows["lateral"]["omega_rad_s"] == pytest.approx(math.sqrt(2 * k / Mt), rel=1e-9)
    assert rows["bounce"]["omega_rad_s"] == pytest.approx(math.sqrt(2 * k / Mt), rel=1e-9)
    w_pitch = math.sqrt(4 * k * 0.5 * Lr ** 2 / J2)
    assert rows["pitch"]["omega_rad_s"] == pytest.approx(w_pitch, rel=1e-9)
    assert rows["yaw"]["omega_rad_s"] == pytest.approx(w_pitch, rel=1e-9)
    # each split mode is a pure DOF motion
    assert rows["pitch"]["shape"]["theta2"] == 1.0 and abs(rows["pitch"]["shape"]["theta3"]) < 1e-9
    assert rows["axial"]["shape"]["x"] == 1.0 and rows["roll"]["shape"]["theta1"] == 1.0


@pytest.mark.parametrize("damper", ["viscous", "jenkins"])
def test_eom_3d_gravity_on_every_mode_stiff_and_named(damper):
    _, m = build_model("3d", {}, {"damper": damper, "gravity": True})
    rep = eom_report(m)
    assert rep["zero_stiffness_modes"] == []
    for key in rep["modes"]:
        rows = _modes(rep, key)
        assert all(r["status"] == "stiff" for r in rows)
        # every motion dominates exactly one mode (first name of the "a+b" label)
        dominant = sorted(r["name"].split("+")[0] for r in rows)
        assert dominant == sorted(["axial", "lateral", "bounce", "roll", "pitch", "yaw"]), dominant
    rows = {r["name"].split("+")[0]: r for r in _modes(rep)}
    # the bounce mode is the vertical translation: K_zz = 2k + preload stiffness, nothing else moves
    assert rows["bounce"]["energy_share"]["z"] > 0.999
    # the preload's geometric stiffness couples axial with pitch and lateral with roll
    assert rows["axial"]["energy_share"]["theta2"] > 0.05
    assert rows["roll"]["energy_share"]["theta1"] > 0.5
    assert 15.0 < rows["roll"]["omega_rad_s"] < 16.5  # the lightly damped roll mode near 15.6 rad/s


def test_eom_2d_names_unchanged_and_degenerate_pair_split():
    _, m = build_model("2d", {}, {"damper": "viscous", "gravity": False})
    rep = eom_report(m)
    assert sorted(r["name"] for r in _modes(rep)) == ["theta", "x", "y"]
    assert [z["name"] for z in rep["zero_stiffness_modes"]] == ["theta"]


# --------------------------------------------------- HB vs time integration
def _amplitudes(q):
    return np.max(np.abs(q - q.mean(axis=1, keepdims=True)), axis=1)


def _hb_vs_ti(damper, params, H, N, speeds, n_periods, tol):
    _, m = build_model("3d", dict(e1=0.1, **params), {"damper": damper, "gravity": True})
    hb = HarmonicBalance(m, HBSettings(harmonics=H, points=N))
    ti = TimeIntegrator(m)
    x = hb.zero()
    worst = 0.0
    slipped = []
    for om in speeds:
        r = solve_fixed(hb, om, x)
        assert r.success, f"HB at {om} rad/s: {r.message}"
        x = r.x
        s = hb.sample(x, om, 1024)
        A_hb = _amplitudes(s["q"])
        ss = steady_state(m, om, x, hb=hb, tol=1e-9, n_periods=n_periods, min_periods=n_periods,
                          n_samples=1024, integrator=ti)
        A_ti = _amplitudes(ss.q)
        # per DOF, relative to its own amplitude, floored at 5 % of the largest of its unit group
        # (an axial amplitude 300 times smaller than the lateral one is measured against the lateral)
        floor = np.r_[np.full(3, A_hb[:3].max()), np.full(3, A_hb[3:].max())] * 0.05
        rel = np.abs(A_ti - A_hb) / np.maximum(A_hb, floor)
        worst = max(worst, float(rel.max()))
        assert rel.max() < tol, f"{damper} at {om} rad/s: HB/TI amplitude mismatch {rel}"
        if m.n_hyst:
            slipped.append(bool(np.max(np.abs(ss.f_h)) >= params["muN"] * (1 - 1e-9)))
    return worst, slipped


def test_hb_matches_time_integration_viscous_e1():
    # stable speeds (Hill): below resonance, between resonance and the roll mode, past the roll mode
    worst, _ = _hb_vs_ti("viscous", {}, H=3, N=32, speeds=(5.0, 12.0, 20.0), n_periods=40, tol=1e-3)
    assert worst > 0.0


def test_hb_matches_time_integration_jenkins_e1_slipping():
    # muN = 10 N makes the dampers slip above resonance (at Table 4.1's 50 N they stay stuck there,
    # which would only test the linear case); H = 5 resolves the stick-slip force
    worst, slipped = _hb_vs_ti("jenkins", {"muN": 10.0}, H=5, N=64, speeds=(35.0, 60.0, 120.0),
                               n_periods=60, tol=2e-3)
    assert all(slipped), "the Jenkins elements should slip at every speed of this check"


# ------------------------------------------------------ mechanism drift warning
def test_run_gravity_off_warns_mean_offset_beyond_clearance():
    # reduced speed range (9-12 rad/s at H = 1) instead of the full 1-150 rad/s branch: the
    # full gravity-off branch takes minutes; the axial mean passes the 0.06 m clearance near
    # 11.7 rad/s already (and reaches decimetres further up)
    cfg = load_config(CONFIGS / "3d_viscous.toml",
                      ["continuation.omega_min=9", "continuation.omega_max=12", "hb.harmonics=1",
                       "hb.points=32", "continuation.max_points=90"])
    res = run(cfg, progress=False)
    mean_x = np.abs(np.asarray(res.table["mean_x"]))
    assert mean_x.max() > cfg.output.clearance
    assert any(w.startswith("mean x reaches") and "clearance" in w for w in res.summary["warnings"])
    # the same range with gravity on is stiff: no drift warning
    cfg1 = load_config(CONFIGS / "3d_viscous.toml",
                       ["model.gravity=true", "continuation.omega_min=9", "continuation.omega_max=12",
                        "hb.harmonics=1", "hb.points=32"])
    res1 = run(cfg1, progress=False)
    assert not any("clearance" in w for w in res1.summary["warnings"])
    assert np.abs(np.asarray(res1.table["mean_x"])).max() < 0.01


# ------------------------------------------------------------------ draw
@pytest.mark.parametrize("config", ["3d_gasket.toml", "2d_viscous.toml"])
def test_draw_writes_png(tmp_path, config, capsys):
    rc = main(["draw", str(CONFIGS / config), "--out", str(tmp_path)])
    assert rc == 0
    png = tmp_path / "geometry.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000
    assert "geometry.png" in capsys.readouterr().out


def test_draw_bad_config_exit_2_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[model]\nkind = "3d"\n[params]\nk = -1.0\n')
    out = tmp_path / "out"
    assert main(["draw", str(bad), "--out", str(out)]) == 2
    assert "params.k" in capsys.readouterr().err
    assert not out.exists()
    assert main(["draw", str(CONFIGS / "duffing.toml"), "--out", str(out)]) == 2
    assert not out.exists()


def test_draw_geometry_matches_table():
    from wm_casadi.draw import draw_config

    cfg = load_config(CONFIGS / "3d_viscous.toml", ["params.theta_k=30"])
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        dr = draw_config(cfg, Path(d) / "g.png")
    kind, s, Q = dr.elements["E"]
    assert kind == "spring"
    # spring E: (+Lr, -R cos 30, +R sin 30) on the drum, radius R + L on the cabinet
    assert np.allclose(s, [0.3, -0.3 * math.cos(math.radians(30)), 0.3 * math.sin(math.radians(30))])
    assert np.allclose(Q[1:], s[1:] * (0.8 / 0.3)) and Q[0] == pytest.approx(0.3)
    assert dr.elements["A"][0] == "damper" and dr.elements["A"][1][2] < 0
