"""Command-line interface: ``wm-casadi run | eom | ...``.

Bad input (unknown keys, values out of range, missing files, unusable output
folders, problems too large for this machine) prints one line
``wm-casadi: error: <message>`` and exits with code 2 before anything is computed
or written. A continuation that stops early writes what it computed and exits
with code 1. SIGINT exits with 130 and SIGTERM with 143, leaving the result
folder as it was (a sweep keeps its journal and marks itself interrupted).
A result folder is written as one set (see :class:`wm_casadi.io.ResultFolder`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import ConfigError


def _default_out(config_path: str, sub: str = "") -> Path:
    stem = Path(config_path).stem
    return Path("out") / (f"{stem}{sub}")


def _out_path(args, default: Path) -> Path:
    """``--out`` (refused when given empty) or the command's default folder."""
    if args.out is None:
        return default
    if not args.out.strip():
        raise ConfigError("--out: empty path; give a folder or leave --out out")
    return Path(args.out)


def _folder(args, default: Path, command: str):
    """The checked (not yet written) result folder of a command: ``--out`` or ``default``."""
    from .io import ResultFolder

    out = _out_path(args, default)
    src = getattr(args, "config", None) or getattr(args, "study", None)
    return ResultFolder(out, "--out", info={"command": command, "input": str(src),
                                            "overrides": list(getattr(args, "set", []) or [])})


def _number(kind, lo=None, lo_open=False, hi=None):
    """argparse type: a finite int/float within bounds (argparse prints usage + one error line, exit 2)."""
    import math

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: not {'an integer' if kind is int else 'a number'}")
        if kind is float and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise argparse.ArgumentTypeError(f"{text}: must be {'>' if lo_open else '>='} {lo:g}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{text}: must be <= {hi:g}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def cmd_run(args) -> int:
    from .config import load_config
    from .run import run, write_run

    from .resources import check_hb

    cfg = load_config(args.config, args.set, check_design=True)
    check_hb(cfg)
    folder = _folder(args, _default_out(args.config), "run")
    out = folder.folder
    plots = cfg.output.plots and not args.no_plots
    # a second process builds the model too (if two runs fit in memory), analyses half of the
    # stability batches and draws the figures while this one computes; a lost worker only means
    # that all is done here
    import contextlib

    from .resources import available_memory, run_memory_estimate
    from .worker import RunWorker

    twice = 2.0 * run_memory_estimate(cfg) <= available_memory()
    # (forked once run() has built the model: ready at once, with no imports or build of its own)
    worker = (RunWorker(figures=plots, config=cfg if cfg.output.stability != "off" and twice else None, fork=True)
              if _worker_wanted() else contextlib.nullcontext())
    with worker as helper, folder as stage:
        result = run(cfg, progress=args.progress, worker=helper)
        write_run(result, stage, plots=plots, worker=helper)
    s = result.summary
    print(f"{len(result.response)} points, {len(s['folds'])} folds, "
          f"{s['solver']['wall_time_s']:.2f} s continuation -> {out}")
    for k in ("F_total", "F_peak") + tuple(f"amp_{d}" for d in result.response.hb.model.dofs):
        if k in s["peaks"]:
            pk = s["peaks"][k]
            print(f"  max {k:<10s} = {pk['value']:.6g} at {pk['omega']:.4g} rad/s ({pk['rpm']:.1f} rpm)")
    for w in s["warnings"]:
        print(f"  warning: {w}")
    if not result.success:
        print(f"wm-casadi: {result.response.message} (partial branch written)", file=sys.stderr)
        return 1
    return 0


def _worker_wanted() -> bool:
    """Whether ``run`` starts its second process: two usable CPUs, and ``WM_CASADI_WORKER`` not 0."""
    import os

    env = os.environ.get("WM_CASADI_WORKER", "1").strip()
    if env not in ("0", "1"):
        raise ConfigError(f"WM_CASADI_WORKER = {env!r}: must be 0 (no second process) or 1 (the default)")
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cpus = os.cpu_count() or 1
    # on one CPU the worker's imports and drawing only take time from the run
    return env == "1" and cpus >= 2


def cmd_eom(args) -> int:
    import json

    from .config import load_config
    from .eom import eom_report, format_eom

    cfg = load_config(args.config, args.set)
    definition, model = cfg.build()
    # the definition carries the parameter units (instance-level for the chain's elements)
    report = eom_report(model, definition)
    if args.format == "json":
        from .io import _jsonable

        print(json.dumps(_jsonable(report), indent=2))
    elif args.format == "text":
        print(format_eom(report))
    else:  # latex / markdown: a document (and the per-DOF equations as a PNG) in the output folder
        from .eom import format_latex, format_markdown, plot_equations
        from .io import atomic_write_text

        out = Path(args.out) if args.out else _default_out(args.config)
        png = None if args.no_png else "eom.png"
        if args.format == "latex":
            path = atomic_write_text(out / "eom.tex", format_latex(report))
        else:
            path = atomic_write_text(out / "eom.md", format_markdown(report, png))
        written = [path]
        if png:
            written.append(plot_equations(report, out / png))
        print("eom: " + ", ".join(str(p) for p in written))
    return 0


def cmd_verify(args) -> int:
    import math

    from .config import load_config
    from .continuation import RPM

    cfg = load_config(args.config, args.set)
    oms = [r / RPM for r in args.rpm]
    c = cfg.continuation
    for r, om in zip(args.rpm, oms):
        if not c.omega_min <= om <= c.omega_max:
            raise ConfigError(f"--rpm {r:g}: outside the continuation range "
                              f"{c.omega_min * RPM:.4g}..{c.omega_max * RPM:.4g} rpm of the config")
    from .resources import check_hb

    check_hb(cfg)
    folder = _folder(args, _default_out(args.config, "_verify"), "verify")
    out = folder.folder
    with folder as stage:
        res, doc, model = _verify(cfg, args, oms, stage)
    print(f"verify: {len(res.points)} HB solutions at {len(oms)} speeds -> {out}")
    for p in res.points:
        st = "stable" if p.hill.stable else "unstable"
        line = f"  {p.rpm:8.2f} rpm  Hill {st:<8s} max|mu| {max(abs(p.hill.multipliers)):.6f}"
        if p.monodromy is not None and p.monodromy.success:
            line += f"  monodromy {abs(p.monodromy.multipliers[0]):.6f}  |dmu| {p.multiplier_error:.1e}"
        for chk in (p.from_hb, p.from_rest):
            if chk is not None:
                e = float(max(chk.amplitude_error)) if len(chk.amplitude_error) else math.nan
                line += f"  from {chk.start}: amp err {e:.1e}" + ("" if chk.success else " (not periodic)")
        print(line)
    if not res.success:
        print(f"wm-casadi: verify: {res.message}", file=sys.stderr)
        return 1
    return 0


def _verify(cfg, args, oms, out):
    """The computation of ``verify`` writing into ``out``: (VerifyResult, verify.json document, model)."""
    from .continuation import frequency_response
    from .hb import HarmonicBalance
    from .io import write_json
    from .verify import VerifySettings, plot_verify, verify_branch

    c = cfg.continuation
    _, model = cfg.build()
    hb = HarmonicBalance(model, cfg.hb)
    fr = frequency_response(hb, c)
    vs = VerifySettings(max_periods=args.max_periods, from_rest=not args.no_rest)
    res = verify_branch(fr, oms, vs)
    doc = {"config": cfg.resolved(), "success": res.success, "message": res.message,
           "hb_continuation_time_s": res.hb_time_s, "hb_points": len(fr),
           "hb_time_per_point_s": res.hb_time_s / max(len(fr), 1), "verify_time_s": res.verify_time_s,
           "method": {"integrator": "scipy DOP853 with exact stick/slip events (wm_casadi.timesim)",
                      "rtol": vs.rtol, "steady_state_tol": vs.tol,
                      "monodromy": "shooting Newton + central finite differences over one period, "
                                   f"eps = {vs.eps:g} of each state scale",
                      "hill": "wm_casadi.stability (AFT Jacobian for Jenkins elements)"},
           "points": [p.to_dict(model.dofs) for p in res.points]}
    write_json(out / "verify.json", doc)
    if not args.no_plots and res.points:
        plot_verify(res, model, out / "verify.png", title=f"{Path(args.config).name}: HB (lines) vs time "
                    "integration (o from HB, x from rest)")
    return res, doc, model


def cmd_runup(args) -> int:
    from .config import load_config
    from .continuation import RPM
    from .resources import check_hb, check_runup
    from .runup import RunupSettings

    cfg = load_config(args.config, args.set)
    c = cfg.continuation
    om0 = (args.from_rpm / RPM) if args.from_rpm is not None else c.omega_min
    settings = RunupSettings(om0, args.to_rpm / RPM, args.seconds, start=args.start)
    check_runup(settings)
    if not args.no_hb or args.start == "hb":
        check_hb(cfg)
    folder = _folder(args, _default_out(args.config, "_runup"), "runup")
    out = folder.folder
    with folder as stage:
        res, summ, key = _runup(cfg, args, settings, stage)
    env = res.envelope
    print(f"runup: {len(env['t'])} revolutions in {res.time_s:.2f} s -> {out}")
    if "runup_max" in summ:
        print(f"  run-up max {key} = {summ['runup_max']['value']:.6g} at {summ['runup_max']['rpm']:.1f} rpm")
    if "hb_max" in summ:
        print(f"  HB max     {key} = {summ['hb_max']['value']:.6g} at {summ['hb_max']['rpm']:.1f} rpm")
    if not res.success:
        print(f"wm-casadi: runup: {res.message}", file=sys.stderr)
        return 1
    return 0


def _runup(cfg, args, settings, out):
    """The computation of ``runup`` writing into ``out``: (RunupResult, runup.json document, max key)."""
    import dataclasses

    from .continuation import RPM, frequency_response
    from .hb import HarmonicBalance
    from .io import write_csv, write_json
    from .postprocess import response_table
    from .runup import plot_runup, simulate_runup
    from .stability import branch_stability

    c = cfg.continuation
    om0 = settings.omega_start
    _, model = cfg.build()
    hb = HarmonicBalance(model, cfg.hb)
    res = simulate_runup(hb, settings)
    table = None
    if not args.no_hb:
        cs = dataclasses.replace(c, omega_min=min(c.omega_min, om0), omega_max=max(settings.omega_end, om0 * 1.0001))
        fr = frequency_response(hb, cs)
        table = response_table(fr, cfg.output.fine_points)
        if len(fr):
            table["stable"] = branch_stability(fr).stable
    write_csv(out / "runup.csv", res.envelope)
    if table is not None:
        write_csv(out / "runup_hb.csv", table)
    env = res.envelope
    summ = {"config": cfg.resolved(), "success": res.success, "message": res.message,
            "omega_start": settings.omega_start, "omega_end": settings.omega_end, "seconds": settings.seconds,
            "start": settings.start, "revolutions": int(len(env["t"])), "stick_slip_events": res.events,
            "integration_time_s": res.time_s,
            "note": "no dOmega/dt (tangential unbalance) force in the model contract"}
    key = "F_total" if model.n_force else f"amp_{model.dofs[0]}"
    if len(env["t"]):
        i = int(env[key].argmax())
        summ["runup_max"] = {"quantity": key, "value": float(env[key][i]), "rpm": float(env["rpm"][i])}
    if table is not None and len(table["rpm"]):
        j = int(table[key].argmax())
        summ["hb_max"] = {"quantity": key, "value": float(table[key][j]), "rpm": float(table["rpm"][j])}
    write_json(out / "runup.json", summ)
    if not args.no_plots:
        plot_runup(res, model, table, out / "runup.png",
                   title=f"{Path(args.config).name}: run-up {settings.omega_start * RPM:.0f} -> "
                         f"{settings.omega_end * RPM:.0f} rpm in {settings.seconds:g} s over the HB curve")
    return res, summ, key


def cmd_study(args) -> int:
    from .study import load_study, run_study, write_study

    from .resources import check_hb

    study = load_study(args.study)
    for job in _study_configs(study):
        check_hb(job)
    folder = _folder(args, Path("out") / "studies" / Path(args.study).stem, "study")
    out = folder.folder
    with folder as stage:
        collected = run_study(study, workers=args.workers, progress=args.progress)
        summary = write_study(study, stage, collected)
    failed = [c for c in summary["cases"] if not c.get("ok") or not c.get("success")]
    for c in summary["cases"]:
        tag = c["label"] + (f" @ {c['grid_value']:g}" if "grid_value" in c else "")
        if not c.get("ok"):
            print(f"  {tag}: FAILED {c['error']}")
            continue
        pk = c["peaks"].get("F_total") or next(iter(c["peaks"].values()), None)
        extra = f", {len(c['gaps'])} gap(s)" if c.get("gaps") else ""
        if pk:
            print(f"  {tag}: max {'F_total' if 'F_total' in c['peaks'] else next(iter(c['peaks']))} = "
                  f"{pk['value']:.4g} at {pk['rpm']:.1f} rpm ({c['folds']} folds{extra})")
        if not c.get("success"):  # the reason for the exit status 1
            print(f"  {tag}: INCOMPLETE {c['message']}")
    print(f"{len(summary['cases'])} runs -> {out}")
    return 1 if failed else 0


def _study_configs(study):
    from .study import _config, _jobs

    return [_config(study, ov) for _, ov in _jobs(study)]


def cmd_draw(args) -> int:
    from .config import load_config
    from .draw import draw_config

    from .io import FolderLock, check_output_folder

    cfg = load_config(args.config, args.set)
    # the drawing goes beside a run's results (same default folder): one file, written
    # atomically under the folder's lock, instead of replacing the folder
    out = check_output_folder(_out_path(args, _default_out(args.config)))
    with FolderLock(out):
        d = draw_config(cfg, out / "geometry.png")
    print(f"draw: {d.kind} geometry, {len(d.elements)} elements -> {d.path}")
    return 0


def cmd_optimize(args) -> int:
    from .design import load_design_config, parse_design, run_design
    from .resources import check_hb

    cfg = load_design_config(args.config, args.set)
    parse_design(cfg)  # validate [design] before anything is written
    check_hb(cfg)
    folder = _folder(args, _default_out(args.config, "_design"), "optimize")
    out = folder.folder
    log = (lambda m: print(m, file=sys.stderr)) if args.verbose else None
    with folder as stage:
        doc = run_design(cfg, stage, starts=args.starts, with_baseline=args.baseline,
                         pareto_clearances=args.pareto, plots=not args.no_plots, log=log)
    d = ", ".join(f"{k} = {v:.6g}" for k, v in doc["design"].items())
    print(f"optimize: {d} -> {out}")
    print(f"  verified max F_total = {doc['max_total_force_N']:.6g} N at {doc['max_total_force_rpm']:.1f} rpm; "
          + (f"IPOPT {doc['ipopt']['status']} ({doc['ipopt']['iterations']} it); " if doc["ipopt"]["solves"]
             else f"derivative-free search ({doc['model_evaluations'].get('polish_verifications', 0)} verified "
                  "evaluations, no NLP); " if doc.get("formulation") == "search"
             else "IPOPT not run (NLP skipped); ")
          + f"{doc['model_evaluations']['total']} model evaluations, {doc['wall_time_s']:.1f} s")
    for c in doc.get("cases", []):
        o = c["optimum"] or {}
        disp = ", ".join(f"max |{d}| {v['value'] * 1e3:.1f}/{v['limit'] * 1e3:.0f} mm"
                         for d, v in o.get("max_displacement", {}).items() if v.get("limit"))
        print(f"  load case {c['name']} ({', '.join(f'{k} = {v:g}' for k, v in c['params'].items())}): "
              f"{o.get('max_total_force_N', float('nan')):.6g} N at {o.get('max_total_force_rpm', float('nan')):.1f} rpm"
              + (f", {disp}" if disp else "") + (" <- worst case" if c["worst_case"] else "")
              + (f"; active: {', '.join(c['active_constraints'])}" if c.get("active_constraints") else ""))
    sens = (doc.get("sensitivities") or {})
    act = [f"{n} {b['at']} bound {b['N_per_unit']:+.4g} N per unit" for n, b in
           (sens.get("bounds_N_per_unit") or {}).items() if b["at"] != "interior" and b["N_per_unit"] is not None]
    act += [f"limit {d} {v['N_per_unit']:+.4g} {v['unit']}" for d, v in (sens.get("limits_N_per_unit") or {}).items()
            if abs(v["N_per_unit"]) > 1e-6]
    if act:
        print("  sensitivities of the optimum: " + "; ".join(act))
    if "thesis_design" in doc:
        th = doc["thesis_design"]
        print(f"  thesis design in the same model: {th['max_total_force_N']:.6g} N"
              + ("" if th["branch_complete"] else " (NOT verified over the whole speed range: speeds reached only)"))
    if "baseline" in doc:
        b = doc["baseline"]
        print(f"  differential evolution: {b['max_total_force_N']:.6g} N, {b['model_evaluations']} model "
              f"evaluations, {b['wall_time_s']:.1f} s")
    conv = (doc.get("converged_verification") or {}).get("optimum")
    if conv:
        print(f"  converged: {conv['max_total_force_N']:.6g} N at H = {conv['harmonics']} / N = {conv['points']}"
              + ("" if conv["converged"] else " (NOT converged within the limits)"))
    best = doc.get("converged_best")
    if best:
        print(f"  converged best: {', '.join(f'{k} = {v:.6g}' for k, v in best['design'].items())}: "
              f"{best['max_total_force_N']:.6g} N at H = {best['harmonics']} / N = {best['points']} "
              f"(the design a restart replaced)")
    for key in ("warning", "converged_warning"):
        if doc.get(key):
            print(f"  warning: {doc[key]}")
    if not doc["success"]:
        print(f"wm-casadi: optimize: {doc['message']}", file=sys.stderr)
        return 1
    return 0


def cmd_sweep(args) -> int:
    from .sweep import load_sweep, percentiles, run_sweep, table_columns

    sweep = load_sweep(args.sweep)
    out = _out_path(args, Path("out") / "sweeps" / Path(args.sweep).stem)
    res = run_sweep(sweep, out, workers=args.workers, backend=args.backend, scheduler=args.scheduler,
                    resume=args.resume, progress=args.progress, fmt=None if args.format == "auto" else args.format,
                    plots=not args.no_plots)
    print(f"sweep: {res.message}; {res.computed} computed in {res.wall_time_s:.1f} s -> {res.table_path}")
    if sweep.kind == "monte_carlo" and res.rows:
        cols = table_columns(sweep, res.rows)
        key = "max_F_total" if sweep.has_force else f"max_{sweep.dofs[0]}"
        pc = percentiles(cols, key)
        if pc:
            print(f"  {key}: " + ", ".join(f"{k} = {v:.5g}" for k, v in pc.items()))
    for r in res.rows:
        if r["status"] == "failed":
            print(f"  case {r['case']} ({r['case_id']}): FAILED {r['error']}")
    return 0 if res.success else 1


def cmd_modes(args) -> int:
    from .config import load_config
    from .modes import ModeSettings, nonlinear_modes, write_modes

    cfg = load_config(args.config, args.set)
    lo, hi = args.amplitudes if args.amplitudes else (0.0, 0.0)
    if args.amplitudes and not 0 < lo < hi:
        raise ConfigError(f"--amplitudes {lo:g} {hi:g}: need 0 < LO < HI")
    settings = ModeSettings(amplitude_min=lo, amplitude_max=hi, clearance=cfg.output.clearance,
                            fine_points=cfg.output.fine_points, **({"points": args.points} if args.points else {}))
    _, model = cfg.build()
    selectors = [s for m in (args.mode or ()) for s in m.split(",") if s.strip()]
    nm = nonlinear_modes(model, cfg.hb, selectors, settings)
    out = Path(args.out) if args.out else _default_out(args.config, "_modes")
    write_modes(nm, out, plots=not args.no_plots and cfg.output.plots,
                title=f"{Path(args.config).name}: nonlinear modes (EPMC, H = {cfg.hb.harmonics}, N = {nm.epmc.hb.N})",
                extra={"config": cfg.resolved()})
    print(f"modes: {len(nm.backbones)} backbone(s) in {nm.wall_time:.2f} s -> {out}")
    for b in nm.backbones:
        md = b.mode
        line = (f"  {md.index + 1}: {md.motion:<8s} ({md.name}) linear {md.omega:.5g} rad/s "
                f"({md.omega * 30 / 3.141592653589793:.1f} rpm), D = {md.D:.4g}")
        if len(b):
            i = int(b.damping.argmax())
            line += (f"; at {b.amplitude[-1]:.4g}: {b.omega[-1]:.5g} rad/s, D = {b.damping[-1]:.4g}; "
                     f"max D = {b.damping[i]:.4g} at {b.amplitude[i]:.4g}")
        print(line + ("" if b.success else f"  INCOMPLETE: {b.message}"))
    for m in nm.modes:
        if m.status != "stiff":
            print(f"  {m.index + 1}: {m.name} skipped ({m.status} stiffness: a mechanism, no vibration mode)")
    if not nm.success:
        print("wm-casadi: modes: " + "; ".join(b.message for b in nm.backbones if not b.success), file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wm-casadi", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp):
        sp.add_argument("config", help="TOML config file")
        sp.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config key (repeatable)")

    r = sub.add_parser("run", help="frequency response by harmonic balance and arc-length continuation")
    common(r)
    r.add_argument("--out", help="output folder (default out/<config name>)")
    r.add_argument("--no-plots", action="store_true", help="skip PNG plots")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--progress", dest="progress", action="store_true", default=None, help="force a progress bar")
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    r.set_defaults(func=cmd_run)

    e = sub.add_parser("eom", help="print the symbolic equations of motion, equilibrium and linearisation")
    common(e)
    e.add_argument("--format", choices=("text", "json", "latex", "markdown"), default="text",
                   help="text or json on stdout; latex (eom.tex) or markdown (eom.md) with eom.png in --out")
    e.add_argument("--out", help="output folder for latex/markdown (default out/<config name>)")
    e.add_argument("--no-png", action="store_true", help="latex/markdown: skip eom.png")
    e.set_defaults(func=cmd_eom)

    st = sub.add_parser("study", help="run a set of configurations and draw the overlay figure")
    st.add_argument("study", help="study TOML file (studies/*.toml)")
    st.add_argument("--out", help="output folder (default out/studies/<study name>)")
    st.add_argument("--workers", type=_number(int, 1), default=None,
                    help="parallel processes (default: all cores)")
    gs = st.add_mutually_exclusive_group()
    gs.add_argument("--progress", dest="progress", action="store_true", default=None)
    gs.add_argument("--no-progress", dest="progress", action="store_false")
    st.set_defaults(func=cmd_study)

    v = sub.add_parser("verify", help="check HB solutions by time integration: steady state and Floquet multipliers")
    common(v)
    v.add_argument("--rpm", type=_number(float, 0, lo_open=True), nargs="+", required=True, metavar="R",
                   help="drum speeds, rpm")
    v.add_argument("--out", help="output folder (default out/<config name>_verify)")
    v.add_argument("--max-periods", type=_number(int, 10, hi=10_000_000), default=3000,
                   help="periods allowed to reach a steady state (>= 10)")
    v.add_argument("--no-rest", action="store_true", help="skip the integration from rest")
    v.add_argument("--no-plots", action="store_true", help="skip the PNG plot")
    v.set_defaults(func=cmd_verify)

    u = sub.add_parser("runup", help="time integration of a linear spin ramp over the steady-state HB curve")
    common(u)
    u.add_argument("--to-rpm", type=_number(float, 0, lo_open=True), required=True, help="final speed, rpm")
    u.add_argument("--seconds", type=_number(float, 0, lo_open=True), required=True, help="ramp duration, s")
    u.add_argument("--from-rpm", type=_number(float, 0, lo_open=True), default=None,
                   help="start speed, rpm (default continuation.omega_min)")
    u.add_argument("--start", choices=("hb", "rest"), default="hb",
                   help="start on the HB steady state at the start speed (default) or from rest")
    u.add_argument("--out", help="output folder (default out/<config name>_runup)")
    u.add_argument("--no-hb", action="store_true", help="skip the HB curve")
    u.add_argument("--no-plots", action="store_true", help="skip the PNG plot")
    u.set_defaults(func=cmd_runup)

    dr = sub.add_parser("draw", help="draw the drum geometry of a config (isometric PNG for 3D, drum plane for 2D)")
    common(dr)
    dr.add_argument("--out", help="output folder (default out/<config name>); writes geometry.png")
    dr.set_defaults(func=cmd_draw)
    op = sub.add_parser("optimize", help="min-max transmitted-force design by IPOPT ([design] section)")
    common(op)
    op.add_argument("--out", help="output folder (default out/<config name>_design)")
    op.add_argument("--starts", type=_number(int, 1, hi=1000), default=1,
                    help="multi-start: number of starts (processes)")
    op.add_argument("--baseline", action="store_true", help="also run the differential-evolution baseline")
    op.add_argument("--pareto", type=_number(float, 0, lo_open=True), nargs="+", metavar="M",
                    help="epsilon-constraint sweep over these clearance limits, m")
    op.add_argument("--no-plots", action="store_true", help="skip PNG plots")
    op.add_argument("--verbose", action="store_true", help="progress lines on stderr")
    op.set_defaults(func=cmd_optimize)

    sw = sub.add_parser("sweep", help="grid or Monte-Carlo sweep of frequency responses (local pool or dask)")
    sw.add_argument("sweep", help="sweep TOML file (sweeps/*.toml)")
    sw.add_argument("--out", help="output folder (default out/sweeps/<sweep name>)")
    sw.add_argument("--workers", type=_number(int, 1), default=None, help="worker processes (default: all cores)")
    sw.add_argument("--backend", choices=("local", "dask"), default="local",
                    help="local process pool (default) or dask.distributed")
    sw.add_argument("--scheduler", default="local", metavar="ADDRESS|local",
                    help="dask scheduler address, or 'local' for a LocalCluster (default)")
    sw.add_argument("--resume", action="store_true", help="skip the cases already in the output folder")
    sw.add_argument("--format", choices=("auto", "parquet", "csv"), default="auto",
                    help="result table format (auto: Parquet if pyarrow is installed)")
    sw.add_argument("--no-plots", action="store_true", help="skip PNG plots")
    gw = sw.add_mutually_exclusive_group()
    gw.add_argument("--progress", dest="progress", action="store_true", default=None)
    gw.add_argument("--no-progress", dest="progress", action="store_false")
    sw.set_defaults(func=cmd_sweep)

    mo = sub.add_parser("modes", help="nonlinear modes (EPMC): backbone curves and amplitude-dependent damping")
    common(mo)
    mo.add_argument("--mode", action="append", metavar="NAME|N",
                    help="mode by eom's number, eom's name or motion (lateral, bounce, rocking, pitch, ...); "
                         "repeatable or comma-separated (default: every stiff mode)")
    mo.add_argument("--amplitudes", type=float, nargs=2, metavar=("LO", "HI"),
                    help="modal amplitude range, m (rad for a rotational modal DOF); default "
                         "1e-3 x clearance .. clearance")
    mo.add_argument("--points", type=int, default=None, help="amplitude steps aimed at over the range (default 40)")
    mo.add_argument("--out", help="output folder (default out/<config name>_modes)")
    mo.add_argument("--no-plots", action="store_true", help="skip modes.png")
    mo.set_defaults(func=cmd_modes)
    return p


def main(argv=None) -> int:
    """Run one command; returns the exit status (0 ok, 1 incomplete, 2 bad input, 130/143 interrupted)."""
    import os
    import signal

    from . import interrupt

    parser = build_parser()
    args = parser.parse_args(argv)
    with interrupt.handlers():
        try:
            rc = args.func(args)
            interrupt.check()  # a signal swallowed by CasADi in the last step still counts
            return rc
        except ConfigError as exc:
            if interrupt.requested():
                return _interrupted(interrupt, args)
            print(f"wm-casadi: error: {exc}", file=sys.stderr)
            return 2
        except BrokenPipeError:
            # the reader of stdout went away (``| head -1``): the results are written; no traceback,
            # and no second error when Python flushes stdout at exit
            try:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
            except OSError:  # pragma: no cover
                pass
            return 128 + signal.SIGPIPE
        except BaseException:
            # CasADi turns an exception raised by the signal handler into a SystemError or a
            # RuntimeError; after a signal any exception is the interruption
            if interrupt.requested():
                return _interrupted(interrupt, args)
            raise


def entry() -> None:
    """Console-script entry: :func:`main`, then exit with its status.

    The interpreter's teardown (freeing CasADi's graphs, matplotlib and the modules) takes
    ~0.12 s, 5 % of the main job's wall time. Once the output is flushed and no child
    process or non-daemon thread is left that the teardown would wait for, it is skipped
    (after one garbage collection, ~0.05 s).
    """
    import os
    import threading

    rc = main()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed or broken stream: let the normal exit report it
        sys.exit(rc)
    import multiprocessing

    others = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
    if not others and not multiprocessing.active_children():
        import gc

        # a worker pool's queues sit in reference cycles with semaphores registered with
        # multiprocessing's resource tracker; left to the teardown that is skipped here, they made
        # the tracker warn of "leaked semaphore objects" after ~3 in 10 short runs (0.05 s on the main job)
        gc.collect()
        os._exit(rc)
    sys.exit(rc)


def _interrupted(interrupt, args) -> int:
    import signal

    name = signal.Signals(interrupt.requested()).name
    where = "" if args.command == "eom" else (
        "; the sweep folder keeps the finished cases (--resume continues)" if args.command == "sweep"
        else "; nothing written (the result folder is as it was)")
    try:
        print(f"wm-casadi: interrupted by {name}{where}", file=sys.stderr)
    except (OSError, ValueError):  # pragma: no cover - stderr closed
        pass
    return interrupt.exit_code()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
