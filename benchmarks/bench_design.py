"""Design optimisation benchmark (issue 5): IPOPT (simultaneous HB NLP + verification) against
scipy's differential evolution on continuation-evaluated max F_total.

Usage: python benchmarks/bench_design.py [CONFIG ...] [--json out.json]
(default: the shipped 2D problems). Prints a Markdown table for BENCHMARKS.md.

Model evaluation = one evaluation of the HB equations (residual and/or derivatives) at one design
and one speed. IPOPT's count includes its warm-start and verification continuations. DE is bounded
(maxiter, popsize and the per-member continuation point cap baseline_max_points from [design]; no
polishing; one process), so its objective is what that budget buys.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from wm_casadi.design import DesignProblem, baseline, load_design_config, optimize  # noqa: E402

DEFAULT = ["configs/opt_2d_linear_viscous.toml", "configs/opt_2d_friction.toml"]


def bench(path: str) -> dict:
    cfg = load_design_config(ROOT / path)
    prob = DesignProblem(cfg)
    t = time.perf_counter()
    r = optimize(prob)
    t_ip = time.perf_counter() - t
    th = prob.verify(prob.settings.thesis) if prob.settings.thesis else None
    prob2 = DesignProblem(cfg)
    b = baseline(prob2)
    return {
        "config": path,
        "ipopt": {"design": r.design, "max_total_force_N": r.verified.max_total_force_N,
                  "rpm": r.verified.max_total_force_rpm, "feasible": r.verified.feasible, "success": r.success,
                  "message": r.message, "wall_time_s": t_ip, "model_evaluations": r.evaluations["total"],
                  "nlp_evaluations": r.evaluations["nlp"], "iterations": sum(s["iterations"] for s in r.solves),
                  "solves": len(r.solves)},
        "thesis": None if th is None else {"design": th.design, "max_total_force_N": th.max_total_force_N,
                                            "rpm": th.max_total_force_rpm, "feasible": th.feasible},
        "de": {"design": b.design, "max_total_force_N": b.verified.max_total_force_N,
               "feasible": b.verified.feasible, "wall_time_s": b.wall_time, "model_evaluations": b.evaluations,
               "continuations": b.continuations, "message": b.message},
    }


def table(rows) -> str:
    lines = ["| problem | method | design | verified max F_total (N) | feasible | time (s) | model evals |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        name = Path(r["config"]).stem
        f = lambda d: ", ".join(f"{k} {v:.5g}" for k, v in d.items())  # noqa: E731
        i, d = r["ipopt"], r["de"]
        lines.append(f"| {name} | IPOPT | {f(i['design'])} | {i['max_total_force_N']:.2f} | {i['feasible']} | "
                     f"{i['wall_time_s']:.1f} | {i['model_evaluations']} |")
        lines.append(f"| | DE | {f(d['design'])} | {d['max_total_force_N']:.2f} | {d['feasible']} | "
                     f"{d['wall_time_s']:.1f} | {d['model_evaluations']} |")
        if r["thesis"]:
            t = r["thesis"]
            lines.append(f"| | thesis design | {f(t['design'])} | {t['max_total_force_N']:.2f} | {t['feasible']} | | |")
        lines.append(f"| | ratio DE/IPOPT | | | | {d['wall_time_s'] / i['wall_time_s']:.1f}x | "
                     f"{d['model_evaluations'] / max(i['model_evaluations'], 1):.1f}x |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("configs", nargs="*", default=DEFAULT)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = []
    for c in a.configs:
        rows.append(bench(c))
        print(json.dumps(rows[-1], indent=1, default=str), file=sys.stderr)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
    print(table(rows))


if __name__ == "__main__":
    main()
