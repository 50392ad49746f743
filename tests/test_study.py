"""The study runner through the CLI: overlay study, grid study, bad input."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.cli import main
from wm_casadi.config import load_config
from wm_casadi.io import read_csv
from wm_casadi.run import run

BASE = (Path(__file__).resolve().parents[1] / "configs" / "2d_linear_viscous.toml").as_posix()
COMMON = 'set = ["model.gravity=false", "continuation.omega_max=30", "output.fine_points=64"]'


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_overlay_study_writes_curves_of_both_cases(tmp_path):
    study = write(tmp_path, f'''
[study]
title = "tiny"
base = "{BASE}"
quantities = ["amp_x", "F_total"]
{COMMON}

[[case]]
label = "c=200"

[[case]]
label = "c=100"
set = {{ "params.c" = 100.0 }}
''')
    out = tmp_path / "out"
    assert main(["study", str(study), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    for f in ("curves.csv", "study.json", "amp_x.png", "F_total.png"):
        assert (out / f).stat().st_size > 0, f
    cur = read_csv(out / "curves.csv")
    labels = np.asarray(cur["case"])
    assert set(labels) == {"c=200", "c=100"}
    # less damping, higher resonance peak: the two curves really are the two configurations
    ft = np.asarray(cur["F_total"], float)
    assert ft[labels == "c=100"].max() > 1.2 * ft[labels == "c=200"].max()
    js = json.loads((out / "study.json").read_text())
    assert [c["label"] for c in js["cases"]] == ["c=200", "c=100"]
    assert all(c["ok"] and c["success"] for c in js["cases"])


def test_grid_study_equals_max_of_each_run(tmp_path):
    values = [100.0, 200.0, 400.0]
    study = write(tmp_path, f'''
[study]
base = "{BASE}"
{COMMON}

[grid]
param = "params.c"
values = {values}
metric = "F_total"

[[case]]
label = "k=4000"

[[case]]
label = "k=8000"
set = {{ "params.k" = 8000.0 }}
''')
    out = tmp_path / "grid"
    assert main(["study", str(study), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    g = read_csv(out / "grid.csv")
    np.testing.assert_allclose(np.asarray(g["value"], float), values)
    for label, k in (("k=4000", 4000.0), ("k=8000", 8000.0)):
        col = np.asarray(g[f"{label} max F_total"], float)
        ref = []
        for c in values:
            cfg = load_config(BASE, ["model.gravity=false", "continuation.omega_max=30",
                                     "output.fine_points=64", f"params.c={c}", f"params.k={k}"])
            one = run(cfg, progress=False, stability=False)
            # the study reports the maximum located between the branch points, as run does
            ref.append(one.summary["peaks"]["F_total"]["value"])
            assert ref[-1] >= np.max(one.table["F_total"])
        np.testing.assert_allclose(col, ref, rtol=1e-12)
    assert (out / "grid_F_total.png").stat().st_size > 0


@pytest.mark.parametrize("body, key", [
    ('[study]\nbase = "{b}"\nbogus = 1\n', "study.bogus"),
    ('[study]\nbase = "{b}"\n[[case]]\nlabel = "a"\ncolour = "red"\n', "case[0].colour"),
    ('[study]\nbase = "{b}"\n[[case]]\nset = {{ "params.k" = -1.0 }}\n', "k"),
    ('[study]\nbase = "{b}"\n[grid]\nparam = "params.c"\nvalues = [1.0]\n', "grid.metric"),
])
def test_bad_study_key_exit_2_named(tmp_path, capsys, body, key):
    study = write(tmp_path, body.format(b=BASE))
    out = tmp_path / "never"
    assert main(["study", str(study), "--out", str(out), "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wm-casadi: error:") and key in err and "\n" not in err
    assert not out.exists()
