"""Benchmark of the nonlinear modes (issue 15): all backbones of a friction drum vs one frequency response.

For each case the same config (model, H, N) is used twice:

1. ``nonlinear_modes``: every stiff mode's backbone by the EPMC, amplitude from
   1e-2 to 1 x the clearance (0.06 m; rotational modal DOFs: the angle that moves the
   radius of gyration by the clearance), default step control (``ModeSettings``);
2. ``frequency_response``: the full 1-150 rad/s branch with the config's continuation
   settings (``output`` post-processing and Hill stability not included).

Build times (the HB of the unforced model, the HB of the forced one) are listed apart.
Cases: ``configs/2d_friction.toml`` (H = 3, N = 128, gravity on), ``configs/3d_friction.toml``
with gravity on (H = 3, N = 128) and gravity off (the thesis's mechanism: roll and axial
have zero stiffness and are skipped), and the 3D gravity-on drum at the H = 1, N = 32,
step_max = 1 setting of ``bench_3d.py --h1-only``.

Run: ``python benchmarks/bench_modes.py [--json out.json] [--skip-frf-3d-off]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from wm_casadi.config import load_config  # noqa: E402
from wm_casadi.continuation import frequency_response  # noqa: E402
from wm_casadi.hb import HarmonicBalance  # noqa: E402
from wm_casadi.modes import nonlinear_modes  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")

CASES = [
    ("2D friction, gravity on, H = 3, N = 128", "configs/2d_friction.toml", [], True),
    ("3D friction, gravity on, H = 3, N = 128", "configs/3d_friction.toml", ["model.gravity=true"], True),
    ("3D friction, gravity on, H = 1, N = 32, step_max 1", "configs/3d_friction.toml",
     ["model.gravity=true", "hb.harmonics=1", "hb.points=32", "continuation.step_max=1.0"], True),
    ("3D friction, gravity off (thesis), H = 3, N = 128", "configs/3d_friction.toml", [], False),
]


def bench(label, path, overrides, with_frf):
    cfg = load_config(os.path.join(ROOT, path), overrides)
    _, model = cfg.build()
    c0, t0 = time.process_time(), time.perf_counter()
    nm = nonlinear_modes(model, cfg.hb)
    rec = {"case": label, "config": path, "overrides": overrides,
           "modes_build_s": nm.build_time, "modes_s": nm.wall_time,
           "modes_cpu_s": time.process_time() - c0, "modes_total_s": time.perf_counter() - t0,
           "modes": [{"mode": b.mode.index + 1, "motion": b.mode.motion, "name": b.mode.name, "points": len(b),
                      "evaluations": b.evaluations, "s": b.wall_time, "success": b.success,
                      "a_max": float(b.amplitude.max()) if len(b) else None,
                      "D_max": float(b.damping.max()) if len(b) else None, "message": b.message}
                     for b in nm.backbones],
           "skipped": [m.name for m in nm.modes if m.status != "stiff"]}
    if with_frf:
        t1 = time.perf_counter()
        hb = HarmonicBalance(model, cfg.hb)
        rec["frf_build_s"] = time.perf_counter() - t1
        c1, t2 = time.process_time(), time.perf_counter()
        fr = frequency_response(hb, cfg.continuation)
        rec.update(frf_s=time.perf_counter() - t2, frf_cpu_s=time.process_time() - c1, frf_points=len(fr),
                   frf_success=fr.success, frf_evaluations=fr.n_evaluations, frf_residuals=fr.n_residuals)
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the records here")
    ap.add_argument("--only", type=int, nargs="*", help="case numbers (0-based) to run")
    args = ap.parse_args(argv)
    out = {"python": platform.python_version(), "load_before": os.getloadavg(), "cases": []}
    for k, case in enumerate(CASES):
        if args.only is not None and k not in args.only:
            continue
        rec = bench(*case)
        out["cases"].append(rec)
        line = (f"{rec['case']}: modes {rec['modes_s']:.2f} s (build {rec['modes_build_s']:.2f} s, "
                f"{sum(m['points'] for m in rec['modes'])} points)")
        if "frf_s" in rec:
            line += f"; FRF {rec['frf_s']:.2f} s ({rec['frf_points']} points, build {rec['frf_build_s']:.2f} s)"
        print(line, flush=True)
        for m in rec["modes"]:
            print(f"    {m['mode']}: {m['motion']:<8s} {m['points']:4d} points {m['evaluations']:5d} evals "
                  f"{m['s']:6.2f} s  D_max {m['D_max']:.4g}  {m['message']}", flush=True)
    out["load_after"] = os.getloadavg()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
