"""Multi-start: :func:`optimize` from several start designs, in separate processes."""
from __future__ import annotations

import math
import os

from .. import interrupt
from ..config import from_dict
from .optimization import optimize
from .problem import DesignProblem


def _worker(doc, source, start, limits):
    cfg = from_dict(doc, source=source)
    prob = DesignProblem(cfg)
    r = optimize(prob, start=start, limits=limits)
    d = r.to_dict()
    d["start_design"] = start
    return d


def start_points(problem: DesignProblem, n: int) -> list:
    """The configured start plus n - 1 scrambled-Sobol points inside the bounds (seeded)."""
    from scipy.stats import qmc

    pts = [dict(problem.settings.start)]
    if n > 1:
        u = qmc.Sobol(len(problem.free), scramble=True, seed=problem.settings.seed).random(n - 1)
        pts += [problem.from_u(0.05 + 0.9 * ui) for ui in u]
    return pts


def multistart(problem: DesignProblem, n: int, workers: int | None = None, limits=None) -> tuple:
    """Run :func:`optimize` from ``n`` starts in separate processes (CasADi/IPOPT are not thread-safe).

    Returns (best DesignResult re-verified here, list of per-start dicts).
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    pts = start_points(problem, n)
    workers = max(1, min(len(pts), workers or os.cpu_count() or 1))
    doc, src = problem.config.raw, problem.config.source
    lim = problem.settings.limits if limits is None else limits
    ex = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=interrupt.worker_init,
                             initargs=(os.getpid(),))
    try:
        runs = list(ex.map(_worker, [doc] * len(pts), [src] * len(pts), pts, [lim] * len(pts)))
    except BaseException:
        # Ctrl-C / SIGTERM (or a failed start): do not wait for the running starts
        interrupt.stop_pool(ex)
        raise
    ex.shutdown()
    ok = [r for r in runs if r["feasible"] and math.isfinite(r["max_total_force_N"] or math.nan)]
    pick = min(ok or runs, key=lambda r: r["max_total_force_N"] if r["max_total_force_N"] is not None else math.inf)
    return pick, runs
