"""Nonlinear modes by the EPMC (issue 15): closed forms, an independent solver, linear modal values."""
import math

import numpy as np
import pytest
from scipy.optimize import fsolve, minimize_scalar

from wm_casadi.config import from_dict, load_config
from wm_casadi.eom import eom_report
from wm_casadi.hb import HBSettings
from wm_casadi.jenkins import jenkins_energy_per_cycle, jenkins_first_harmonic
from wm_casadi.modes import (ModeSettings, damping_peak, linear_epmc, nonlinear_modes, predict_peak,
                             state_space_damping)


def _oscillator(**params):
    doc = {"model": {"kind": "oscillator"}, "params": params}
    return from_dict(doc).build()[1]


# ------------------------------------------------------------------------------------ Duffing
def test_duffing_backbone_h1_closed_form():
    m, c, k, k3 = 2.0, 0.1, 3.0, 0.7
    model = _oscillator(m=m, c=c, k=k, k3=k3, F=1.0)
    nm = nonlinear_modes(model, HBSettings(harmonics=1, points=16),
                         settings=ModeSettings(amplitude_min=0.01, amplitude_max=3.0, tol=1e-12))
    b = nm.backbones[0]
    assert b.success and len(b) > 20
    a = b.amplitude_h1
    w2 = k / m + 0.75 * k3 * a ** 2 / m
    assert np.max(np.abs(b.omega ** 2 - w2)) < 1e-8
    # H = 1: the amplitude max|q - mean| is the first-harmonic amplitude
    assert np.max(np.abs(b.amplitude - a) / a) < 1e-6
    # the viscous term c qdot is balanced by 2 D omega m qdot: D = c / (2 m omega)
    assert np.max(np.abs(b.damping - c / (2 * m * b.omega))) < 1e-9
    # energy per cycle of a viscous damper: pi c omega a^2
    assert np.max(np.abs(b.energy - math.pi * c * b.omega * a ** 2) / b.energy) < 1e-8


def _duffing_epmc_numpy(a, m, c, k, k3, H, N, guess):
    """Independent fixed-amplitude EPMC solve: numpy AFT + scipy's fsolve (finite-difference Jacobian).

    Unknowns: all coefficients but s1, c1 of q (s1 = 0, c1 = a), omega, D.
    """
    tau = 2 * np.pi * np.arange(N) / N
    hs = np.arange(1, H + 1)
    S, C = np.sin(np.outer(hs, tau)), np.cos(np.outer(hs, tau))

    def unpack(z):
        x0, om, D = z[0], z[-2], z[-1]
        s = np.concatenate([[0.0], z[1:H]])
        cc = np.concatenate([[a], z[H:2 * H - 1]])
        return x0, s, cc, om, D

    def res(z):
        x0, s, cc, om, D = unpack(z)
        q = x0 + s @ S + cc @ C
        qp = (hs * s) @ C - (hs * cc) @ S
        qpp = -(hs ** 2 * s) @ S - (hs ** 2 * cc) @ C
        r = -m * om ** 2 * qpp - (c - 2 * D * om * m) * om * qp - k * q - k3 * q ** 3
        R0 = r.mean()
        Rs = 2 * (S @ r) / N
        Rc = 2 * (C @ r) / N
        return np.concatenate([[R0], Rs, Rc])

    z = fsolve(res, guess, xtol=1e-13, full_output=True)[0]
    # fsolve may report "no further improvement" at round-off: judge by the residual itself
    assert np.max(np.abs(res(z))) < 1e-12
    return unpack(z)


def test_duffing_h7_matches_independent_newton():
    m, c, k, k3 = 1.0, 0.05, 1.0, 0.5
    H, N = 7, 64
    model = _oscillator(m=m, c=c, k=k, k3=k3, F=1.0)
    nm = nonlinear_modes(model, HBSettings(harmonics=H, points=N),
                         settings=ModeSettings(amplitude_min=0.01, amplitude_max=2.0, points=20))
    b = nm.backbones[0]
    hb = nm.epmc.hb
    assert b.success
    for i in (len(b) // 2, len(b) - 1):
        a = b.amplitude_h1[i]
        w = math.sqrt(k + 0.75 * k3 * a * a)
        guess = np.zeros(2 * H + 1)
        guess[-2], guess[-1] = w, c / (2 * w)
        x0, s, cc, om, D = _duffing_epmc_numpy(a, m, c, k, k3, H, N, guess)
        Xm = hb.coefficient_matrix(b.x[i])
        assert abs(om - b.omega[i]) < 1e-8 * om
        assert abs(D - b.damping[i]) < 1e-8
        assert np.max(np.abs(Xm[0, 1::2] - s)) < 1e-8 * a and np.max(np.abs(Xm[0, 2::2] - cc)) < 1e-8 * a
    # the large-amplitude solution carries a real third harmonic (H = 1 would be wrong there)
    assert b.x[-1][hb.index(0, "c3")] != 0.0
    assert abs(hb.coefficient_matrix(b.x[-1])[0, 6]) > 1e-3 * b.amplitude_h1[-1]


# ------------------------------------------------------------------------------------ Jenkins
M_J, K_J, KD_J, MU_J = 1.0, 1.0, 2.0, 0.1     # slip amplitude muN/kd = 0.05


def _jenkins_closed(A):
    """omega, D of the H = 1 describing function: first-harmonic stiffness and dissipated energy."""
    a1, _ = jenkins_first_harmonic(A, KD_J, MU_J)
    w2 = (K_J * A + a1) / (M_J * A)
    D = jenkins_energy_per_cycle(A, KD_J, MU_J) / (2 * math.pi * M_J * w2 * A * A)
    return math.sqrt(w2), D


def _jenkins_sampled(A, N):
    """omega, D from the exact piecewise force of s = A cos(tau) at N uniform samples, trapezoidal projection.

    The AFT's march is exact at the samples (the extremes of s are at tau = 0 and pi, samples for
    even N), so this is what the HB must give to round-off; only the quadrature of the kinked force
    differs from the continuous closed form (by O(1/N^2)).
    """
    tau = 2 * np.pi * np.arange(N) / N
    if A <= MU_J / KD_J:
        f = KD_J * A * np.cos(tau)
    else:
        beta = math.acos(1 - 2 * MU_J / (KD_J * A))
        f = np.where(tau <= beta, MU_J - KD_J * A * (1 - np.cos(tau)), -MU_J)
        f = np.where(tau > math.pi, np.where(tau <= math.pi + beta, -MU_J + KD_J * A * (1 + np.cos(tau)), MU_J), f)
    a1 = 2 * np.mean(f * np.cos(tau))
    b1 = 2 * np.mean(f * np.sin(tau))
    w2 = (K_J * A + a1) / (M_J * A)
    return math.sqrt(w2), -b1 / (2 * M_J * w2 * A)


def _jenkins_modes(N, **kw):
    model = _oscillator(m=M_J, c=0.0, k=K_J, kd=KD_J, muN=MU_J, F=1.0)
    s = ModeSettings(amplitude_min=0.005, amplitude_max=2.0, **kw)
    nm = nonlinear_modes(model, HBSettings(harmonics=1, points=N), settings=s)
    return nm, nm.backbones[0]


def test_jenkins_h1_sample_exact():
    _, b = _jenkins_modes(64)
    assert b.success
    stuck = b.amplitude_h1 <= MU_J / KD_J
    assert stuck.any() and (~stuck).sum() > 20
    for a, om, D in zip(b.amplitude_h1, b.omega, b.damping):
        w_ref, D_ref = _jenkins_sampled(a, 64)
        assert abs(om - w_ref) < 1e-9 * w_ref
        assert abs(D - D_ref) < 1e-9
    # stuck: the element is a spring kd, no damping
    assert np.max(np.abs(b.omega[stuck] - math.sqrt((K_J + KD_J) / M_J))) < 1e-10
    assert np.max(np.abs(b.damping[stuck])) < 1e-12


def test_jenkins_h1_closed_forms_and_damping_peak():
    # the continuous closed forms need the AFT's quadrature error O(1/N^2) below 1e-6
    nm, b = _jenkins_modes(2048, points=25)
    assert b.success
    for a, om, D in zip(b.amplitude_h1, b.omega, b.damping):
        w_ref, D_ref = _jenkins_closed(a)
        assert abs(om - w_ref) < 1e-6 * w_ref
        assert abs(D - D_ref) < 1e-6
        assert abs(b.energy[list(b.amplitude_h1).index(a)] - jenkins_energy_per_cycle(a, KD_J, MU_J)) \
            < 1e-5 * max(jenkins_energy_per_cycle(a, KD_J, MU_J), 1e-3)
    # damping peak: where the closed form puts it
    ref = minimize_scalar(lambda A: -_jenkins_closed(A)[1], bounds=(MU_J / KD_J, 1.0), method="bounded",
                          options={"xatol": 1e-10})
    pk = damping_peak(nm.epmc, b)
    assert abs(pk["amplitude_h1"] - ref.x) < 1e-3 * ref.x
    assert abs(pk["damping_ratio"] - (-ref.fun)) < 1e-6


# ------------------------------------------------------------------------------------ linear drum
def test_linear_2d_classical_damping_equals_modal_values():
    # gravity off: DOFs x, y decoupled, C and K diagonal (classical damping); angles split the frequencies
    cfg = load_config("configs/2d_linear_viscous.toml",
                      ["model.gravity=false", "params.theta_k=40.0", "params.theta_c=50.0"])
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, settings=ModeSettings(amplitude_min=1e-5, amplitude_max=1e-3, points=4))
    rep = eom_report(model)
    w_eom = sorted(r["omega_rad_s"] for r in rep["modes"]["springs"]["modes"])
    lin = nm.epmc.lin
    wn, zeta = state_space_damping(lin.M, lin.C, lin.K)
    assert len(nm.backbones) == 2
    for b, w, wz, z in zip(sorted(nm.backbones, key=lambda b: b.omega[0]), w_eom, wn, zeta):
        assert np.max(np.abs(b.omega - w)) < 1e-6 * w
        assert abs(wz - w) < 1e-9 * w
        assert np.max(np.abs(b.damping - z)) < 1e-6


def test_linear_2d_nonclassical_damping():
    # gravity on couples x with theta; the dampers do not damp theta: non-classical damping.
    cfg = load_config("configs/2d_linear_viscous.toml")
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, settings=ModeSettings(amplitude_min=1e-5, amplitude_max=1e-3, points=4))
    lin = nm.epmc.lin
    wn, zeta = state_space_damping(lin.M, lin.C, lin.K)
    rep = eom_report(model)
    w_eom = [r["omega_rad_s"] for r in rep["modes"]["springs"]["modes"]]
    assert len(nm.backbones) == 3
    for b, w in zip(nm.backbones, w_eom):
        om, D, _ = linear_epmc(lin.M, lin.C, lin.K, w)
        assert np.max(np.abs(b.omega - om)) < 1e-6 * om
        assert np.max(np.abs(b.damping - D)) < 1e-6
    # the y mode is uncoupled (classical): EPMC = eom's frequency = state-space damping ratio
    by = next(b for b in nm.backbones if b.mode.name == "y")
    assert abs(by.omega[0] - w_eom[1]) < 1e-6 * w_eom[1]
    assert abs(by.damping[0] - zeta[1]) < 1e-6
    # the coupled modes: EPMC's D differs from the state-space ratio by the damping coupling (documented)
    bx = nm.backbones[0]
    assert 1e-4 < abs(bx.damping[0] - zeta[0]) < 5e-3


def test_friction_2d_small_amplitude_is_the_stuck_linear_mode():
    cfg = load_config("configs/2d_friction.toml")
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, settings=ModeSettings(amplitude_min=1e-5, amplitude_max=0.06, points=30))
    rep = eom_report(model)
    w_stuck = [r["omega_rad_s"] for r in rep["modes"]["jenkins_stuck"]["modes"]]
    assert [b.mode.motion for b in nm.backbones] == ["lateral", "bounce", "rocking"]
    for b, w in zip(nm.backbones, w_stuck):
        assert b.success
        assert abs(b.omega[0] - w) < 1e-6 * w
        assert abs(b.damping[0]) < 1e-9
    # the friction dampers slip within the clearance in the translational modes: damping appears,
    # the frequency drops toward the springs-only value
    for b in nm.backbones[:2]:
        assert b.damping[-1] > 0.01 and b.omega[-1] < 0.97 * b.omega[0]


# ------------------------------------------------------------------------------------ peak prediction
def _frf_peak(cfg, column):
    from wm_casadi.run import run

    r = run(cfg, progress=False, stability=False)
    assert r.success
    i = int(np.argmax(r.table[column]))
    return r.table[column][i], r.table["omega"][i]


def test_peak_prediction_jenkins_oscillator_within_2_percent():
    # one DOF: single-nonlinear-mode theory only neglects the higher harmonics' share of the forcing
    cfg = load_config("configs/jenkins_oscillator.toml", ["continuation.omega_min=0.6", "continuation.omega_max=1.6"])
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, settings=ModeSettings(amplitude_min=0.05, amplitude_max=20.0, points=40))
    pk = predict_peak(nm.epmc, nm.backbones[0])
    a_frf, w_frf = _frf_peak(cfg, "amp_q")
    assert pk["within_range"]
    assert abs(pk["amplitude"] - a_frf) < 0.02 * a_frf          # measured: 0.06 %
    assert abs(pk["omega"] - w_frf) < 0.02 * w_frf


def test_peak_prediction_linear_drum_uncoupled_modes():
    # gravity-free small-angle drum, classical damping: x and y are independent oscillators under the
    # rotating unbalance, so the single-mode prediction of each is the exact FRF peak
    cfg = load_config("configs/2d_linear_viscous.toml",
                      ["model.gravity=false", "params.theta_k=40.0", "params.theta_c=50.0",
                       "continuation.omega_min=4.0", "continuation.omega_max=16.0"])
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, settings=ModeSettings(amplitude_min=1e-3, amplitude_max=0.2, points=40))
    for b in nm.backbones:
        d = model.dofs[b.mode.modal_dof]
        pk = predict_peak(nm.epmc, b)
        a_frf, w_frf = _frf_peak(cfg, f"amp_{d}")
        assert pk["within_range"]
        # the continuation's points resolve the FRF peak to its step; the prediction is continuous
        assert abs(pk["amplitude"] - a_frf) < 2e-3 * a_frf
        assert abs(pk["omega"] - w_frf) < 1e-2 * w_frf


def test_peak_prediction_friction_drum_documented_difference():
    """2D friction drum (configs/2d_friction.toml) near its first resonance: NOT within 2 %.

    The rotating unbalance excites the lateral (x+theta, 13.0 rad/s stuck) and the bounce (y,
    13.7 rad/s) modes at once, 5 % apart, and both slip the same two dampers: the forced
    response is a two-mode motion, which single-nonlinear-mode theory does not describe.
    Measured (H = 3, N = 128): bounce predicted 0.0690 m at 12.12 rad/s vs FRF 0.0779 m at
    11.53 rad/s (-11 %, speed +5 %); lateral 0.0673 m at 11.44 rad/s vs FRF 0.0465 m at
    11.98 rad/s (+45 %, speed -4.5 %).
    The lateral FRF peak is lower than the lateral mode predicts because the bounce motion
    slips the dampers too (more dissipation), the bounce peak higher because the lateral
    motion's share of the slip is not counted against the bounce mode's forcing.
    """
    cfg = load_config("configs/2d_friction.toml", ["continuation.omega_min=6.0", "continuation.omega_max=20.0",
                                                   'output.stability="off"'])
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, ["bounce", "lateral"],
                         ModeSettings(amplitude_max=0.3, points=60))
    from wm_casadi.run import run

    r = run(cfg, progress=False, stability=False)
    tb = r.table
    near = tb["omega"] < 14.0                                     # the first resonance, not the rocking one
    res = {}
    for b in nm.backbones:
        d = model.dofs[b.mode.modal_dof]
        pk = predict_peak(nm.epmc, b)
        i = int(np.argmax(np.where(near, tb[f"amp_{d}"], 0.0)))
        res[b.mode.motion] = (pk["amplitude"] / tb[f"amp_{d}"][i] - 1.0, pk["omega"] / tb["omega"][i] - 1.0)
    assert -0.15 < res["bounce"][0] < -0.07 and abs(res["bounce"][1]) < 0.08
    assert 0.35 < res["lateral"][0] < 0.55 and abs(res["lateral"][1]) < 0.08


# ------------------------------------------------------------------------------------ integration
def test_run_backbone_overlay_and_damping_quantity(tmp_path):
    from wm_casadi.io import read_csv
    from wm_casadi.run import run, write_run

    cfg = load_config("configs/2d_linear_viscous.toml",
                      ["model.gravity=false", "params.theta_k=40.0", "params.theta_c=50.0",
                       "continuation.omega_min=4.0", "continuation.omega_max=16.0", "output.backbone=true",
                       "output.damping_amplitude=0.01", 'output.damping_mode="lateral"'])
    r = run(cfg, progress=False, stability=False)
    s = r.summary
    assert [m["motion"] for m in s["nonlinear_modes"]] == ["bounce", "lateral"]
    for m in s["nonlinear_modes"]:
        assert m["predicted_peak"]["within_range"]
        assert abs(m["difference"]["amplitude_rel"]) < 2e-3
    md = s["modal_damping"]
    # linear model: the damping ratio at any amplitude is the linear one
    lat = next(b for b in r.extra["modes"].backbones if b.mode.motion == "lateral")
    assert md["motion"] == "lateral" and md["success"] and abs(md["damping_ratio"] - lat.mode.D) < 1e-9
    paths = {p.name for p in write_run(r, tmp_path)}
    assert {"backbone.csv", "backbone.png", "frf.csv", "summary.json"} <= paths
    t = read_csv(tmp_path / "backbone.csv")
    assert set(t["motion"]) == {"bounce", "lateral"} and np.all(np.isfinite(t["damping_ratio"]))


def test_sweep_case_reports_damping_ratio():
    from wm_casadi.sweep import harmonic_balance_for, run_case

    cfg = load_config("configs/2d_friction.toml",
                      ["hb.harmonics=1", "hb.points=32", "continuation.omega_min=8.0", "continuation.omega_max=10.0",
                       "output.damping_amplitude=0.02", 'output.damping_mode="bounce"'])
    _, model = cfg.build()
    hb, _ = harmonic_balance_for(cfg, model)
    rows = {}
    for mu in (20.0, 100.0):
        rows[mu] = run_case(cfg, hb, model.with_params(muN=mu))
    # muN = 100 N: the dampers stick at 20 mm (kd * 0.02 sin 45 = 57 N < muN): no damping
    assert abs(rows[100.0]["damping_ratio"]) < 1e-9
    # muN = 20 N: they slip; equal to the modes command's value
    nm = nonlinear_modes(model, cfg.hb, ["bounce"], ModeSettings(amplitude_min=2e-4, amplitude_max=0.021),
                         p=model.with_params(muN=20.0))
    assert rows[20.0]["damping_ratio"] > 0.05
    assert abs(rows[20.0]["damping_ratio"] - nm.backbones[0].damping_at(0.02)) < 2e-3


def test_cli_modes(tmp_path):
    from wm_casadi.cli import main
    from wm_casadi.io import read_csv

    out = tmp_path / "m"
    assert main(["modes", "configs/2d_friction.toml", "--mode", "bounce", "--mode", "1",
                 "--amplitudes", "0.001", "0.05", "--out", str(out)]) == 0
    t = read_csv(out / "modes.csv")
    assert list(dict.fromkeys(t["motion"])) == ["bounce", "lateral"]
    assert (out / "modes.png").exists() and (out / "modes.json").exists()
    for k in ("amplitude", "omega", "rpm", "damping_ratio", "energy_per_cycle", "harmonic_1", "harmonic_3"):
        assert k in t
    assert main(["modes", "configs/2d_friction.toml", "--mode", "nope", "--out", str(out)]) == 2
    assert main(["modes", "configs/2d_friction_thesis.toml", "--mode", "theta", "--out", str(out)]) == 2
    # a bad damping mode in a run fails before the continuation and writes nothing
    bad = tmp_path / "bad"
    assert main(["run", "configs/2d_friction.toml", "--set", "output.damping_amplitude=0.02",
                 "--set", "output.damping_mode=nope", "--out", str(bad)]) == 2
    assert not bad.exists()


def test_study_grid_metric_damping_ratio(tmp_path):
    from wm_casadi.study import load_study, run_study, write_study

    from pathlib import Path

    cfg = Path("configs/2d_friction.toml").resolve()
    f = tmp_path / "s.toml"
    f.write_text(f'''[study]
title = "bounce damping at 20 mm"
base = "{cfg}"
stability = false
set = ["hb.harmonics=1", "hb.points=32", "continuation.omega_min=8.0", "continuation.omega_max=10.0",
       "output.damping_amplitude=0.02", 'output.damping_mode="bounce"']

[grid]
param = "params.muN"
values = [20.0, 100.0]
metric = "damping_ratio"
''')
    st = load_study(f)
    summary = write_study(st, tmp_path / "out", run_study(st, workers=1, progress=False))
    col = summary["grid"]["table"]["base damping_ratio"]
    assert col[0] > 0.05 and abs(col[1]) < 1e-9
    assert all(c["modal_damping"]["motion"] == "bounce" for c in summary["cases"])


def test_backbone_followed_past_a_fold_in_amplitude():
    # the 2D rocking mode turns back in amplitude near 0.295 rad (its mean bounce offset grows)
    cfg = load_config("configs/2d_friction.toml")
    _, model = cfg.build()
    nm = nonlinear_modes(model, cfg.hb, ["rocking"], ModeSettings(amplitude_min=0.05, amplitude_max=0.6, points=20))
    b = nm.backbones[0]
    k = int(np.argmax(b.amplitude_h1))
    assert 0.28 < b.amplitude_h1[k] < 0.31 and k < len(b) - 3
    assert "fold" in b.message
    # past the fold: smaller amplitude, lower frequency, larger mean offset; still EPMC solutions
    assert b.amplitude_h1[-1] < b.amplitude_h1[k] and b.omega[-1] < b.omega[k] - 0.3
    assert np.max(b.residual) < 1e-6
    # the single-valued part is what damping_at interpolates
    assert math.isnan(b.damping_at(0.35)) and abs(b.omega_at(0.1) - np.interp(0.1, b.amplitude[:k], b.omega[:k])) < 1e-3
