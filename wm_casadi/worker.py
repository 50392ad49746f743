"""The run's second process: it draws the figures and analyses stability beside the run (issue 17).

This machine class has two cores and a run uses one. ``wm-casadi run`` therefore makes a
:class:`RunWorker` (``fork=True``) before it builds the model, and :func:`wm_casadi.run.run`
starts it as soon as the model and its HB are built (:meth:`RunWorker.adopt`): forked, with
that HB in its memory, it needs no imports or build of its own (0.4-0.7 s for a spawned
process) and imports :mod:`wm_casadi.plotting` (matplotlib, ~0.4 s) before the continuation's
first batch of points arrives. Where a fork is not safe (not Linux, or another thread is
running) it is spawned and builds the same model, HB and stability analyser from the config,
then imports matplotlib after the branch's points. Then

* the continuation hands its points to the worker as it accepts them, in batches of
  :data:`PREFETCH` (:meth:`RunWorker.on_point`): the worker analyses their stability while
  the branch is still traced, and the analysis of the branch's points then takes those
  results;
* the stability analysis of a branch (:func:`wm_casadi.stability.branch_stability`) hands
  half of every later large batch of orbits to the worker (:meth:`RunWorker.split`), once the
  worker is ready (the same code on the same numbers: the same labels, values to round-off,
  as a batch's vectorised root searches iterate until its slowest orbit converges); the
  table's rows likewise (:meth:`RunWorker.split_columns`, the same values to the bit), and
  half of each pass's label changes to locate, their HB solves included
  (:meth:`RunWorker.split_locate`);
* once the table and the stability labels are known, the worker draws the figures
  (:meth:`RunWorker.submit_figures`) while the main process locates the maxima and writes
  the data files. The figures come back as PNG bytes and are written by the main process
  into the result folder, so the folder is still written as one set.

Failure paths: a worker that dies (killed, out of memory), cannot be started or cannot build
the model costs only time: its batches are analysed here, :meth:`RunWorker.figures` returns
None and the caller draws in-process; ``lost`` says why. An error raised by the plotting code
itself is raised again in the main process, as if drawn there. The worker ignores SIGINT (a
Ctrl-C reaches the whole process group); the main process stops it (:meth:`RunWorker.close`)
on every way out, and a worker whose parent was killed ends by itself within 0.2 s. A forked
worker closes its copies of the result folders' lock files at once (:mod:`wm_casadi.io`), so it
never holds a folder's lock for its owner.
"""
from __future__ import annotations

import multiprocessing
import signal
import struct
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

__all__ = ["RunWorker"]


_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _sigmask(how, mask=_SIGNALS):
    # POSIX only; elsewhere the worker takes its chances during its first milliseconds
    return signal.pthread_sigmask(how, mask) if hasattr(signal, "pthread_sigmask") else set()


#: a batch of orbits smaller than this is analysed here (the hand-over costs ~1 ms)
MIN_SPLIT = 32

#: continuation points handed over per batch while the branch is traced (:meth:`RunWorker.on_point`)
PREFETCH = 64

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
    from .stability import make_analyser

    if config is not None:
        from .hb import HarmonicBalance

        _, model = config.build()
        _STATE["hb"] = HarmonicBalance(model, config.hb)
    # (config None: forked from the run's process, with its built HB in _STATE)
    _STATE["analyser"] = make_analyser(_STATE["hb"], settings)
    return True


def _can_fork() -> bool:
    """Whether the worker may be forked from this process now: Linux, and no other Python thread
    (a fork copies only the calling thread; one holding a lock then would leave it held)."""
    import sys
    import threading

    return sys.platform.startswith("linux") and threading.active_count() == 1


def _columns(xs, omegas, p, fine_points) -> dict:
    from .postprocess import output_columns

    return output_columns(_STATE["hb"], fine_points, xs, omegas, p)


def _ahead(xs, omegas, p, settings, fine_points):
    """A batch of continuation points handed over while the branch is traced: their stability
    results and (with ``fine_points``) their table columns."""
    return _analyse(xs, omegas, p, settings), None if fine_points is None else _columns(xs, omegas, p, fine_points)


def _analyse(xs, omegas, p, settings) -> list:
    an = _STATE["analyser"]
    an.settings = settings
    return an.analyse_many(xs, omegas, p)


def _locate(pairs, p, oscale, tol, iters, mono, threshold, settings) -> list:
    """:func:`wm_casadi.stability.locate_changes` of these pairs here; an end that did not move is
    returned as "a" or "b" (the caller holds the originals)."""
    from .stability import locate_changes

    def analyse(pts):
        for pt, r in zip(pts, _analyse([q.x for q in pts], [q.omega for q in pts], p, settings)):
            pt.res = r

    ends = locate_changes(_STATE["hb"], p, oscale, tol, pairs, iters, mono, threshold, analyse)
    return [("a" if lo is a else lo, "b" if hi is b else hi) for (a, b), (lo, hi) in zip(pairs, ends)]


def _key(x, omega) -> bytes:
    """A point's identity: its coefficients and speed, to the bit."""
    import numpy as np

    return np.ascontiguousarray(x, dtype=float).tobytes() + struct.pack("d", float(omega))


def _render(kwargs: dict) -> dict:
    from .plotting import render_response_plots

    return render_response_plots(**kwargs)


class RunWorker:
    """One spawned process that helps a run: the branch's points, stability batches, table rows and figures.

    Parameters
    ----------
    figures : bool
        Import matplotlib (now, or after the branch's points with ``config``), to draw the
        figures later (:meth:`submit_figures`).
    config : RunConfig, optional
        Build this config's model and stability analyser now (:meth:`on_point`, :meth:`split`,
        :meth:`split_columns`).
    stability : StabilitySettings, optional
        The analyser's settings (default ``StabilitySettings()``).

    Use as a context manager (the process is stopped on exit). With neither ``figures`` nor
    ``config`` no process is started and every method does the work here or nothing.
    """

    def __init__(self, figures: bool = True, config=None, stability=None, fork: bool = False):
        self._future = None
        self._pool = None
        self._startup = []
        self._prepared = None
        self.lost = None          # why the worker was lost, when it was
        self.analysed = 0         # orbits the worker analysed
        self.sampled = 0          # table rows the worker sampled
        self.model = config is not None  # whether it builds the model (to take stability batches and rows)
        self.draws = bool(figures)         # whether it draws the figures
        self._settings = None              # the analyser's settings in the worker
        self._pending = []                 # continuation points not yet handed over: (x, omega)
        self._ahead = {}                   # point key -> (future, row) of the points handed over
        self._ahead_p = None               # their parameters
        self._ahead_fine = None            # their table's fine_points (None: stability only)
        self._inflight = []                # the futures of the batches handed over
        self._plotting_deferred = False    # matplotlib is imported after the branch's points
        self._waiting = None               # (figures, config): to be forked from the built model (adopt)
        self._locating = False             # the worker is locating brackets (split_locate)
        self.located = 0                   # label-change brackets the worker located
        self.start_method = None           # how the process was started: "spawn" or "fork"
        if not figures and config is None:
            return
        if config is not None:
            from .stability import StabilitySettings

            self._settings = stability or StabilitySettings()
        if fork and config is not None and _can_fork():
            self._waiting = (figures, config)
            return
        self._start(figures, config, "spawn")

    def _start(self, figures, config, method: str, hb=None) -> None:
        """Start the process: spawned (it imports and builds ``config``'s model itself), or forked
        with ``hb``, the HB this process has built, in its memory."""
        try:
            import os
            import sys

            if method == "fork":
                # a forked child that flushes its copy of a pending buffer would print it twice
                for stream in (sys.stdout, sys.stderr):
                    try:
                        stream.flush()
                    except (AttributeError, OSError, ValueError):  # closed or replaced streams
                        pass
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context(method), initializer=_init,
                                             initargs=(os.getpid(),))
            self.start_method = method
            # the first submission starts the process, so that its imports overlap the run; with
            # the signals blocked, which the process inherits until its initializer has taken them over
            mask = _sigmask(signal.SIG_BLOCK)
            if hb is not None:
                _STATE["hb"] = hb          # the forked process's copy of this process's memory
            try:
                if config is not None and hb is not None and figures:
                    # forked, the worker is ready before the continuation's first batch of points
                    # (~0.2 s on the main job), and the batches then come no faster than it
                    # analyses them: matplotlib first costs the points nothing, and leaves the
                    # worker free for the stability's later batches and for the figures
                    self._startup.append(self._pool.submit(_import_plotting))
                if config is not None:
                    self._prepared = self._pool.submit(_prepare, None if hb is not None else config,
                                                       self._settings)
                    self._startup.append(self._prepared)
                    # spawned, the points' analyses are wanted before the figures: matplotlib after them
                    self._plotting_deferred = bool(figures) and hb is None
                elif figures:
                    self._startup.append(self._pool.submit(_import_plotting))
            finally:
                _STATE.clear()
                _sigmask(signal.SIG_SETMASK, mask)
        except (OSError, RuntimeError) as exc:  # no processes on this platform / limits reached
            self._pool = None
            self.lost = f"not started: {exc}"

    def adopt(self, hb) -> None:
        """The run has built ``hb`` (its model and HB): a worker made with ``fork=True`` starts now,
        forked with that HB in its memory, so it is ready within milliseconds instead of after its
        own imports and build (0.4-0.7 s). Where a fork is not safe any more (a thread has been
        started meanwhile), it is spawned and builds the model itself, as without ``fork``."""
        if self._waiting is None:
            return
        figures, config = self._waiting
        self._waiting = None
        if _can_fork():
            self._start(figures, config, "fork", hb=hb)
        else:
            self._start(figures, config, "spawn")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # ---------------------------------------------------------------- stability
    def ready(self) -> bool:
        """Whether the worker has built its analyser and is idle (a batch handed over now starts now)."""
        if self._pool is None or self._prepared is None or self._future is not None or self._locating:
            return False
        if not all(f.done() for f in self._startup):
            return False
        if any(not f.done() for f in self._inflight):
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

    def on_point(self, p, fine_points: int | None = None):
        """A callback ``(x, omega)`` for :func:`wm_casadi.continuation.frequency_response`'s
        ``on_point``: the points are handed to the worker in batches of :data:`PREFETCH`, whose
        stability (and, with ``fine_points``, table columns) it computes while the branch is
        traced. None if the worker builds no model.

        The analyses are those of the worker's stability settings at parameters ``p``; a batch
        of :meth:`split` (or rows of :meth:`split_columns`) with the same points, settings and
        parameters takes them. Call :meth:`end_of_branch` when the continuation has returned.
        """
        import numpy as np

        if self._pool is None or self._prepared is None:
            return None
        self._ahead_p = np.array(p, float)
        self._ahead_fine = None if fine_points is None else int(fine_points)

        def take(x, omega):
            self._pending.append((x, omega))
            if len(self._pending) >= PREFETCH:
                self._hand_over()

        return take

    def _hand_over(self):
        import numpy as np

        pts, self._pending = self._pending, []
        if not pts or self._prepared is None or self.lost is not None:
            return
        fut = self._submit(_ahead, np.array([x for x, _ in pts]), np.array([o for _, o in pts]), self._ahead_p,
                           self._settings, self._ahead_fine)
        if fut is not None:
            self._inflight.append(fut)
            for i, (x, om) in enumerate(pts):
                self._ahead[_key(x, om)] = (fut, i)

    def end_of_branch(self) -> None:
        """The continuation has returned: hand over its last points, then import matplotlib."""
        self._hand_over()
        if self._plotting_deferred and self._pool is not None:
            self._plotting_deferred = False
            fut = self._submit(_import_plotting)
            if fut is not None:
                self._startup.append(fut)

    def _same_ahead(self, p) -> bool:
        import numpy as np

        return self._ahead_p is not None and np.array_equal(np.asarray(p, float), self._ahead_p)

    def _take_ahead(self, xs, omegas, p, settings, here):
        """The stability results of a batch's points that were handed over ahead, the rest analysed by
        ``here(indices)`` (a list of results): ``{index: result}``, or None if none was handed over.

        The two processes share what is left from both ends: the worker goes on through its
        batches in the order they were handed over, while this process takes back the last one
        the worker has not started, analyses it, and so on. Then it waits for the worker's
        (or, if the worker has not even built its model by then, analyses those here too).
        """
        try:
            return self._take_ahead_results(xs, omegas, p, settings, here)
        finally:
            for fut in self._inflight:
                fut.cancel()               # batches of no use here (e.g. of retraced points)
            if self._ahead_fine is None:
                self._ahead = {}           # no table rows to come from them

    def _take_ahead_results(self, xs, omegas, p, settings, here):
        if settings != self._settings or not self._same_ahead(p):
            return None
        hits = {}                          # future -> [(index in this batch, row in its batch)]
        for j in range(len(omegas)):
            hit = self._ahead.get(_key(xs[j], omegas[j]))
            if hit is not None and not hit[0].cancelled():
                hits.setdefault(hit[0], []).append((j, hit[1]))
        if not hits:
            return None
        for fut in self._inflight:
            if fut not in hits:
                fut.cancel()               # not to hold up the worker's queue
        taken = {j for pairs in hits.values() for j, _ in pairs}
        rest = [j for j in range(len(omegas)) if j not in taken]
        out = dict(zip(rest, here(rest))) if rest else {}
        order = [f for f in self._inflight if f in hits]      # the order handed over (the worker's)
        while order and order[-1].cancel():
            idx = [j for j, _ in hits.pop(order.pop())]
            out.update(zip(idx, here(idx)))
        late = []
        if self._prepared is None or not self._prepared.done():
            late, hits = [j for pairs in hits.values() for j, _ in pairs], {}
        for fut, pairs in hits.items():
            try:
                res = fut.result()[0]
            except BrokenProcessPool as exc:
                self.lost = f"worker died: {exc}"
                late += [j for j, _ in pairs]
                continue
            except Exception:  # noqa: BLE001 - e.g. its model failed to build; here it raises if it must
                late += [j for j, _ in pairs]
                continue
            out.update((j, res[i]) for j, i in pairs)
            self.analysed += len(pairs)
        if late:
            out.update(zip(late, here(late)))
        return out

    def _take_ahead_columns(self, xs, omegas, p, fine_points):
        """``[(rows, batch rows, columns)]`` of the rows whose columns the worker computed ahead
        (finished batches only), or None; every handed-over point is then forgotten."""
        ahead, self._ahead = self._ahead, {}
        if self._ahead_fine is None or int(fine_points) != self._ahead_fine or not self._same_ahead(p):
            return None
        by_batch = {}
        for j in range(len(omegas)):
            hit = ahead.get(_key(xs[j], omegas[j]))
            if hit is None or not hit[0].done() or hit[0].cancelled() or hit[0].exception() is not None:
                continue
            by_batch.setdefault(hit[0], ([], []))
            by_batch[hit[0]][0].append(j)
            by_batch[hit[0]][1].append(hit[1])
        return [(rows, at, fut.result()[1]) for fut, (rows, at) in by_batch.items()] or None

    def split(self, analyser):
        """``analyse_many(xs, omegas, p)`` of ``analyser``, with half of every large batch done by the worker.

        Points handed over ahead (:meth:`on_point`) come from the worker. A batch smaller than
        :data:`MIN_SPLIT`, or one that arrives while the worker is not :meth:`ready`, is
        analysed here whole; so is the worker's half if the worker dies.
        """
        import numpy as np

        def many(xs, omegas, p):
            if self._ahead:
                def here(idx):
                    # here whole: the worker is busy with the points handed over
                    return analyser.analyse_many([xs[j] for j in idx], [omegas[j] for j in idx], p)

                out = self._take_ahead(xs, omegas, p, analyser.settings, here)
                if out is not None:
                    return [out[j] for j in range(len(omegas))]
            return halves(xs, omegas, p)

        def halves(xs, omegas, p):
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

    def split_locate(self):
        """``locate_many`` of :func:`wm_casadi.stability.branch_stability`: half of a round's
        label-change brackets located in the worker (their HB solves and analyses), the other
        half here at the same time. Fewer than two brackets, a worker not :meth:`ready`, or a
        worker lost during the job: all of them here."""
        def locate(pairs, p, oscale, tol, iters, mono, threshold, settings, here):
            if len(pairs) < 2 or settings != self._settings or not self.ready():
                return here(pairs)
            # every other bracket: neighbouring brackets cost alike (the same kind of orbit), so the
            # halves take about as long (the first and second halves of the list did not: 0.44
            # against 0.24 s on the 3D drum)
            ours, their_pairs = pairs[0::2], pairs[1::2]
            self._locating = True  # the analyses of this process's half are not handed over meanwhile
            try:
                mine, theirs, there = self._beside(_locate, (their_pairs, p, oscale, tol, iters, mono, threshold,
                                                             settings),
                                                   lambda: here(ours), lambda: here(their_pairs))
            finally:
                self._locating = False
            if there:
                theirs = [(a if lo == "a" else lo, b if hi == "b" else hi)
                          for (a, b), (lo, hi) in zip(their_pairs, theirs)]
                self.located += len(their_pairs)
            out = [None] * len(pairs)
            out[0::2], out[1::2] = mine, theirs
            return out

        return locate

    def split_columns(self, hb):
        """:func:`wm_casadi.postprocess.output_columns` of ``hb`` (the signal columns of a table's
        rows) as ``cols(xs, omegas, p, fine_points)``. Rows computed ahead (:meth:`on_point`) come
        from the worker; of the rest, the last ones are done by the worker, split at a multiple of
        the rows sampled per call. Every row comes out as it would here (the sampler maps over the
        rows)."""
        import numpy as np

        from .postprocess import ROWS_PER_CALL as chunk
        from .postprocess import output_columns

        def columns(xs, omegas, p, fine_points):
            return output_columns(hb, fine_points, xs, omegas, p)

        def cols(xs, omegas, p, fine_points):
            got = self._take_ahead_columns(xs, omegas, p, fine_points) if self._ahead else None
            if not got:
                return halves(xs, omegas, p, fine_points)
            out = {name: np.empty(len(omegas)) for name in got[0][2]}
            rest = np.ones(len(omegas), bool)
            for rows, at, their in got:
                for name, v in their.items():
                    out[name][rows] = v[at]
                rest[rows] = False
                self.sampled += len(rows)
            if rest.any():
                for name, v in halves(np.asarray(xs, float)[rest], np.asarray(omegas, float)[rest], p,
                                      fine_points).items():
                    out[name][rest] = v
            return out

        def halves(xs, omegas, p, fine_points):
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
        self._ahead, self._pending, self._inflight = {}, [], []
        if self._pool is not None:
            from .interrupt import stop_pool

            # stop_pool's shutdown(wait=False) also drops the executor's references to its
            # manager thread and queues (a later shutdown(wait=True) joins nothing); the queues
            # are left in reference cycles, which cli.entry collects before its fast exit
            stop_pool(self._pool, join=5.0)
            self._pool = None
