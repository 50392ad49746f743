"""Benchmark of the 2D drum model (issue 3): one full response, and every Chapter 3 study.

1. Full 0-150 rad/s response of ``configs/2d_friction.toml`` (Jenkins dampers, gravity
   on, 128 points) with H = 1 (target < 1 s) and H = 8 (target < 5 s), through
   :func:`wm_casadi.run.run`; split into HB build (CasADi graph + Functions),
   continuation, postprocess (the output table: amplitudes and forces re-marched on
   512 phases per point) and Hill stability of every point. Stability is what
   ``wm-casadi run`` adds by default; it is timed only with ``--with-stability``
   (for H = 8 it costs minutes: see BENCHMARKS.md).
2. Every ``studies/fig3_*.toml`` end to end (``run_study`` + ``write_study``: all
   cases, CSV, JSON, PNGs into out/studies/<name>) with the study's own settings, wall
   time per study.

Run: ``python benchmarks/bench_2d.py [--with-stability] [--no-studies] [--workers N]
[--markdown BENCHMARKS.md]`` (appends/replaces the "2D drum" section).
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import casadi
import numpy as np

from wm_casadi.config import load_config
from wm_casadi.run import run
from wm_casadi.study import load_study, run_study, write_study

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## 2D drum: full response and Chapter 3 studies"
TARGETS = {1: 1.0, 8: 5.0}
STABILITY_NOTE = (
    "- Hill stability (`output.stability`, on by default in `wm-casadi run`) is extra. Measured once before the "
    "Broyden corrector and `output.stability = \"auto\"` (code at commit 3297644, same machine, load ~2): "
    "H = 8 took 420 s in all: 61 s continuation (1059 points, 1 gap), 352 s Hill (79 s for the points, 273 s "
    "bisecting 134 stability changes, mostly noise of the approximate Jenkins exponents); H = 1: 5 s in all, 2 s Hill. "
    "The viscous H = 8 case of `fig3_02_05_viscous_gravity` (stability on) still spends ~95 s of its 103 s in Hill.")


def bench_response(H: int, stability: bool) -> dict:
    cfg = load_config(ROOT / "configs" / "2d_friction.toml", [f"hb.harmonics={H}"])
    t0 = time.perf_counter()
    res = run(cfg, progress=False, stability=stability)
    wall = time.perf_counter() - t0
    s = res.summary["solver"]
    st = res.summary.get("stability", {})
    return {"H": H, "unknowns": s["unknowns"], "points": len(res.table["omega"]), "folds": len(res.summary["folds"]),
            "gaps": len(res.summary["gaps"]), "success": res.success, "wall": wall, "build": s["build_time_s"],
            "cont": s["wall_time_s"], "post": s["postprocess_time_s"] - st.get("time_points_s", 0.0)
            - st.get("time_locate_s", 0.0),
            "stab": (st.get("time_points_s", 0.0) + st.get("time_locate_s", 0.0)) if stability else None,
            "ms_per_point": 1e3 * s["wall_time_s"] / max(1, len(res.table["omega"])),
            "evaluations": s["evaluations"], "residual_evaluations": s.get("residual_evaluations", 0),
            "F_total": res.summary["peaks"]["F_total"]}


def bench_studies(workers: int | None) -> list:
    rows = []
    out_root = ROOT / "out" / "studies"  # the CLI default: the run refreshes the figures
    for f in sorted((ROOT / "studies").glob("fig3_*.toml")):
        t0 = time.perf_counter()
        study = load_study(f)
        col = run_study(study, workers=workers, progress=False)
        summ = write_study(study, out_root / f.stem, col)
        wall = time.perf_counter() - t0
        cases = summ["cases"]
        rows.append({"study": f.name, "runs": len(cases), "wall": wall,
                     "cpu_sum": sum(c.get("wall_time_s", 0.0) for c in cases if c.get("ok")),
                     "failed": sum(1 for c in cases if not c.get("ok") or not c.get("success"))})
        print(f"  {f.name}: {len(cases)} runs, {wall:.1f} s", flush=True)
    return rows


def markdown(resp, studies, args, total) -> str:
    load = os.getloadavg()[0]
    lines = [SECTION, "",
             f"`python benchmarks/bench_2d.py{' --with-stability' if args.with_stability else ''}` on "
             f"{datetime.date.today()}, {os.cpu_count()} cores shared with other engineers' jobs "
             f"(1-min load {load:.1f} at the end), Python {platform.python_version()}, casadi {casadi.__version__}; "
             f"whole script {total:.0f} s.", "",
             "### Full 0-150 rad/s response of `configs/2d_friction.toml` (Jenkins, gravity on, N = 128)", "",
             "| H | unknowns | points | folds | gaps | build s | continuation s | postprocess s | stability s | "
             "total s | target | met | max F_total |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in resp:
        tot = r["build"] + r["cont"] + r["post"]
        tgt = TARGETS[r["H"]]
        stab = "-" if r["stab"] is None else f"{r['stab']:.1f}"
        lines.append(f"| {r['H']} | {r['unknowns']} | {r['points']} | {r['folds']} | {r['gaps']} | {r['build']:.2f} | "
                     f"{r['cont']:.2f} | {r['post']:.2f} | {stab} | "
                     f"{tot:.2f} | < {tgt:g} | {'yes' if tot < tgt else 'no'} | "
                     f"{r['F_total']['value']:.1f} N at {r['F_total']['rpm']:.1f} rpm |")
    lines += ["", "total = build + continuation + postprocess (without stability; `wm-casadi run` adds the "
              "stability column unless it is skipped).", ""]
    for r in resp:
        tot = r["build"] + r["cont"] + r["post"]
        lines.append(f"- H = {r['H']}: continuation {100 * r['cont'] / tot:.0f} % ({r['ms_per_point']:.2f} ms per "
                     f"accepted point, {r['evaluations']} Jacobian + {r['residual_evaluations']} residual evaluations), "
                     f"postprocess {100 * r['post'] / tot:.0f} % (the output table re-marches the Jenkins forces on "
                     f"512 phases at every point), build {100 * r['build'] / tot:.0f} %.")
    lines += [STABILITY_NOTE, ""]
    if studies:
        lines += ["### Chapter 3 studies end to end (`studies/fig3_*.toml`)", "",
                  "| study | runs | wall s | sum of continuation s | runs not reaching 150 rad/s |", "|---|---|---|---|---|"]
        for r in studies:
            lines.append(f"| {r['study']} | {r['runs']} | {r['wall']:.1f} | {r['cpu_sum']:.1f} | {r['failed']} |")
        lines.append(f"| **all** | {sum(r['runs'] for r in studies)} | {sum(r['wall'] for r in studies):.1f} | "
                     f"{sum(r['cpu_sum'] for r in studies):.1f} | {sum(r['failed'] for r in studies)} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def write_section(path: Path, text: str):
    old = path.read_text() if path.exists() else ""
    if SECTION in old:
        head, rest = old.split(SECTION, 1)
        nxt = rest.find("\n## ")
        new = head + text + (rest[nxt + 1:] if nxt >= 0 else "")
    else:
        new = old.rstrip("\n") + ("\n\n" if old else "") + text
    tmp = path.with_suffix(".tmp")
    tmp.write_text(new)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--with-stability", action="store_true", help="also time Hill stability (minutes for H = 8)")
    ap.add_argument("--no-studies", action="store_true", help="skip the Chapter 3 studies")
    ap.add_argument("--workers", type=int, default=None, help="study processes (default: all cores)")
    ap.add_argument("--markdown", help="write the section into this file (e.g. BENCHMARKS.md)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    resp = []
    for H in (1, 8):
        r = bench_response(H, args.with_stability)
        resp.append(r)
        print(f"2d_friction H={H}: build {r['build']:.2f} s, continuation {r['cont']:.2f} s, postprocess "
              f"{r['post']:.2f} s" + ("" if r["stab"] is None else f", stability {r['stab']:.1f} s")
              + f"; {r['points']} points ({r['ms_per_point']:.2f} ms each), {r['evaluations']} Jacobian and "
              f"{r['residual_evaluations']} residual evaluations; target < {TARGETS[H]:g} s", flush=True)
    studies = [] if args.no_studies else bench_studies(args.workers)
    total = time.perf_counter() - t0
    text = markdown(resp, studies, args, total)
    if not studies and args.markdown and Path(args.markdown).exists():
        # keep the studies table of the last full run (marked as such)
        old = Path(args.markdown).read_text()
        key = "### Chapter 3 studies end to end"
        if SECTION in old and key in old.split(SECTION, 1)[1]:
            body = old.split(SECTION, 1)[1]
            nxt = body.find("\n## ")
            body = body[:nxt + 1] if nxt >= 0 else body
            kept = body[body.index(key):].rstrip("\n")
            if "(kept from an earlier full run)" not in kept:
                kept = kept.replace(key, key + " (kept from an earlier full run)", 1)
            text += "\n" + kept + "\n"
    print(text)
    if args.markdown:
        write_section(Path(args.markdown), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
