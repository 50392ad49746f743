"""Cost of the Jenkins-monodromy stability against the continuation's own cost (issue 18).

For each case, side by side in one process:

1. ``frequency_response`` of the config (the continuation alone, wall and CPU time);
2. ``branch_stability`` with ``scan = 0, locate = False``: every continuation point analysed
   (the per-point cost);
3. ``branch_stability`` with the ``run`` defaults (``StabilitySettings()``): points, long steps
   scanned and every label change located (the per-branch cost that ``wm-casadi run`` pays).

Each timed step is repeated ``--repeat`` times and the minimum kept (the machine is shared).
Printed: points, times, ms per point, ratio stability / continuation (target <= 1), scanned and
inserted points, located changes and the label counts (so that a speed-up that changes the
answer shows). ``--markdown`` prints the table rows for BENCHMARKS.md.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_stability_jenkins.py [--cases 2d 3d] [--repeat 3]``
(the 3D case is a 2700-point branch: minutes).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from wm_casadi.config import load_config  # noqa: E402
from wm_casadi.continuation import frequency_response  # noqa: E402
from wm_casadi.hb import HarmonicBalance  # noqa: E402
from wm_casadi.stability import StabilitySettings, branch_stability, make_analyser  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")
CASES = {
    "2d": ("2d_friction (main job, H = 3, N = 128)", "configs/2d_friction.toml", []),
    "3d": ("3d_friction, gravity on (H = 3, N = 128)", "configs/3d_friction.toml", ["model.gravity=true"]),
    "3d-off": ("3d_friction as shipped, gravity off (H = 3, N = 128)", "configs/3d_friction.toml", []),
}


def timed(f, repeat):
    best_w = best_c = float("inf")
    out = None
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        out = f()
        best_w = min(best_w, time.perf_counter() - w0)
        best_c = min(best_c, time.process_time() - c0)
    return best_w, best_c, out


def counts(codes):
    codes = np.asarray(codes)
    return int(np.sum(codes == 1)), int(np.sum(codes == 0)), int(np.sum(codes == 2))


def bench(key, repeat):
    label, path, overrides = CASES[key]
    cfg = load_config(os.path.join(ROOT, path), overrides)
    _, model = cfg.build()
    hb = HarmonicBalance(model, cfg.hb)
    w_c, c_c, fr = timed(lambda: frequency_response(hb, cfg.continuation), repeat)
    n = len(fr)
    an = make_analyser(hb, StabilitySettings())
    an.analyse(fr.x[0], fr.omega[0], fr.p)        # build the Functions outside the timing
    pts_only = StabilitySettings(scan=0.0, locate=False)
    w_p, c_p, bp = timed(lambda: branch_stability(fr, pts_only, hill=an), repeat)
    w_f, c_f, bf = timed(lambda: branch_stability(fr, StabilitySettings(), hill=an), repeat)
    n_ins = int(np.sum(bf.inserted))
    return dict(case=label, points=n, cont_w=w_c, cont_c=c_c, pts_w=w_p, pts_c=c_p, full_w=w_f, full_c=c_f,
                full_points=bf.time_points, full_locate=bf.time_locate, scanned=bf.scanned, inserted=n_ins,
                changes=sum(b.detected_by == "stability" for b in bf.bifurcations),
                labels_pts=counts(bp.stable), labels_full=counts(bf.refined_stable), branch=len(bf.refined_stable))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="+", default=["2d", "3d"], choices=sorted(CASES))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--markdown", action="store_true")
    a = ap.parse_args()
    print(f"load average at start: {os.getloadavg()}", flush=True)
    rows = []
    for k in a.cases:
        rows.append(bench(k, a.repeat if k == "2d" else 1))
        r = rows[-1]
        print(f"{r['case']}: {r['points']} points; continuation {r['cont_w']:.3f} s wall ({r['cont_c']:.3f} CPU), "
              f"{1e3 * r['cont_w'] / r['points']:.2f} ms/pt", flush=True)
        print(f"  points only: {r['pts_w']:.3f} s wall ({r['pts_c']:.3f} CPU), {1e3 * r['pts_w'] / r['points']:.2f} "
              f"ms/pt, ratio {r['pts_w'] / r['cont_w']:.2f}; labels stable/unstable/neutral {r['labels_pts']}")
        print(f"  full (scan + locate): {r['full_w']:.3f} s wall ({r['full_c']:.3f} CPU) = {r['full_points']:.3f} "
              f"points + {r['full_locate']:.3f} scan/locate, ratio {r['full_w'] / r['cont_w']:.2f}; scanned "
              f"{r['scanned']}, inserted {r['inserted']}, located changes {r['changes']}, branch {r['branch']} "
              f"labels {r['labels_full']}", flush=True)
    print(f"load average at end: {os.getloadavg()}")
    if a.markdown:
        print("| config | continuation points | continuation s | stability, points only s (ms/pt) | ratio | "
              "full stability s (points + scan/locate) | ratio | scanned / inserted | located changes | "
              "branch labels s/u/n |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['case']} | {r['points']} | {r['cont_w']:.2f} | {r['pts_w']:.2f} "
                  f"({1e3 * r['pts_w'] / r['points']:.2f}) | {r['pts_w'] / r['cont_w']:.2f}x | {r['full_w']:.2f} "
                  f"({r['full_points']:.2f} + {r['full_locate']:.2f}) | {r['full_w'] / r['cont_w']:.2f}x | "
                  f"{r['scanned']} / {r['inserted']} | {r['changes']} | "
                  f"{'/'.join(map(str, r['labels_full']))} |")


if __name__ == "__main__":
    main()
