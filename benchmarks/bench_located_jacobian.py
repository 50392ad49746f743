"""The located Jenkins Jacobian: C assembly and product against the numpy and scipy path (issue 17).

For each case a branch is traced once (its points give realistic stick/slip/onset patterns), then
the HB Jacobian is evaluated at those points with the C path (:mod:`wm_casadi.jenkins_kernel`)
and with it declined (the sparse assembly), alternately, in one process. Printed per case: the
time of one whole Jacobian and of its located part (``_located_march_jacobian``) each way, and
whether all results have the same bits (they must: the C path reproduces the sparse one).

Run: ``python benchmarks/bench_located_jacobian.py [--points 300] [--repeat 3]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)

import wm_casadi.hb as hbmod  # noqa: E402
from wm_casadi.config import load_config  # noqa: E402
from wm_casadi.continuation import frequency_response  # noqa: E402
from wm_casadi.jenkins_kernel import located_product  # noqa: E402

CASES = [
    ("2D friction, gravity, H = 3, N = 128", "configs/opt_2d_friction_gravity.toml", []),
    ("3D drum, gravity, H = 1, N = 128", "configs/3d_friction.toml", ["model.gravity=true", "hb.harmonics=1"]),
    ("3D drum, gravity, H = 3, N = 128", "configs/3d_friction.toml", ["model.gravity=true"]),
    ("3D drum, gravity, H = 12, N = 512", "configs/3d_friction.toml",
     ["model.gravity=true", "hb.harmonics=12", "hb.points=512", "continuation.omega_max=20"]),
]


def declined(*a, **k):
    return None


def timed(hb, xs, oms, p, use_c, repeat):
    """Best time of one Jacobian (s) and of its located part (s), and the Jacobians."""
    hbmod.located_product = located_product if use_c else declined
    part = [0.0]
    inner = hbmod.HarmonicBalance._located_march_jacobian

    def located(self, *a):
        t = time.perf_counter()
        try:
            return inner(self, *a)
        finally:
            part[0] += time.perf_counter() - t

    hbmod.HarmonicBalance._located_march_jacobian = located
    best, best_part, out = np.inf, np.inf, []
    try:
        for _ in range(repeat):
            part[0] = 0.0
            out = []
            t = time.perf_counter()
            for x, om in zip(xs, oms):
                out.append(hb.jacobian(x, om, p)[1].copy())
            best = min(best, (time.perf_counter() - t) / len(xs))
            best_part = min(best_part, part[0] / len(xs))
    finally:
        hbmod.HarmonicBalance._located_march_jacobian = inner
        hbmod.located_product = located_product
    return best, best_part, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=300, help="branch points evaluated per case")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    if located_product(np.zeros((1, 4)), np.zeros((1, 4)), np.zeros((1, 24)), np.ones(1), np.ones(1),
                       np.zeros((1, 4, 1)), np.zeros((1, 4, 1))) is None:
        sys.exit("no C compiler: only the numpy path exists here")
    rows = []
    for label, path, sets in CASES:
        cfg = load_config(os.path.join(ROOT, path), sets)
        _, model = cfg.build()
        hb = hbmod.HarmonicBalance(model, cfg.hb)
        fr = frequency_response(hb, cfg.continuation)
        idx = np.linspace(0, len(fr) - 1, min(a.points, len(fr))).astype(int)
        xs, oms, p = fr.x[idx], fr.omega[idx], fr.p
        tn, pn, jn = timed(hb, xs, oms, p, False, a.repeat)
        tc, pc, jc = timed(hb, xs, oms, p, True, a.repeat)
        same = all(u.tobytes() == v.tobytes() for u, v in zip(jn, jc))
        rows.append((label, len(xs), hb.n_x, tn, tc, pn, pc, same))
        print(f"{label}: {len(xs)} points done", flush=True)
    print("\n| case | points | n_x | Jacobian, sparse path ms | Jacobian, C ms | located part, sparse ms | "
          "located part, C ms | ratio (located part) | same bits |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, n, nx, tn, tc, pn, pc, same in rows:
        print(f"| {label} | {n} | {nx} | {tn * 1e3:.3f} | {tc * 1e3:.3f} | {pn * 1e3:.3f} | {pc * 1e3:.3f} | "
              f"{pn / pc:.1f}x | {'yes' if same else 'NO'} |")


if __name__ == "__main__":
    main()
