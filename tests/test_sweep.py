"""Sweeps: validation, failure handling, loss-free interruption and resume, local vs dask, Monte Carlo."""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.cli import main
from wm_casadi.errors import ConfigError
from wm_casadi.sweep import JOURNAL, load_sweep, read_table, run_sweep

ROOT = Path(__file__).resolve().parents[1]
DUFFING = ROOT / "configs" / "duffing.toml"
# H = 1 Duffing: m q'' + c q' + k q + k3 q^3 = F cos(Omega t) (configs/duffing.toml: c = 0.05, k = 1, k3 = 0.1)
C, K, K3 = 0.05, 1.0, 0.1

GRID = f"""
[sweep]
title = "Duffing test grid"
base = "{DUFFING.as_posix()}"
set = ["hb.harmonics=1", "hb.points=16", "output.fine_points=64"]

[grid]
"params.F" = [0.1, 0.18]
"params.m" = [1.0, 0.5, 2.0]
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def duffing_peak(F, m):
    """Exact maximum amplitude of the one-harmonic Duffing response (the top of the resonance curve).

    With q = A cos(w t + phi) the H = 1 balance is (k - m w^2 + 3/4 k3 A^2)^2 A^2 + (c w A)^2 = F^2;
    its largest A has k - m w^2 + 3/4 k3 A^2 = 0 and c w A = F (fixed-point iteration).
    """
    A = F / (C * math.sqrt(K / m))
    for _ in range(200):
        w = math.sqrt((K + 0.75 * K3 * A * A) / m)
        A = F / (C * w)
    return A


def _same_table(a, b):
    assert list(a) == list(b)
    for k in a:
        if k == "time_s":
            continue
        if a[k].dtype == object:
            assert list(a[k]) == list(b[k]), k
        else:
            assert np.array_equal(np.asarray(a[k], float), np.asarray(b[k], float), equal_nan=True), k


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted local run of the test grid (2 workers)."""
    d = tmp_path_factory.mktemp("ref")
    sw = load_sweep(_write(d, GRID))
    res = run_sweep(sw, d / "out", workers=2, progress=False)
    return sw, res, read_table(res.table_path)


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize("edit, key", [
    (("[sweep]", "[sweep]\ncolour = 1"), "sweep.colour"),
    (('"params.m" = [1.0, 0.5, 2.0]', '"params.mass" = [1.0]'), "grid.params.mass"),
    (('"params.m" = [1.0, 0.5, 2.0]', '"params.m" = []'), "grid.params.m"),
    (('"params.m" = [1.0, 0.5, 2.0]', '"params.m" = {start = 1.0, stop = 2.0}'), "grid.params.m.num"),
    (('"params.m" = [1.0, 0.5, 2.0]', '"physics.m" = [1.0]'), "grid.physics.m"),
    (("[grid]", "[grid]\n[monte_carlo]\nn = 3\nseed = 1\n[monte_carlo.vary]\n\"params.m\" = "
      "{dist = \"uniform\", low = 1.0, high = 2.0}\n[grid2]"), "grid2"),
])
def test_bad_sweep_files_name_the_key(tmp_path, edit, key):
    text = GRID.replace(*edit)
    with pytest.raises(ConfigError) as exc:
        load_sweep(_write(tmp_path, text))
    assert str(exc.value).startswith(key)


@pytest.mark.parametrize("dist, key", [
    ('{dist = "gamma", k = 1.0}', "monte_carlo.vary.params.m.dist"),
    ('{dist = "uniform", low = 2.0, high = 1.0}', "monte_carlo.vary.params.m"),
    ('{dist = "normal", mean = 1.0}', "monte_carlo.vary.params.m.std"),
    ('{dist = "relative-normal", percent = -5}', "monte_carlo.vary.params.m.percent"),
    ('{dist = "uniform", low = 1.0, high = 2.0, sigma = 3}', "monte_carlo.vary.params.m.sigma"),
])
def test_bad_distributions(tmp_path, dist, key):
    text = GRID.split("[grid]")[0] + f'[monte_carlo]\nn = 4\nseed = 3\n[monte_carlo.vary]\n"params.m" = {dist}\n'
    with pytest.raises(ConfigError) as exc:
        load_sweep(_write(tmp_path, text))
    assert str(exc.value).startswith(key), str(exc.value)


def test_cli_bad_sweep_exits_2_and_writes_nothing(tmp_path, capsys):
    p = _write(tmp_path, GRID.replace('"params.m" = [1.0, 0.5, 2.0]', '"params.m" = []'))
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--no-progress"]) == 2
    assert "grid.params.m" in capsys.readouterr().err
    assert not out.exists()


# ---------------------------------------------------------------- local runs
def test_cases_match_closed_form(reference):
    sw, res, t = reference
    assert res.success and len(t["case"]) == 6
    assert list(t["case"]) == list(range(6))
    for i in range(6):
        F, m = t["F"][i], t["m"][i]
        assert t["status"][i] == "ok" and t["error"][i] == ""
        # the hardening Duffing curve bends over: two folds around the peak
        assert t["folds"][i] == 2
        assert t["max_q"][i] == pytest.approx(duffing_peak(F, m), rel=5e-3)
        # the peak sits at the backbone speed sqrt((k + 3/4 k3 A^2)/m)
        A = duffing_peak(F, m)
        w = math.sqrt((K + 0.75 * K3 * A * A) / m)
        assert t["rpm_max_q"][i] * 2 * math.pi / 60 == pytest.approx(w, rel=1e-2)
    assert res.counts == {"ok": 6, "not-converged": 0, "failed": 0}
    # the 2-parameter grid gives a heat map
    assert [f.name for f in res.figures] == ["heatmap_F_m.png"]
    # one HarmonicBalance per worker process serves all parameter values
    recs = [json.loads(s) for s in (res.table_path.parent / JOURNAL).read_text().splitlines()]
    assert len({r["case_id"] for r in recs}) == 6


def test_out_of_range_grid_value_refused_before_running(tmp_path):
    """A grid value outside a parameter's range is a mistake in the file, not a failed case (issue 13)."""
    with pytest.raises(ConfigError) as exc:
        load_sweep(_write(tmp_path, GRID.replace("[1.0, 0.5, 2.0]", "[1.0, -1.0, 2.0]")))
    assert str(exc.value).startswith("grid case 1") and "params.m = -1" in str(exc.value)
    assert "(0, inf)" in str(exc.value)  # the allowed range is named



def test_existing_results_need_resume(reference, tmp_path):
    sw, res, _ = reference
    with pytest.raises(ConfigError, match="--resume"):
        run_sweep(sw, res.table_path.parent, workers=1, progress=False)


def test_killed_worker_loses_nothing(reference, tmp_path):
    """SIGKILL a pool process mid-sweep: the pool is restarted, in-flight cases rerun, table unchanged."""
    sw, _, ref = reference
    state = {"killed": None}

    def kill_one(rec):
        if state["killed"] is None:
            kids = multiprocessing.active_children()
            assert kids, "no worker processes to kill"
            os.kill(kids[0].pid, signal.SIGKILL)
            state["killed"] = kids[0].pid

    res = run_sweep(sw, tmp_path / "out", workers=2, progress=False, on_record=kill_one)
    assert state["killed"] is not None
    assert res.success
    _same_table(read_table(res.table_path), ref)
    lines = (tmp_path / "out" / JOURNAL).read_text().splitlines()
    assert len(lines) == 6 and len({json.loads(s)["case_id"] for s in lines}) == 6
    # resuming a complete sweep computes nothing and keeps the table
    res2 = run_sweep(sw, tmp_path / "out", workers=2, progress=False, resume=True)
    assert res2.computed == 0
    _same_table(read_table(res2.table_path), ref)


def test_ctrl_c_then_resume(reference, tmp_path):
    sw, _, ref = reference
    seen = []

    def interrupt(rec):
        seen.append(rec["case_id"])
        if len(seen) == 2:
            raise KeyboardInterrupt

    res = run_sweep(sw, tmp_path / "out", workers=2, progress=False, on_record=interrupt, fmt="csv")
    assert res.interrupted and not res.success
    part = read_table(res.table_path)
    assert 2 <= len(part["case"]) < 6  # what was computed is in the table already
    res2 = run_sweep(sw, tmp_path / "out", workers=2, progress=False, resume=True, fmt="csv")
    assert res2.success and res2.computed == 6 - len(part["case"])
    _same_table(read_table(res2.table_path), ref)


def test_hard_kill_of_the_sweep_process_then_cli_resume(reference, tmp_path):
    """SIGKILL the whole `wm-casadi sweep` process group mid-sweep, then `--resume`."""
    sw, _, ref = reference
    # short continuation steps make each case take long enough to be caught mid-sweep
    slow = '"output.fine_points=64", "continuation.step=0.01", "continuation.step_max=0.01"]'
    p = _write(tmp_path, GRID.replace('"output.fine_points=64"]', slow))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "wm_casadi", "sweep", str(p), "--out", str(out), "--workers", "1", "--no-progress",
           "--no-plots"]
    # this checkout's package, whatever is installed
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT)] + os.environ.get("PYTHONPATH", "").split(os.pathsep))}
    proc = subprocess.Popen(cmd, cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=env)
    journal = out / JOURNAL
    t0 = time.time()
    n_at_kill = 0
    while time.time() - t0 < 60 and proc.poll() is None:
        if journal.exists():
            n_at_kill = journal.read_text().count("\n")
            if n_at_kill >= 2:
                break
        time.sleep(0.01)
    running = proc.poll() is None
    if running:
        os.killpg(proc.pid, signal.SIGKILL)
    err = proc.communicate()[1].decode()[-400:]
    assert running and 2 <= n_at_kill < 6, f"the sweep was not interrupted mid-way ({n_at_kill} cases journaled) {err}"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "2", "--resume", "--no-progress",
                 "--no-plots"]) == 0
    fin = read_table(next(out.glob("results.*")))
    assert list(fin["case"]) == list(range(6)) and len(set(fin["case_id"])) == 6
    ref_slow = run_sweep(load_sweep(p), tmp_path / "again", workers=2, progress=False, plots=False)
    _same_table(fin, read_table(ref_slow.table_path))
    lines = journal.read_text().splitlines()
    assert len(lines) == 6 and len({json.loads(s)["case_id"] for s in lines}) == 6


# ---------------------------------------------------------------- dask
def test_dask_local_cluster_gives_the_same_table(reference, tmp_path):
    pytest.importorskip("distributed")
    sw, _, ref = reference
    res = run_sweep(sw, tmp_path / "out", workers=2, backend="dask", scheduler="local", progress=False,
                    plots=False)
    assert res.success
    _same_table(read_table(res.table_path), ref)


# ---------------------------------------------------------------- Monte Carlo
MC = GRID.split("[grid]")[0] + """
[monte_carlo]
n = 200
seed = 7

[monte_carlo.vary]
"params.F" = { dist = "uniform", low = 0.1, high = 0.2 }
"params.c" = { dist = "relative-normal", percent = 20 }
"params.k3" = { dist = "normal", mean = 0.1, std = 0.01 }
"""


def test_monte_carlo_draws_are_reproducible(tmp_path):
    a = load_sweep(_write(tmp_path, MC, "a.toml"))
    b = load_sweep(_write(tmp_path, MC, "b.toml"))
    c = load_sweep(_write(tmp_path, MC.replace("seed = 7", "seed = 8"), "c.toml"))
    assert [x.values for x in a.cases] == [x.values for x in b.cases]
    assert [x.case_id for x in a.cases] == [x.case_id for x in b.cases]
    assert [x.values for x in a.cases] != [x.values for x in c.cases]
    F = np.array([x.values["params.F"] for x in a.cases])
    cc = np.array([x.values["params.c"] for x in a.cases])
    k3 = np.array([x.values["params.k3"] for x in a.cases])
    assert F.min() >= 0.1 and F.max() <= 0.2
    # relative-normal about the base value c = 0.05 with 20 % standard deviation (200 draws: ~10 % error)
    assert cc.mean() == pytest.approx(0.05, rel=0.05) and cc.std() == pytest.approx(0.01, rel=0.2)
    assert k3.std() == pytest.approx(0.01, rel=0.2)


def test_monte_carlo_run_reproducible_with_histograms(tmp_path):
    text = MC.replace("n = 200", "n = 4")
    sw = load_sweep(_write(tmp_path, text))
    r1 = run_sweep(sw, tmp_path / "o1", workers=2, progress=False)
    r2 = run_sweep(load_sweep(_write(tmp_path, text, "t2.toml")), tmp_path / "o2", workers=1, progress=False)
    _same_table(read_table(r1.table_path), read_table(r2.table_path))
    assert r1.counts["ok"] == 4
    assert [f.name for f in r1.figures] == ["histograms.png"]
    t = read_table(r1.table_path)
    for i in range(4):
        # independent check of each drawn case against the closed form (m = 1; k3 and c vary)
        A = t["F"][i] / (t["c"][i] * 1.0)
        for _ in range(200):
            A = t["F"][i] / (t["c"][i] * math.sqrt(K + 0.75 * t["k3"][i] * A * A))
        assert t["max_q"][i] == pytest.approx(A, rel=5e-3)


def test_dask_killed_worker_loses_nothing(reference, tmp_path):
    """SIGKILL the dask worker process that returned the first case: its in-flight work is rescheduled."""
    pytest.importorskip("distributed")
    sw, _, ref = reference
    state = {"killed": None}

    def kill_worker(rec):
        if state["killed"] is None:
            os.kill(rec["pid"], signal.SIGKILL)
            state["killed"] = rec["pid"]

    res = run_sweep(sw, tmp_path / "out", workers=2, backend="dask", scheduler="local", progress=False,
                    plots=False, on_record=kill_worker)
    assert state["killed"] is not None and res.success
    _same_table(read_table(res.table_path), ref)
    recs = [json.loads(s) for s in (tmp_path / "out" / JOURNAL).read_text().splitlines()]
    assert len(recs) == 6 and len({r["case_id"] for r in recs}) == 6
