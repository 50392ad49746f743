"""benchmarks/bench_design.py: --set reaches both legs, and a design.json of another [hb] is refused."""
import json
import sys
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_design  # noqa: E402


def _doc(hb):
    return {"design": {"k": 6000.0, "muN": 120.0, "kd": 2e5}, "max_total_force_N": 600.0,
            "max_total_force_rpm": 160.0, "feasible": True, "success": True, "message": "ok",
            "wall_time_s": 1.0, "model_evaluations": {"total": 10, "nlp": 5},
            "ipopt": {"iterations": 3, "solves": 1}, "hb": hb}


def test_ipopt_json_must_share_the_overridden_discretisation(tmp_path):
    cfg = bench_design.load_design_config(ROOT / "configs/opt_2d_friction_loads.toml",
                                          ["hb.harmonics=1", "hb.points=32"])
    assert (cfg.hb.harmonics, cfg.hb.points) == (1, 32)
    hb = asdict(cfg.hb)
    prob = SimpleNamespace(free=["k", "muN", "kd"], cases=[{"name": "light"}])
    same = tmp_path / "same.json"
    same.write_text(json.dumps(_doc(hb)))
    assert bench_design.ipopt_from_json(same, prob, hb)["model_evaluations"] == 10
    other = tmp_path / "other.json"
    other.write_text(json.dumps(_doc({**hb, "points": 128})))
    with pytest.raises(SystemExit, match="points"):
        bench_design.ipopt_from_json(other, prob, hb)
