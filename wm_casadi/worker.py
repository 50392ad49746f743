"""The run's second process: it draws the figures and analyses stability beside the run (issue 17).

This machine class has two cores and a run uses one. ``wm-casadi run`` therefore starts a
:class:`RunWorker` before it builds the model. While the continuation runs, the worker
imports :mod:`wm_casadi.plotting` (matplotlib, ~0.5 s) and builds the same model, HB and
stability analyser from the config. Then

* the stability analysis of a branch (:func:`wm_casadi.stability.branch_stability`) hands
  half of every large batch of orbits to the worker (:meth:`RunWorker.split`), once the
  worker is ready (the same code on the same numbers: the same labels, values to round-off,
  as a batch's vectorised root searches iterate until its slowest orbit converges); the
  table's rows likewise (:meth:`RunWorker.split_columns`, the same values to the bit);
* once the table and the stability labels are known, the worker draws the figures
  (:meth:`RunWorker.submit_figures`) while the main process locates the maxima and writes
  the data files. The figures come back as PNG bytes and are written by the main process
  into the result folder, so the folder is still written as one set.

Failure paths: a worker that dies (killed, out of memory), cannot be started or cannot build
the model costs only time: its batches are analysed here, :meth:`RunWorker.figures` returns
None and the caller draws in-process; ``lost`` says why. An error raised by the plotting code
itself is raised again in the main process, as if drawn there. The worker ignores SIGINT (a
Ctrl-C reaches the whole process group); the main process stops it (:meth:`RunWorker.close`)
on every way out, and a worker whose parent was killed ends by itself within 0.2 s.
"""
from __future__ import annotations

import multiprocessing
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

__all__ = ["RunWorker"]


_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _sigmask(how, mask=_SIGNALS):
    # POSIX only; elsewhere the worker takes its chances during its first milliseconds
    return signal.pthread_sigmask(how, mask) if hasattr(signal, "pthread_sigmask") else set()


#: a batch of orbits smaller than this is analysed here (the hand-over costs ~1 ms)
MIN_SPLIT = 32

#: what the worker process built (its analyser)
_STATE: dict = {}


def _init(parent: int) -> None:
    from . import interrupt

    # SIGINT ignored, SIGTERM fatal, and an end of our own if the parent is killed
    interrupt.worker_init(parent)
    # blocked by the parent while it started this process (a Ctrl-C then would have printed a
    # traceback from the bootstrap): now they act as worker_init set them
    _sigmask(signal.SIG_UNBLOCK)


def _import_plotting() -> bool:
    from . import plotting  # noqa: F401 - the import is what the worker starts early for

    return True


def _prepare(config, settings) -> bool:
    from .hb import HarmonicBalance
    from .stability import make_analyser

    _, model = config.build()
    _STATE["hb"] = HarmonicBalance(model, config.hb)
    _STATE["analyser"] = make_analyser(_STATE["hb"], settings)
    return True


def _columns(xs, omegas, p, fine_points) -> dict:
    from .postprocess import output_columns

    return output_columns(_STATE["hb"], fine_points, xs, omegas, p)


def _analyse(xs, omegas, p, settings) -> list:
    an = _STATE["analyser"]
    an.settings = settings
    return an.analyse_many(xs, omegas, p)


def _render(kwargs: dict) -> dict:
    from .plotting import render_response_plots

    return render_response_plots(**kwargs)


class RunWorker:
    """One spawned process that helps a run: stability batches and figures.

    Parameters
    ----------
    figures : bool
        Import matplotlib now, to draw the figures later (:meth:`submit_figures`).
    config : RunConfig, optional
        Build this config's model and stability analyser now (:meth:`split`).
    stability : StabilitySettings, optional
        The analyser's settings (default ``StabilitySettings()``).

    Use as a context manager (the process is stopped on exit). With neither ``figures`` nor
    ``config`` no process is started and every method does the work here or nothing.
    """

    def __init__(self, figures: bool = True, config=None, stability=None):
        self._future = None
        self._pool = None
        self._startup = []
        self._prepared = None
        self.lost = None          # why the worker was lost, when it was
        self.analysed = 0         # orbits the worker analysed
        self.sampled = 0          # table rows the worker sampled
        self.model = config is not None  # whether it builds the model (to take stability batches and rows)
        self.draws = bool(figures)         # whether it draws the figures
        if not figures and config is None:
            return
        try:
            # spawn, not fork: the caller may run threads (a test runner, tqdm), and the worker
            # needs none of the parent's state
            import os

            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_init,
                                             initargs=(os.getpid(),))
            # starts the process now, so that its imports overlap the run; with the signals
            # blocked, which the process inherits until its initializer has taken them over
            mask = _sigmask(signal.SIG_BLOCK)
            try:
                if figures:
                    self._startup.append(self._pool.submit(_import_plotting))
                if config is not None:
                    from .stability import StabilitySettings

                    self._prepared = self._pool.submit(_prepare, config, stability or StabilitySettings())
                    self._startup.append(self._prepared)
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

    # ---------------------------------------------------------------- stability
    def ready(self) -> bool:
        """Whether the worker has built its analyser and is idle (a batch handed over now starts now)."""
        if self._pool is None or self._prepared is None or self._future is not None:
            return False
        if not all(f.done() for f in self._startup):
            return False
        exc = self._prepared.exception()
        if exc is not None:
            self.lost = f"could not build the model: {type(exc).__name__}: {exc}"
            self._prepared = None
            return False
        return True

    def _submit(self, job, *args):
        """The future of ``job(*args)`` in the worker, or None (and ``lost`` set) if it is gone."""
        try:
            return self._pool.submit(job, *args)
        except (BrokenProcessPool, RuntimeError) as exc:
            self.lost = f"{type(exc).__name__}: {exc}"
            return None

    def _beside(self, job, args, here, instead):
        """``job(*args)`` in the worker while ``here()`` runs in this process.

        Returns (``here()``, the worker's answer, True), or (``here()``, ``instead()``, False)
        when the worker was lost before or during the job.
        """
        fut = self._submit(job, *args)
        mine = here()
        if fut is not None:
            try:
                return mine, fut.result(), True
            except BrokenProcessPool as exc:
                self.lost = f"worker died: {exc}"
        return mine, instead(), False

    def split(self, analyser):
        """``analyse_many(xs, omegas, p)`` of ``analyser``, with half of every large batch done by the worker.

        A batch smaller than :data:`MIN_SPLIT`, or one that arrives while the worker is not
        :meth:`ready`, is analysed here whole; so is the worker's half if the worker dies.
        """
        import numpy as np

        def many(xs, omegas, p):
            P = len(omegas)
            if P < MIN_SPLIT or not self.ready():
                return analyser.analyse_many(xs, omegas, p)
            k = (P + 1) // 2
            mine, theirs, there = self._beside(
                _analyse, ([np.asarray(x, float) for x in xs[k:]], np.asarray(omegas[k:], float), p, analyser.settings),
                lambda: analyser.analyse_many(xs[:k], omegas[:k], p), lambda: analyser.analyse_many(xs[k:], omegas[k:], p))
            self.analysed += (P - k) * there
            return mine + theirs

        return many

    def split_columns(self, hb):
        """:func:`wm_casadi.postprocess.output_columns` of ``hb`` (the signal columns of a table's
        rows) as ``cols(xs, omegas, p, fine_points)``, with the last rows done by the worker; split
        at a multiple of the rows sampled per call, so that every row comes out as it would here."""
        import numpy as np

        from .postprocess import ROWS_PER_CALL as chunk
        from .postprocess import output_columns

        def columns(xs, omegas, p, fine_points):
            return output_columns(hb, fine_points, xs, omegas, p)

        def cols(xs, omegas, p, fine_points):
            n = len(omegas)
            k = -(-((n + 1) // 2) // chunk) * chunk
            if n < 2 * chunk or k >= n or not self.ready():
                return columns(xs, omegas, p, fine_points)
            mine, theirs, there = self._beside(
                _columns, (np.asarray(xs[k:], float), np.asarray(omegas[k:], float), p, fine_points),
                lambda: columns(xs[:k], omegas[:k], p, fine_points), lambda: columns(xs[k:], omegas[k:], p, fine_points))
            self.sampled += (n - k) * there
            return {name: np.concatenate([v, theirs[name]]) for name, v in mine.items()}

        return cols

    # ---------------------------------------------------------------- figures
    def submit_figures(self, **kwargs) -> bool:
        """Hand the figures' arguments (those of ``render_response_plots``) to the worker; False if it
        was started without ``figures`` or is lost."""
        if self._pool is None or not self.draws:
            return False
        self._future = self._submit(_render, kwargs)
        return self._future is not None

    def figures(self) -> dict | None:
        """``{file name: PNG bytes}`` of the submitted figures, or None if there are none or the worker died."""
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
        """Stop the worker now (it is idle or its work is no longer wanted)."""
        if self._pool is not None:
            from .interrupt import stop_pool

            stop_pool(self._pool, join=5.0)
            # and join its manager thread, which then lets go of the queues: their semaphores
            # are unregistered from multiprocessing's resource tracker now, not at a teardown
            # that the console entry may skip (the tracker would warn of leaked semaphores)
            self._pool.shutdown(wait=True)
            self._pool = None
