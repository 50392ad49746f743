"""Cost of Hill's stability analysis and of time-domain verification relative to the HB solve.

Prints, per model: HB continuation time per point, stability (Hill + eigenproblem) time
per point, their ratio (target < 1x), bifurcation location time, and the wall time of
``verify`` at one speed against the HB solve of that point, with the Hill-vs-monodromy
multiplier agreement.

Run: ``python benchmarks/bench_stability.py`` (about a minute; single-threaded BLAS
recommended: ``OMP_NUM_THREADS=1``).
"""
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from wm_casadi import ContinuationSettings, HarmonicBalance, HBSettings, build_model, frequency_response  # noqa: E402
from wm_casadi.continuation import solve_fixed  # noqa: E402
from wm_casadi.stability import HillStability, branch_stability  # noqa: E402
from wm_casadi.verify import VerifySettings, verify_point  # noqa: E402

CASES = [
    # name, kind, params, options, H, N, omega range, verify speed
    ("Duffing H=7", "oscillator", dict(c=0.05, k3=0.1, F=0.18), {}, 7, 64, (0.1, 3.0), 1.5),
    ("2d-linear viscous H=1", "2d-linear", {}, {"damper": "viscous", "gravity": True}, 1, 16, (1.0, 150.0), 40.0),
    ("2d viscous gravity H=3", "2d", {}, {"damper": "viscous", "gravity": True}, 3, 64, (1.0, 150.0), 12.0),
    ("2d jenkins gravity H=3", "2d", {}, {"damper": "jenkins", "gravity": True}, 3, 64, (1.0, 150.0), 12.0),
    ("3d viscous gravity H=3", "3d", {}, {"damper": "viscous", "gravity": True}, 3, 64, (1.0, 150.0), None),
]


def best(f, n=3):
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = f()
        t.append(time.perf_counter() - t0)
    return min(t), out


def main():
    rows = []
    for name, kind, params, opts, H, N, (lo, hi), om_v in CASES:
        _, model = build_model(kind, params, opts)
        hb = HarmonicBalance(model, HBSettings(harmonics=H, points=N))
        t_hb, fr = best(lambda: frequency_response(hb, ContinuationSettings(omega_min=lo, omega_max=hi)), 2)
        n = len(fr)
        hill = HillStability(hb)
        hill.analyse(fr.x[0], fr.omega[0], fr.p)  # build + warm up
        t_pts, _ = best(lambda: [hill.analyse(fr.x[i], fr.omega[i], fr.p) for i in range(n)], 2)
        bs = branch_stability(fr, hill=hill)
        row = dict(name=name, n_x=hb.n_x, points=n, hb_pp=t_hb / n, stab_pp=t_pts / n,
                   ratio=t_pts / t_hb, locate=bs.time_locate, bifs=len(bs.bifurcations),
                   unstable=int(n - bs.stable.sum()))
        if om_v is not None:
            t_solve, r = best(lambda: solve_fixed(hb, om_v), 3)
            t0 = time.perf_counter()
            vp = verify_point(hb, om_v, r.x, settings=VerifySettings(max_periods=400, tol=1e-6))
            row.update(verify=time.perf_counter() - t0, solve=t_solve, dmu=vp.multiplier_error,
                       orbit=vp.from_hb.orbit_error, rest=vp.from_rest.orbit_error)
        rows.append(row)
        print(f"done {name}", flush=True)
    print()
    print(f"{'model':<26s} {'n_x':>4s} {'pts':>5s} {'HB/pt ms':>9s} {'Hill/pt ms':>10s} {'ratio':>6s} "
          f"{'locate s':>8s} {'bif':>4s} {'unst':>5s} | {'verify s':>8s} {'HB solve ms':>11s} {'x HB':>8s} "
          f"{'|dmu|':>8s} {'orbit':>8s} {'rest':>8s}")
    for r in rows:
        line = (f"{r['name']:<26s} {r['n_x']:>4d} {r['points']:>5d} {1e3 * r['hb_pp']:>9.3f} "
                f"{1e3 * r['stab_pp']:>10.3f} {r['ratio']:>6.2f} {r['locate']:>8.3f} {r['bifs']:>4d} "
                f"{r['unstable']:>5d} |")
        if "verify" in r:
            line += (f" {r['verify']:>8.2f} {1e3 * r['solve']:>11.2f} {r['verify'] / r['solve']:>8.0f} "
                     f"{r['dmu']:>8.1e} {r['orbit']:>8.1e} {r['rest']:>8.1e}")
        print(line)


if __name__ == "__main__":
    main()
