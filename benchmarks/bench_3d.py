"""Benchmark of the 3D drum (issue 4): Jenkins frequency response and HB graph cost.

1. 3D Jenkins (configs/3d_friction.toml, Table 4.1, e1 = 0.1 m) frequency response
   over 1-150 rad/s by arc-length continuation, H = 1 (N = 32, continuation.step_max = 1;
   N = 32 is within 0.5 % of N = 64 in max F_total) and H = 12 (N = 512).
   Gravity on (the stiff, physical model); the gravity-off (thesis) branch is also
   tried at H = 1 and its outcome recorded. If ``--h12-omega-max`` is below 150 the
   H = 12 branch is measured over 1..that speed and its cost extrapolated to the
   full range by the time per accepted point times the H = 1 full-range point count
   scaled by the ratio of the two point counts over the reduced range (stated in the
   output).
2. Graph build time and memory of the 3D Jenkins HB residual + Jacobian at H = 12,
   N = 512 with ``HBSettings(graph="sx")`` and ``graph="mx"``: build wall time,
   peak RSS of a fresh process (``resource.getrusage``), CasADi ``n_nodes`` of the
   Jacobian function, and the time of one Jacobian evaluation. Each graph is built
   in its own subprocess so the peaks do not mix.

Run: ``python benchmarks/bench_3d.py [--h12-omega-max 20] [--markdown BENCHMARKS.md]``;
``--h1-only`` runs and prints just the H = 1 gravity-on branch.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## 3D drum"


def _graph_child(graph: str, H: int, N: int) -> dict:
    """Build the H/N 3D Jenkins HB in this process and measure it."""
    import resource

    import numpy as np

    from wm_casadi.hb import HarmonicBalance, HBSettings
    from wm_casadi.models import build_model

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    _, m = build_model("3d", {"e1": 0.1}, {"damper": "jenkins", "gravity": True})
    t0 = time.perf_counter()
    hb = HarmonicBalance(m, HBSettings(harmonics=H, points=N, graph=graph))
    x = hb.zero()
    hb.jacobian(x, 10.0, m.param_values)  # forces the build of every function used
    t_build = time.perf_counter() - t0
    t1 = time.perf_counter()
    n_eval = 3
    for _ in range(n_eval):
        hb.jacobian(x + 1e-3, 10.0, m.param_values)
    t_eval = (time.perf_counter() - t1) / n_eval
    nodes = None
    try:
        nodes = int(hb.f_jacobian.n_nodes())
    except Exception:  # noqa: BLE001 - n_nodes exists for SX and MX functions; keep the timing if not
        pass
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"graph": graph, "H": H, "N": N, "n_x": hb.n_x, "build_s": t_build, "jacobian_eval_s": t_eval,
            "n_nodes": nodes, "peak_rss_MB": rss1 / 1024.0, "rss_before_MB": rss0 / 1024.0}


def graph_cost(graph: str, H: int = 12, N: int = 512) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", graph, str(H), str(N)],
                         capture_output=True, text=True, cwd=ROOT, check=False)
    if out.returncode != 0:
        return {"graph": graph, "H": H, "N": N, "error": out.stderr.strip().splitlines()[-1:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


# H = 1 settings: the step cap 0.2 (scaled units) of the config would need ~1700 points on this
# branch (the amplitudes reach ~50 scaled units); 1.0 still follows every stick-slip kink
H1 = {"N": 32, "step_max": 1.0}


def response(H: int, N: int, omega_max: float, gravity: bool, step_max: float | None = None) -> dict:
    from wm_casadi.config import load_config
    from wm_casadi.run import run

    over = [f"hb.harmonics={H}", f"hb.points={N}", f"continuation.omega_max={omega_max}",
            f"model.gravity={'true' if gravity else 'false'}"]
    if step_max is not None:
        over.append(f"continuation.step_max={step_max}")
    cfg = load_config(ROOT / "configs" / "3d_friction.toml", over)
    t0 = time.perf_counter()
    res = run(cfg, progress=False)
    wall = time.perf_counter() - t0
    s = res.summary
    pk = s["peaks"].get("F_total", {})
    return {"H": H, "N": N, "omega_max": omega_max, "gravity": gravity, "step_max": cfg.continuation.step_max,
            "wall_s": wall, "evaluations": s["solver"]["evaluations"],
            "residual_evaluations": s["solver"]["residual_evaluations"],
            "continuation_s": s["solver"]["wall_time_s"], "points": len(res.response),
            "folds": len(s["folds"]), "success": bool(res.success), "message": res.response.message,
            "max_F_total": pk.get("value"), "rpm_at_max": pk.get("rpm")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h12-omega-max", type=float, default=20.0,
                    help="upper speed of the measured H = 12 branch (rad/s; 150 = full range)")
    ap.add_argument("--markdown", help="append/replace the '3D drum' section of this file")
    ap.add_argument("--h1-only", action="store_true", help="only the H = 1 gravity-on branch")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(_graph_child(a.child[0], int(a.child[1]), int(a.child[2]))))
        return 0

    rows = []
    r1 = response(1, H1["N"], 150.0, True, H1["step_max"])
    rows.append(r1)
    print("H=1 full:", r1, flush=True)
    if a.h1_only:
        return 0
    r1off = response(1, H1["N"], 150.0, False, H1["step_max"])
    print("H=1 gravity off:", r1off, flush=True)
    wr = a.h12_omega_max
    r1r = response(1, H1["N"], wr, True, H1["step_max"]) if wr < 150.0 else r1
    r12 = response(12, 512, wr, True)
    print("H=1 reduced:", r1r, "\nH=12:", r12, flush=True)
    if wr < 150.0 and r12["points"]:
        est_points = r1["points"] * r12["points"] / max(r1r["points"], 1)
        est = r12["continuation_s"] / r12["points"] * est_points
    else:
        est = r12["continuation_s"]
    # a pure-SX graph at H = 12, N = 512 needs tens of millions of nodes (several GB on this
    # shared machine): it is measured at N = 32 and 64 and extrapolated linearly in N (the
    # SX Jacobian graph grows with N x n_x); MX is measured at the target size
    graphs = [graph_cost("sx", 12, 32), graph_cost("sx", 12, 64), graph_cost("mx", 12, 64),
              graph_cost("mx", 12, 128), graph_cost("mx", 12, 512)]
    sx = [g for g in graphs if g["graph"] == "sx" and "error" not in g]
    if len(sx) == 2:
        f = (512 - sx[0]["N"]) / (sx[1]["N"] - sx[0]["N"])
        ext = {"graph": "sx (extrapolated)", "H": 12, "N": 512, "n_x": sx[1]["n_x"]}
        for k in ("build_s", "jacobian_eval_s", "n_nodes", "peak_rss_MB"):
            ext[k] = sx[0][k] + f * (sx[1][k] - sx[0][k])
        graphs.append(ext)
    for g in graphs:
        print("graph:", g, flush=True)

    lines = [SECTION, "",
             f"`python benchmarks/bench_3d.py --h12-omega-max {wr:g}` on {platform.machine()} "
             f"({os.cpu_count()} cores shared with other jobs), {datetime.date.today()}; "
             "3D Jenkins = configs/3d_friction.toml (Table 4.1, e1 = 0.1 m).", "",
             "| case | range rad/s | points | folds | continuation s | max F_total N (rpm) | note |",
             "|---|---|---|---|---|---|---|"]
    for r, note in ((r1, "target < 3 s"), (r1off, "gravity off (thesis)"),
                    (r1r, "reduced range, for the extrapolation") if wr < 150.0 else (None, ""),
                    (r12, f"measured; full range extrapolated: {est:.0f} s" if wr < 150.0 else "")):
        if r is None:
            continue
        mf = f"{r['max_F_total']:.1f} ({r['rpm_at_max']:.0f})" if r["max_F_total"] is not None else "-"
        g = "on" if r["gravity"] else "off"
        msg = "" if r["success"] else f" FAILED: {r['message'][:80]}"
        lines.append(f"| H = {r['H']}, N = {r['N']}, gravity {g} | 1-{r['omega_max']:g} | {r['points']} | "
                     f"{r['folds']} | {r['continuation_s']:.2f} | {mf} | {note}{msg} |")
    lines += ["", "HB residual + Jacobian graph, 3D Jenkins, H = 12 (one fresh process each; pure SX at N = 512 "
              "extrapolated linearly in N from N = 32, 64):", "",
              "| graph | N | n_x | build s | one Jacobian s | n_nodes | peak RSS MB |", "|---|---|---|---|---|---|---|"]
    for g in graphs:
        if "error" in g:
            lines.append(f"| {g['graph']} | {g['N']} | - | - | - | - | error: {g['error']} |")
        else:
            lines.append(f"| {g['graph']} | {g['N']} | {g['n_x']} | {g['build_s']:.2f} | "
                         f"{g['jacobian_eval_s']:.3f} | {g['n_nodes']:.0f} | {g['peak_rss_MB']:.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.markdown:
        p = Path(a.markdown)
        old = p.read_text() if p.exists() else ""
        if SECTION in old:
            head, rest = old.split(SECTION, 1)
            nxt = rest.find("\n## ")
            tail = rest[nxt + 1:] if nxt >= 0 else ""
            new = head + text + ("\n" + tail if tail else "")
        else:
            new = old.rstrip("\n") + "\n\n" + text
        from wm_casadi.io import atomic_write_bytes

        atomic_write_bytes(p, new.encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
