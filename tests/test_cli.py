"""The command line: outputs of `wm-casadi run` and one-line errors for bad input."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.cli import main
from wm_casadi.io import read_csv

ROOT = Path(__file__).resolve().parents[1]
DUFFING = ROOT / "configs" / "duffing.toml"


def test_run_writes_csv_summary_and_plot(tmp_path):
    out = tmp_path / "duf"
    rc = main(["run", str(DUFFING), "--out", str(out), "--set", "hb.harmonics=3", "--no-progress"])
    assert rc == 0
    cols = read_csv(out / "frf.csv")
    for k in ("omega", "rpm", "mean_q", "amp_q", "max_q", "residual", "newton_iters"):
        assert k in cols
    assert np.allclose(cols["rpm"], cols["omega"] * 30 / np.pi)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] and len(summary["folds"]) == 2
    assert summary["config"]["hb"]["harmonics"] == 3
    pk = summary["peaks"]["amp_q"]
    # the peak is located between the branch points (issue 18): at least the largest row
    assert pk["table_value"] == pytest.approx(cols["amp_q"].max())
    assert cols["amp_q"].max() <= pk["value"] <= cols["amp_q"].max() * (1 + 1e-3)
    assert (out / "response.png").stat().st_size > 10000
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries


BAD = [
    (["--set", "params.mass=1"], "params.mass"),
    (["--set", "hb.harmonic=3"], "hb.harmonic"),
    (["--set", "solver.x=1"], "solver"),
    (["--set", "params.k=\"stiff\""], "params.k"),
    (["--set", "hb.harmonics=0"], "hb.harmonics"),
    (["--set", "hb.harmonics=2.5"], "hb.harmonics"),
    (["--set", "hb.points=10"], "hb.points"),
    (["--set", "continuation.omega_max=0.05"], "continuation.omega_max"),
    (["--set", "continuation.omega_min=-1"], "continuation.omega_min"),
    (["--set", "params.m=-1"], "params.m"),
    (["--set", "params.k=-2"], "params.k"),
    (["--set", "params.c=nan"], "params.c"),
    (["--set", "hb.quadrature=\"simpson\""], "hb.quadrature"),
    (["--set", "model.kind=\"5d\""], "model.kind"),
]


@pytest.mark.parametrize("extra,key", BAD, ids=[b[1] + str(i) for i, b in enumerate(BAD)])
def test_bad_input_one_line_error_exit_2_nothing_written(tmp_path, capsys, extra, key):
    out = tmp_path / "never"
    rc = main(["run", str(DUFFING), "--out", str(out), "--no-progress"] + extra)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and key in err, err
    assert not out.exists()


def test_unknown_key_in_file(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(DUFFING.read_text().replace("[hb]", "[hb]\nharmonix = 3"))
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "hb.harmonix" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.toml")]) == 2


def test_console_script_exit_code(tmp_path):
    exe = shutil.which("wm-casadi")
    cmd = [exe] if exe else [sys.executable, "-m", "wm_casadi.cli"]
    p = subprocess.run(cmd + ["run", str(DUFFING), "--set", "params.k=-1", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "params.k" in p.stderr and "[0, inf)" in p.stderr
    assert not (tmp_path / "x").exists()


def test_partial_branch_written_on_failure(tmp_path, capsys):
    out = tmp_path / "partial"
    rc = main(["run", str(DUFFING), "--out", str(out), "--no-progress", "--no-plots",
               "--set", "continuation.max_iters=2", "--set", "continuation.tol=1e-14",
               "--set", "continuation.step=0.2", "--set", "continuation.step_min=0.1",
               # (the branch creeps on by kink steps until the point cap: 400, not the default
               # 20000, which took 160 s to reach the same end)
               "--set", "continuation.max_points=400"])
    assert rc == 1
    assert "rad/s" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] is False and summary["message"]
    assert (out / "frf.csv").exists()
