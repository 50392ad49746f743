"""A background process that draws a run's figures while the run computes (issue 17).

Importing matplotlib and drawing the two response figures is about a quarter of the main
job's wall time (~0.5 s import, ~0.75 s drawing), all of it on one core while the other one idles.
``wm-casadi run`` therefore starts a :class:`PlotWorker` before it builds the model: the
worker imports :mod:`wm_casadi.plotting` while the continuation runs, and draws the figures
once the table and the stability labels are known, while the main process locates the
maxima and writes the data files. The figures are returned as PNG bytes and written by the
main process into the result folder, so the folder is still written as one set.

Failure paths: a worker that dies (killed, out of memory) or cannot be started costs only
time: :meth:`PlotWorker.result` returns None and the caller draws in-process. An error
raised by the plotting code itself is raised again in the main process, as if drawn there.
The worker ignores SIGINT (a Ctrl-C reaches the whole process group); the main process
stops it (:meth:`PlotWorker.close`) on every way out.
"""
from __future__ import annotations

import multiprocessing
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

__all__ = ["PlotWorker"]


_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _sigmask(how, mask=_SIGNALS):
    # POSIX only; elsewhere the worker takes its chances during its first milliseconds
    return signal.pthread_sigmask(how, mask) if hasattr(signal, "pthread_sigmask") else set()


def _init() -> None:
    from . import interrupt

    interrupt.worker_init()
    # blocked by the parent while it started this process (a Ctrl-C then would have printed a
    # traceback from the bootstrap): now ignored (SIGINT) or fatal (SIGTERM: the parent stops us)
    _sigmask(signal.SIG_UNBLOCK)
    from . import plotting  # noqa: F401 - the import is what the worker starts early for


def _ready() -> bool:
    return True


def _render(kwargs: dict) -> dict:
    from .plotting import render_response_plots

    return render_response_plots(**kwargs)


class PlotWorker:
    """One spawned process that renders :func:`wm_casadi.plotting.render_response_plots`.

    Use as a context manager (the process is stopped on exit). ``submit`` hands over one job;
    ``result`` waits for its PNG bytes, or returns None when the worker was lost.
    """

    def __init__(self, start: bool = True):
        self._future = None
        self._pool = None
        self.lost = None  # why the worker was lost, when it was
        if not start:  # no figures wanted: an inert worker, so callers need no second code path
            return
        try:
            # spawn, not fork: the caller may run threads (a test runner, tqdm), and the worker
            # needs none of the parent's state
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_init)
            # starts the process now, so that its imports overlap the run; with the signals
            # blocked, which the process inherits until its initializer has taken them over
            mask = _sigmask(signal.SIG_BLOCK)
            try:
                self._pool.submit(_ready)
            finally:
                _sigmask(signal.SIG_SETMASK, mask)
        except (OSError, RuntimeError) as exc:  # no processes on this platform / limits reached
            self._pool = None
            self.lost = f"not started: {exc}"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def submit(self, **kwargs) -> bool:
        """Hand the figures' arguments (those of ``render_response_plots``) to the worker; False if lost."""
        if self._pool is None:
            return False
        try:
            self._future = self._pool.submit(_render, kwargs)
        except (BrokenProcessPool, RuntimeError) as exc:
            self.lost = f"{type(exc).__name__}: {exc}"
            self._future = None
        return self._future is not None

    def result(self) -> dict | None:
        """``{file name: PNG bytes}`` of the submitted job, or None if there is none or the worker died."""
        if self._future is None:
            return None
        try:
            return self._future.result()
        except BrokenProcessPool as exc:
            self.lost = f"worker died: {exc}"
            return None
        finally:
            self._future = None

    def close(self) -> None:
        """Stop the worker now (it is idle or its job is no longer wanted)."""
        if self._pool is not None:
            from .interrupt import stop_pool

            stop_pool(self._pool, join=5.0)
            self._pool = None
