"""The background plot process of ``wm-casadi run`` (wm_casadi.plot_worker): the same figures as
drawn in-process, and a defined outcome when the worker is lost or gets a Ctrl-C."""
import multiprocessing
import os
import signal
import time
from pathlib import Path

import pytest

from wm_casadi.config import load_config
from wm_casadi.plot_worker import PlotWorker
from wm_casadi.run import run, write_run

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
    with PlotWorker() as w:
        cfg = load_config(DRUM, SMALL)
        res = run(cfg, progress=False, figures=w)
        assert w._future is not None  # the job went to the worker
        write_run(res, tmp_path / "worker", figures=w)
        assert w.lost is None
    here, there = _pngs(tmp_path / "here"), _pngs(tmp_path / "worker")
    assert set(here) == {"response.png", "force.png"}
    assert here == there  # byte for byte
    assert not _workers()  # closed with the context


def test_lost_worker_means_the_figures_are_drawn_here(drum_result, tmp_path, capsys):
    with PlotWorker() as w:
        for p in _workers():
            p.kill()
            p.join(10)
        cfg = load_config(DRUM, SMALL)
        res = run(cfg, progress=False, figures=w)
        write_run(res, tmp_path / "lost", figures=w)
        assert w.lost is not None
    assert "plot worker" in capsys.readouterr().err
    write_run(drum_result, tmp_path / "here")
    assert _pngs(tmp_path / "lost") == _pngs(tmp_path / "here")


def test_worker_ignores_ctrl_c_from_its_first_moment(drum_result, tmp_path):
    # a Ctrl-C reaches the whole process group; the parent decides, the worker keeps quiet
    with PlotWorker() as w:
        (p,) = _workers()
        os.kill(p.pid, signal.SIGINT)  # right after the start, while the interpreter boots
        time.sleep(1.0)
        os.kill(p.pid, signal.SIGINT)
        time.sleep(0.2)
        assert p.is_alive()
        cfg = load_config(DRUM, SMALL)
        res = run(cfg, progress=False, figures=w)
        write_run(res, tmp_path / "after", figures=w)
        assert w.lost is None
    assert set(_pngs(tmp_path / "after")) == {"response.png", "force.png"}


def test_plotting_error_is_raised_in_the_main_process():
    with PlotWorker() as w:
        assert w.submit(cols={"omega": [1.0, 2.0]}, dofs=["x"], units={"x": "m"})
        with pytest.raises(KeyError, match="amp_x"):
            w.result()


def test_inert_worker_when_no_figures_are_wanted():
    with PlotWorker(start=False) as w:
        assert not _workers()
        assert not w.submit(cols={}, dofs=[], units={})
        assert w.result() is None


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
    assert "plot worker" not in p.stderr
