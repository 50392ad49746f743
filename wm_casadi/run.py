"""One frequency-response run: config -> model -> HB -> continuation -> table, summary, plots."""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .compiled import status as compiled_status
from .config import RunConfig
from .continuation import RPM, FrequencyResponse, frequency_response
from .hb import HarmonicBalance
from .io import write_csv, write_json
from .postprocess import local_maxima, locate_maxima, response_table


@dataclass
class RunResult:
    """Everything one run produced.

    Attributes
    ----------
    config : RunConfig
    response : FrequencyResponse
        The branch: the continuation's points and those added by the stability analysis
        (``table["inserted"]``), in branch order.
    table : dict
        Output columns (see :func:`wm_casadi.postprocess.response_table`).
    summary : dict
        Peaks, folds, warnings, solver statistics, resolved config.
    success : bool
        Whether the branch reached omega_max.
    """

    config: RunConfig
    response: FrequencyResponse
    table: dict
    summary: dict
    success: bool
    extra: dict = field(default_factory=dict)


def drift_warnings(table: dict, dofs, units, clearance: float, max_angle: float,
                   mechanism: bool = True) -> list:
    """Warnings for mean offsets beyond the clearance (m) or mean angles beyond ``max_angle`` (rad).

    ``mechanism`` says whether the model has zero-stiffness directions (gravity off), which
    is then named as the cause.
    """
    out = []
    for d, u in zip(dofs, units):
        v = np.abs(table[f"mean_{d}"])
        if not len(v):
            continue
        i = int(np.argmax(v))
        limit = clearance if u == "m" else max_angle
        if v[i] > limit:
            out.append(f"mean {d} reaches {table[f'mean_{d}'][i]:+.4g} {u} at {table['rpm'][i]:.1f} rpm, "
                       f"beyond the {'clearance' if u == 'm' else 'mean-angle limit'} {limit:g} {u}"
                       + (": the suspension drifts along a zero-stiffness path (mechanism)" if mechanism
                          else ": large-amplitude mean shift (second-order forces of the elements)"))
    return out


def run(config: RunConfig, progress: bool | None = None, stability: bool = True, worker=None) -> RunResult:
    """Compute the frequency response described by ``config``.

    Parameters
    ----------
    config : RunConfig
        Validated configuration.
    progress : bool, optional
        Show a progress bar (default: only on an interactive terminal).
    stability : bool
        Stability of every point (the ``stable`` column: 1 stable, 0 unstable, 2 neutral)
        and the stability changes located between points; False skips it.
    worker : wm_casadi.worker.RunWorker, optional
        The run's second process: it analyses half of the stability batches (once it has
        built the model, or as soon as it has been forked from this process's model:
        :meth:`~wm_casadi.worker.RunWorker.adopt`) and draws the response figures (if the
        config wants plots) while this process locates the maxima; :func:`write_run` collects them.
    """
    t0 = time.perf_counter()
    definition, model = config.build()
    if config.output.damping_amplitude:
        from .modes import check_mode_selector

        check_mode_selector(model, config.output.damping_mode)  # a bad mode name fails before the run
    hb = HarmonicBalance(model, config.hb)
    if worker is not None:
        worker.adopt(hb)  # a worker waiting for the built model starts now, with it
    t_build = time.perf_counter() - t0
    c = config.continuation
    from . import interrupt

    bar = None
    state = {"top": c.omega_min}

    def cb(om):
        # called after every continuation step: a signal that CasADi swallowed (it catches the
        # exception the handler raises inside its evaluations) stops the run here
        interrupt.check()
        if bar is not None and om > state["top"]:
            bar.update(om - state["top"])
            state["top"] = om

    if progress is not False:
        from tqdm import tqdm

        bar = tqdm(total=round(c.omega_max - c.omega_min, 3), unit="rad/s", desc="continuation",
                   disable=None if progress is None else not progress, file=sys.stderr, leave=False,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} rad/s [{elapsed}<{remaining}]")
    mode = config.output.stability
    analyse = stability and mode != "off"
    # the worker analyses the points' stability and samples their table rows while the branch is traced
    ahead = worker.on_point(model.param_values, config.output.fine_points) if worker is not None and analyse else None
    try:
        fr = frequency_response(hb, c, progress=cb, on_point=ahead)
    finally:
        if bar is not None:
            bar.close()
    if worker is not None:
        worker.end_of_branch()
    t_cont = time.perf_counter() - t0 - t_build
    # stability of every point (MODEL.md section 8): the Jenkins monodromy for friction
    # models, Hill's method for smooth ones; long steps scanned and every stability change
    # located by bisection and added to the branch (the table then has more rows than the
    # continuation had points; the ``inserted`` column marks them)
    from .stability import StabilitySettings, branch_stability, make_analyser

    stab = None
    branch = fr
    if analyse and len(fr):
        settings = StabilitySettings()
        analyser = make_analyser(hb, settings)
        stab = branch_stability(fr, settings, hill=analyser,
                                many=worker.split(analyser) if worker is not None else None,
                                locate_many=worker.split_locate() if worker is not None else None)
        branch = stab.response
    table = response_table(branch, config.output.fine_points,
                           columns=None if worker is None else worker.split_columns(hb))
    if stab is not None:
        table["stable"] = stab.refined_stable
        table["floquet_growth"] = stab.refined_growth
        table["inserted"] = stab.inserted.astype(int)
    t_post = time.perf_counter() - t0 - t_build - t_cont
    quantities = [f"amp_{d}" for d in model.dofs] + [f"max_{d}" for d in model.dofs]
    quantities += list(model.force_components) + (["F_total", "F_peak"] if model.n_force else [])
    warnings = []
    if model.n_force:
        warnings += drift_warnings(table, model.dofs, model.dof_units, config.output.clearance,
                                   config.output.max_mean_angle,
                                   mechanism=model.mechanism)
    if not config.hb.mean:
        warnings.append("hb.mean = false: the zeroth harmonic is dropped; this is NON-PHYSICAL and hides "
                        "mean drift (offered only for comparison with the thesis)")
    if not fr.success:
        warnings.append(fr.message)
        if model.mechanism and not len(fr):
            # no start at all: nothing holds the mean of a mechanism, say so rather than only the solver's words
            warnings.append(f"{model.info['warning']}: a branch may not exist from rest at omega_min; model.gravity = true (the "
                            "preloaded suspension) or the linearised model kind (2d-linear / 3d-linear) has one")
    for g in branch.gaps:
        if g.backfilled:
            # the restarted branch was followed back below the speed where the old one was
            # left: the range is covered, by two branch pieces that are not connected
            warnings.append(f"branch restarted at {g.omega_to:.5g} rad/s after {g.omega_from:.5g} rad/s "
                            f"({g.omega_from * RPM:.1f}-{g.omega_to * RPM:.1f} rpm) and followed back "
                            f"below it (range covered, pieces not connected): {g.reason}")
        else:
            warnings.append(f"gap in the branch from {g.omega_from:.5g} to {g.omega_to:.5g} rad/s "
                            f"({g.omega_from * RPM:.1f}-{g.omega_to * RPM:.1f} rpm): {g.reason}")
    try:  # the resonance the plots zoom into: the linearised model's natural frequencies
        from .eom import natural_frequencies

        natural = natural_frequencies(model)
    except Exception as exc:  # noqa: BLE001 - a plot aid; the run stands without it
        natural = {}
        warnings.append(f"natural frequencies of the linearised model not available: {exc}")
    folds = [{"index": f.index, "omega": f.omega, "rpm": f.rpm, "kind": f.kind} for f in branch.folds]
    bifurcations = [b.to_dict() for b in stab.bifurcations] if stab is not None else None
    if worker is not None and config.output.plots and len(branch):
        # drawn in the background while the maxima are located below (write_run collects them)
        worker.submit_figures(**plot_arguments(config, hb, table, folds, warnings, bifurcations, natural))
    summary = {
        "model": model.name,
        "kind": config.kind,
        "success": bool(fr.success),
        "message": fr.message,
        "non_physical": not config.hb.mean,
        # maxima located between the branch points (the table's rows are where the
        # continuation stepped; ``table_value`` is the largest row)
        "peaks": {k: v.to_dict() for k, v in locate_maxima(branch, table, quantities,
                                                           config.output.fine_points).items()},
        "folds": folds,
        "gaps": [{"index": g.index, "omega_from": g.omega_from, "omega_to": g.omega_to,
                  "rpm_from": g.omega_from * RPM, "rpm_to": g.omega_to * RPM, "reason": g.reason,
                  "backfilled": bool(g.backfilled), "closed": bool(g.closed)} for g in branch.gaps],
        "warnings": warnings,
        "solver": {**{k: v for k, v in fr.stats().items() if k != "points"},
                   "continuation_points": len(fr), "branch_points": len(branch),
                   "build_time_s": t_build, "postprocess_time_s": t_post,
                   "harmonics": hb.H, "collocation_points": hb.N, "quadrature": config.hb.quadrature,
                   "unknowns": hb.n_x, "graph": hb.graph, "compiled": compiled_status(),
                   # the second process (wm_casadi.worker): orbits it analysed, why it was lost
                   "worker": None if worker is None else {"model": worker.model, "analysed": worker.analysed,
                                                      "sampled": worker.sampled, "located": worker.located,
                                                      "lost": worker.lost, "start": worker.start_method}},
        "model_info": model.info,
        "config": config.resolved(),
    }
    if model.n_force:
        summary["F_total_local_maxima"] = local_maxima(table, "F_total")
    summary["natural_frequencies_rad_s"] = natural
    if stab is not None:
        summary["bifurcations"] = bifurcations
        summary["stability"] = stab.summary()
    extra = {}
    if config.output.backbone or config.output.damping_amplitude:
        # nonlinear modes (issue 15): backbones with peak predictions, damping at an amplitude
        from .modes import response_modes

        nmr = response_modes(config, model, table, fr.p)
        extra["modes"] = nmr["modes"]
        for k in ("nonlinear_modes", "modal_damping"):
            if k in nmr:
                summary[k] = nmr[k]
        summary["solver"]["modes_time_s"] = nmr["time_s"]
    return RunResult(config, branch, table, summary, bool(fr.success), extra)


def plot_arguments(config: RunConfig, hb, table: dict, folds, warnings, bifurcations, natural) -> dict:
    """Keyword arguments of :func:`wm_casadi.plotting.render_response_plots` for a run's figures."""
    m = hb.model
    title = _plot_title(config, hb, table)
    note = "; ".join(w.split(":")[0] for w in warnings) if warnings else None
    return dict(cols=table, dofs=m.dofs, units=m.dof_units, force_components=m.force_components, folds=folds,
                title=title, stable=table.get("stable"), note=note,
                bifurcations=[b for b in bifurcations or () if b.get("kind") != "neutral-boundary"],
                natural=natural)


def _plot_title(config: RunConfig, hb, table: dict) -> str:
    title = (f"{config.kind} {config.options.get('damper', '')} "
             f"(H = {config.hb.harmonics}, N = {hb.N}, {config.hb.quadrature}"
             + (f", gravity {'on' if config.options.get('gravity', True) else 'off'}" if hb.model.n_force else "") + ")")
    if "stable" in table:
        title += "\nline: solid stable, dashed unstable, dotted neutral (multipliers on the unit circle)"
    return title


def write_run(result: RunResult, out_dir, plots: bool | None = None, worker=None) -> list:
    """Write frf.csv, summary.json and plots into ``out_dir`` (each file atomically).

    ``worker``: the :class:`~wm_casadi.worker.RunWorker` given to :func:`run`; its PNGs
    are written if it drew them, else (no worker, or the worker was lost) they are drawn here.
    """
    from .io import atomic_write_bytes

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_csv(out / "frf.csv", result.table)]
    do_plots = result.config.output.plots if plots is None else plots
    s = result.summary
    if do_plots and len(result.response):
        pngs = worker.figures() if worker is not None else None
        if pngs is None:
            from .plotting import render_response_plots

            if worker is not None and worker.lost:
                print(f"wm-casadi: worker {worker.lost}; drawing the figures here", file=sys.stderr)
            pngs = render_response_plots(**plot_arguments(
                result.config, result.response.hb, result.table, s["folds"], s["warnings"],
                s.get("bifurcations"), s.get("natural_frequencies_rad_s")))
        paths += [atomic_write_bytes(out / name, data) for name, data in pngs.items()]
    nm = result.extra.get("modes")
    if nm is not None:
        paths.append(write_csv(out / "backbone.csv", nm.table()))
        if do_plots and len(result.response):
            import matplotlib.pyplot as plt

            from .io import save_figure
            from .modes import plot_backbones

            fig = plot_backbones(result.table, nm, result.summary.get("nonlinear_modes", []),
                                 _plot_title(result.config, result.response.hb, result.table))
            paths.append(save_figure(fig, out / "backbone.png"))
            plt.close(fig)
    paths.append(write_json(out / "summary.json", result.summary))
    return paths
