"""Parameter sweeps at scale: grids and Monte-Carlo draws of frequency responses.

A sweep file (TOML) names a base run config and either a grid or a draw::

    [sweep]
    title = "k-kd map of the 2D friction model"
    base = "../configs/2d_friction.toml"   # relative to the sweep file
    set = ["hb.harmonics=1"]               # overrides for every case (optional)
    clearance = 0.06                       # m, contour of the heat map (default output.clearance)

    [grid]                                 # cartesian product, first key varies slowest
    "params.k" = [2000.0, 4000.0, 8000.0]
    "params.kd" = { start = 1000.0, stop = 8000.0, num = 4 }   # linspace (log = true: geomspace)

    # or
    [monte_carlo]
    n = 200
    seed = 1
    [monte_carlo.vary]
    "params.m2" = { dist = "uniform", low = 1.0, high = 8.0 }
    "params.muN" = { dist = "relative-normal", percent = 20 }  # mean = base value, std = 20 % of it
    "params.e" = { dist = "normal", mean = 0.1, std = 0.01 }

Each case is one continuation and gives one row of the result table: case
index and id (a hash of its parameter values), the parameters, the maximum of
F_total and its speed, the maximum displacement of every DOF and its speed,
folds, gaps, status (``ok`` / ``not-converged`` / ``failed``), error, time.

Backends: ``local`` (a process pool) and ``dask`` (``dask.distributed`` on a
scheduler address, or a ``LocalCluster``); both run :func:`run_case_task` in
worker processes, which keep one :class:`~wm_casadi.hb.HarmonicBalance` per
model structure: parameters are inputs ``p`` of the compiled HB functions, so
one build serves every parameter value of a sweep.

Results are loss-free: every finished case is appended to ``cases.jsonl``
(flushed and fsynced) as soon as it arrives, and the tidy table
(``results.parquet`` with pyarrow, ``results.csv`` otherwise) is rewritten
atomically every few cases and at the end. ``resume=True`` skips the cases
already in the journal.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .config import apply_overrides, from_dict, read_sectioned, read_toml
from .config import format_value as _fmt, override_list as _override_list
from .errors import ConfigError
from .io import atomic_write_bytes, write_csv, write_json

SWEEP_KEYS = {"title", "description", "figure", "base", "set", "clearance", "workers"}
MC_KEYS = {"n", "seed", "vary"}
RANGE_KEYS = {"start", "stop", "num", "log"}
DISTRIBUTIONS = {
    "uniform": {"low", "high"},
    "normal": {"mean", "std"},
    "relative-normal": {"percent"},
}
#: sections whose keys a sweep may vary
VARY_SECTIONS = ("params", "model", "hb", "continuation", "output")
STATUSES = ("ok", "not-converged", "failed")
JOURNAL = "cases.jsonl"
MANIFEST = "sweep.json"
#: pool breaks (killed worker processes) a case may be in flight for before it is recorded as failed
MAX_ATTEMPTS = 3
#: thread-count variables of the BLAS/OpenMP runtimes, set to 1 in local workers (dask's nanny does the same)
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class SweepCase:
    """One case of a sweep.

    Attributes
    ----------
    index : int
        Position in the sweep (row order of the table).
    case_id : str
        Hash of the parameter values (stable across runs; the resume key).
    values : dict
        ``section.key`` -> value.
    """

    index: int
    case_id: str
    values: dict


@dataclass
class Sweep:
    """A parsed, validated sweep definition (see module docstring).

    Attributes
    ----------
    kind : str
        ``"grid"`` or ``"monte_carlo"``.
    parameters : list of str
        Varied keys (``section.key``), in file order.
    columns : list of str
        Table column name of each varied key (the key without its section unless ambiguous).
    base_doc : dict
        The base config document with the sweep-wide overrides applied.
    cases : list of SweepCase
    fingerprint : str
        Hash of ``base_doc``: a resumed sweep must have the same one.
    dofs, dof_units : tuple
        DOFs of the base model (table columns ``max_<dof>``).
    has_force : bool
        Whether the model has cabinet forces (``max_F_total`` column).
    clearance : float
        Displacement limit of the heat-map contour, m.
    grid_axes : dict
        For grids, ``section.key`` -> list of values.
    distributions : dict
        For Monte Carlo, ``section.key`` -> distribution table.
    """

    title: str
    description: str
    figure: str
    source: str
    base: Path
    kind: str
    parameters: list
    columns: list
    base_doc: dict
    cases: list
    fingerprint: str
    dofs: tuple
    dof_units: tuple
    has_force: bool
    clearance: float
    workers: int = 0
    grid_axes: dict = field(default_factory=dict)
    grid_log: dict = field(default_factory=dict)
    distributions: dict = field(default_factory=dict)
    seed: int | None = None


@dataclass
class SweepResult:
    """Outcome of :func:`run_sweep`.

    Attributes
    ----------
    success : bool
        Every case finished (ok, not-converged or failed: recorded) and the sweep was not interrupted.
    message : str
    rows : list of dict
        Table rows of all finished cases (journal order replaced by case order).
    table_path : Path
    counts : dict
        Status -> number of cases.
    computed : int
        Cases computed by this call (the others came from the journal).
    wall_time_s : float
    interrupted : bool
    figures : list of Path
    """

    success: bool
    message: str
    rows: list
    table_path: Path
    counts: dict
    computed: int
    wall_time_s: float
    interrupted: bool = False
    figures: list = field(default_factory=list)


# ------------------------------------------------------------------ loading
def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_key(path: str, where: str, kind: str, specs=None):
    """ConfigError unless ``path`` (``section.key``) names a key a case may set.

    ``specs``: the base config's parameter specs (the chain's element parameters exist per instance).
    """
    if not isinstance(path, str) or path.count(".") != 1:
        raise ConfigError(f"{where}.{path}: must be a 'section.key' name, e.g. \"params.muN\"")
    sec, key = path.split(".")
    if sec not in VARY_SECTIONS:
        raise ConfigError(f"{where}.{path}: section {sec!r} cannot be varied; allowed: {', '.join(VARY_SECTIONS)}")
    from dataclasses import fields

    from .config import OutputSettings
    from .continuation import ContinuationSettings
    from .hb import HBSettings
    from .models import model_class

    cls = model_class(kind)
    allowed = {"params": list(cls.params if specs is None else specs), "model": list(cls.options),
               "hb": [f.name for f in fields(HBSettings)],
               "continuation": [f.name for f in fields(ContinuationSettings)],
               "output": [f.name for f in fields(OutputSettings)]}[sec]
    if key not in allowed:
        raise ConfigError(f"{where}.{path}: unknown key for model kind {kind!r}; allowed {sec} keys: "
                          + ", ".join(allowed))


def _grid_values(spec, where):
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(f"{where}: empty list; give at least one value")
        if not all(isinstance(v, (int, float, str, bool)) for v in spec):
            raise ConfigError(f"{where}: values must be numbers, strings or booleans")
        if any(isinstance(v, float) and not math.isfinite(v) for v in spec):
            raise ConfigError(f"{where}: values must be finite")
        # 80 and 80.0 are the same case (TOML keeps the int); booleans are not numbers here
        norm = [json.dumps(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v)
                for v in spec]
        dup = [v for i, v in enumerate(spec) if norm[i] in norm[:i]]
        if dup:
            raise ConfigError(f"{where}: repeated value {dup[0]!r}; give each value once")
        return list(spec)
    if isinstance(spec, dict):
        bad = sorted(set(spec) - RANGE_KEYS)
        if bad:
            raise ConfigError(f"{where}.{bad[0]}: unknown key; a range has start, stop, num (and log)")
        for k in ("start", "stop", "num"):
            if k not in spec:
                raise ConfigError(f"{where}.{k}: missing (a range is {{start, stop, num}})")
        a, b, n = spec["start"], spec["stop"], spec["num"]
        if not _number(a) or not _number(b):
            raise ConfigError(f"{where}: start and stop must be finite numbers")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"{where}.num = {n!r}: must be an integer >= 1")
        if n > 1 and a == b:
            raise ConfigError(f"{where}: start = stop with num > 1 repeats one value")
        log = spec.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"{where}.log = {log!r}: must be true or false")
        if log:
            if a <= 0 or b <= 0:
                raise ConfigError(f"{where}: log = true needs start > 0 and stop > 0")
            vals = np.geomspace(a, b, n)
        else:
            vals = np.linspace(a, b, n)
        # 12 significant digits: 2000.0, not 2000.0000000000002, in ids, tables and plots
        return [float(f"{v:.12g}") for v in vals]
    raise ConfigError(f"{where}: must be a list of values or a range {{start, stop, num}}")


def _check_distribution(spec, where, base_value):
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: must be a table with dist = \"uniform\" | \"normal\" | \"relative-normal\"")
    dist = spec.get("dist")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"{where}.dist = {dist!r}: must be one of " + ", ".join(repr(d) for d in DISTRIBUTIONS))
    need = DISTRIBUTIONS[dist]
    bad = sorted(set(spec) - need - {"dist"})
    if bad:
        raise ConfigError(f"{where}.{bad[0]}: unknown key for dist = {dist!r}; allowed: dist, {', '.join(sorted(need))}")
    for k in sorted(need):
        if k not in spec:
            raise ConfigError(f"{where}.{k}: missing for dist = {dist!r}")
        if not _number(spec[k]):
            raise ConfigError(f"{where}.{k} = {spec[k]!r}: must be a finite number")
    if dist == "uniform" and not spec["low"] < spec["high"]:
        raise ConfigError(f"{where}: low = {spec['low']!r} must be < high = {spec['high']!r}")
    if dist == "normal" and not spec["std"] > 0:
        raise ConfigError(f"{where}.std = {spec['std']!r}: must be > 0")
    if dist == "relative-normal":
        if not spec["percent"] > 0:
            raise ConfigError(f"{where}.percent = {spec['percent']!r}: must be > 0")
        if not _number(base_value):
            raise ConfigError(f"{where}: relative-normal needs a numeric value of the key in the base config")


def _draw(rng, spec, n, base_value):
    d = spec["dist"]
    if d == "uniform":
        v = rng.uniform(spec["low"], spec["high"], n)
    elif d == "normal":
        v = rng.normal(spec["mean"], spec["std"], n)
    else:
        v = rng.normal(base_value, abs(base_value) * spec["percent"] / 100.0, n)
    return [float(x) for x in v]


def _canon(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def case_id(values: dict) -> str:
    """Stable id of a case: hash of its parameter values (``section.key`` -> value)."""
    return hashlib.sha1(_canon(values).encode()).hexdigest()[:16]


def _base_value(doc, path, specs=None):
    sec, key = path.split(".")
    if key in doc.get(sec, {}):
        return doc[sec][key]
    if sec == "params":
        from .models import model_class

        spec = (model_class(doc["model"]["kind"]).params if specs is None else specs).get(key)
        return None if spec is None else spec.default
    return None


def load_sweep(path) -> Sweep:
    """Read and validate a sweep file (ConfigError naming the key on any problem)."""
    path = Path(path)
    doc, sw = read_sectioned(path, "sweep", ("sweep", "grid", "monte_carlo"), SWEEP_KEYS)
    if "base" not in sw:
        raise ConfigError("sweep.base: missing (path of the base run config, relative to the sweep file)")
    if not isinstance(sw["base"], str) or not sw["base"].strip():
        raise ConfigError(f"sweep.base = {sw['base']!r}: must be a path (a string), relative to the sweep file")
    base = (path.parent / sw["base"]).resolve()
    try:
        base_doc = apply_overrides(read_toml(base, "base run config"), _override_list(sw.get("set"), "sweep.set"))
    except ConfigError as exc:
        if str(exc).startswith("--set "):  # the override came from this file, not the command line
            raise ConfigError("sweep.set: " + str(exc)[len("--set "):]) from None
        raise
    cfg = from_dict(base_doc, source=str(base))  # the base itself must be a valid run config
    definition, model = cfg.build()
    if cfg.output.damping_amplitude:
        from .modes import check_mode_selector

        check_mode_selector(model, cfg.output.damping_mode)  # a bad mode name fails before any case runs
    clearance = sw.get("clearance", cfg.output.clearance)
    if not _number(clearance) or clearance <= 0:
        raise ConfigError(f"sweep.clearance = {clearance!r}: must be a number > 0 (m)")
    workers = sw.get("workers", 0)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ConfigError(f"sweep.workers = {workers!r}: must be an integer >= 0 (0 = all cores)")
    has_grid, has_mc = "grid" in doc, "monte_carlo" in doc
    if has_grid == has_mc:
        raise ConfigError("grid: give exactly one of [grid] and [monte_carlo]")
    grid_axes, grid_log, dists, seed = {}, {}, {}, None
    if has_grid:
        g = doc["grid"]
        if not isinstance(g, dict) or not g:
            raise ConfigError("grid: empty; give at least one \"section.key\" = [values] or {start, stop, num}")
        grid_log = {}
        for k, spec in g.items():
            _check_key(k, "grid", cfg.kind, definition.params)
            grid_axes[k] = _grid_values(spec, f"grid.{k}")
            grid_log[k] = isinstance(spec, dict) and bool(spec.get("log", False))
        params = list(grid_axes)
        combos = list(itertools.product(*grid_axes.values()))
        values = [dict(zip(params, c)) for c in combos]
        kind = "grid"
    else:
        mc = doc["monte_carlo"]
        if not isinstance(mc, dict):
            raise ConfigError("monte_carlo: must be a table with n, seed and [monte_carlo.vary]")
        bad = sorted(set(mc) - MC_KEYS)
        if bad:
            raise ConfigError(f"monte_carlo.{bad[0]}: unknown key; allowed: n, seed, vary")
        n, seed = mc.get("n"), mc.get("seed")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"monte_carlo.n = {n!r}: must be an integer >= 1")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"monte_carlo.seed = {seed!r}: must be an integer >= 0 (draws are reproducible)")
        vary = mc.get("vary")
        if not isinstance(vary, dict) or not vary:
            raise ConfigError("monte_carlo.vary: missing or empty; give \"section.key\" = {dist = ..., ...}")
        rng = np.random.default_rng(seed)
        draws = {}
        for k, spec in vary.items():
            _check_key(k, "monte_carlo.vary", cfg.kind, definition.params)
            bv = _base_value(base_doc, k, definition.params)
            _check_distribution(spec, f"monte_carlo.vary.{k}", bv)
            dists[k] = dict(spec)
            draws[k] = _draw(rng, spec, n, bv)
        params = list(vary)
        values = [{k: draws[k][i] for k in params} for i in range(n)]
        kind = "monte_carlo"
    cases, seen = [], {}
    from .resources import check_hb

    checked_hb = set()
    for i, v in enumerate(values):
        cid = case_id(v)
        if cid in seen:
            raise ConfigError(f"{kind}: cases {seen[cid]} and {i} have the same parameters")
        seen[cid] = i
        cases.append(SweepCase(i, cid, v))
        # every case must be a valid run config before the first one runs: a value out of
        # range is a mistake in the sweep file, not a failed case
        where = "grid" if kind == "grid" else "monte_carlo draw"
        try:
            ccfg = from_dict(apply_overrides(base_doc, [f"{k}={_fmt(x)}" for k, x in v.items()]),
                             source=f"sweep case {i}")
        except ConfigError as exc:
            vals = ", ".join(f"{k} = {x!r}" for k, x in v.items())
            raise ConfigError(f"{where} case {i} ({vals}): {exc}") from None
        key = _canon(asdict(ccfg.hb))
        if key not in checked_hb:
            checked_hb.add(key)
            check_hb(ccfg)
    short = [k.split(".")[1] for k in params]
    columns = [s if short.count(s) == 1 else k for s, k in zip(short, params)]
    return Sweep(title=str(sw.get("title", path.stem)), description=str(sw.get("description", "")),
                 figure=str(sw.get("figure", "")), source=str(path), base=base, kind=kind, parameters=params,
                 columns=columns, base_doc=base_doc, cases=cases,
                 fingerprint=hashlib.sha1(_canon(base_doc).encode()).hexdigest()[:16],
                 dofs=tuple(model.dofs), dof_units=tuple(model.dof_units), has_force=bool(model.n_force),
                 clearance=float(clearance), workers=workers, grid_axes=grid_axes, grid_log=grid_log, distributions=dists, seed=seed)


# ------------------------------------------------------------------ worker side
#: per-process cache: structure key -> HarmonicBalance (one build serves all parameter values)
_HB_CACHE: dict = {}
#: per-process cache: base fingerprint -> (serialised structure, reference SymbolicModel)
_REF_CACHE: dict = {}
_STATS = {"builds": 0, "cases": 0}


def _signature(model) -> str:
    """Hash of the symbolic structure: equal for models that differ only in parameter values."""
    h = hashlib.sha1()
    h.update(model.sample_function().serialize().encode())
    h.update(model.hysteresis_function().serialize().encode())
    return h.hexdigest()


def harmonic_balance_for(cfg, model, ref=None):
    """The cached :class:`HarmonicBalance` for ``model`` (built on first use in this process).

    Parameters
    ----------
    cfg : RunConfig
        The case's validated configuration (kind, options and hb settings are part of the key).
    model : SymbolicModel
        The case's model; only its structure and (if no ``ref``) its scales are used.
    ref : SymbolicModel, optional
        Reference model (the sweep's base) whose unknown/equation scales are used when its
        structure equals the case's: all cases of a sweep then share one build, and the
        result does not depend on which case a worker happened to see first.

    Returns
    -------
    hb : HarmonicBalance
    built : bool
        Whether this call compiled it.
    """
    from .hb import HarmonicBalance

    sig = _signature(model)
    scaled_by = ref if (ref is not None and _signature(ref) == sig) else model
    key = (cfg.kind, _canon(cfg.options), _canon(asdict(cfg.hb)), sig,
           np.asarray(scaled_by.dof_scale, float).tobytes(), np.asarray(scaled_by.force_scale, float).tobytes())
    hb = _HB_CACHE.get(key)
    if hb is not None:
        return hb, False
    hb = HarmonicBalance(scaled_by, cfg.hb)
    _HB_CACHE[key] = hb
    _STATS["builds"] += 1
    return hb, True


def _reference(base_doc, fingerprint):
    if fingerprint not in _REF_CACHE:
        cfg = from_dict(base_doc)
        _REF_CACHE[fingerprint] = cfg.build()[1]
    return _REF_CACHE[fingerprint]


def run_case(cfg, hb, p) -> dict:
    """One continuation on a prebuilt HB with parameters ``p``; the summary quantities of a table row.

    Returns
    -------
    dict
        status, message, max_F_total / rpm_max_F_total (models with cabinet forces),
        max_<dof> / rpm_max_<dof> (m or rad, the largest |q| over a period including the mean),
        all located between the continuation points (:func:`~wm_casadi.postprocess.locate_maxima`),
        folds, gaps, points, warnings; with ``output.damping_amplitude`` also damping_ratio and
        damping_rpm (the modal damping ratio of ``output.damping_mode`` at that amplitude and
        the modal frequency there, :func:`wm_casadi.modes.modal_damping`).
    """
    from .continuation import frequency_response
    from .postprocess import locate_maxima, response_table
    from .run import drift_warnings

    m = hb.model
    fr = frequency_response(hb, cfg.continuation, p=np.asarray(p, float))
    table = response_table(fr, cfg.output.fine_points)
    names = [f"max_{d}" for d in m.dofs] + (["F_total"] if m.n_force else [])
    # maxima located between the branch points, as run reports them
    pk = {k: v.to_dict() for k, v in locate_maxima(fr, table, names, cfg.output.fine_points).items()}
    row = {"status": "ok" if fr.success else "not-converged", "message": fr.message}
    if m.n_force:
        v = pk.get("F_total")
        row["max_F_total"] = v["value"] if v else math.nan
        row["rpm_max_F_total"] = v["rpm"] if v else math.nan
    for d in m.dofs:
        v = pk.get(f"max_{d}")
        row[f"max_{d}"] = v["value"] if v else math.nan
        row[f"rpm_max_{d}"] = v["rpm"] if v else math.nan
    warnings = drift_warnings(table, m.dofs, m.dof_units, cfg.output.clearance,
                              cfg.output.max_mean_angle) if m.n_force else []
    row.update(folds=len(fr.folds), gaps=len(fr.gaps), points=len(fr), warnings="; ".join(warnings))
    if cfg.output.damping_amplitude:
        # the damping ratio of the critical mode at the stated amplitude (nonlinear modes, issue 15)
        from .modes import modal_damping_case

        md = modal_damping_case(hb, p, cfg.output)
        row["damping_ratio"], row["damping_rpm"] = md["damping_ratio"], md["rpm"]
        if not md["success"]:
            row["warnings"] = "; ".join(w for w in (row["warnings"], f"modal damping: {md['message']}") if w)
    return row


def run_case_task(task: dict) -> dict:
    """Worker entry point (local pool and dask): one case -> one table row; never raises.

    ``task`` holds index, case_id, values (``section.key`` -> value), base_doc, fingerprint.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    row = {"case": task["index"], "case_id": task["case_id"], "values": task["values"]}
    built = False
    try:
        doc = apply_overrides(task["base_doc"], [f"{k}={_fmt(v)}" for k, v in task["values"].items()])
        cfg = from_dict(doc, source=f"sweep case {task['index']}")
        _, model = cfg.build()
        ref = _reference(task["base_doc"], task["fingerprint"])
        tb = time.perf_counter()
        hb, built = harmonic_balance_for(cfg, model, ref)
        row["build_s"] = time.perf_counter() - tb
        if tuple(hb.model.param_names) != tuple(model.param_names):  # pragma: no cover - same kind
            raise RuntimeError("parameter layout of the cached model differs")
        row.update(run_case(cfg, hb, model.param_values))
        row["error"] = ""
    except Exception as exc:  # a failed case is recorded; the sweep goes on
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}".replace("\n", " "), message="")
    _STATS["cases"] += 1
    row["time_s"] = time.perf_counter() - t0
    # CPU seconds of the worker process: the per-case cost on a dedicated core (wall time on a
    # shared machine also counts the waits for a core)
    row["cpu_s"] = time.process_time() - c0
    row["built_hb"] = built
    row["pid"] = os.getpid()
    return row


# ------------------------------------------------------------------ table
def _row_columns(sweep: Sweep) -> list:
    cols = ["case", "case_id"] + list(sweep.columns) + ["status"]
    if sweep.has_force:
        cols += ["max_F_total", "rpm_max_F_total"]
    for d in sweep.dofs:
        cols += [f"max_{d}", f"rpm_max_{d}"]
    if (sweep.base_doc.get("output") or {}).get("damping_amplitude"):
        cols += ["damping_ratio", "damping_rpm"]
    return cols + ["folds", "gaps", "points", "message", "warnings", "error", "time_s"]


def _flatten(sweep: Sweep, rec: dict) -> dict:
    """Journal record -> table row (missing numbers are NaN, missing counts -1)."""
    out = {}
    for c in _row_columns(sweep):
        if c in sweep.columns:
            out[c] = rec["values"][sweep.parameters[sweep.columns.index(c)]]
        elif c in ("case", "folds", "gaps", "points"):
            out[c] = int(rec.get(c, -1))
        elif c in ("case_id", "status", "message", "warnings", "error"):
            out[c] = str(rec.get(c, ""))
        else:
            v = rec.get(c)
            out[c] = math.nan if v is None else float(v)
    return out


def table_columns(sweep: Sweep, rows: list) -> dict:
    """Rows -> columns (dict of lists) in table order."""
    cols = _row_columns(sweep)
    return {c: [r[c] for r in rows] for c in cols}


def write_table(path: Path, columns: dict, fmt: str) -> Path:
    """Atomically write the table as Parquet (``fmt = "parquet"``) or CSV."""
    if fmt == "parquet":
        import io as _io

        import pyarrow as pa
        import pyarrow.parquet as pq

        buf = _io.BytesIO()
        pq.write_table(pa.table({k: list(v) for k, v in columns.items()}), buf)
        return atomic_write_bytes(path, buf.getvalue())
    return write_csv(path, columns) if columns and len(next(iter(columns.values()))) else \
        atomic_write_bytes(path, (",".join(columns) + "\n").encode())


def read_table(path) -> dict:
    """Read a sweep table (Parquet or CSV) into a dict of numpy arrays."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        t = pq.read_table(path)
        return {k: np.asarray(t.column(k).to_pylist(), dtype=object if t.schema.field(k).type == "string"
                              else None) for k in t.column_names}
    import csv

    from .io import read_csv

    out = read_csv(path)
    with open(path, newline="") as fh:  # text columns verbatim (an id of digits is not a number)
        raw = list(csv.DictReader(fh))
    for k in ("case_id", "status", "message", "warnings", "error"):
        if k in out:
            out[k] = np.array([r[k] for r in raw], dtype=object)
    return out


def default_format() -> str:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401

        return "parquet"
    except ImportError:
        return "csv"


class Journal:
    """Append-only JSON-lines record of finished cases (each line flushed and fsynced)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.fh = None

    def read(self) -> dict:
        """case_id -> record of every complete line (a torn last line from a hard kill is dropped)."""
        out = {}
        if not self.path.exists():
            return out
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            # a write torn by a kill: cut it so that the next append starts on a fresh line
            data = data[: data.rfind(b"\n") + 1]
            with open(self.path, "r+b") as fh:
                fh.truncate(len(data))
        try:
            text = data.decode()
        except UnicodeDecodeError:
            raise ConfigError(f"--resume: {self.path} is not a sweep journal (not UTF-8 text); "
                              "choose another --out or remove the folder") from None
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    rec = json.loads(line)
                    ok = isinstance(rec, dict) and isinstance(rec.get("case_id"), str)
                except ValueError:
                    ok = False
                if not ok:
                    raise ConfigError(f"--resume: {self.path} line {n} is not a sweep journal record; "
                                      "the folder is damaged: choose another --out or remove the folder")
                out[rec["case_id"]] = rec
        return out

    def append(self, rec: dict):
        if self.fh is None:
            self.fh = open(self.path, "a", encoding="utf-8")
        self.fh.write(json.dumps(rec, allow_nan=True, separators=(",", ":")) + "\n")
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        if self.fh is not None:
            self.fh.close()
            self.fh = None


# ------------------------------------------------------------------ backends
def _tasks(sweep: Sweep, cases) -> list:
    return [{"index": c.index, "case_id": c.case_id, "values": c.values, "base_doc": sweep.base_doc,
             "fingerprint": sweep.fingerprint} for c in cases]


def _failed_record(task, error, worker_died=False):
    rec = {"case": task["index"], "case_id": task["case_id"], "values": task["values"], "status": "failed",
           "error": error, "message": "", "time_s": math.nan}
    if worker_died:
        rec["worker_died"] = True  # not the case's own fault as far as we know: --resume retries it
    return rec


def _run_local(tasks, workers, on_record, max_inflight=None):
    """Worker processes with one case each at a time; a killed worker is replaced and its case retried.

    ``max_inflight`` is accepted for compatibility and ignored: a worker holds one case, so a
    worker's death is charged to the case it was running and to no other.
    """
    import multiprocessing

    pending = list(reversed(tasks))
    attempts = {}
    # fresh (spawned) workers with single-threaded BLAS, as dask workers have: one thread per
    # process avoids oversubscription and makes the results bit-identical between the backends
    ctx = multiprocessing.get_context("spawn")
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        _local_loop(pending, attempts, workers, ctx, on_record)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker end when the sweep's main process ends, however that ends (even SIGKILL).

    Linux delivers SIGKILL to us when the parent dies (``PR_SET_PDEATHSIG``); elsewhere, and
    for the race of a parent that died before the call, a thread polls the parent's pid.
    """
    import threading

    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _worker_main(conn, parent_pid: int) -> None:
    """Local worker: receive a task, send its record back, until None or the pipe closes."""
    _die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: the main process stops us (and records nothing
    # of the cases in flight), so a worker does not print its own KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(run_case_task(task))


def _local_loop(pending, attempts, workers, ctx, on_record):
    from multiprocessing.connection import wait

    def start():
        a, b = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker_main, args=(b, os.getpid()), daemon=True, name="wm-sweep-worker")
        proc.start()
        b.close()
        return {"proc": proc, "conn": a, "task": None}

    pool = [start() for _ in range(max(1, min(workers, len(pending))))]
    try:
        while pending or any(w["task"] is not None for w in pool):
            for i, w in enumerate(pool):
                if w["task"] is None and pending:
                    if not w["proc"].is_alive():  # died while idle: nothing to charge
                        w["proc"].join()
                        w["conn"].close()
                        pool[i] = w = start()
                    try:
                        w["conn"].send(pending[-1])
                    except (BrokenPipeError, ConnectionResetError, EOFError):
                        continue  # died just now: replaced on the next round, the case stays pending
                    w["task"] = pending.pop()
            busy = [w for w in pool if w["task"] is not None]
            ready = set(wait([w["conn"] for w in busy] + [w["proc"].sentinel for w in busy]))
            for i, w in enumerate(pool):
                t = w["task"]
                if t is None or (w["conn"] not in ready and w["proc"].sentinel not in ready):
                    continue
                rec = None
                if w["conn"] in ready:
                    try:
                        rec = w["conn"].recv()
                    except (EOFError, OSError):  # the worker died (the pipe closed with it)
                        rec = None
                    except Exception as exc:  # an unpicklable result etc.: record, go on
                        rec = _failed_record(t, f"{type(exc).__name__}: {exc}")
                if rec is not None:
                    w["task"] = None
                    on_record(rec)
                    continue
                # the worker died while running t (killed, out of memory, a crash in C code):
                # this case and no other is charged; it is retried in a fresh worker
                w["proc"].join(timeout=5)
                code = w["proc"].exitcode
                w["conn"].close()
                attempts[t["case_id"]] = attempts.get(t["case_id"], 0) + 1
                if attempts[t["case_id"]] >= MAX_ATTEMPTS:
                    on_record(_failed_record(t, f"worker process died {MAX_ATTEMPTS} times while running this "
                                                f"case (last exit code {code}); --resume retries it",
                                             worker_died=True))
                else:
                    pending.append(t)
                pool[i] = start()
    finally:
        # normal end: let the workers exit; Ctrl-C / SIGTERM / an error: stop them now rather
        # than after their current case
        for w in pool:
            try:
                if w["task"] is None:
                    w["conn"].send(None)
            except (OSError, ValueError):
                pass
        for w in pool:
            if w["task"] is not None and w["proc"].is_alive():
                w["proc"].terminate()
        for w in pool:
            w["proc"].join(timeout=5)
            if w["proc"].is_alive():  # pragma: no cover - ignored SIGTERM
                w["proc"].kill()
                w["proc"].join()
            w["conn"].close()


def _dask_client(scheduler, workers):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--backend dask: dask.distributed is not installed; "
                          "pip install 'wm_casadi[dask]'") from None
    if scheduler in (None, "", "local"):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=40)
        return Client(cluster), cluster
    return Client(scheduler, timeout=30), None


def _run_dask(tasks, workers, on_record, scheduler=None, max_inflight=None):
    """Same worker function on a dask.distributed cluster (a KilledWorker case is recorded as failed)."""
    from distributed import as_completed

    client, cluster = _dask_client(scheduler, workers)
    futures = []
    try:
        n_threads = max(1, sum(client.nthreads().values()))
        limit = max_inflight or 2 * n_threads
        queue = list(reversed(tasks))
        by_key = {}

        def submit():
            t = queue.pop()
            f = client.submit(run_case_task, t, key=f"wm-sweep-{t['case_id']}-{os.getpid()}-{time.time_ns()}",
                              pure=False)
            by_key[f.key] = t
            futures.append(f)
            return f

        ac = as_completed([submit() for _ in range(min(limit, len(queue)))])
        for f in ac:
            t = by_key.pop(f.key)
            try:
                rec = f.result()
            except Exception as exc:  # KilledWorker after distributed.scheduler.allowed-failures, etc.
                rec = _failed_record(t, f"{type(exc).__name__}: {exc}")
            f.release()
            on_record(rec)
            if queue:
                ac.add(submit())
    finally:
        for f in futures:
            if not f.done():
                f.cancel()
        client.close()
        if cluster is not None:
            cluster.close()


# ------------------------------------------------------------------ driver
def _manifest(sweep: Sweep, **extra) -> dict:
    return {"title": sweep.title, "description": sweep.description, "figure": sweep.figure,
            "source": sweep.source, "base": str(sweep.base), "kind": sweep.kind, "parameters": sweep.parameters,
            "columns": sweep.columns, "grid": sweep.grid_axes, "monte_carlo": (
                {"seed": sweep.seed, "n": len(sweep.cases), "vary": sweep.distributions}
                if sweep.kind == "monte_carlo" else None),
            "fingerprint": sweep.fingerprint, "n_cases": len(sweep.cases), "base_config": sweep.base_doc, **extra}


def prepare_output(sweep: Sweep, out, resume: bool) -> dict:
    """Check the output folder (before anything is written); returns the journal records to keep."""
    from .io import check_output_folder

    out = Path(out)
    check_output_folder(out)
    jpath = out / JOURNAL
    if not resume:
        if jpath.exists() and jpath.stat().st_size > 0:
            raise ConfigError(f"--out {out}: already holds sweep results ({JOURNAL}); pass --resume to continue "
                              "it or choose another folder")
        return {}
    man = out / MANIFEST
    if man.exists():
        try:
            old = json.loads(man.read_text(encoding="utf-8"))
            if not isinstance(old, dict):
                raise ValueError("not a table")
        except (ValueError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--resume: {man} is damaged ({exc}); choose another --out or remove the folder") \
                from None
        if old.get("fingerprint") != sweep.fingerprint:
            raise ConfigError(f"--resume: {out} holds a sweep of a different base config "
                              f"(fingerprint {old.get('fingerprint')} != {sweep.fingerprint}); choose another --out")
    return Journal(jpath).read()


def run_sweep(sweep: Sweep, out, workers: int | None = None, backend: str = "local", scheduler: str | None = None,
              resume: bool = False, progress: bool | None = None, fmt: str | None = None, plots: bool = True,
              flush_every: int = 10, flush_seconds: float = 10.0, on_record=None) -> SweepResult:
    """Run (or resume) a sweep into ``out``; see the module docstring for the files.

    Parameters
    ----------
    workers : int, optional
        Worker processes (default ``[sweep] workers`` or all cores; dask LocalCluster too).
    backend : str
        ``"local"`` or ``"dask"``.
    scheduler : str, optional
        Dask scheduler address, or ``"local"``/None for a LocalCluster.
    resume : bool
        Skip cases already in ``out/cases.jsonl``.
    fmt : str, optional
        ``"parquet"`` or ``"csv"`` (default: Parquet if pyarrow is importable).
    flush_every, flush_seconds : int, float
        The table is rewritten after this many new cases or seconds (the journal after every case).
    on_record : callable, optional
        Called with each new journal record after it is stored (tests use it to interrupt).
    """
    if backend not in ("local", "dask"):
        raise ConfigError(f"--backend {backend!r}: must be 'local' or 'dask'")
    fmt = fmt or default_format()
    if fmt not in ("parquet", "csv"):
        raise ConfigError(f"format {fmt!r}: must be 'parquet' or 'csv'")
    if fmt == "parquet" and default_format() != "parquet":
        raise ConfigError("format 'parquet': pyarrow is not installed")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}: must be >= 1")
    if backend == "dask":
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise ConfigError("--backend dask: dask.distributed is not installed; "
                              "pip install 'wm_casadi[dask]'") from None
    from .io import FolderLock

    out = Path(out)
    prepare_output(sweep, out, resume)  # the path checks, before the lock creates anything
    # one process per sweep folder: a second sweep into it is refused (the journal is not
    # shared); the lock is released however this process ends
    with FolderLock(out):
        return _run_sweep_locked(sweep, out, workers, backend, scheduler, resume, progress, fmt, plots,
                                 flush_every, flush_seconds, on_record)


def _run_sweep_locked(sweep, out, workers, backend, scheduler, resume, progress, fmt, plots, flush_every,
                      flush_seconds, on_record) -> SweepResult:
    kept = prepare_output(sweep, out, resume)
    ids = {c.case_id for c in sweep.cases}
    # a case recorded as failed because its worker died is computed again on --resume
    done = {k: v for k, v in kept.items() if k in ids and not v.get("worker_died")}
    todo = [c for c in sweep.cases if c.case_id not in done]
    n = workers or sweep.workers or (os.cpu_count() or 1)
    n = max(1, min(n, len(todo))) if todo else 1
    out.mkdir(parents=True, exist_ok=True)
    table_path = out / f"results.{fmt}"
    write_json(out / MANIFEST, _manifest(sweep, backend=backend, workers=n, status="running"))
    journal = Journal(out / JOURNAL)
    index = {c.case_id: c.index for c in sweep.cases}
    records = dict(done)
    state = {"since": 0, "t": time.monotonic(), "computed": 0, "cost": 0.0}

    def rows():
        recs = sorted(records.values(), key=lambda r: index[r["case_id"]])
        return [_flatten(sweep, {**r, "case": index[r["case_id"]]}) for r in recs]

    def flush():
        t = time.monotonic()
        write_table(table_path, table_columns(sweep, rows()), fmt)
        state["since"], state["t"], state["cost"] = 0, time.monotonic(), time.monotonic() - t

    from tqdm import tqdm

    bar = tqdm(total=len(sweep.cases), initial=len(done), unit="case", desc="sweep", file=sys.stderr,
               disable=None if progress is None else not progress, smoothing=0.1)

    def on_rec(rec):
        journal.append(rec)
        records[rec["case_id"]] = rec
        state["since"] += 1
        state["computed"] += 1
        bar.update(1)
        if rec.get("status") == "failed":
            bar.set_postfix_str(f"failed: {sum(r.get('status') == 'failed' for r in records.values())}")
        # the journal already holds every case; the table is rewritten whole, so large sweeps
        # rewrite it no more than every 20 rewrite durations
        age = time.monotonic() - state["t"]
        if (state["since"] >= flush_every or age > flush_seconds) and age >= 20.0 * state["cost"]:
            flush()
        if on_record is not None:
            on_record(rec)

    t0 = time.perf_counter()
    interrupted = False
    # SIGTERM (e.g. a batch scheduler) is handled like Ctrl-C: stop, keep what is done
    old_term = None
    from . import interrupt

    # the CLI's handler (wm_casadi.interrupt) already turns SIGTERM into an interrupt and
    # records which signal it was (exit 143): keep it
    if hasattr(signal, "SIGTERM") and _is_main_thread() and \
            signal.getsignal(signal.SIGTERM) is not interrupt._handler:
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        if todo:
            tasks = _tasks(sweep, todo)
            if backend == "local":
                _run_local(tasks, n, on_rec)
            else:
                _run_dask(tasks, n, on_rec, scheduler=scheduler)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        journal.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        flush()
    wall = time.perf_counter() - t0
    final = rows()
    counts = {s: sum(r["status"] == s for r in final) for s in STATUSES}
    complete = len(final) == len(sweep.cases)
    msg = (f"{len(final)}/{len(sweep.cases)} cases done" + (" (interrupted; rerun with --resume)" if interrupted
                                                              else "") + ", " +
           ", ".join(f"{v} {k}" for k, v in counts.items()))
    if counts["failed"]:
        msg += f"; {counts['failed']} case(s) FAILED"
    figs = []
    if plots and complete and not interrupted:
        figs = plot_sweep(sweep, table_columns(sweep, final), out)
    write_json(out / MANIFEST, _manifest(sweep, backend=backend, workers=n,
                                         status="interrupted" if interrupted else (
                                             "complete" if complete else "incomplete"), counts=counts,
                                         computed=state["computed"], wall_time_s=wall,
                                         table=table_path.name, figures=[p.name for p in figs]))
    return SweepResult(success=complete and not interrupted and not counts["failed"], message=msg, rows=final, table_path=table_path,
                       counts=counts, computed=state["computed"], wall_time_s=wall, interrupted=interrupted,
                       figures=figs)


def _is_main_thread():
    import threading

    return threading.current_thread() is threading.main_thread()


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


# ------------------------------------------------------------------ plots
def _metric(sweep: Sweep):
    if sweep.has_force:
        return "max_F_total", "max F_total over the branch [N]"
    d = sweep.dofs[0]
    return f"max_{d}", f"max |{d}| over the branch [{sweep.dof_units[0]}]"


def _max_displacement(sweep: Sweep, cols: dict) -> np.ndarray:
    """Largest max |q| over the translational DOFs, m."""
    ds = [d for d, u in zip(sweep.dofs, sweep.dof_units) if u == "m"]
    if not ds:
        return np.full(len(cols["case"]), np.nan)
    A = np.vstack([np.asarray(cols[f"max_{d}"], float) for d in ds])
    out = np.full(A.shape[1], np.nan)
    some = np.isfinite(A).any(axis=0)  # failed cases stay NaN
    out[some] = np.nanmax(A[:, some], axis=0)
    return out


def plot_sweep(sweep: Sweep, cols: dict, out) -> list:
    """Curve (1 parameter), heat map with the clearance contour (2 parameters) or histograms (Monte Carlo)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import save_figure

    out = Path(out)
    key, label = _metric(sweep)
    y = np.asarray(cols[key], float)
    ok = np.array([s != "failed" for s in cols["status"]])
    title = sweep.title + (f" (cf. thesis Fig. {sweep.figure})" if sweep.figure else "")
    figs = []
    numeric = all(all(_number(v) for v in cols[c]) for c in sweep.columns)
    if sweep.kind == "grid" and len(sweep.parameters) == 1 and numeric:
        x = np.asarray(cols[sweep.columns[0]], float)
        o = np.argsort(x)  # grid values are drawn in increasing order whatever the file order
        x, y, ok = x[o], y[o], ok[o]
        conv = np.array([s == "ok" for s in cols["status"]])[o]
        gap = np.array([g > 0 for g in cols["gaps"]])[o] & ok
        fig, ax = plt.subplots(figsize=(7, 4.5))
        ax.plot(x[ok], y[ok], "o-", ms=4)
        if (ok & ~conv).any():
            ax.plot(x[ok & ~conv], y[ok & ~conv], "x", color="C3", ms=7, label="branch not converged")
        if gap.any():
            ax.plot(x[gap], y[gap], "o", mfc="w", mec="C0", ms=6,
                    label="branch with gaps (max over the computed parts)")
        for j, xi in enumerate(x[~ok]):
            ax.axvline(xi, color="C3", lw=0.8, ls=":", label="failed case" if j == 0 else None)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        ax.set_xlabel(sweep.parameters[0])
        ax.set_ylabel(label)
        if sweep.grid_log.get(sweep.parameters[0]):
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.set_title(title, fontsize=9)
        figs.append(save_figure(fig, out / f"sweep_{sweep.columns[0]}.png"))
        plt.close(fig)
    elif sweep.kind == "grid" and len(sweep.parameters) >= 2 and numeric:
        ax_vals = [sweep.grid_axes[p] for p in sweep.parameters]
        shape = tuple(len(v) for v in ax_vals)
        Y = y.reshape(shape)
        D = _max_displacement(sweep, cols).reshape(shape)
        # the grid lists values in file order: sort the two drawn axes for the cell layout
        o0, o1 = np.argsort(np.asarray(ax_vals[0], float)), np.argsort(np.asarray(ax_vals[1], float))
        Y, D = Y[o0][:, o1], D[o0][:, o1]
        ax_vals = [list(np.asarray(ax_vals[0], float)[o0]), list(np.asarray(ax_vals[1], float)[o1])] + ax_vals[2:]
        # grids of more than two parameters: one panel per value of the remaining ones
        rest = list(itertools.product(*[range(s) for s in shape[2:]])) or [()]
        ncol = min(len(rest), 3)
        nrow = math.ceil(len(rest) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(6.2 * ncol, 4.6 * nrow), squeeze=False)
        finite = Y[np.isfinite(Y)]
        vmin, vmax = (finite.min(), finite.max()) if finite.size else (0, 1)
        xs, ys = np.asarray(ax_vals[1], float), np.asarray(ax_vals[0], float)
        for j, idx in enumerate(rest):
            ax = axes[j // ncol][j % ncol]
            sl = (slice(None), slice(None)) + idx
            im = ax.pcolormesh(xs, ys, Y[sl], shading="nearest", vmin=vmin, vmax=vmax, cmap="viridis")
            Dm = D[sl]
            if np.isfinite(Dm).any() and Dm.shape[0] > 1 and Dm.shape[1] > 1 and \
                    np.nanmin(Dm) < sweep.clearance < np.nanmax(Dm):
                cs = ax.contour(xs, ys, Dm, levels=[sweep.clearance], colors="w", linewidths=1.5)
                ax.clabel(cs, fmt=f"max displacement {sweep.clearance:g} m", fontsize=7)
                # hatched: the drum hits the clearance limit
                ax.contourf(xs, ys, Dm, levels=[sweep.clearance, 2.0 * float(np.nanmax(Dm))], colors="none",
                            hatches=["//"])
            nc = np.array([s == "not-converged" for s in cols["status"]]).reshape(shape)[o0][:, o1][sl]
            if nc.any():
                yy, xx = np.nonzero(nc)
                ax.plot(xs[xx], ys[yy], "o", mfc="none", mec="r", ms=9, label="branch not converged")
            if sweep.grid_log.get(sweep.parameters[1]):
                ax.set_xscale("log")
            if sweep.grid_log.get(sweep.parameters[0]):
                ax.set_yscale("log")
            bad = ~np.isfinite(Y[sl])
            if bad.any():
                yy, xx = np.nonzero(bad)
                ax.plot(xs[xx], ys[yy], "rx", ms=8, label="failed")
            if nc.any() or bad.any():
                ax.legend(fontsize=7, loc="upper right")
            ax.set_xlabel(sweep.parameters[1])
            ax.set_ylabel(sweep.parameters[0])
            sub = ", ".join(f"{p} = {ax_vals[2 + i][k]:g}" for i, (p, k) in enumerate(zip(sweep.parameters[2:], idx)))
            ax.set_title(sub or title, fontsize=9)
            fig.colorbar(im, ax=ax, label=label)
        for j in range(len(rest), nrow * ncol):
            axes[j // ncol][j % ncol].set_visible(False)
        if rest != [()]:
            fig.suptitle(title, fontsize=10)
        figs.append(save_figure(fig, out / f"heatmap_{sweep.columns[0]}_{sweep.columns[1]}.png"))
        plt.close(fig)
    elif sweep.kind == "monte_carlo":
        qs = [(key, label)]
        qs += [(f"max_{d}", f"max |{d}| [{u}]") for d, u in zip(sweep.dofs, sweep.dof_units)]
        fig, axes = plt.subplots(1, len(qs), figsize=(4.2 * len(qs), 3.8), squeeze=False)
        for ax, (k, lab) in zip(axes[0], qs):
            v = np.asarray(cols[k], float)
            v = v[np.isfinite(v)]
            if not v.size:
                ax.set_visible(False)
                continue
            ax.hist(v, bins=max(5, min(40, int(math.sqrt(v.size)) * 2)), color="C0", alpha=0.8)
            for q, ls in ((5, ":"), (50, "--"), (95, "-.")):
                pv = float(np.percentile(v, q))
                ax.axvline(pv, color="k", ls=ls, lw=1, label=f"P{q} = {pv:.4g}")
            if k.startswith("max_") and k != "max_F_total" and sweep.dof_units[sweep.dofs.index(k[4:])] == "m":
                share = float(np.mean(v > sweep.clearance))
                ax.axvline(sweep.clearance, color="C3", lw=1.2,
                           label=f"clearance {sweep.clearance:g} m ({100 * share:.0f} % beyond)")
            ax.legend(fontsize=7)
            ax.set_xlabel(lab)
            ax.set_ylabel("cases")
            ax.grid(alpha=0.3)
        nfail = int((~ok).sum())
        fig.suptitle(title + f": {ok.sum()} cases" + (f", {nfail} failed" if nfail else ""), fontsize=10)
        figs.append(save_figure(fig, out / "histograms.png"))
        plt.close(fig)
    return figs


def percentiles(cols: dict, key: str, qs=(5, 50, 95)) -> dict:
    """Percentiles of a table column over the finite values (Monte Carlo summaries)."""
    v = np.asarray(cols[key], float)
    v = v[np.isfinite(v)]
    return {f"P{q}": float(np.percentile(v, q)) for q in qs} if v.size else {}
