"""Wall time of the main job, ``wm-casadi run configs/2d_friction.toml`` with its stability and plots (issue 17).

Each repetition is a fresh interpreter (imports included), as a user runs it; the phases are read
from the run's summary.json (continuation, stability points and scan/location, post-processing;
in-process wall times) and the rest (imports, HB build, located maxima, plots, writing) is the remainder. With
``--tree A --tree B`` the source trees are run alternately, side by side (e.g. an export of an
older commit, ``git archive <commit> | tar -x -C /tmp/old``); the minimum over ``--repeat`` runs
is reported for each, with the child process's CPU time (user + system), which a loaded machine
inflates less than the wall time. Each tree's package is byte-compiled first (``compileall``), as a
user's second run finds it: this environment sets ``PYTHONDONTWRITEBYTECODE``, under which every
run would compile the package's sources again (~0.06 s per process); ``--no-compile`` skips it.

Run: ``python benchmarks/bench_main_job.py [--tree PATH ...] [--repeat 3] [--config configs/2d_friction.toml]``
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def one(tree, config, out):
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1")
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "wm_casadi", "run", os.path.join(ROOT, config), "--out", out,
                        "--no-progress"], env=env, capture_output=True, text=True, cwd=tree)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    if r.returncode not in (0, 1):
        raise RuntimeError(r.stderr)
    s = json.load(open(os.path.join(out, "summary.json")))
    st = s.get("stability", {})
    return dict(wall=wall, cpu=cpu, cont=s["solver"]["wall_time_s"], stab_points=st.get("time_points_s", 0.0),
                stab_locate=st.get("time_locate_s", 0.0), post=s["solver"]["postprocess_time_s"],
                build=s["solver"]["build_time_s"], points=s["solver"]["continuation_points"],
                branch=s["solver"]["branch_points"], F_total=s["peaks"]["F_total"]["value"],
                labels=(st.get("stable_points"), st.get("unstable_points"), st.get("neutral_points")))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tree", action="append", default=None, help="source tree (default: this one)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--config", default="configs/2d_friction.toml")
    ap.add_argument("--no-compile", action="store_true", help="do not byte-compile the trees first")
    a = ap.parse_args()
    trees = a.tree or [ROOT]
    if not a.no_compile:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        for t in trees:
            subprocess.run([sys.executable, "-m", "compileall", "-q", os.path.join(t, "wm_casadi")], env=env, check=True)
    print(f"load average at start: {os.getloadavg()}", flush=True)
    res = {t: [] for t in trees}
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.repeat):
            for j, t in enumerate(trees):
                r = one(t, a.config, os.path.join(d, f"out{j}"))
                res[t].append(r)
                print(f"{t}: run {k + 1}: {r['wall']:.2f} s wall, {r['cpu']:.2f} s CPU", flush=True)
    print(f"load average at end: {os.getloadavg()}")
    print("| tree | wall s (min of runs) | CPU s (min) | continuation s | stability s (points + scan/locate) | "
          "stability + table s | rest s (imports, located maxima, plots, files) | points / branch | max F_total N |")
    print("|---|---|---|---|---|---|---|---|---|")
    for t in trees:
        r = min(res[t], key=lambda r: r["wall"])
        stab = r["stab_points"] + r["stab_locate"]
        rest = r["wall"] - r["cont"] - r["post"] - r["build"]
        runs = ", ".join(f"{x['wall']:.2f}" for x in res[t])
        cpu = min(x["cpu"] for x in res[t])
        print(f"| {t} | {r['wall']:.2f} (runs: {runs}) | {cpu:.2f} | {r['cont']:.2f} | "
              f"{stab:.2f} ({r['stab_points']:.2f} + {r['stab_locate']:.2f}) | {r['post']:.2f} | {rest:.2f} | "
              f"{r['points']} / {r['branch']} | {r['F_total']:.3f} |")


if __name__ == "__main__":
    main()
