"""SIGINT / SIGTERM handling that survives CasADi and IPOPT.

The CLI installs :func:`handlers` around every command. The first signal records
itself (:func:`requested`) and raises :class:`Interrupted` (a ``KeyboardInterrupt``)
in the main thread. That is enough in pure-Python code, but not inside CasADi:

* while IPOPT iterates, CasADi polls Python's signal handlers; the exception our
  handler raises there is caught by CasADi, which prints a ``KeyboardInterrupt``
  warning and returns from the solve with ``NonIpopt_Exception_Thrown`` as if
  nothing special had happened;
* inside other CasADi evaluations it may surface as a ``SystemError``.

So code that calls CasADi solvers calls :func:`check` right after the call, which
raises :class:`Interrupted` again when a signal arrived during the call, and the CLI
treats *any* exception raised after a signal as the interruption (exit 130 for
SIGINT, 143 for SIGTERM). A second signal while the first is being handled ends
the process at once (``os._exit``), for a clean-up that hangs.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

__all__ = ["Interrupted", "check", "exit_code", "handlers", "requested", "reset"]

#: signal number of the first interrupt received since :func:`reset`, or None
_state = {"signum": None}


class Interrupted(KeyboardInterrupt):
    """A SIGINT or SIGTERM asked the command to stop.

    Attributes
    ----------
    signum : int
        The signal number.
    """

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def requested() -> int | None:
    """Signal number of the interrupt received since :func:`reset`, or None."""
    return _state["signum"]


def reset() -> None:
    """Forget a received interrupt (a new command starts)."""
    _state["signum"] = None


def check() -> None:
    """Raise :class:`Interrupted` if a SIGINT/SIGTERM arrived (call after every CasADi solve)."""
    if _state["signum"] is not None:
        raise Interrupted(_state["signum"])


def exit_code(signum: int | None = None) -> int:
    """Shell convention 128 + signal number: 130 for SIGINT, 143 for SIGTERM."""
    s = _state["signum"] if signum is None else signum
    return 128 + int(s if s is not None else signal.SIGINT)


def _handler(signum, frame):
    if _state["signum"] is not None:
        # second signal: the first one's clean-up is taking too long; stop without it
        try:
            sys.stderr.write(f"\nwm-casadi: {signal.Signals(signum).name} again: stopping now\n")
            sys.stderr.flush()
        finally:
            os._exit(128 + signum)
    _state["signum"] = signum
    raise Interrupted(signum)


@contextlib.contextmanager
def handlers(signals=(signal.SIGINT, signal.SIGTERM)):
    """Install the interrupt handler for ``signals`` (main thread only) and restore the old ones.

    Outside the main thread (e.g. a test runner's worker thread) nothing is installed.
    """
    reset()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    for s in signals:
        old[s] = signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def worker_init(parent: int | None = None) -> None:
    """Initializer for worker pools: leave Ctrl-C and SIGTERM to the main process, end with it.

    A Ctrl-C in a terminal reaches the whole process group; a worker that handled it
    would print a ``KeyboardInterrupt`` traceback per running task. Forked workers would
    also inherit :func:`_handler`. The main process stops the workers (:func:`stop_pool`);
    a main process that is killed (SIGKILL, or :func:`_handler`'s ``os._exit`` on a second
    signal) cannot, and a pool's worker never learns it from its task queue (it holds both
    ends of the queue's pipe), so it would wait for a task forever. A daemon thread ends the
    worker within 0.2 s of being reparented. ``parent``: the main process's pid, passed by it
    (``initargs=(os.getpid(),)``), since a worker whose parent died while it booted would
    otherwise take its new parent for it; default: the parent now.
    """
    import time

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent = os.getppid() if parent is None else int(parent)

    def watch():
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(0)

    threading.Thread(target=watch, name="wm-casadi-parent-watch", daemon=True).start()


def stop_pool(executor, join: float | None = None) -> None:
    """Stop a ``concurrent.futures.ProcessPoolExecutor`` now: terminate its workers, drop queued tasks.

    ``with ProcessPoolExecutor() as ex:`` waits on exit for the running tasks, which after
    an interrupt can be minutes; call this from an ``except BaseException:`` before re-raising.
    ``join``: wait up to this many seconds per worker for it to be gone.
    """
    procs = list((getattr(executor, "_processes", None) or {}).values())
    # shutdown(wait=False) drops the executor's reference to its manager thread
    manager = getattr(executor, "_executor_manager_thread", None)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    executor.shutdown(wait=False, cancel_futures=True)
    if join is not None:
        for proc in procs:
            proc.join(join)
        # the manager thread closes its wake-up pipe as it ends; if the interpreter's exit wakes
        # it at that moment (Python 3.11's atexit hook), the write hits the closed pipe and prints
        # "OSError: [Errno 9] Bad file descriptor" with a traceback (seen once in ~20 SIGTERMs)
        if manager is not None and manager.is_alive():
            manager.join(join)
        # the executor's own thread may have reaped a worker just before the join looked: then
        # that thread sets its exit code a moment later, and until it has, is_alive() says True
        import time

        from .io import process_alive

        for proc in procs:
            t_end = time.monotonic() + 1.0
            while proc.exitcode is None and not process_alive(proc.pid) and time.monotonic() < t_end:
                time.sleep(0.002)
