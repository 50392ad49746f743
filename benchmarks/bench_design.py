"""Design optimisation benchmark (issue 5): IPOPT (simultaneous HB NLP + verification) against
scipy's differential evolution on continuation-evaluated max F_total.

Usage: python benchmarks/bench_design.py [CONFIG ...] [--json out.json]
(default: the shipped 2D problems). Prints a Markdown table for BENCHMARKS.md.

``--ipopt-json design.json`` (one config only) takes the IPOPT leg from an earlier
``wm-casadi optimize`` of the same config and H / N instead of repeating it (its verified
optimum, evaluations, wall time as recorded there). ``--de-wall S`` stops DE at the first
generation that ends after S seconds (a budget: the ratio is then a lower bound), and
``--de-progress FILE`` appends each generation's trace entry to FILE as a JSON line.
``--set SECTION.KEY=VALUE`` (repeatable, as in ``wm-casadi``) overrides every config for both legs,
e.g. a cheaper discretisation (``--set hb.harmonics=1 --set hb.points=32``); with ``--ipopt-json``
the design.json's ``[hb]`` must be the overridden config's (else the legs would not share an objective).

DE runs at most ``--de-maxiter`` generations of ``baseline_popsize x n_free`` members and stops
at the first generation whose best objective is within ``--target`` (relative) of IPOPT's
verified optimum: the table gives its cost to reach IPOPT's objective, or a lower bound.

Model evaluation = one evaluation of the HB equations (residual and/or derivatives) at one design
and one speed. IPOPT's count includes its warm-start and verification continuations. DE is bounded
(maxiter, popsize and the per-member continuation point cap baseline_max_points from [design]; no
polishing; one process), so its objective is what that budget buys.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dataclasses import asdict  # noqa: E402

from wm_casadi.design import DesignProblem, baseline, load_design_config, optimize, perturbations  # noqa: E402

DEFAULT = ["configs/opt_2d_linear_viscous.toml", "configs/opt_2d_friction.toml"]


def kkt(prob: DesignProblem, design: dict, step: float) -> dict:
    """The best verified move of +-step (fraction of the box) per parameter from ``design``."""
    moves = perturbations(prob, design, (step,))
    feas = [v for v in moves if v.feasible]
    best = min(feas, key=lambda v: v.max_total_force_N) if feas else None
    return {"step": step, "moves": len(moves), "best_design": None if best is None else best.design,
            "best_max_total_force_N": None if best is None else best.max_total_force_N}


def ipopt_from_json(path, prob: DesignProblem, hb=None) -> dict:
    """The IPOPT leg as recorded in an earlier ``wm-casadi optimize``'s design.json.

    ``hb`` (the config's ``[hb]`` as a dict), if given, must equal the design.json's ``hb``.
    """
    doc = json.loads(Path(path).read_text())
    if set(doc["design"]) != set(prob.free):
        raise SystemExit(f"{path}: its free parameters {sorted(doc['design'])} are not the config's "
                         f"{sorted(prob.free)}")
    if hb is not None and "hb" in doc:
        hb = json.loads(json.dumps(hb, default=str))  # as design.json writes it
        diff = {k: (doc["hb"].get(k), v) for k, v in hb.items() if doc["hb"].get(k) != v}
        if diff:
            raise SystemExit(f"{path}: its [hb] differs from the config's (design.json, config): {diff}")
    return {"design": doc["design"], "max_total_force_N": doc["max_total_force_N"],
            "rpm": doc.get("max_total_force_rpm"), "feasible": doc["feasible"], "success": doc["success"],
            "message": doc["message"], "wall_time_s": doc["wall_time_s"],
            "model_evaluations": doc["model_evaluations"]["total"],
            "nlp_evaluations": doc["model_evaluations"].get("nlp"), "iterations": doc["ipopt"]["iterations"],
            "solves": doc["ipopt"]["solves"], "formulation": doc.get("formulation"),
            "cases": [c["name"] for c in prob.cases], "from": str(path)}


def bench(path: str, de_maxiter: int, target_rel: float, kkt_step: float = 0.0, ipopt_json=None,
          de_wall=None, de_progress=None, overrides=()) -> dict:
    load = {"start": os.getloadavg()}
    cfg = load_design_config(ROOT / path, list(overrides))
    prob = DesignProblem(cfg)
    if ipopt_json:
        ip = ipopt_from_json(ipopt_json, prob, asdict(cfg.hb))
        th, kkt_row = None, None
    else:
        t = time.perf_counter()
        r = optimize(prob)
        t_ip = time.perf_counter() - t
        ip = {"design": r.design, "max_total_force_N": r.verified.max_total_force_N,
              "rpm": r.verified.max_total_force_rpm, "feasible": r.verified.feasible, "success": r.success,
              "message": r.message, "wall_time_s": t_ip, "model_evaluations": r.evaluations["total"],
              "nlp_evaluations": r.evaluations["nlp"], "iterations": sum(s["iterations"] for s in r.solves),
              "solves": len(r.solves), "formulation": r.formulation,
              "cases": [c["name"] for c in prob.cases]}
        th = prob.verify(prob.settings.thesis) if prob.settings.thesis else None
        kkt_row = kkt(prob, r.design, kkt_step) if kkt_step > 0 else None
    load["after_ipopt"] = os.getloadavg()
    prob2 = DesignProblem(cfg)
    # DE until its best (penalised) objective is within target_rel of IPOPT's verified optimum
    target = ip["max_total_force_N"] * (1 + target_rel) if ip["feasible"] else None

    def progress(e):
        if de_progress:
            with open(de_progress, "a") as fh:
                fh.write(json.dumps({**e, "loadavg": os.getloadavg(), "utc": time.strftime("%H:%M:%S", time.gmtime())})
                         + "\n")

    b = baseline(prob2, maxiter=de_maxiter, target=target, max_wall_s=de_wall, progress=progress)
    load["end"] = os.getloadavg()
    return {
        "config": path,
        "overrides": list(overrides),
        "hb": asdict(cfg.hb),
        "ipopt": ip,
        "thesis": None if th is None else {"design": th.design, "max_total_force_N": th.max_total_force_N,
                                            "rpm": th.max_total_force_rpm, "feasible": th.feasible},
        "kkt": kkt_row,
        "de": {"design": b.design, "max_total_force_N": b.verified.max_total_force_N,
               "feasible": b.verified.feasible, "wall_time_s": b.wall_time, "model_evaluations": b.evaluations,
               "continuations": b.continuations, "message": b.message, "target_N": target,
               "target_reached": b.target_reached, "maxiter": de_maxiter, "wall_budget_s": de_wall,
               "generations": len(b.trace), "trace": b.trace},
        "loadavg": load,
    }


def table(rows) -> str:
    lines = ["| problem | method | design | verified max F_total (N) | feasible | time (s) | model evals |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        name = Path(r["config"]).stem
        if r.get("overrides"):
            name += " (" + ", ".join(r["overrides"]) + ")"
        f = lambda d: ", ".join(f"{k} {v:.5g}" for k, v in d.items())  # noqa: E731
        i, d = r["ipopt"], r["de"]
        method = {"reduced": "IPOPT (reduced)", "simultaneous": "IPOPT (simultaneous)",
                  "search": "Nelder-Mead (search)"}.get(i.get("formulation"), "IPOPT")
        if i.get("cases"):
            name += f" ({len(i['cases'])} load cases: worst case)"
        lines.append(f"| {name} | {method} | {f(i['design'])} | {i['max_total_force_N']:.2f} | {i['feasible']} | "
                     f"{i['wall_time_s']:.1f} | {i['model_evaluations']} |")
        lines.append(f"| | DE | {f(d['design'])} | {d['max_total_force_N']:.2f} | {d['feasible']} | "
                     f"{d['wall_time_s']:.1f} | {d['model_evaluations']} |")
        if r["thesis"]:
            t = r["thesis"]
            lines.append(f"| | thesis design | {f(t['design'])} | {t['max_total_force_N']:.2f} | {t['feasible']} | | |")
        k = r.get("kkt")
        if k and k["best_max_total_force_N"] is not None:
            lines.append(f"| | best of {k['moves']} moves of +-{100 * k['step']:g} % of the box (KKT sanity) | "
                         f"{f(k['best_design'])} | {k['best_max_total_force_N']:.2f} "
                         f"({100 * (k['best_max_total_force_N'] / i['max_total_force_N'] - 1):+.2f} %) | yes | | |")
        hit = d.get("target_reached")
        if hit:
            lines.append(f"| | DE at {d['target_N']:.2f} N (first generation within target) | | | | "
                         f"{hit['wall_time_s']:.1f} | {hit['model_evaluations']} |")
            lines.append(f"| | ratio DE-to-target/IPOPT | | | | {hit['wall_time_s'] / i['wall_time_s']:.1f}x | "
                         f"{hit['model_evaluations'] / max(i['model_evaluations'], 1):.1f}x |")
        else:
            lines.append(f"| | DE did not reach {d.get('target_N') or float('nan'):.2f} N in "
                         f"{d.get('generations', d.get('maxiter'))} generations | | | | "
                         f">= {d['wall_time_s'] / i['wall_time_s']:.1f}x | "
                         f">= {d['model_evaluations'] / max(i['model_evaluations'], 1):.1f}x |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("configs", nargs="*", default=DEFAULT)
    ap.add_argument("--json", default=None)
    ap.add_argument("--de-maxiter", type=int, default=40, help="DE generations at most")
    ap.add_argument("--target", type=float, default=0.005,
                    help="DE stops within this relative excess over IPOPT's verified optimum")
    ap.add_argument("--kkt", type=float, default=0.0,
                    help="also verify the optimum moved by +-this fraction of the box per parameter")
    ap.add_argument("--ipopt-json", default=None,
                    help="take the IPOPT leg from this design.json of an earlier optimize (one config only)")
    ap.add_argument("--de-wall", type=float, default=None,
                    help="stop DE at the first generation ending after this many seconds")
    ap.add_argument("--de-progress", default=None, help="append each DE generation's trace to this file")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config value for both legs (repeatable), as in wm-casadi")
    a = ap.parse_args()
    if a.ipopt_json and len(a.configs) != 1:
        ap.error("--ipopt-json needs exactly one config")
    rows = []
    for c in a.configs:
        rows.append(bench(c, a.de_maxiter, a.target, a.kkt, a.ipopt_json, a.de_wall, a.de_progress,
                          a.set))
        print(json.dumps(rows[-1], indent=1, default=str), file=sys.stderr)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
    print(table(rows))


if __name__ == "__main__":
    main()
