"""Issue 13: bad input refused up front, interrupts honoured, one run per result folder.

Subprocess tests use tiny configurations (the Duffing oscillator with few harmonics)
so that each takes seconds; the property-based tests validate through the loaders
directly (no subprocess) with a bounded number of examples.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wm_casadi.cli import main
from wm_casadi.errors import ConfigError
from wm_casadi.io import MARKER, FolderLock, ResultFolder, write_json

ROOT = Path(__file__).resolve().parents[1]
DUFFING = ROOT / "configs" / "duffing.toml"
OPT = ROOT / "configs" / "opt_2d_linear_viscous.toml"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg"}
# a run that takes several seconds (~10 s: continuation and Hill stability at H = 35) without
# using much memory (0.2 GB); the tests below signal or kill it 0.5-4 s in and need it unfinished
# (H = 25 took 12 s while the Hill matrices were one expanded AD graph, now under 5 s)
SLOW = ["--set", "hb.harmonics=35", "--set", "hb.points=0", "--no-plots", "--no-progress"]


def cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "wm_casadi", *map(str, args)], env=ENV, cwd=kw.pop("cwd", ROOT),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def one_line_error(err: str, key: str):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("wm-casadi: error: ") and key in lines[0], err


def snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# ---------------------------------------------------------------- 1. validation up front
@pytest.mark.parametrize("make, key", [
    (lambda t: (t / "f").write_text("x") and t / "f", "exists and is not a folder"),
    (lambda t: (t / "f").write_text("x") and t / "f" / "sub", "is a file, not a folder"),
    (lambda t: t / ("n" * 250), "name longer than"),
    (lambda t: (t / "mine").mkdir() or (t / "mine" / "notes.md").write_text("keep") and t / "mine",
     "not wm-casadi results"),
])
def test_bad_output_paths_refused_before_computing(tmp_path, capsys, make, key):
    out = make(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    t0 = time.perf_counter()
    # H = 25 takes seconds to build: a refusal after the computation would show in the time
    assert main(["run", str(DUFFING), "--out", str(out), *SLOW]) == 2
    assert time.perf_counter() - t0 < 2.0
    one_line_error(capsys.readouterr().err, key)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("out, key", [("/sys/wm-casadi-test", "/sys"), ("", "--out: empty path"),
                                      ("/proc/wm-casadi-test", "/proc")])
def test_unwritable_or_empty_output_paths(tmp_path, capsys, out, key):
    if not os.path.isdir(str(Path(out).parent)) and out:
        pytest.skip(f"no {Path(out).parent} here")
    assert main(["run", str(DUFFING), "--out", out, *SLOW]) == 2
    one_line_error(capsys.readouterr().err, key)


def test_working_directory_is_not_a_result_folder(tmp_path, capsys, monkeypatch):
    write_json(tmp_path / "summary.json", {})
    monkeypatch.chdir(tmp_path)
    assert main(["draw", str(ROOT / "configs" / "2d_viscous.toml"), "--out", "."]) == 2
    one_line_error(capsys.readouterr().err, "working directory")


def _bad_config(tmp_path, name, data: bytes | None):
    p = tmp_path / name
    if data is None:
        p.mkdir()
    else:
        p.write_bytes(data)
    return p


@pytest.mark.parametrize("name, data, key", [
    ("dir.toml", None, "is a folder"),
    ("latin.toml", b"# caf\xe9\n[model]\nkind = \"oscillator\"\n", "not UTF-8"),
    ("kind.toml", b"[model]\nkind = [\"2d\"]\n", "model.kind"),
    ("study.toml", DUFFING.read_bytes() + b"\n[study]\nx = 1\n", "study: unknown section"),
    ("design.toml", DUFFING.read_bytes() + b"\n[design]\nfree_k = 1\n", "design.free_k"),
])
def test_bad_config_files(tmp_path, capsys, name, data, key):
    p = _bad_config(tmp_path, name, data)
    assert main(["run", str(p), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys.readouterr().err, key)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, key", [
    (["optimize", str(OPT), "--pareto", "nan"], "--pareto"),
    (["runup", str(DUFFING), "--to-rpm", "inf", "--seconds", "1"], "--to-rpm"),
    (["verify", str(DUFFING), "--rpm", "-5"], "--rpm"),
    (["sweep", str(ROOT / "sweeps" / "fig3_17_muN_2d.toml"), "--workers", "0"], "--workers"),
    (["study", str(ROOT / "studies" / "ch4_k.toml"), "--workers", "two"], "--workers"),
])
def test_bad_numbers_on_the_command_line(tmp_path, capsys, argv, key):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err.splitlines()[-1] and key in err.splitlines()[-1]
    assert not (tmp_path / "o").exists()


STUDY = f'''
[study]
base = "{DUFFING.as_posix()}"
set = ["hb.harmonics=1"]
'''


@pytest.mark.parametrize("line, key", [
    ("base = 5", "study.base"),
    ("xlim = 5", "study.xlim"),
    ('workers = "two"', "study.workers"),
    ("workers = -1", "study.workers"),
    ('x = "speed"', "study.x"),
    ('stability = "no"', "study.stability"),
    ('logy = "false"', "study.logy"),
    ('quantities = ["amp_zz"]', "study.quantities"),
])
def test_bad_study_values(tmp_path, capsys, line, key):
    text = STUDY.replace("[study]\n", f"[study]\n{line}\n") if not line.startswith("base") else \
        STUDY.replace(f'base = "{DUFFING.as_posix()}"', line)
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert main(["study", str(p), "--out", str(tmp_path / "o"), "--workers", "1", "--no-progress"]) == 2
    one_line_error(capsys.readouterr().err, key)
    assert not (tmp_path / "o").exists()


def test_study_case_written_as_single_brackets(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(STUDY + '\n[case]\nlabel = "a"\n')
    assert main(["study", str(p), "--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys.readouterr().err, "[[case]]")


def test_corrupt_sweep_journal_on_resume(tmp_path, capsys):
    sw = tmp_path / "s.toml"
    sw.write_text(f'[sweep]\nbase = "{DUFFING.as_posix()}"\nset = ["hb.harmonics=1", "hb.points=16"]\n'
                  '[grid]\n"params.F" = [0.1]\n')
    out = tmp_path / "o"
    out.mkdir()
    (out / "cases.jsonl").write_text('{"case_id": "x"}\nnot json\n')
    assert main(["sweep", str(sw), "--out", str(out), "--resume", "--no-progress"]) == 2
    one_line_error(capsys.readouterr().err, "cases.jsonl line 2")
    (out / "cases.jsonl").write_text("")
    (out / "sweep.json").write_bytes(b"\xff\xfe")
    assert main(["sweep", str(sw), "--out", str(out), "--resume", "--no-progress"]) == 2
    one_line_error(capsys.readouterr().err, "sweep.json")


def test_sweep_repeated_value_80_and_80_0(tmp_path):
    from wm_casadi.sweep import load_sweep

    sw = tmp_path / "s.toml"
    sw.write_text(f'[sweep]\nbase = "{DUFFING.as_posix()}"\n[grid]\n"params.F" = [80, 80.0]\n')
    with pytest.raises(ConfigError, match="repeated value"):
        load_sweep(sw)


def test_broken_pipe_is_quiet():
    p = subprocess.run(f"{sys.executable} -m wm_casadi eom {DUFFING} | head -1", shell=True, env=ENV,
                       capture_output=True, text=True, cwd=ROOT)
    assert p.stdout.strip() and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr


# ---------------------------------------------------------------- 2. resources
def test_huge_harmonic_balance_refused_with_estimate_and_limit(tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["run", str(DUFFING), "--out", str(tmp_path / "o"), "--set", "hb.harmonics=1000",
                 "--set", "hb.points=0"]) == 2
    assert time.perf_counter() - t0 < 2.0
    err = capsys.readouterr().err
    one_line_error(err, "hb.harmonics = 1000")
    assert "GB" in err and "available" in err and "hb.harmonics <=" in err


def test_memory_limit_from_environment(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("WM_CASADI_MEMORY_LIMIT_GB", "0.1")
    assert main(["run", str(DUFFING), "--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys.readouterr().err, "0.1 GB available")


def test_runaway_runup_refused(tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["runup", str(DUFFING), "--to-rpm", "1e7", "--seconds", "1", "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - t0 < 2.0
    one_line_error(capsys.readouterr().err, "revolutions")


# ---------------------------------------------------------------- 3. interrupts
def _wait_for(proc, text, timeout):
    """Read proc's stdout until a line contains ``text``; the lines read."""
    t0 = time.monotonic()
    seen = []
    while time.monotonic() - t0 < timeout:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return seen
    raise AssertionError(f"{text!r} not seen in {timeout} s: {''.join(seen[-5:])}")


def test_sigint_while_ipopt_iterates_stops_optimize(tmp_path):
    out = tmp_path / "design"
    # print_level 5: IPOPT's iteration table on stdout tells when it is iterating
    p = cli("optimize", OPT, "--out", out, "--no-plots", "--set", "design.print_level=5",
            "--set", "design.grid_points=400", "--set", "design.tol=1e-14", "--set", "design.formulation=simultaneous")
    try:
        _wait_for(p, "iter    objective", 300)
        _wait_for(p, "   2  ", 60)  # a few iterations in
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        rest, err = p.communicate(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        p.kill()
    assert p.returncode == 130, err
    assert elapsed < 10.0
    assert "interrupted by SIGINT" in err and "Traceback" not in err
    assert not out.exists()
    assert "success: true" not in rest and '"success": true' not in rest


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_run_exits_130_or_143_and_keeps_the_old_folder(tmp_path, sig, code):
    out = tmp_path / "o"
    assert main(["run", str(DUFFING), "--out", str(out), "--set", "hb.harmonics=1", "--no-plots",
                 "--no-progress"]) == 0
    before = snapshot(out)
    p = cli("run", DUFFING, "--out", out, *SLOW)
    time.sleep(4.0)  # inside the CasADi build / continuation
    t0 = time.monotonic()
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    assert p.returncode == code, err
    assert time.monotonic() - t0 < 5.0
    assert "interrupted by " + sig.name in err and "Traceback" not in err
    assert snapshot(out) == before
    assert not list(tmp_path.glob(".o.*"))  # no temporary folder, no lock left


# ---------------------------------------------------------------- 4. one run per folder
def test_killed_rerun_leaves_the_old_run_and_a_finished_one_replaces_it(tmp_path):
    out = tmp_path / "o"
    assert main(["run", str(DUFFING), "--out", str(out), "--set", "hb.harmonics=1", "--no-progress"]) == 0
    old = snapshot(out)
    assert "response.png" in old and MARKER in old
    for delay in (0.5, 2.0, 4.0):
        p = cli("run", DUFFING, "--out", out, *SLOW)
        time.sleep(delay)
        p.kill()
        p.wait()
        assert snapshot(out) == old, delay
    # the next run cleans the killed runs' temporary folders and replaces the whole set
    assert main(["run", str(DUFFING), "--out", str(out), "--set", "hb.harmonics=3", "--no-plots",
                 "--no-progress"]) == 0
    new = snapshot(out)
    assert "response.png" not in new  # no stale file of the earlier run
    assert json.loads(new["summary.json"])["config"]["hb"]["harmonics"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]
    assert oct((out / "frf.csv").stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    m = os.umask(0o022)
    os.umask(m)
    return m


def test_second_concurrent_run_refused_then_stale_lock_taken_over(tmp_path):
    out = tmp_path / "o"
    first = cli("run", DUFFING, "--out", out, *SLOW)
    try:
        t0 = time.monotonic()
        while not (tmp_path / ".o.lock").exists():
            assert time.monotonic() - t0 < 60 and first.poll() is None
            time.sleep(0.05)
        second = cli("run", DUFFING, "--out", out, "--set", "hb.harmonics=1", "--no-plots")
        _, err = second.communicate(timeout=60)
        assert second.returncode == 2
        one_line_error(err, f"pid {first.pid}")
    finally:
        first.kill()
        first.wait()
    # the killed owner's lock file is stale: the next run takes it over
    assert (tmp_path / ".o.lock").exists()
    assert main(["run", str(DUFFING), "--out", str(out), "--set", "hb.harmonics=1", "--no-plots",
                 "--no-progress"]) == 0
    assert not (tmp_path / ".o.lock").exists()


def test_result_folder_exception_keeps_target(tmp_path):
    out = tmp_path / "o"
    with ResultFolder(out) as stage:
        (stage / "a.csv").write_text("1")
    with pytest.raises(RuntimeError):
        with ResultFolder(out) as stage:
            (stage / "b.csv").write_text("2")
            raise RuntimeError("boom")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "a.csv"]
    with FolderLock(out):
        with pytest.raises(ConfigError, match="being written"):
            ResultFolder(out).__enter__()


# ---------------------------------------------------------------- 5. sweep workers
SWEEP = f'''
[sweep]
base = "{DUFFING.as_posix()}"
set = ["hb.harmonics=1", "hb.points=16", "output.fine_points=64"]
[grid]
"params.F" = [0.1, 0.12, 0.14, 0.16, 0.18, 0.2]
'''


def _children(pid):
    """Live (non-zombie) child processes of ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                st = (d / "stat").read_text()
            except OSError:
                continue
            fields = st[st.rfind(")") + 2:].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _workers(pid):
    """Spawned multiprocessing workers among the children of ``pid`` (not the resource tracker)."""
    out = []
    for c in _children(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes():
                out.append(c)
        except OSError:
            pass
    return out


def _alive(pid):
    try:
        st = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return st[st.rfind(")") + 2:].split()[0] != "Z"


def test_worker_deaths_charge_only_the_running_case_and_resume_retries_it(tmp_path):
    """One worker; its process is killed three times while it runs the first case.

    The first case is recorded as failed (its worker died 3 times), no other case is
    charged, the sweep reports the failure, and --resume computes that case again.
    """
    import threading

    from wm_casadi.sweep import MAX_ATTEMPTS, load_sweep, run_sweep

    p = tmp_path / "s.toml"
    p.write_text(SWEEP)
    sw = load_sweep(p)
    killed, stop = [], threading.Event()

    def killer():
        me = os.getpid()
        while not stop.is_set() and len(killed) < MAX_ATTEMPTS:
            for c in _workers(me):
                if c not in killed and len(killed) < MAX_ATTEMPTS:
                    time.sleep(0.3)  # it has received its case (sent right after the start)
                    os.kill(c, signal.SIGKILL)
                    killed.append(c)
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    try:
        res = run_sweep(sw, tmp_path / "o", workers=1, progress=False, plots=False, fmt="csv")
    finally:
        stop.set()
        th.join()
    assert len(killed) == MAX_ATTEMPTS
    failed = [r for r in res.rows if r["status"] == "failed"]
    assert [r["case"] for r in failed] == [0] and "died 3 times" in failed[0]["error"]
    assert res.counts == {"ok": 5, "not-converged": 0, "failed": 1}
    assert not res.success and "1 case(s) FAILED" in res.message
    res2 = run_sweep(sw, tmp_path / "o", workers=1, progress=False, plots=False, fmt="csv", resume=True)
    assert res2.computed == 1 and res2.success and res2.counts["failed"] == 0


def test_cli_sweep_failure_exit_1_with_count(tmp_path):
    """A case that fails inside its worker makes the sweep exit non-zero, naming the count."""
    p = tmp_path / "s.toml"
    # a continuation that cannot take a step: every case ends not converged, one fails outright
    p.write_text(SWEEP)
    from wm_casadi.sweep import JOURNAL

    out = tmp_path / "o"
    out.mkdir()
    # a resumed journal holding one failed record of the sweep: the sweep is complete but failed
    from wm_casadi.sweep import load_sweep

    sw = load_sweep(p)
    c = sw.cases[0]
    (out / JOURNAL).write_text(json.dumps({"case": 0, "case_id": c.case_id, "values": c.values,
                                           "status": "failed", "error": "RuntimeError: x", "message": "",
                                           "time_s": 0.0}) + "\n")
    q = cli("sweep", p, "--out", out, "--resume", "--workers", "1", "--no-progress", "--no-plots")
    so, se = q.communicate(timeout=300)
    assert q.returncode == 1, se
    assert "1 case(s) FAILED" in so


def test_pool_dies_with_the_sweep_process(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(SWEEP.replace("hb.harmonics=1", "hb.harmonics=12").replace('"hb.points=16", ', ""))
    q = cli("sweep", p, "--out", tmp_path / "o", "--workers", "2", "--no-progress", "--no-plots")
    try:
        t0 = time.monotonic()
        kids = []
        while len(kids) < 2:
            assert time.monotonic() - t0 < 60 and q.poll() is None
            time.sleep(0.2)
            kids = _children(q.pid)
        time.sleep(1.0)
        kids = _children(q.pid)  # the workers (and multiprocessing's resource tracker)
        q.send_signal(signal.SIGKILL)
        q.wait()
        t0 = time.monotonic()
        while any(_alive(k) for k in kids) and time.monotonic() - t0 < 10:
            time.sleep(0.1)
        assert not [k for k in kids if _alive(k)]
    finally:
        for k in _children(q.pid):
            os.kill(k, signal.SIGKILL)
        q.kill()


def test_sigterm_to_sweep_exit_143_journal_kept_manifest_interrupted(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(SWEEP.replace("hb.harmonics=1", "hb.harmonics=12").replace('"hb.points=16", ', ""))
    out = tmp_path / "o"
    q = cli("sweep", p, "--out", out, "--workers", "2", "--no-progress", "--no-plots")
    t0 = time.monotonic()
    while len(_workers(q.pid)) < 2:
        assert time.monotonic() - t0 < 60 and q.poll() is None
        time.sleep(0.2)
    kids = _workers(q.pid)
    # a second sweep into the same folder meanwhile is refused (the journal is not shared)
    r = cli("sweep", p, "--out", out, "--resume", "--workers", "1", "--no-progress")
    _, err2 = r.communicate(timeout=120)
    assert r.returncode == 2
    one_line_error(err2, "being written by another")
    q.send_signal(signal.SIGTERM)
    _, err = q.communicate(timeout=30)
    assert q.returncode == 143, err
    assert "Traceback" not in err
    assert json.loads((out / "sweep.json").read_text())["status"] == "interrupted"
    assert not [k for k in kids if _alive(k)]


def test_sigint_to_study_with_a_pool(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(STUDY.replace('set = ["hb.harmonics=1"]', 'set = ["hb.harmonics=20", "hb.points=0"]\n'
                                                          'quantities = ["amp_q"]')
                 + '[[case]]\nlabel = "a"\n[[case]]\nlabel = "b"\nset = {"params.F" = 0.1}\n')
    out = tmp_path / "o"
    q = cli("study", p, "--out", out, "--workers", "2", "--no-progress")
    t0 = time.monotonic()
    while len(_children(q.pid)) < 2:
        assert time.monotonic() - t0 < 60 and q.poll() is None
        time.sleep(0.2)
    time.sleep(1.0)
    t0 = time.monotonic()
    q.send_signal(signal.SIGINT)
    _, err = q.communicate(timeout=30)
    assert q.returncode == 130, err
    assert time.monotonic() - t0 < 10
    assert "Traceback" not in err and not out.exists()


def test_fallback_commit_without_rename_exchange_and_its_recovery(tmp_path, monkeypatch):
    """Where renameat2 is missing the commit is two renames; a kill between them is recovered."""
    import wm_casadi.io as wio

    monkeypatch.setattr(wio, "_exchange", lambda a, b: False)
    out = tmp_path / "o"
    with ResultFolder(out) as stage:
        (stage / "a.csv").write_text("old")
    with ResultFolder(out) as stage:
        (stage / "b.csv").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.csv"]
    # a kill after the first rename (target moved aside, new one not yet in place)
    os.rename(out, tmp_path / ".o.old")
    (tmp_path / ".o.abcd1234.tmp").mkdir()  # and a killed run's temporary folder
    with ResultFolder(out) as stage:
        assert (out / "b.csv").read_text() == "new"  # the old run is back before anything else
        (stage / "c.csv").write_text("newer")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "c.csv"]


@pytest.mark.parametrize("table, key", [
    ('[grid]\n"params.F" = ["a", "b"]\n', "params.F"),
    ('[grid]\n"params.m" = {start = -1.0, stop = 1.0, num = 3}\n', "params.m"),
    ('[monte_carlo]\nn = 20\nseed = 1\n[monte_carlo.vary]\n"params.m" = {dist = "uniform", low = -0.5, high = 1.0}\n',
     "params.m"),
])
def test_sweep_values_out_of_range_or_of_the_wrong_type_refused(tmp_path, capsys, table, key):
    p = tmp_path / "s.toml"
    p.write_text(f'[sweep]\nbase = "{DUFFING.as_posix()}"\n' + table)
    out = tmp_path / "o"
    assert main(["sweep", str(p), "--out", str(out), "--no-progress"]) == 2
    one_line_error(capsys.readouterr().err, key)
    assert not out.exists()


def test_override_errors_in_files_name_the_file_key_not_the_flag(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(f'[sweep]\nbase = "{DUFFING.as_posix()}"\nset = ["hb.harmonics"]\n[grid]\n"params.F" = [0.1]\n')
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    one_line_error(err, "sweep.set")
    assert "--set" not in err
    p.write_text(STUDY + '[[case]]\nlabel = "a"\nset = ["hb.harmonics"]\n')
    assert main(["study", str(p), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    one_line_error(err, "case 'a'")
    assert "--set" not in err


def test_a_mechanism_without_a_start_says_why_and_what_has_one(tmp_path, capsys):
    """configs/3d_friction.toml as shipped (gravity off, exact geometry: a mechanism, MODEL.md
    section 1) has no solution from rest at omega_min. The run fails with exit 1, keeps the
    (empty) branch, and says that the suspension is a mechanism and which inputs have a branch."""
    rc = main(["run", str(ROOT / "configs" / "3d_friction.toml"), "--out", str(tmp_path / "o"), "--no-plots"])
    out = capsys.readouterr()
    assert rc == 1
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    hint = [w for w in summary["warnings"] if "mechanism" in w]
    assert hint and "model.gravity = true" in hint[0] and "3d-linear" in hint[0]
    assert "no solution at omega_min" in out.out + out.err
