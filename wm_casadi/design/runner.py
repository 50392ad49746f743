"""``wm-casadi optimize``: :func:`load_design_config` and :func:`run_design` (design.json and plots)."""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

from ..config import RunConfig, apply_overrides, from_dict, read_toml
from .evolution import baseline
from .front import pareto
from .optimization import DesignResult, optimize, restart_from_neighbours
from .problem import DesignProblem
from .report import designer_summary, plot_cases, plot_design, plot_pareto
from .starts import multistart
from .verification import converged_verification


def load_design_config(path, overrides=()) -> RunConfig:
    """Read a config with a ``[design]`` section (the run loader ignores that section)."""
    doc = apply_overrides(read_toml(path), overrides)
    return from_dict(doc, source=str(path))


def run_design(config: RunConfig, out_dir, starts: int = 1, with_baseline: bool = False,
               pareto_clearances=None, plots: bool = True, log=None) -> dict:
    """Everything ``wm-casadi optimize`` does; writes ``design.json`` (+ plots) into ``out_dir``.

    Returns the design.json document; its ``success`` decides the exit code.
    """
    from ..io import write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prob = DesignProblem(config)
    s = prob.settings
    t0 = time.perf_counter()
    res = optimize(prob, log=log)
    # the label "optimum" checked by the exact model next to it, and the NLP started again
    # from a neighbour that verifies better
    res, nb, restarts = restart_from_neighbours(prob, res, log=log)
    doc = res.to_dict()
    # verifications of a design already verified with the same limits and discretisation, taken
    # from DesignProblem.verify's memo (no continuation, no evaluations counted)
    doc["model_evaluations"]["verifications_reused"] = prob.verify_repeats
    # HB evaluations of the NLP's peak tracking repeated at the same inputs (PeakTracker's memo:
    # the same arrays, not counted as evaluations)
    doc["model_evaluations"]["jacobians_reused"] = prob.jacobians_reused
    if nb is not None:
        doc["neighbour_check"] = nb
    if restarts:
        doc["neighbour_restarts"] = restarts
    if starts > 1:
        pick, runs = multistart(prob, starts)
        doc["multistart"] = [{"start": r["start_design"], "design": r["design"], "success": r["success"],
                              "max_total_force_N": r["max_total_force_N"], "feasible": r["feasible"],
                              "model_evaluations": r["model_evaluations"]["total"]} for r in runs]
        if (pick["feasible"] and pick["max_total_force_N"] < res.verified.max_total_force_N * (1 - 1e-6)
                or not res.verified.feasible and pick["feasible"]):
            ver = prob.verify(pick["design"])
            res = DesignResult(pick["success"], pick["message"] + f" (best of {starts} starts)", ver.design,
                               ver, res.start, res.solves, res.evaluations, res.wall_time, res.limits)
            doc.update({k: v for k, v in pick.items() if k not in ("start_design", "start")})
            doc["message"] = res.message
    thesis = prob.verify(s.thesis) if s.thesis else None
    if thesis is not None:
        doc["thesis_design"] = thesis.summary(s.limits)
        doc["optimum_vs_thesis_N"] = res.verified.max_total_force_N - thesis.max_total_force_N
    if s.converged_check and res.verified.complete:
        # a friction optimum judged at one H / N can be a few per cent off: raise both until it stops moving
        def converged(design, first):
            return converged_verification(prob, design, first=first, rel=s.converged_tol,
                                          max_harmonics=s.converged_max_harmonics, max_points=s.converged_max_points,
                                          window_harmonics=s.converged_window_harmonics,
                                          window_points=s.converged_window_points)

        conv = {"optimum": converged(res.design, res.verified)}
        # a restart's gain judged at the config's H / N only could be a feature of that
        # discretisation (a stick/slip tongue that a higher H does not have): the design it
        # replaced is judged at the converged discretisation too
        replaced = {f"before_restart_{k + 1}": r["previous"]["design"] for k, r in enumerate(restarts) if r["improved"]}
        for k, d in replaced.items():
            conv[k] = converged(d, None)
        if thesis is not None and thesis.complete:
            conv["thesis_design"] = converged(s.thesis, thesis)
        doc["converged_verification"] = {k: c.to_dict() for k, c in conv.items()}
        o = conv["optimum"]
        if log:
            log("converged verification of the optimum: " + ", ".join(
                f"H={lv['harmonics']}/N={lv['points']}"
                + (" (window {:.0f}-{:.0f} rpm)".format(*lv["window_rpm"]) if "window_rpm" in lv else "")
                + f": {lv['max_total_force_N']:.5g} N" for lv in o.levels)
                + ("" if o.converged else " (NOT converged within the limits)"))
        worse = {k: c.max_total_force_N for k, c in conv.items() if k.startswith("before_restart")
                 and c.converged and c.max_total_force_N < o.max_total_force_N * (1 - s.converged_tol)}
        if worse:
            best = min(worse, key=worse.get)
            c = conv[best]
            # the design a designer should take at the converged discretisation, named beside
            # the optimum at the config's H / N (which stays what the NLP and its checks are about)
            doc["converged_best"] = {"from": best, "design": dict(replaced[best]), "max_total_force_N": c.max_total_force_N,
                                     "harmonics": c.harmonics, "points": c.points,
                                     "optimum_max_total_force_N": o.max_total_force_N}
            doc["converged_warning"] = (
                "at the converged discretisation the design that a restart replaced is better ("
                + ", ".join(f"{k}: {v:.5g} N" for k, v in worse.items())
                + f" against {o.max_total_force_N:.5g} N): the gain at the config's H = {config.hb.harmonics} / "
                f"N = {config.hb.points} is a feature of that discretisation; design at a higher H, or take "
                "design.json's converged_best")
            if log:
                log("WARNING: " + doc["converged_warning"])
    if with_baseline:
        b = baseline(prob)
        doc["baseline"] = b.to_dict(s.limits)
        doc["comparison"] = {
            "ipopt": {"max_total_force_N": doc["max_total_force_N"], "wall_time_s": doc["wall_time_s"],
                      "model_evaluations": doc["model_evaluations"]["total"]},
            "differential_evolution": {"max_total_force_N": b.verified.max_total_force_N,
                                       "wall_time_s": b.wall_time, "model_evaluations": b.evaluations}}
    if pareto_clearances:
        # the optimum and the configured start are verified already
        pts = pareto(prob, pareto_clearances, start=res.design, log=log, verified=[res.verified, res.start])
        doc["pareto"] = pts
        if plots:
            plot_pareto(out / "pareto.png", pts, f"{Path(config.source).name}: Pareto front (epsilon-constraint)")
    if not res.verified.complete and prob.mechanism:
        doc["warning"] = ("NOT VERIFIED over the whole speed range: the gravity-free nonlinear model is a "
                          "mechanism whose branch cannot be continued; numbers cover the speeds reached only")
    doc.update(designer_summary(prob, res))
    doc["model"] = {"kind": config.kind, **prob.definition.opts}
    doc["hb"] = asdict(config.hb)
    doc["settings"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.to_dict().items()}
    doc["evaluation_unit"] = ("one evaluation of the HB residual and Jacobian at one design and one speed: "
                              "the continuations' Newton and corrector steps (residual-only Broyden steps "
                              "not counted), the reduced NLP's peak tracking (repeats answered by its memo "
                              "not counted: jacobians_reused); simultaneous NLP: grid points x "
                              "(g + jac_g + hess_l calls)")
    doc["total_wall_time_s"] = time.perf_counter() - t0
    if plots:
        curves = [("optimum", res.verified), ("start", res.start)] + ([("thesis", thesis)] if thesis else [])
        plot_design(out / "design.png", curves, s.limits, prob.model.dofs,
                    f"{Path(config.source).name}: verified responses (optimum vs start vs thesis design)"
                    + (f", worst case {res.verified.case}" if prob.cases else ""), s.limit_from)
        if prob.cases and res.verified.cases and res.start.cases:
            doc["plots"] = [Path(p).name for p in plot_cases(out, res.verified, res.start, s.limits,
                                                            prob.model.dofs, Path(config.source).name,
                                                            s.limit_from)]
    write_json(out / "design.json", doc)
    return doc
