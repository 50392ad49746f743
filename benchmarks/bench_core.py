"""Benchmark of the harmonic-balance core (issue 2): AD-HB vs FD-HB vs time integration.

One full frequency response of the Duffing oscillator (configs/duffing.toml, H = 1, 7)
and of the Jenkins oscillator (configs/jenkins_oscillator.toml, H = 1, 5, 11; N = 256),
solved three ways:

AD-HB
    ``frequency_response(hb, settings)``: pseudo-arc-length continuation, Newton on
    the bordered system with CasADi AD Jacobians.
(a) FD-HB
    The same HB equations solved by ``scipy.optimize.root`` (MINPACK ``hybr``:
    finite-difference Jacobian plus Broyden updates; no Jacobian supplied) along
    the same branch: for every consecutive pair of AD points (y_k, y_k+1) the same
    pseudo-arc-length bordered system R(y) = 0, t_k . (y - y_k) = ds with
    ds = t_k . (y_k+1 - y_k) is solved from the same tangent predictor y_k + ds t_k.
    t_k is the AD-HB tangent at y_k, recomputed outside the timing, which favours
    (a). Only residual evaluations (CasADi ``hb.f_residual``) are used.
(b) time integration to steady state (``wm_casadi.timesim.steady_state``, from
    rest) at a subset of speeds on the unique (fold-free) parts of the branch,
    tolerance 1e-6 on the scaled period-to-period change and on the
    extrapolated remaining error, integrator rtol 1e-9; the per-point cost is
    extrapolated to the branch's point count.

Plus a profile of AD-HB (CasADi Jacobian evaluation vs numpy linear algebra vs the
rest: Python and numpy array assembly), HB build times, and the cost of one
Jacobian of the Jenkins H = 11, N = 256 equations with an SX graph, an MX graph
and (``--jit``) a JIT-compiled SX graph.

Run: ``python benchmarks/bench_core.py [--jit] [--markdown BENCHMARKS.md]``.
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import root

import wm_casadi.continuation as cont
from wm_casadi.config import load_config
from wm_casadi.continuation import frequency_response, solve_fixed
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.timesim import TimeIntegrator, steady_state

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Core: harmonic balance vs finite differences vs time integration"

CASES = [  # (label, config, H, N or None for the config's)
    ("Duffing H=1", "configs/duffing.toml", 1, None),
    ("Duffing H=7", "configs/duffing.toml", 7, None),
    ("Jenkins H=1", "configs/jenkins_oscillator.toml", 1, 256),
    ("Jenkins H=5", "configs/jenkins_oscillator.toml", 5, 256),
    ("Jenkins H=11", "configs/jenkins_oscillator.toml", 11, 256),
]
TI_TOL = 1e-6      # steady_state tol (scaled period-to-period change and remaining-error estimate)
TI_RTOL = 1e-9     # integrator relative tolerance
TI_SPEEDS = 12     # speeds per model for the time integration
TI_SAMPLES = 1024  # phase samples of the compared period
FD_XTOL = 1e-11    # hybr relative step tolerance (gives |R| comparable to the AD tol 1e-9)


class BufferedResidual:
    """R(x, Omega) into a preallocated array (the zero-copy call AD-HB's Jacobian also uses)."""

    def __init__(self, hb: HarmonicBalance, p):
        self.buf, self.trigger = hb.f_residual.buffer()
        self.args = [np.zeros(hb.n_x), np.zeros(1), np.array(p, float)]
        self.out = np.zeros(hb.n_x)
        for i, a in enumerate(self.args):
            self.buf.set_arg(i, memoryview(a))
        self.buf.set_res(0, memoryview(self.out))

    def __call__(self, x, omega):
        self.args[0][:] = x
        self.args[1][0] = omega
        self.trigger()
        return self.out.copy()


def per_call(f, n_min=20, t_min=0.2):
    """Mean seconds per call of f() (at least n_min calls and t_min seconds)."""
    f()
    n, t0 = 0, time.perf_counter()
    while n < n_min or time.perf_counter() - t0 < t_min:
        f()
        n += 1
    return (time.perf_counter() - t0) / n


def build(case):
    label, cfg_path, H, N = case
    ov = [f"hb.harmonics={H}"] + ([f"hb.points={N}"] if N else [])
    cfg = load_config(ROOT / cfg_path, ov)
    _, model = cfg.build()
    t0 = time.perf_counter()
    hb = HarmonicBalance(model, cfg.hb)
    return cfg, model, hb, time.perf_counter() - t0


# --------------------------------------------------------------------------- AD-HB
def run_ad(hb, settings, repeats):
    best = None
    for _ in range(repeats):
        fr = frequency_response(hb, settings)
        if best is None or fr.wall_time < best.wall_time:
            best = fr
    return best


def profile_ad(hb, settings):
    """Re-run AD-HB with timers around the Jacobian and the linear solves.

    Returns fractions of the (timed) wall time: casadi, linalg, rest.
    """
    acc = {"jac": 0.0, "lin": 0.0}
    jac0, solve0, svd0 = hb.jacobian, cont._solve, np.linalg.svd

    def jac(*a):
        t = time.perf_counter()
        out = jac0(*a)
        acc["jac"] += time.perf_counter() - t
        return out

    def solve(*a):
        t = time.perf_counter()
        out = solve0(*a)
        acc["lin"] += time.perf_counter() - t
        return out

    def svd(*a, **k):
        t = time.perf_counter()
        out = svd0(*a, **k)
        acc["lin"] += time.perf_counter() - t
        return out

    hb.jacobian, cont._solve, np.linalg.svd = jac, solve, svd
    try:
        fr = frequency_response(hb, settings)
    finally:
        del hb.jacobian
        cont._solve, np.linalg.svd = solve0, svd0
    T = fr.wall_time
    return {"casadi": acc["jac"] / T, "linalg": acc["lin"] / T, "rest": 1.0 - (acc["jac"] + acc["lin"]) / T}


# --------------------------------------------------------------------------- FD-HB
def ad_tangents(hb, fr, oscale):
    """Unit tangents at the AD points, exactly as frequency_response computes them."""
    n = hb.n_x
    Y = np.column_stack([fr.x, fr.omega / oscale])
    T = np.zeros_like(Y)
    for k, y in enumerate(Y):
        prev = np.append(np.zeros(n), 1.0) if k == 0 else Y[k] - Y[k - 1]
        prev = prev / np.linalg.norm(prev)
        R, Jx, Jo = hb.jacobian(y[:-1], y[-1] * oscale, fr.p)
        A = np.vstack([np.hstack([Jx, oscale * Jo[:, None]]), prev[None, :]])
        b = np.zeros(n + 1)
        b[-1] = 1.0
        t = cont._solve(A, b)
        T[k] = t / np.linalg.norm(t)
    return Y, T


def run_fd(hb, fr, oscale, resfun, Y, Tg):
    """Solve the AD branch's bordered systems with scipy root (hybr, FD Jacobians).

    MINPACK's forward-difference step is relative, sqrt(eps) |u_j|: on the raw unknowns
    the near-zero coefficients of the higher harmonics get steps of ~1e-20 and noise
    columns (hybr then fails at every point of Jenkins H = 11). The unknowns are
    therefore shifted, u = 1 + (y - y_k) (u = 1 + y at the first point), which makes the step an absolute ~1.5e-8 in
    the O(1)-scaled unknowns; the shift changes nothing else.

    Returns dict: time, evaluations, failures, max |y_fd - y_ad|, max |R|.
    """
    count = [0]

    def R(x, w):
        count[0] += 1
        return resfun(x, w * oscale)

    t0 = time.perf_counter()
    sols = [None] * len(Y)
    fails = 0
    w0 = Y[0, -1]
    s0 = root(lambda u: R(u - 1.0, w0), np.ones(hb.n_x) + hb.zero(), method="hybr",
              options={"xtol": FD_XTOL})  # the linear start, shifted
    fails += not s0.success
    sols[0] = np.append(s0.x - 1.0, w0)
    for k in range(len(Y) - 1):
        yk, tk = Y[k], Tg[k]
        ds = float(tk @ (Y[k + 1] - yk))

        def G(u, yk=yk, tk=tk, ds=ds):
            z = u - 1.0 + yk
            return np.append(R(z[:-1], z[-1]), tk @ (u - 1.0) - ds)

        s = root(G, 1.0 + ds * tk, method="hybr", options={"xtol": FD_XTOL})
        fails += not s.success
        sols[k + 1] = s.x - 1.0 + yk
    elapsed = time.perf_counter() - t0
    S = np.array(sols)
    n_eval = count[0]
    dev = float(np.max(np.abs(S - Y)))
    rmax = max(float(np.linalg.norm(resfun(z[:-1], z[-1] * oscale))) for z in S)
    return {"time": elapsed, "evals": n_eval, "fails": fails, "dev": dev, "rmax": rmax}


class FDJacobian:
    """Drop-in for ``hb.jacobian``: (R, dR/dX, dR/dOmega) by forward differences of the residual.

    n_x + 2 residual calls per Jacobian, absolute step sqrt(eps) max(1, |v|).
    """

    def __init__(self, hb, resfun):
        self.res, self.n = resfun, hb.n_x
        self.h = math.sqrt(np.finfo(float).eps)
        self.calls = 0

    def __call__(self, x, omega, p=None):
        n, h = self.n, self.h
        R0 = self.res(x, omega)
        Jx = np.empty((n, n))
        for j in range(n):
            xj = np.array(x, float)
            hj = h * max(1.0, abs(xj[j]))
            xj[j] += hj
            Jx[:, j] = (self.res(xj, omega) - R0) / hj
        ho = h * max(1.0, abs(omega))
        Jo = (self.res(x, omega + ho) - R0) / ho
        self.calls += n + 2
        return R0, Jx, Jo


def run_fd_continuation(hb, settings, resfun, fr_ad):
    """The same frequency_response code with hb.jacobian replaced by FDJacobian."""
    fdj = FDJacobian(hb, resfun)
    hb.jacobian = fdj
    try:
        fr = frequency_response(hb, settings)
    finally:
        del hb.jacobian
    same = len(fr) == len(fr_ad)
    dev = float(np.max(np.abs(fr.x - fr_ad.x))) if same else float("nan")
    return {"time": fr.wall_time, "points": len(fr), "evals": fdj.calls, "success": fr.success,
            "dev": dev, "message": fr.message}


# --------------------------------------------------------------------------- time integration
def unique_speeds(fr_list, lo, hi, n):
    """n speeds spread over [lo, hi] outside every fold interval of the branches (5 % margin)."""
    bad = []
    for fr in fr_list:
        if fr.folds:
            oms = [f.omega for f in fr.folds]
            bad.append((min(oms) * 0.95, max(oms) * 1.05))
    cand = np.linspace(lo, hi, 4 * n + 1)[1:-1]
    ok = [w for w in cand if not any(a <= w <= b for a, b in bad)]
    idx = np.round(np.linspace(0, len(ok) - 1, n)).astype(int)
    return [float(ok[i]) for i in idx]


def run_ti(model, speeds):
    integ = TimeIntegrator(model)
    out = []
    for om in speeds:
        t0 = time.perf_counter()
        ss = steady_state(model, om, tol=TI_TOL, rtol=TI_RTOL, n_samples=TI_SAMPLES, integrator=integ)
        out.append({"omega": om, "time": time.perf_counter() - t0, "ss": ss})
    return out


def hb_agreement(hb, fr, ti):
    """Agreement of TI and HB at the TI speeds (maxima over the speeds).

    Returns (waveform, amplitude, mean): max_tau |(q - mean q)_TI - (q - mean q)_HB| / amplitude
    on the same phase grid, relative amplitude error, |mean_TI - mean_HB| / amplitude. The
    mean is compared separately because where the Jenkins element sticks all period
    the slider offset (hence the mean) is undetermined: TI keeps whatever offset the
    transient left, HB takes zero (MODEL.md section 3).
    """
    wave, ampl, mean = 0.0, 0.0, 0.0
    for r in ti:
        om, ss = r["omega"], r["ss"]
        i = int(np.argmin(np.abs(fr.omega - om)))
        sol = solve_fixed(hb, om, x0=fr.x[i], p=fr.p)
        smp = hb.sample(sol.x, om, fr.p, n_fine=TI_SAMPLES)
        q = np.asarray(smp["q"])
        a_hb = np.max(np.abs(q - q.mean(axis=1, keepdims=True)), axis=1)
        A = float(np.max(ss.amplitude))
        qh, qt = q - q.mean(axis=1, keepdims=True), ss.q - ss.q.mean(axis=1, keepdims=True)
        wave = max(wave, float(np.max(np.abs(qh - qt))) / A)
        ampl = max(ampl, float(np.max(np.abs(a_hb - ss.amplitude) / ss.amplitude)))
        mean = max(mean, float(np.max(np.abs(q.mean(axis=1) - ss.q.mean(axis=1)))) / A)
    return wave, ampl, mean


# --------------------------------------------------------------------------- graph variants
def graph_variants(jit: bool):
    cfg = load_config(ROOT / "configs/jenkins_oscillator.toml", ["hb.harmonics=11", "hb.points=256"])
    _, model = cfg.build()
    p = model.param_values
    rows = []
    ref = None
    x = 0.3 * np.random.default_rng(0).standard_normal(2 * 11 + 1)
    hbs = None
    for g in ("sx", "mx"):
        t0 = time.perf_counter()
        hb = HarmonicBalance(model, HBSettings(11, 256, graph=g))
        tb = time.perf_counter() - t0
        tj = per_call(lambda: hb.jacobian(x, 1.0, p))
        tr = per_call(lambda: hb.residual(x, 1.0, p))
        J = [np.array(v) for v in hb.jacobian(x, 1.0, p)]
        ref = J if ref is None else ref
        size = (f"{hb.f_jacobian.n_instructions()} instructions" if g == "sx"
                else f"{hb.f_jacobian.n_nodes()} nodes")
        rows.append([g, f"{tb:.2f}", "-", f"{tj * 1e3:.3f}", f"{tr * 1e3:.3f}", size,
                     f"{max(float(np.max(np.abs(a - b))) for a, b in zip(J, ref)):.1e}"])
        if g == "sx":
            hbs = hb
    if jit:
        f = hbs.f_jacobian
        for flag in ("-O0", "-O1"):
            t0 = time.perf_counter()
            fj = ca.Function("hb_jacobian_jit", f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out(),
                             {"jit": True, "compiler": "shell", "jit_cleanup": True,
                              "jit_options": {"flags": [flag]}})
            buf, trig = fj.buffer()
            args = [np.array(x, float), np.array([1.0]), np.array(p, float)]
            outs = [np.zeros(23), np.zeros(23 * 23), np.zeros(23)]
            for i, a in enumerate(args):
                buf.set_arg(i, memoryview(a))
            for i, o in enumerate(outs):
                buf.set_res(i, memoryview(o))
            trig()
            tc = time.perf_counter() - t0
            tj = per_call(trig)
            J = [outs[0], outs[1].reshape(23, 23, order="F"), outs[2]]
            rows.append([f"sx + JIT (gcc {flag})", "-", f"{tc:.1f}", f"{tj * 1e3:.3f}", "-", "C code",
                         f"{max(float(np.max(np.abs(a - b))) for a, b in zip(J, ref)):.1e}"])
    return rows


# --------------------------------------------------------------------------- output
def table(head, rows):
    w = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "| " + " | ".join(str(c).ljust(w[i]) for i, c in enumerate(r)) + " |"
    return "\n".join([line(head), "|" + "|".join("-" * (x + 2) for x in w) + "|"] + [line(r) for r in rows])


def git_state() -> str:
    """Commit of the measured code, and whether the working tree had changes (read-only git)."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown commit"
    return f"commit {head}" + (" + uncommitted changes" if dirty else "")


def write_section(path: Path, text: str):
    """Replace (or append) this benchmark's section of BENCHMARKS.md, keeping the others."""
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    lines = old.splitlines(keepends=True)
    start = next((i for i, l in enumerate(lines) if l.rstrip() == SECTION), None)
    if start is None:
        new = old.rstrip("\n") + "\n\n" + text.rstrip("\n") + "\n"
    else:
        end = next((j for j in range(start + 1, len(lines)) if lines[j].startswith("## ")), len(lines))
        new = "".join(lines[:start]) + text.rstrip("\n") + "\n" + ("\n" + "".join(lines[end:]) if end < len(lines) else "")
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(new)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jit", action="store_true", help="also time a JIT-compiled Jacobian (~1 min of gcc)")
    ap.add_argument("--markdown", metavar="FILE", help="write the tables into this BENCHMARKS.md section")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    load0 = os.getloadavg()[0]

    results = {}
    for case in CASES:
        label = case[0]
        cfg, model, hb, t_build = build(case)
        s = cfg.continuation
        oscale = s.omega_scale or (s.omega_max - s.omega_min)
        p = model.param_values
        t_res = per_call(lambda: hb.residual(hb.zero(), 1.0, p))
        bres = BufferedResidual(hb, p)
        t_bres = per_call(lambda: bres(hb.zero(), 1.0))
        t_jac = per_call(lambda: hb.jacobian(hb.zero(), 1.0, p))
        fr = run_ad(hb, s, repeats=3 if hb.H < 5 else 1)
        prof = profile_ad(hb, s)
        Y, Tg = ad_tangents(hb, fr, oscale)
        fd = run_fd(hb, fr, oscale, bres, Y, Tg)
        fd_plain = run_fd(hb, fr, oscale, lambda x, om: hb.residual(x, om, p), Y, Tg)
        fdc = run_fd_continuation(hb, s, bres, fr)
        results[label] = dict(cfg=cfg, model=model, hb=hb, t_build=t_build, fr=fr, prof=prof, fd=fd,
                              fd_plain=fd_plain, fdc=fdc, t_res=t_res, t_bres=t_bres, t_jac=t_jac)
        print(f"{label}: AD {fr.wall_time:.3f} s ({len(fr)} points, {fr.message}); "
              f"FD {fd['time']:.3f} s ({fd['fails']} failures, max dev {fd['dev']:.1e}); "
              f"FD continuation {fdc['time']:.3f} s ({fdc['points']} points, {fdc['message']})", flush=True)

    ti = {}
    for model_name in ("Duffing", "Jenkins"):
        labels = [k for k in results if k.startswith(model_name)]
        r0 = results[labels[0]]
        s = r0["cfg"].continuation
        speeds = unique_speeds([results[k]["fr"] for k in labels], s.omega_min, s.omega_max, TI_SPEEDS)
        runs = run_ti(r0["model"], speeds)
        ti[model_name] = runs
        print(f"{model_name}: time integration at {len(speeds)} speeds, "
              f"{sum(r['time'] for r in runs):.1f} s", flush=True)

    graph_rows = graph_variants(args.jit)

    # ---------------------------------------------------------------- tables
    main_rows, cost_rows, prof_rows, ti_rows, ratio_rows = [], [], [], [], []
    for label, r in results.items():
        fr, fd, fdp, fdc, hb = r["fr"], r["fd"], r["fd_plain"], r["fdc"], r["hb"]
        npts = len(fr)
        T_ad = fr.wall_time
        runs = ti[label.split()[0]]
        ti_pp = float(np.mean([q["time"] for q in runs]))
        ti_tot = ti_pp * npts
        ti_ok = sum(q["ss"].success for q in runs)
        wave, ampl, mean = hb_agreement(hb, fr, runs)
        main_rows.append([label, hb.n_x, npts, len(fr.folds), f"{T_ad:.3f}", f"{fd['time']:.3f}",
                          f"{fdp['time']:.3f}",
                          f"{fdc['time']:.3f}" + ("" if fdc["success"] else " (failed)"),
                          f"{ti_tot:.0f} (extrapolated)"])
        ratio_rows.append([label, f"{fd['time'] / T_ad:.1f}", f"{fdp['time'] / T_ad:.1f}",
                           f"{fdc['time'] / T_ad:.1f}", f"{ti_tot / T_ad:.0f}",
                           "yes" if fd["time"] / T_ad >= 10 else "no",
                           "yes" if ti_tot / T_ad >= 100 else "no"])
        fdj_cost = (hb.n_x + 2) * r["t_bres"]
        cost_rows.append([label, f"{1e3 * T_ad / npts:.3f}", f"{np.mean(fr.newton_iters):.2f}",
                          f"{fr.n_evaluations / npts:.2f}", f"{r['t_jac'] * 1e6:.0f}",
                          f"{r['t_bres'] * 1e6:.0f} / {r['t_res'] * 1e6:.0f}",
                          f"{fdj_cost / r['t_jac']:.1f}",
                          f"{1e3 * fd['time'] / npts:.3f}", f"{fd['evals'] / npts:.1f}",
                          f"{fd['fails']}", f"{fd['dev']:.1e}", f"{fd['rmax']:.1e}",
                          f"{1e3 * fdc['time'] / npts:.3f}", f"{fdc['dev']:.1e}", f"{1e3 * ti_pp:.0f}"])
        pr = r["prof"]
        prof_rows.append([label, hb.graph, f"{r['t_build']:.3f}", f"{100 * pr['casadi']:.0f} %",
                          f"{100 * pr['linalg']:.0f} %", f"{100 * pr['rest']:.0f} %",
                          fr.rejected_steps, fr.kinks, fr.lm_points])
        ti_rows.append([label, len(runs), f"{min(q['omega'] for q in runs):.2f}-{max(q['omega'] for q in runs):.2f}",
                        f"{ti_ok}/{len(runs)}", f"{np.mean([q['ss'].periods for q in runs]):.0f}",
                        f"{1e3 * ti_pp:.0f}", f"{wave:.1e}", f"{ampl:.1e}", f"{mean:.1e}"])

    stuck = ", ".join(f"{q['omega']:.2f}" for q in ti["Jenkins"] if not q["ss"].events) or "none"
    stuck += " rad/s" if stuck != "none" else ""
    t_total = time.perf_counter() - t_all
    md = []
    md.append(SECTION + "\n")
    md.append(f"`python benchmarks/bench_core.py{' --jit' if args.jit else ''}` on {datetime.date.today()}, "
              f"{os.cpu_count()} cores ({platform.processor() or platform.machine()}, shared with other jobs), "
              f"Python {platform.python_version()}, casadi {ca.__version__}, numpy {np.__version__}, "
              f"scipy {__import__('scipy').__version__}; code at {git_state()}; whole script {t_total:.0f} s; "
              f"1-min load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end "
              "(other jobs share the cores: absolute times are inflated accordingly, ratios less so).\n")
    md.append("Methods. **AD-HB**: `frequency_response(hb, settings)` with the config's continuation "
              "settings (pseudo-arc-length, tol 1e-9 on the scaled residual norm), best of 3 runs for H < 5; "
              "wall time of the continuation only (HB build listed separately). "
              "**(a) FD-HB** (`scipy.optimize.root(method='hybr')`: MINPACK, forward-difference Jacobian "
              f"plus Broyden updates, no Jacobian given, xtol {FD_XTOL:g}): for each consecutive pair of AD "
              "points (y_k, y_k+1) the same bordered system R(y) = 0, t_k.(y - y_k) = ds with "
              "ds = t_k.(y_k+1 - y_k), solved from the same tangent predictor y_k + ds t_k; t_k is the AD "
              "tangent at y_k computed outside the timing, and FD never pays for rejected steps: both "
              "favour FD. Unknowns shifted by a constant, u = 1 + (y - y_k), so that MINPACK's relative "
              "difference step becomes an absolute ~1.5e-8 (on the raw unknowns the near-zero "
              "higher-harmonic coefficients get noise columns and hybr fails at every point of Jenkins "
              "H = 11). Only residual calls: `(a) FD` a zero-copy buffered call of `hb.f_residual` (the "
              "cheapest way to call it), `(a) hb.residual` the public `hb.residual` (numpy/DM conversion "
              "overhead). The FD points are checked against the AD branch (max |y_FD - y_AD|, scaled). "
              "**(a2) FD continuation**: the same `frequency_response` code with `hb.jacobian` replaced "
              "by forward differences of the buffered residual (n_x + 2 calls per Jacobian, step "
              "1.5e-8 max(1, |v|)). "
              f"**(b) time integration**: `steady_state` from rest, tol {TI_TOL:g} (scaled period-to-period "
              f"change and extrapolated remaining error), rtol {TI_RTOL:g}, DOP853 with exact stick/slip "
              f"events, at {TI_SPEEDS} speeds spread over the range outside the fold interval (unique, stable "
              "response); the mean per-speed cost is **extrapolated** to the branch's point count "
              "(one steady state per branch point). It does not depend on H: one set of runs per model.\n")
    ra = [results[k]["fd"]["time"] / results[k]["fr"].wall_time for k in results]
    rb = [float(np.mean([q["time"] for q in ti[k.split()[0]]])) * len(results[k]["fr"])
          / results[k]["fr"].wall_time for k in results]
    jr = [results[k]["t_jac"] / results[k]["t_bres"] for k in results]
    ev_fd = [results[k]["fd"]["evals"] / len(results[k]["fr"]) for k in results]
    ev_ad = [results[k]["fr"].n_evaluations / len(results[k]["fr"]) for k in results]
    md.append(f"**Result.** (b) AD-HB is {min(rb):.0f}-{max(rb):.0f}x faster than time integration: target "
              f">= 100x met in {sum(r >= 100 for r in rb)}/{len(rb)} cases. (a) AD-HB is only "
              f"{min(ra):.1f}-{max(ra):.1f}x faster than the scipy FD solution of the same equations: target "
              f">= 10x met in {sum(r >= 10 for r in ra)}/{len(ra)} cases. Why: these systems are small "
              f"(3-23 unknowns), so a forward-difference Jacobian costs only n_x + 2 = 5-25 residual calls, "
              f"while one AD Jacobian costs {min(jr):.1f}-{max(jr):.1f} residual calls (dense SX forward "
              f"AD through the whole AFT graph, for Jenkins through the 2N-step march), and hybr's Broyden "
              f"updates need only {min(ev_fd):.0f}-{max(ev_fd):.0f} residual calls per point against AD-HB's "
              f"{min(ev_ad):.1f}-{max(ev_ad):.1f} Jacobians per point.\n")
    md.append("### Wall time of one full frequency response (s)\n")
    md.append(table(["case", "unknowns", "points", "folds", "AD-HB", "(a) FD", "(a) hb.residual",
                     "(a2) FD continuation", "(b) time integration"], main_rows) + "\n")
    md.append("### Speed ratios and targets (AD-HB >= 10x faster than (a), >= 100x faster than (b))\n")
    md.append(table(["case", "(a)/AD", "(a hb.residual)/AD", "(a2)/AD", "(b)/AD", "(a) >= 10x",
                     "(b) >= 100x"], ratio_rows) + "\n")
    md.append("### Per-point cost\n")
    md.append("`AD evals`: Jacobian evaluations (each also gives R), including line-search trials, the "
              "tangent and rejected steps. `FDJ/ADJ`: cost of one forward-difference Jacobian "
              "((n_x + 2) buffered residuals) over one AD Jacobian.\n")
    md.append(table(["case", "AD ms/pt", "Newton it/pt", "AD evals/pt", "1 AD Jacobian (us)",
                     "1 residual (us, buffered / hb.residual)", "FDJ/ADJ", "(a) ms/pt", "(a) residuals/pt",
                     "(a) failures", "(a) max dy", "(a) max R", "(a2) ms/pt", "(a2) max dy", "(b) ms/pt"],
                    cost_rows) + "\n")
    md.append("### Where the AD-HB time goes\n")
    md.append("Separate run with timers around `hb.jacobian` (CasADi evaluation into preallocated "
              "buffers) and around the dense solves and SVDs of corrector and tangent (numpy/LAPACK); the "
              "rest is Python (Newton, step control) and numpy array assembly (bordered matrices, copies). "
              "HB build: `HarmonicBalance(model, settings)` (graph construction, AD, SX expansion).\n")
    md.append(table(["case", "graph", "HB build (s)", "CasADi Jacobian", "numpy linalg", "Python + assembly",
                     "rejected steps", "kinks", "LM points"], prof_rows) + "\n")
    md.append("### Time integration at the subset of speeds, and its agreement with HB\n")
    md.append("HB solved at exactly each TI speed; both on the same 1024-point phase grid. Waveform: "
              "max_tau |(q - mean)_TI - (q - mean)_HB| / amplitude; amplitude: relative; mean: "
              "|mean_TI - mean_HB| / amplitude (maxima over the speeds). For small H the differences "
              "are HB truncation error. The Jenkins mean differs where the element sticks all period "
              f"(here at the TI speeds {stuck}): there the slider offset, hence the mean, is undetermined; TI keeps the "
              "offset its transient left, HB takes zero (MODEL.md section 3).\n")
    md.append(table(["case", "speeds", "range (rad/s)", "converged", "mean periods", "ms/speed",
                     "waveform", "amplitude", "mean"], ti_rows) + "\n")
    md.append("### Jacobian of the Jenkins H = 11, N = 256 equations: graph variants\n")
    md.append("Same point, buffered calls; JIT: `ca.Function(..., {'jit': True, 'compiler': 'shell'})` of "
              "the expanded SX Jacobian, gcc with the flag shown (compile time = code generation + gcc).\n")
    md.append(table(["graph", "build (s)", "compile (s)", "Jacobian (ms)", "residual (ms)", "size",
                     "max diff vs sx"], graph_rows) + "\n")
    text = "\n".join(md)
    print()
    print(text)
    if args.markdown:
        write_section(Path(args.markdown), text)
        print(f"wrote section into {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
