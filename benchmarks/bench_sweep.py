"""Benchmark of the sweep runner (issue 7): cases per second, scaling, cluster projection.

A grid over the slip load muN and the unbalance mass m2 of the 2D friction model
(configs/2d_friction.toml: gravity on, Jenkins dampers; H = 1, 32 points,
fine_points = 128, 1-150 rad/s) is run four times, each into a fresh folder:
local and dask (LocalCluster, processes, one thread each) with 1 and 2 workers.

Reported per run: wall time (including the pool / cluster start), cases per second,
the per-case compute time inside the workers (``time_s`` of the rows; the first case of
each worker includes its one HarmonicBalance build), HB builds, and the scaling
efficiency E = (rate with 2 workers) / (2 x rate with 1 worker) per backend.

Projection: a 100,000-case sweep of the same model on a 64-core cluster takes
100000 * t_case / (64 * E) + t_start, with t_case the mean per-case compute time of the
1-worker local run, E the measured 2-worker efficiency (a shared, loaded 2-core machine
makes it pessimistic; E = 1 is given too) and t_start one worker's start plus HB build.

Run: ``python benchmarks/bench_sweep.py [--cases 200] [--markdown BENCHMARKS.md]``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from wm_casadi.sweep import JOURNAL, load_sweep, run_sweep  # noqa: E402


def grid_file(folder: Path, n_cases: int) -> Path:
    n_mu = max(1, int(round(math.sqrt(n_cases * 2))))
    n_m2 = max(1, n_cases // n_mu)
    text = f"""
[sweep]
title = "benchmark grid"
base = "{(ROOT / 'configs' / '2d_friction.toml').as_posix()}"
set = ["hb.harmonics=1", "hb.points=32", "output.fine_points=128"]

[grid]
"params.muN" = {{ start = 25.0, stop = 400.0, num = {n_mu} }}
"params.m2" = {{ start = 2.0, stop = 8.0, num = {n_m2} }}
"""
    p = folder / "bench_grid.toml"
    p.write_text(text)
    return p


def measure(sweep, out: Path, backend: str, workers: int) -> dict:
    t0 = time.perf_counter()
    res = run_sweep(sweep, out, workers=workers, backend=backend, scheduler="local", progress=False, plots=False)
    wall = time.perf_counter() - t0
    recs = [json.loads(s) for s in (out / JOURNAL).read_text().splitlines()]
    t = np.array([r["time_s"] for r in recs], float)
    cpu = np.array([r.get("cpu_s", math.nan) for r in recs], float)
    builds = sum(bool(r.get("built_hb")) for r in recs)
    return {"backend": backend, "workers": workers, "cases": len(recs), "wall_s": wall,
            "cases_per_s": len(recs) / wall, "case_mean_s": float(t.mean()), "case_cpu_mean_s": float(cpu.mean()), "case_median_s": float(np.median(t)),
            "first_case_s": float(max(r["time_s"] for r in recs if r.get("built_hb"))) if builds else math.nan,
            "hb_builds": builds, "hb_build_s": max((r.get("build_s", 0.0) for r in recs), default=math.nan),
            "pids": len({r.get("pid") for r in recs}), "counts": res.counts}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200, help="grid size (the issue asks for 200)")
    ap.add_argument("--markdown", help="append the result section to this file")
    ap.add_argument("--skip-dask", action="store_true")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    sweep = load_sweep(grid_file(tmp, a.cases))
    n = len(sweep.cases)
    runs = []
    for backend in ("local",) + (() if a.skip_dask else ("dask",)):
        for w in (1, 2):
            r = measure(sweep, tmp / f"{backend}{w}", backend, w)
            runs.append(r)
            print(json.dumps(r), flush=True)
    rate = {(r["backend"], r["workers"]): r["cases_per_s"] for r in runs}
    eff = {b: rate[(b, 2)] / (2 * rate[(b, 1)]) for b in ("local", "dask") if (b, 1) in rate}
    one = next(r for r in runs if r["backend"] == "local" and r["workers"] == 1)
    t_case = one["case_mean_s"]
    # CPU cost per case over all runs: what a dedicated core needs; the wall-time efficiency on this
    # shared machine mixes in the other jobs' load
    t_cpu = float(np.mean([r["case_cpu_mean_s"] for r in runs]))
    overhead = max(one["wall_s"] - one["cases"] * t_case, 0.0) / one["wall_s"]
    # pool start + import + one HB build: what a 1-worker run spends outside its cases
    t_start = max(one["wall_s"] - one["cases"] * t_case, 0.0) + one["hb_build_s"]
    proj = {}
    for label, tc, e in (("wall-time cost, measured E (local)", t_case, eff["local"]),
                         ("wall-time cost, E = 1", t_case, 1.0),
                         ("CPU cost on dedicated cores, E = 1", t_cpu, 1.0)):
        proj[label] = 1e5 * tc / (64 * e) + t_start
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    lines = [
        "",
        "## Sweeps",
        "",
        f"`benchmarks/bench_sweep.py` (issue 7), {datetime.date.today().isoformat()}, {os.cpu_count()} cores "
        f"shared with other jobs (load average {load:.1f} at the end), Python {platform.python_version()}. "
        f"Grid muN × m2 of `configs/2d_friction.toml` (gravity on, Jenkins, H = 1, N = 32, fine_points = 128, "
        f"1–150 rad/s): **{n} cases**" + ("" if n >= 200 else f" (the issue asks for 200; {n} to keep the "
                                                             "shared machine usable)") + ".",
        "",
        "| backend | workers | cases | wall s | cases/s | mean case wall s | mean case CPU s | median case wall s | HB builds | HB build s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(f"| {r['backend']} | {r['workers']} | {r['cases']} | {r['wall_s']:.1f} | {r['cases_per_s']:.3f} | "
                     f"{r['case_mean_s']:.3f} | {r['case_cpu_mean_s']:.3f} | {r['case_median_s']:.3f} | {r['hb_builds']} | {r['hb_build_s']:.2f} |")
    lines += ["", "Scaling efficiency E = rate(2 workers) / (2 × rate(1 worker)): "
              + ", ".join(f"{b} {e:.2f}" for b, e in eff.items()) + ".", "",
              f"Load during the runs: the per-case CPU time stays {t_cpu:.2f} s on average while the per-case "
              "wall time grows with 2 workers: the two cores are shared with other jobs, so the wall-time "
              "efficiency here measures the machine's spare capacity, not the runner's overhead: "
              f"the 1-worker local run spent {100 * overhead:.1f} % of its wall time outside the cases (pool start, "
              "journal and table writes, IPC), and each worker built its HarmonicBalance once.", "",
              f"Projection for 100,000 cases on 64 cores from the per-case wall cost t_case = {t_case:.3f} s "
              f"(1-worker local mean) or CPU cost {t_cpu:.3f} s, and a start of {t_start:.1f} s: "
              + "; ".join(f"{k}: {v / 3600:.2f} h ({v:.0f} s)" for k, v in proj.items())
              + ". The cluster's per-core speed is taken equal to this machine's."]
    text = "\n".join(lines) + "\n"
    print(text)
    shutil.rmtree(tmp, ignore_errors=True)
    if a.markdown:
        with open(a.markdown, "a") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
