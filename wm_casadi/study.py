"""Studies: a set of runs that differ in a few keys, drawn as one overlay figure.

A study file (TOML) names a base run config and the cases::

    [study]
    title = "Effect of the slip load"
    figure = "3.15-3.16"                 # thesis figure(s) it reproduces
    description = "..."
    base = "../configs/2d_friction_thesis.toml"   # relative to the study file
    stability = true                     # Hill stability per point (false: skip, faster)
    quantities = ["amp_x", "amp_y", "F_total"]    # frf.csv columns to overlay
    set = ["continuation.omega_max=150"]          # overrides for every case (optional)

    [[case]]
    label = "muN = 50 N"
    set = { "params.muN" = 50 }

A grid study adds ``[grid]`` with ``param`` (a ``section.key``), ``values`` and
``metric`` (a column whose maximum over the branch is drawn against the
parameter); each ``[[case]]`` is then a series over the grid.

Outputs (atomic): ``curves.csv`` (long table: case, point, every column),
``study.json`` (per case: peaks, folds, gaps, warnings, solver statistics; for
grids the metric table), ``grid.csv`` and one PNG per quantity.
"""
from __future__ import annotations

import copy
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import apply_overrides, from_dict, read_sectioned, read_toml
from .config import format_value as _fmt, override_list as _override_list
from .errors import ConfigError
from .io import save_figure, write_csv, write_json

STUDY_KEYS = {"title", "figure", "description", "base", "quantities", "set", "x", "xlim", "logy", "workers",
              "stability"}
CASE_KEYS = {"label", "set", "style"}
GRID_KEYS = {"param", "values", "metric", "label", "log"}


@dataclass
class StudyCase:
    """One configuration of a study.

    Attributes
    ----------
    label : str
        Legend text.
    overrides : list of str
        ``section.key=value`` overrides on top of the base config and the study-wide ones.
    style : str
        Matplotlib line style.
    """

    label: str
    overrides: list
    style: str = "-"


@dataclass
class Study:
    """A parsed study definition (see module docstring)."""

    title: str
    figure: str
    description: str
    base: Path
    quantities: list
    overrides: list
    cases: list
    x: str = "rpm"
    xlim: tuple | None = None
    logy: bool = False
    grid: dict | None = None
    source: str = ""
    workers: int = 0
    stability: bool = True


def load_study(path) -> Study:
    """Read and validate a study file; every case's config is validated too."""
    path = Path(path)
    doc, st = read_sectioned(path, "study", ("study", "case", "grid"), STUDY_KEYS)
    if "base" not in st:
        raise ConfigError("study.base: missing (path of the base run config, relative to the study file)")
    if not isinstance(st["base"], str) or not st["base"].strip():
        raise ConfigError(f"study.base = {st['base']!r}: must be a path (a string), relative to the study file")
    base = (path.parent / st["base"]).resolve()
    raw_cases = doc.get("case", [])
    if isinstance(raw_cases, dict):
        raise ConfigError("case: written as [case]; each case is an array-of-tables entry [[case]]")
    if not isinstance(raw_cases, list) or not all(isinstance(c, dict) for c in raw_cases):
        raise ConfigError("case: must be a list of [[case]] tables")
    cases = []
    for i, c in enumerate(raw_cases):
        bad = sorted(set(c) - CASE_KEYS)
        if bad:
            raise ConfigError(f"case[{i}].{bad[0]}: unknown key; allowed: label, set, style")
        for k in ("label", "style"):
            if k in c and not isinstance(c[k], str):
                raise ConfigError(f"case[{i}].{k} = {c[k]!r}: must be a string")
        cases.append(StudyCase(str(c.get("label", f"case {i + 1}")), _override_list(c.get("set"), f"case[{i}].set"),
                               str(c.get("style", "-"))))
    if not cases:
        cases = [StudyCase("base", [])]
    labels = [c.label for c in cases]
    dup = [x for i, x in enumerate(labels) if x in labels[:i]]
    if dup:
        raise ConfigError(f"case: label {dup[0]!r} given twice; each case needs its own label")
    grid = doc.get("grid")
    if grid is not None:
        if not isinstance(grid, dict):
            raise ConfigError("grid: must be a table [grid] with param, values and metric")
        bad = sorted(set(grid) - GRID_KEYS)
        if bad:
            raise ConfigError(f"grid.{bad[0]}: unknown key; allowed: {', '.join(sorted(GRID_KEYS))}")
        for k in ("param", "values", "metric"):
            if k not in grid:
                raise ConfigError(f"grid.{k}: missing")
        if not isinstance(grid["param"], str) or grid["param"].count(".") != 1:
            raise ConfigError(f"grid.param = {grid['param']!r}: must be a 'section.key' name, e.g. \"params.muN\"")
        vals = grid["values"]
        if not isinstance(vals, list) or not vals or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals):
            raise ConfigError("grid.values: must be a non-empty list of finite numbers")
        if len({float(v) for v in vals}) != len(vals):
            raise ConfigError("grid.values: repeated value; give each value once")
        for k in ("label",):
            if k in grid and not isinstance(grid[k], str):
                raise ConfigError(f"grid.{k} = {grid[k]!r}: must be a string")
        if "log" in grid and not isinstance(grid["log"], bool):
            raise ConfigError(f"grid.log = {grid['log']!r}: must be true or false")
        if grid.get("log") and min(vals) <= 0:
            raise ConfigError("grid.values: log = true needs values > 0")
    quantities = st.get("quantities", ["F_total"])
    if not isinstance(quantities, list) or not quantities or not all(isinstance(q, str) for q in quantities):
        raise ConfigError("study.quantities: must be a non-empty list of frf.csv column names")
    for k in ("title", "figure", "description"):
        if k in st and not isinstance(st[k], str):
            raise ConfigError(f"study.{k} = {st[k]!r}: must be a string")
    x = st.get("x", "rpm")
    if x not in ("rpm", "omega"):
        raise ConfigError(f"study.x = {x!r}: must be 'rpm' or 'omega'")
    xlim = st.get("xlim")
    if xlim is not None and not (isinstance(xlim, list) and len(xlim) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in xlim)
            and xlim[0] < xlim[1]):
        raise ConfigError(f"study.xlim = {xlim!r}: must be [low, high] with finite numbers low < high")
    for k in ("logy", "stability"):
        if k in st and not isinstance(st[k], bool):
            raise ConfigError(f"study.{k} = {st[k]!r}: must be true or false")
    workers = st.get("workers", 0)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ConfigError(f"study.workers = {workers!r}: must be an integer >= 0 (0 = all cores)")
    study = Study(title=str(st.get("title", path.stem)), figure=str(st.get("figure", "")),
                  description=str(st.get("description", "")), base=base, quantities=list(quantities),
                  overrides=_override_list(st.get("set"), "study.set"), cases=cases,
                  x=x, xlim=tuple(xlim) if xlim is not None else None,
                  logy=bool(st.get("logy", False)), grid=grid, source=str(path),
                  workers=workers, stability=bool(st.get("stability", True)))
    known = set()
    damping = True
    for (ci, gi), ov in _jobs(study):  # validate every configuration before anything runs
        try:
            cfg = _config(study, ov)
            damping = damping and bool(cfg.output.damping_amplitude)
        except ConfigError as exc:
            if str(exc).startswith("--set"):  # the override came from this file, not the command line
                where = study.cases[ci].label + (f" @ {study.grid['param']} = {study.grid['values'][gi]!r}"
                                                 if gi is not None else "")
                raise ConfigError(f"case {where!r}: {str(exc)[len('--set '):]}") from None
            if gi is not None:
                raise ConfigError(f"grid.values = {study.grid['values'][gi]!r} ({study.grid['param']}, "
                                  f"case {study.cases[ci].label!r}): {exc}") from None
            raise
        known |= _columns(cfg)
    for q in study.quantities:
        if q not in known:
            raise ConfigError(f"study.quantities: {q!r} is not an output column; allowed: " + ", ".join(sorted(known)))
    peak = {q for q in known if not q.startswith("mean_")}  # the run summary's peak quantities
    if damping:
        peak.add("damping_ratio")  # the modal damping ratio at output.damping_amplitude (issue 15)
    if study.grid is not None and study.grid["metric"] not in peak:
        raise ConfigError(f"grid.metric = {study.grid['metric']!r}: not a peak quantity; allowed: "
                          + ", ".join(sorted(peak)))
    return study


def _columns(cfg) -> set:
    """frf.csv columns whose maxima a study may draw (the peak quantities of a run)."""
    _, model = cfg.build()
    cols = {f"{k}_{d}" for d in model.dofs for k in ("amp", "max", "mean")}
    cols |= set(model.force_components) | ({"F_total", "F_peak"} if model.n_force else set())
    return cols


def _config(study: Study, overrides):
    doc = apply_overrides(read_toml(study.base, "base run config"), overrides)
    return from_dict(doc, source=str(study.base))


def _jobs(study: Study):
    jobs = []
    for ci, case in enumerate(study.cases):
        ov = study.overrides + case.overrides
        if study.grid:
            for gi, v in enumerate(study.grid["values"]):
                jobs.append(((ci, gi), ov + [f"{study.grid['param']}={_fmt(v)}"]))
        else:
            jobs.append(((ci, None), ov))
    return jobs


def _run_job(args):
    """Worker: one run; returns picklable columns and summary (never raises)."""
    base, overrides, fine, stability = args
    from .config import from_dict as _fd
    from .run import run

    try:
        doc = apply_overrides(read_toml(base), overrides)
        cfg = _fd(doc, source=str(base))
        if fine:
            cfg.output.fine_points = fine
        res = run(cfg, progress=False, stability=stability)
        cols = {k: np.asarray(v) for k, v in res.table.items()}
        return {"ok": True, "table": cols, "summary": res.summary,
                "dofs": list(res.response.hb.model.dofs), "units": list(res.response.hb.model.dof_units)}
    except Exception as exc:  # a failed case is recorded, the study goes on
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}


def run_study(study: Study, workers: int | None = None, progress: bool | None = None) -> dict:
    """Run every case (in parallel processes) and return the collected results."""
    jobs = _jobs(study)
    n = workers if workers else (study.workers or min(len(jobs), os.cpu_count() or 1))
    args = [(str(study.base), ov, None, study.stability) for _, ov in jobs]
    from tqdm import tqdm

    results = []
    if n <= 1 or len(jobs) == 1:
        for a in tqdm(args, desc="study", disable=None if progress is None else not progress, leave=False):
            results.append(_run_job(a))
    else:
        from . import interrupt

        ex = ProcessPoolExecutor(max_workers=n, initializer=interrupt.worker_init, initargs=(os.getpid(),))
        try:
            results = list(tqdm(ex.map(_run_job, args), total=len(args), desc="study",
                                disable=None if progress is None else not progress, leave=False))
        except BaseException:
            # Ctrl-C / SIGTERM / an error: stop the workers now, not after their current case
            interrupt.stop_pool(ex)
            raise
        ex.shutdown(wait=True)
    return {"jobs": jobs, "results": results}


def _case_summary(res):
    if not res["ok"]:
        return {"ok": False, "error": res["error"]}
    s = res["summary"]
    return {"ok": True, "success": s["success"], "message": s["message"], "peaks": s["peaks"],
            "folds": len(s["folds"]), "gaps": s.get("gaps", []), "warnings": s["warnings"],
            "wall_time_s": s["solver"]["wall_time_s"],
            "points": s["solver"].get("branch_points", s["solver"].get("points")),
            **({"modal_damping": s["modal_damping"]} if "modal_damping" in s else {})}


def write_study(study: Study, out, collected: dict) -> dict:
    """Write curves.csv, study.json, grid.csv and figures; returns the study summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs, results = collected["jobs"], collected["results"]
    summary = {"title": study.title, "figure": study.figure, "description": study.description,
               "base": str(study.base), "source": study.source, "cases": []}
    long = {}
    for ((ci, gi), ov), res in zip(jobs, results):
        case = study.cases[ci]
        entry = {"label": case.label, "overrides": ov, **_case_summary(res)}
        if gi is not None:
            entry["grid_value"] = study.grid["values"][gi]
        summary["cases"].append(entry)
        if res["ok"] and gi is None:
            t = res["table"]
            npts = len(t["omega"])
            long.setdefault("case", []).extend([case.label] * npts)
            long.setdefault("point", []).extend(range(npts))
            for k, v in t.items():
                long.setdefault(k, []).extend(list(v))
    if long:
        # columns present in only some cases (e.g. theta absent in a linear model) are padded
        n = len(long["case"])
        for k in list(long):
            if len(long[k]) != n:
                long.pop(k)
        write_csv(out / "curves.csv", long)
    figs = []
    if study.grid is None:
        from .plotting import _natural_list, resonance_window

        # the resonance region of every case (linearised natural frequencies), beside the full range
        natural = {}  # case index -> natural frequencies in the plot's unit
        for ((ci, _), _), res in zip(jobs, results):
            if res["ok"]:
                sp, sk = _natural_list(res["summary"].get("natural_frequencies_rad_s"), study.x)
                natural.setdefault(ci, set()).update(sp + sk)
        every = [f for fs in natural.values() for f in fs]
        for q in study.quantities:
            drawn = [(ci, res) for ((ci, _), _), res in zip(jobs, results)
                     if res["ok"] and q in res["table"] and len(res["table"][q])]
            if not drawn:
                continue
            x_max = max(float(np.nanmax(res["table"][study.x])) for _, res in drawn)
            if study.xlim:
                x_max = min(x_max, float(study.xlim[1]))
            window = resonance_window(every, x_max)
            if window is None:
                fig, axes = plt.subplots(1, 1, figsize=(7.5, 4.5), squeeze=False)
            else:
                fig, axes = plt.subplots(1, 2, figsize=(12.5, 4.5), squeeze=False, sharey="row",
                                         gridspec_kw={"width_ratios": [3, 2]})
            for c, ax in enumerate(axes[0]):
                for ci, res in drawn:
                    _overlay_case(ax, res["table"], study.x, q, study.cases[ci], ci, legend=c == 0)
                xlabel = "drum speed [rpm]" if study.x == "rpm" else "speed [rad/s]"
                if window is None or c == 0:
                    if window is not None:
                        ax.set_xlim(*window)
                    # a tick in the case's colour at the top edge per natural frequency
                    # (springs only and Jenkins stuck): many cases stay legible
                    for ci, fs in sorted(natural.items()):
                        for f in sorted(fs):
                            ax.axvline(f, ymin=0.93, ymax=1.0, color=f"C{ci % 10}", lw=2.0)
                    if natural and c == 0:
                        ax.plot([], [], color="0.35", lw=2.0,
                                label="natural frequencies, linearised (top ticks, case colours)")
                    ax.set_xlabel(xlabel + (" (resonance region)" if window is not None else ""))
                if window is None or c == 1:
                    if study.xlim:
                        ax.set_xlim(*study.xlim)
                    if window is not None:
                        ax.axvspan(*window, color="0.5", alpha=0.08, lw=0)
                        xlabel += " (full range)"
                    ax.set_xlabel(xlabel)
                if study.logy:
                    ax.set_yscale("log")
                ax.grid(alpha=0.3)
            axes[0, 0].set_ylabel(_label(q))
            axes[0, 0].legend(fontsize=8)
            fig.suptitle(f"{study.title}" + (f" (thesis Fig. {study.figure})" if study.figure else ""), fontsize=9)
            fig.tight_layout()
            figs.append(save_figure(fig, out / f"{q}.png"))
            plt.close(fig)
    else:
        metric = study.grid["metric"]
        vals = study.grid["values"]
        grid_cols = {"value": list(vals)}
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for ci, case in enumerate(study.cases):
            ys, rp = [], []
            for ((cj, gi), _), res in zip(jobs, results):
                if cj != ci:
                    continue
                if res["ok"] and metric in res["summary"]["peaks"]:
                    pk = res["summary"]["peaks"][metric]
                    ys.append(pk["value"]); rp.append(pk["rpm"])
                elif res["ok"] and metric == "damping_ratio" and "modal_damping" in res["summary"]:
                    # not a maximum over the branch: the modal damping at output.damping_amplitude
                    md = res["summary"]["modal_damping"]
                    ys.append(md["damping_ratio"]); rp.append(md["rpm"])
                else:
                    ys.append(math.nan); rp.append(math.nan)
            # the modal damping is a value at a stated amplitude, not a maximum over the branch
            grid_cols[f"{case.label} {'' if metric == 'damping_ratio' else 'max '}{metric}"] = ys
            grid_cols[f"{case.label} rpm"] = rp
            ax.plot(vals, ys, "o" + case.style, label=case.label, ms=3)
        write_csv(out / "grid.csv", grid_cols)
        summary["grid"] = {"param": study.grid["param"], "metric": metric, "table": grid_cols}
        ax.set_xlabel(study.grid.get("label", study.grid["param"]))
        ax.set_ylabel("modal damping ratio at output.damping_amplitude" if metric == "damping_ratio"
                      else f"max {_label(metric)}")
        if study.grid.get("log"):
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{study.title}" + (f" (thesis Fig. {study.figure})" if study.figure else ""), fontsize=9)
        figs.append(save_figure(fig, out / f"grid_{metric}.png"))
        plt.close(fig)
    summary["figures"] = [str(p.name) for p in figs]
    write_json(out / "study.json", summary)
    return summary


def _overlay_case(ax, t, xkey, q, case, ci, legend=True):
    """One case's curve of column ``q``: broken at continuation gaps, unstable parts dashed."""
    x, y = t[xkey], t[q]
    seg = t.get("segment")
    stable = t.get("stable")
    color = f"C{ci % 10}"  # same colour for a case in every figure (cases lacking q skip)
    idx = np.arange(len(x))
    pieces = np.split(idx, np.nonzero(np.diff(seg))[0] + 1) if seg is not None else [idx]
    first = True
    for pc in pieces:
        if stable is not None:
            st = np.asarray(stable).astype(bool)[pc]
            runs = np.split(np.arange(len(pc)), np.nonzero(np.diff(st.astype(int)))[0] + 1)
        else:
            st, runs = None, [np.arange(len(pc))]
        for r in runs:
            rr = pc[r[0]: r[-1] + 2] if r[-1] + 1 < len(pc) else pc[r]
            ls = case.style if (st is None or st[r[0]]) else "--"
            (ln,) = ax.plot(x[rr], y[rr], ls, color=color, lw=1.2,
                            label=case.label if (first and legend) else None)
            color = ln.get_color()
            first = False


def _label(q: str) -> str:
    if q.startswith("amp_"):
        return f"amplitude of {q[4:]} [{'rad' if 'theta' in q else 'm'}]"
    if q.startswith("mean_"):
        return f"mean {q[5:]} [{'rad' if 'theta' in q else 'm'}]"
    if q.startswith("max_"):
        return f"max |{q[4:]}| [{'rad' if 'theta' in q else 'm'}]"
    if q == "F_total":
        return "total transmitted force F_total [N]"
    if q == "F_peak":
        return "peak transmitted force |F| [N]"
    if q.startswith("F_"):
        return f"transmitted force amplitude {q} [N]"
    return q
