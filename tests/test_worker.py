"""The second process of ``wm-casadi run`` (wm_casadi.worker): the same figures, stability results
and table rows as computed in-process, and a defined outcome when the worker is lost or gets a Ctrl-C."""
import multiprocessing
import os
import signal
import time
from pathlib import Path

import pytest

from wm_casadi.config import load_config
from wm_casadi.worker import RunWorker
from wm_casadi.run import run, write_run
from test_reliability import _alive, _children  # /proc: a pid's live children, a pid not a zombie

ROOT = Path(__file__).resolve().parents[1]
# a drum model (both figures, stability styles) that runs in about a second
DRUM = ROOT / "configs" / "2d_linear_friction.toml"
SMALL = ["hb.harmonics=1", "hb.points=32", "continuation.omega_max=40"]


@pytest.fixture(scope="module")
def drum_result():
    cfg = load_config(DRUM, SMALL)
    return run(cfg, progress=False)


def _pngs(folder):
    return {p.name: p.read_bytes() for p in sorted(Path(folder).glob("*.png"))}


def _workers():
    return [p for p in multiprocessing.active_children() if p.is_alive()]


def test_worker_draws_the_same_figures_as_the_main_process(drum_result, tmp_path):
    write_run(drum_result, tmp_path / "here")
    with RunWorker() as w:
        cfg = load_config(DRUM, SMALL)
        res = run(cfg, progress=False, worker=w)
        assert w._future is not None  # the job went to the worker
        write_run(res, tmp_path / "worker", worker=w)
        assert w.lost is None
    here, there = _pngs(tmp_path / "here"), _pngs(tmp_path / "worker")
    assert set(here) == {"response.png", "force.png"}
    assert here == there  # byte for byte
    assert not _workers()  # closed with the context


def test_lost_worker_means_the_figures_are_drawn_here(drum_result, tmp_path, capsys):
    with RunWorker() as w:
        for p in _workers():
            p.kill()
            p.join(10)
        cfg = load_config(DRUM, SMALL)
        res = run(cfg, progress=False, worker=w)
        write_run(res, tmp_path / "lost", worker=w)
        assert w.lost is not None
    assert "wm-casadi: worker" in capsys.readouterr().err
    write_run(drum_result, tmp_path / "here")
    assert _pngs(tmp_path / "lost") == _pngs(tmp_path / "here")


def test_worker_ignores_ctrl_c_from_its_first_moment(drum_result, tmp_path):
    # a Ctrl-C reaches the whole process group; the parent decides, the worker keeps quiet
    with RunWorker() as w:
        (p,) = _workers()
        os.kill(p.pid, signal.SIGINT)  # right after the start, while the interpreter boots
        time.sleep(1.0)
        os.kill(p.pid, signal.SIGINT)
        time.sleep(0.2)
        assert p.is_alive()
        cfg = load_config(DRUM, SMALL)
        res = run(cfg, progress=False, worker=w)
        write_run(res, tmp_path / "after", worker=w)
        assert w.lost is None
    assert set(_pngs(tmp_path / "after")) == {"response.png", "force.png"}


def test_plotting_error_is_raised_in_the_main_process():
    with RunWorker() as w:
        assert w.submit_figures(cols={"omega": [1.0, 2.0]}, dofs=["x"], units={"x": "m"})
        with pytest.raises(KeyError, match="amp_x"):
            w.figures()


def test_inert_worker_when_no_figures_are_wanted():
    with RunWorker(figures=False) as w:
        assert not _workers()
        assert not w.submit_figures(cols={}, dofs=[], units={})
        assert w.figures() is None


def test_console_entry_flushes_its_output(tmp_path):
    # the console entry skips the interpreter's teardown (cli.entry): stdout, piped and so block
    # buffered, must still arrive whole, with the figures drawn by the worker
    import subprocess
    import sys

    out = tmp_path / "o"
    p = subprocess.run([sys.executable, "-m", "wm_casadi", "run", str(DRUM), "--out", str(out), "--no-progress",
                        *[a for kv in SMALL for a in ("--set", kv)]], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].endswith(str(out)) and any(ln.strip().startswith("max F_total") for ln in lines)
    assert set(_pngs(out)) == {"response.png", "force.png"}
    assert "worker" not in p.stderr


def test_fast_exit_leaves_no_semaphore_to_the_resource_tracker(tmp_path):
    # Before cli.entry collected the garbage ahead of its fast exit, 8 of 24 runs of this short
    # case (the worker stopped while it builds) ended with the resource tracker's "There appear to
    # be N leaked semaphore objects" on stderr; with it, none of 30. A cycle holding a semaphore
    # (the pool's queues) was left to a collection the fast exit skips. Not deterministic: four runs,
    # each of which showed it with probability ~1/3 (so this fails ~4 times in 5 without the fix).
    import subprocess
    import sys

    for k in range(4):
        p = subprocess.run([sys.executable, "-m", "wm_casadi", "run", str(ROOT / "configs" / "duffing.toml"),
                            "--set", "hb.harmonics=40", "--set", "hb.points=0", "--set", "continuation.omega_max=1.0",
                            "--out", str(tmp_path / f"o{k}"), "--no-progress", "--no-plots"],
                           capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                           timeout=300)
        assert p.returncode == 0, p.stderr
        assert "resource_tracker" not in p.stderr and "leaked" not in p.stderr, p.stderr


def _wait_ready(w, timeout=120.0):
    t0 = time.monotonic()
    while not w.ready():
        assert time.monotonic() - t0 < timeout, w.lost
        time.sleep(0.05)


def test_split_stability_and_table_rows_equal_the_main_process(drum_result):
    import numpy as np

    from wm_casadi.postprocess import output_columns
    from wm_casadi.stability import StabilitySettings, make_analyser

    fr = drum_result.response
    hb = fr.hb
    an = make_analyser(hb, StabilitySettings())
    xs, om = list(fr.x[:80]), fr.omega[:80]
    here = an.analyse_many(xs, om, fr.p)
    cols_here = output_columns(hb, 512, fr.x, fr.omega, fr.p)
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        there = w.split(an)(xs, om, fr.p)
        cols = w.split_columns(hb)(fr.x, fr.omega, fr.p, 512)
        assert w.analysed == 40 and w.sampled > 0 and w.lost is None
    assert [r.label for r in there] == [r.label for r in here]
    for a, b in zip(here, there):
        # a batch's vectorised root searches iterate until its last orbit converges, so the
        # orbits of another batch may differ by round-off
        np.testing.assert_allclose(np.abs(b.multipliers), np.abs(a.multipliers), rtol=1e-9, atol=1e-12)
    assert set(cols) == set(cols_here)
    for k, v in cols_here.items():
        np.testing.assert_array_equal(cols[k], v)  # the same compiled sampler on the same chunks


def test_worker_lost_before_a_split_means_it_is_done_here(drum_result):
    from wm_casadi.stability import StabilitySettings, make_analyser

    fr = drum_result.response
    an = make_analyser(fr.hb, StabilitySettings())
    xs, om = list(fr.x[:40]), fr.omega[:40]
    here = an.analyse_many(xs, om, fr.p)
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        for p in _workers():
            p.kill()
            p.join(10)
        there = w.split(an)(xs, om, fr.p)
        assert w.lost is not None and w.analysed == 0
    assert [r.label for r in there] == [r.label for r in here]


def test_run_with_the_worker_gives_the_run_without_it(drum_result, tmp_path):
    import numpy as np

    cfg = load_config(DRUM, SMALL)
    with RunWorker(config=cfg) as w:
        _wait_ready(w)  # so that it takes its share (in a real run it may not be ready in time)
        res = run(cfg, progress=False, worker=w)
        write_run(res, tmp_path / "w", worker=w)
    assert res.summary["solver"]["worker"]["analysed"] > 0
    assert res.summary["solver"]["worker"]["sampled"] > 0
    a, b = drum_result.table, res.table
    assert len(a["omega"]) == len(b["omega"])
    np.testing.assert_array_equal(a["stable"], b["stable"])
    for k in ("omega", "F_total", "amp_x", "mean_y"):
        np.testing.assert_allclose(b[k], a[k], rtol=1e-9, atol=1e-12)
    assert res.summary["stability"]["stable_points"] == drum_result.summary["stability"]["stable_points"]


def test_worker_builds_the_model_only_if_two_builds_fit(tmp_path, monkeypatch):
    import json

    from wm_casadi.cli import main
    from wm_casadi.resources import run_memory_estimate

    est = run_memory_estimate(load_config(DRUM, SMALL))
    args = ["run", str(DRUM), "--out", None, "--no-progress", *[a for kv in SMALL for a in ("--set", kv)]]
    for limit, model in ((1.5 * est, False), (2.5 * est, True)):
        monkeypatch.setenv("WM_CASADI_MEMORY_LIMIT_GB", str(limit / 1e9))
        out = tmp_path / f"o{model}"
        args[3] = str(out)
        assert main(args) == 0
        w = json.loads((out / "summary.json").read_text())["solver"]["worker"]
        assert w["model"] is model and w["lost"] is None
        if not model:
            assert w["analysed"] == w["sampled"] == 0
        assert set(_pngs(out)) == {"response.png", "force.png"}


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="ru_maxrss in KiB (Linux)")
def test_run_memory_estimate_bounds_a_measured_run(tmp_path):
    # the estimate that decides whether the worker builds the model too: below the refusal's
    # bound, and above the peak memory of a real run on the default (chain-rule) path
    import subprocess
    import sys

    from wm_casadi.resources import check_hb, hb_memory_estimate, run_memory_estimate

    duffing = ROOT / "configs" / "duffing.toml"
    sets = ["hb.harmonics=40", "hb.points=0", "continuation.omega_max=1.0"]
    cfg = load_config(duffing, sets)
    est = run_memory_estimate(cfg)
    assert est < check_hb(cfg) / 4
    # one DOF below H = 4: the whole-graph AD Jacobian, the refusal's own estimate
    small = load_config(duffing, ["hb.harmonics=3"])
    assert run_memory_estimate(small) == hb_memory_estimate(1, 3, small.hb.n_points)
    code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, capture_output=True); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    cmd = [sys.executable, "-m", "wm_casadi", "run", str(duffing), "--no-progress", "--no-plots",
           "--out", str(tmp_path / "o"),
           *[a for kv in sets for a in ("--set", kv)]]
    p = subprocess.run([sys.executable, "-c", code, *cmd], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300, check=True)
    peak = int(p.stdout.split()[-1]) * 1024  # ru_maxrss in KiB on Linux
    assert 50e6 < peak < est, (peak, est)


def test_no_worker_on_request_and_bad_setting_named(tmp_path, monkeypatch, capsys):
    import json

    from wm_casadi.cli import main

    args = ["run", str(DRUM), "--no-progress", *[a for kv in SMALL for a in ("--set", kv)]]
    monkeypatch.setenv("WM_CASADI_WORKER", "0")
    assert main([*args, "--out", str(tmp_path / "o")]) == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["solver"]["worker"] is None
    assert set(_pngs(tmp_path / "o")) == {"response.png", "force.png"}  # drawn here
    monkeypatch.setenv("WM_CASADI_WORKER", "yes")
    assert main([*args, "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["wm-casadi: error: WM_CASADI_WORKER = 'yes': must be 0 (no second process) or 1 (the default)"]
    assert not (tmp_path / "b").exists()


def test_a_worker_without_figures_is_not_asked_to_draw(drum_result):
    # `run --no-plots` on a config with plots on: the worker builds the model only, and the
    # run's submission of the figures must not make it draw (nor keep it busy for the splits)
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        res = run(load_config(DRUM, SMALL), progress=False, worker=w)
        assert w.ready() and w.figures() is None
    assert res.summary["solver"]["worker"]["analysed"] > 0


def _cmdline(pid) -> str:
    try:
        with open(f"/proc/{pid}/cmdline") as fh:
            return fh.read()
    except (FileNotFoundError, ProcessLookupError):
        return "resource_tracker"  # gone: not the worker we wait for


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc (Linux)")
def test_worker_ends_when_its_parent_is_killed(tmp_path):
    # SIGKILL leaves the parent no way to stop its worker; the worker must not live on as an orphan
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "wm_casadi", "run", str(DRUM), "--out", str(tmp_path / "o"),
                          "--no-progress", *[a for kv in SMALL for a in ("--set", kv)]],
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        kids = []
        while not kids and time.monotonic() - t0 < 60:
            time.sleep(0.05)
            # the worker: forked (the run's own command line) or spawned; not the resource tracker
            kids = [c for c in _children(p.pid) if "resource_tracker" not in _cmdline(c)]
        assert kids, "the run started no worker"
        p.kill()
        p.wait(10)
        t1 = time.monotonic()
        while any(_alive(c) for c in kids) and time.monotonic() - t1 < 10:
            time.sleep(0.05)
        assert not any(_alive(c) for c in kids), f"orphaned worker(s) {kids}"
    finally:
        if p.poll() is None:
            p.kill()


def _hand_over(w, fr):
    take = w.on_point(fr.p, 512)
    for x, om in zip(fr.x, fr.omega):
        take(x, float(om))
    w.end_of_branch()


def test_continuation_reports_every_accepted_point_to_the_bit():
    from wm_casadi.continuation import frequency_response
    from wm_casadi.hb import HarmonicBalance

    cfg = load_config(DRUM, SMALL)
    _, model = cfg.build()
    seen = []
    fr = frequency_response(HarmonicBalance(model, cfg.hb), cfg.continuation,
                            on_point=lambda x, om: seen.append((x.copy(), om)))
    assert fr.retraces == 0 and len(seen) == len(fr) > 50
    assert all(x.tobytes() == fr.x[i].tobytes() and om == fr.omega[i] for i, (x, om) in enumerate(seen))


def test_points_handed_over_ahead_give_the_results_of_the_main_process(drum_result):
    import numpy as np

    from wm_casadi.postprocess import output_columns
    from wm_casadi.stability import StabilitySettings, make_analyser

    fr = drum_result.response
    an = make_analyser(fr.hb, StabilitySettings())
    here = an.analyse_many(list(fr.x), fr.omega, fr.p)
    cols_here = output_columns(fr.hb, 512, fr.x, fr.omega, fr.p)
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        _hand_over(w, fr)
        _wait_ready(w)  # every batch analysed: nothing is taken back
        there = w.split(an)(list(fr.x), fr.omega, fr.p)
        # the table adds rows between (as the stability's inserted points): those are sampled here
        xs = np.vstack([fr.x, 0.5 * (fr.x[:-1] + fr.x[1:])])
        om = np.concatenate([fr.omega, 0.5 * (fr.omega[:-1] + fr.omega[1:])])
        cols = w.split_columns(fr.hb)(xs, om, fr.p, 512)
        assert w.analysed == len(fr) and w.sampled >= len(fr) and w.lost is None
    assert [r.label for r in there] == [r.label for r in here]
    for a, b in zip(here, there):
        np.testing.assert_allclose(np.abs(b.multipliers), np.abs(a.multipliers), rtol=1e-9, atol=1e-12)
    cols_mid = output_columns(fr.hb, 512, xs[len(fr):], om[len(fr):], fr.p)
    for k, v in cols_here.items():
        np.testing.assert_array_equal(cols[k][:len(fr)], v)  # the sampler maps over rows: to the bit
        np.testing.assert_array_equal(cols[k][len(fr):], cols_mid[k])


def test_points_handed_over_to_a_busy_or_lost_worker_are_done_here(drum_result):
    import numpy as np

    from wm_casadi.postprocess import output_columns
    from wm_casadi.stability import StabilitySettings, make_analyser

    fr = drum_result.response
    an = make_analyser(fr.hb, StabilitySettings())
    here = [r.label for r in an.analyse_many(list(fr.x), fr.omega, fr.p)]
    cols_here = output_columns(fr.hb, 512, fr.x, fr.omega, fr.p)
    # handed over before the worker has built its model: the batches not started are taken back
    with RunWorker(figures=False, config=drum_result.config) as w:
        _hand_over(w, fr)
        assert [r.label for r in w.split(an)(list(fr.x), fr.omega, fr.p)] == here
        cols = w.split_columns(fr.hb)(fr.x, fr.omega, fr.p, 512)
        assert w.analysed <= len(fr) and w.lost is None
    for k, v in cols_here.items():
        np.testing.assert_array_equal(cols[k], v)
    # the worker killed with the points handed over: all of them done here, the loss recorded
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        _hand_over(w, fr)
        for p in _workers():
            p.kill()
            p.join(10)
        assert [r.label for r in w.split(an)(list(fr.x), fr.omega, fr.p)] == here
        cols = w.split_columns(fr.hb)(fr.x, fr.omega, fr.p, 512)
        assert w.lost is not None
    for k, v in cols_here.items():
        np.testing.assert_array_equal(cols[k], v)


def test_a_worker_that_cannot_build_its_model_leaves_the_points_to_this_process(drum_result):
    import dataclasses

    from wm_casadi.stability import StabilitySettings, make_analyser

    fr = drum_result.response
    an = make_analyser(fr.hb, StabilitySettings())
    here = [r.label for r in an.analyse_many(list(fr.x), fr.omega, fr.p)]
    broken = dataclasses.replace(drum_result.config, kind="no-such-kind")
    with RunWorker(figures=False, config=broken) as w:
        _hand_over(w, fr)
        t0 = time.monotonic()
        while not w._prepared.done():  # its build fails; the batches behind it then fail too
            assert time.monotonic() - t0 < 120
            time.sleep(0.05)
        assert [r.label for r in w.split(an)(list(fr.x), fr.omega, fr.p)] == here
        assert w.analysed == 0
        assert not w.ready() and w.lost.startswith("could not build the model")
        cols = w.split_columns(fr.hb)(fr.x, fr.omega, fr.p, 512)
        assert w.sampled == 0 and len(cols["F_total"]) == len(fr)


def test_a_forked_worker_takes_the_points_with_the_runs_own_model(drum_result, tmp_path):
    """``fork=True`` (as ``wm-casadi run`` makes it): the process starts when run() has built the
    model, forked with that HB, and gives the results of a run without a worker. In a fresh
    interpreter, where no other thread runs (a test runner's may, and then it is spawned)."""
    import csv
    import json
    import subprocess
    import sys

    import numpy as np

    code = f"""
import json
from wm_casadi.config import load_config
from wm_casadi.run import run, write_run
from wm_casadi.worker import RunWorker
cfg = load_config({str(DRUM)!r}, {SMALL!r})
with RunWorker(config=cfg, fork=True) as w:
    before = (w._pool is None, w.start_method)
    res = run(cfg, progress=False, worker=w)
    write_run(res, {str(tmp_path / "f")!r}, worker=w)
    info = dict(before=before, start=w.start_method, lost=w.lost, summary=res.summary["solver"]["worker"])
import multiprocessing
info["left"] = len([p for p in multiprocessing.active_children() if p.is_alive()])
print(json.dumps(info))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.splitlines()[-1])
    assert info["before"] == [True, None]  # nothing started before the model was built
    assert info["start"] == "fork" and info["lost"] is None and info["left"] == 0
    assert info["summary"]["start"] == "fork" and info["summary"]["analysed"] > 0 and info["summary"]["sampled"] > 0
    rows = list(csv.DictReader(open(tmp_path / "f" / "frf.csv")))
    a = drum_result.table
    assert len(rows) == len(a["omega"])
    np.testing.assert_array_equal([int(float(x["stable"])) for x in rows], a["stable"])
    for k in ("omega", "F_total", "amp_x", "mean_y"):
        np.testing.assert_allclose([float(x[k]) for x in rows], a[k], rtol=1e-9, atol=1e-12)
    write_run(drum_result, tmp_path / "here")
    assert _pngs(tmp_path / "f") == _pngs(tmp_path / "here")  # the figures byte for byte


def test_a_forked_worker_is_spawned_when_a_thread_runs(drum_result):
    # a fork copies only the calling thread: with another one running, the worker is spawned
    import threading

    cfg = load_config(DRUM, SMALL)
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        with RunWorker(figures=False, config=cfg, fork=True) as w:
            assert w.start_method == "spawn"  # decided when made: a thread was running
            res = run(cfg, progress=False, worker=w)
    finally:
        stop.set()
        t.join()
    assert res.summary["solver"]["worker"]["start"] == "spawn"
    assert res.summary["stability"]["stable_points"] == drum_result.summary["stability"]["stable_points"]


@pytest.mark.skipif(not hasattr(os, "register_at_fork"), reason="needs os.register_at_fork")
def test_a_forked_child_does_not_keep_a_dead_owners_folder_lock(tmp_path):
    # the owner killed while its forked worker lives on (for up to 0.2 s): the lock must be free at once
    import subprocess
    import sys

    from wm_casadi.io import FolderLock

    folder = tmp_path / "out"
    code = f"""
import multiprocessing, os, signal, sys, time
from wm_casadi.io import FolderLock
lock = FolderLock({str(folder)!r}).acquire()
child = multiprocessing.get_context("fork").Process(target=time.sleep, args=(30,))
child.start()
print(child.pid, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""
    # (the child holds the pipe: read its line, do not wait for the end of the output)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    child = int(p.stdout.readline())
    p.wait(60)
    try:
        assert _alive(child)
        # the child closes its copy of the lock fd as soon as it runs after the fork (on a loaded
        # machine that can be a few ms after its parent has died): wait for that, not longer
        lockfile = os.path.realpath(tmp_path / ".out.lock")

        def holds():
            fds = f"/proc/{child}/fd"
            try:
                return any(os.path.realpath(os.path.join(fds, fd)) == lockfile for fd in os.listdir(fds))
            except OSError:
                return False

        t0 = time.monotonic()
        while holds() and time.monotonic() - t0 < 5.0:
            time.sleep(0.005)
        assert not holds()
        lock = FolderLock(folder).acquire()  # raises "being written by another wm-casadi process" if held
        assert lock.stale is not None        # the dead owner's lock, taken over
        lock.release()
    finally:
        os.kill(child, signal.SIGKILL)


def test_label_changes_located_half_in_the_worker_equal_those_located_here(drum_result):
    import numpy as np

    from wm_casadi.stability import StabilitySettings, branch_stability, make_analyser

    fr = drum_result.response
    settings = StabilitySettings()
    an = make_analyser(fr.hb, settings)
    here = branch_stability(fr, settings, hill=an)
    assert len(here.bifurcations) >= 4  # brackets to share
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        there = branch_stability(fr, settings, hill=an, many=w.split(an), locate_many=w.split_locate())
        assert w.located > 0 and w.lost is None
    np.testing.assert_array_equal(there.refined_stable, here.refined_stable)
    assert [b.kind for b in there.bifurcations] == [b.kind for b in here.bifurcations]
    np.testing.assert_allclose([b.omega for b in there.bifurcations], [b.omega for b in here.bifurcations],
                               rtol=0, atol=1e-9)
    # the worker lost: every bracket is located here, with the same result
    with RunWorker(figures=False, config=drum_result.config) as w:
        _wait_ready(w)
        for p in _workers():
            p.kill()
            p.join(10)
        lost = branch_stability(fr, settings, hill=an, many=w.split(an), locate_many=w.split_locate())
        assert w.located == 0 and w.lost is not None
    np.testing.assert_array_equal(lost.refined_stable, here.refined_stable)
    assert [b.kind for b in lost.bifurcations] == [b.kind for b in here.bifurcations]
