"""Issue 13, item 6: random types and values for every key of a run config and a sweep file.

Property: the loaders either refuse the input with a :class:`ConfigError` (the CLI's
one-line exit 2) or accept it, and an accepted config builds its model and passes
the resource check without any other exception (no traceback). The loaders are called
directly (no subprocess), so many examples run in seconds; a few CLI cases check the
same through the console entry point.
"""
from __future__ import annotations

import copy
import math
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, Phase, given, settings, strategies as st  # noqa: E402

from wm_casadi.config import OutputSettings, format_value, from_dict, read_toml  # noqa: E402
from wm_casadi.continuation import ContinuationSettings  # noqa: E402
from wm_casadi.errors import ConfigError  # noqa: E402
from wm_casadi.hb import HBSettings  # noqa: E402
from wm_casadi.models import model_class  # noqa: E402
from wm_casadi.resources import check_hb  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {k: read_toml(ROOT / "configs" / f) for k, f in
           (("oscillator", "duffing.toml"), ("2d", "2d_friction.toml"), ("3d", "3d_viscous.toml"))}


def keys_of(kind):
    """Every key a run config of this kind may hold, as (section, key)."""
    cls = model_class(kind)
    out = [("model", "kind")] + [("model", k) for k in cls.options] + [("params", k) for k in cls.params]
    out += [("hb", f.name) for f in fields(HBSettings)]
    out += [("continuation", f.name) for f in fields(ContinuationSettings)]
    out += [("output", f.name) for f in fields(OutputSettings)]
    return out + [("params", "no_such_key"), ("hb", "harmonix"), ("nosection", "x")]


scalars = st.one_of(
    st.booleans(), st.integers(min_value=-2**70, max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.sampled_from(["auto", "sx", "mx", "gauss", "uniform", "viscous", "friction", "2d", "3d", "oscillator",
                     "pseudo", "full", "off"]),
    st.integers(min_value=0, max_value=40), st.floats(min_value=-10, max_value=2000))
values = st.one_of(scalars, st.lists(scalars, max_size=3), st.dictionaries(st.text(max_size=3), scalars, max_size=2))


def edits(kind):
    return st.lists(st.tuples(st.sampled_from(keys_of(kind)), values), min_size=1, max_size=3)


def apply(doc, changes):
    doc = copy.deepcopy(doc)
    for (sec, key), v in changes:
        doc.setdefault(sec, {})
        if isinstance(doc[sec], dict):
            doc[sec][key] = v
    return doc


def accepted_or_config_error(doc):
    """The property: ConfigError, or a config that builds and is resource-checked."""
    try:
        cfg = from_dict(doc)
        check_hb(cfg)
    except ConfigError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg  # one line
        return False
    # accepted: the model must build and the settings must be usable numbers
    cfg.build()
    assert cfg.hb.n_points >= 2 * cfg.hb.harmonics + 1
    c = cfg.continuation
    assert math.isfinite(c.omega_min) and math.isfinite(c.omega_max) and 0 < c.omega_min < c.omega_max
    return True


PROFILE = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                   derandomize=True)


@pytest.mark.parametrize("kind", list(CONFIGS))
def test_run_config_random_values(kind):
    seen = {"accepted": 0, "refused": 0}

    @PROFILE
    @given(edits(kind))
    def prop(changes):
        ok = accepted_or_config_error(apply(CONFIGS[kind], changes))
        seen["accepted" if ok else "refused"] += 1

    prop()
    # both outcomes occur: the strategy is neither all-invalid nor all-valid
    assert seen["accepted"] > 0 and seen["refused"] > 0, seen


SWEEP_KEYS = [("params", "F"), ("params", "m"), ("params", "c"), ("hb", "harmonics"), ("hb", "quadrature"),
              ("continuation", "omega_max"), ("output", "fine_points"), ("model", "kind"), ("params", "nope")]


@PROFILE
@given(st.sampled_from(SWEEP_KEYS), st.one_of(st.lists(scalars, max_size=4), values),
       st.one_of(st.none(), values))
def test_sweep_file_random_values(tmp_path_factory, key, grid_values, sweep_workers):
    from wm_casadi.sweep import load_sweep

    d = tmp_path_factory.mktemp("sw")
    base = (ROOT / "configs" / "duffing.toml").as_posix()
    lines = ["[sweep]", f'base = "{base}"', 'set = ["hb.harmonics=1", "hb.points=16"]']
    if sweep_workers is not None:
        lines.append(f"workers = {_toml(sweep_workers)}")
    lines += ["[grid]", f'"{key[0]}.{key[1]}" = {_toml(grid_values)}']
    p = d / "s.toml"
    p.write_text("\n".join(lines) + "\n")
    try:
        sw = load_sweep(p)
    except ConfigError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    for case in sw.cases:  # accepted: every case is a valid run config
        doc = copy.deepcopy(sw.base_doc)
        for k, v in case.values.items():
            sec, name = k.split(".")
            doc.setdefault(sec, {})[name] = v
        assert accepted_or_config_error(doc)


def _toml(v) -> str:
    """A value as TOML text (tables inline); NaN and infinities as TOML spells them."""
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{format_value(k)} = {_toml(x)}" for k, x in v.items()) + "}"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').encode("unicode_escape").decode("ascii") \
            .replace('\\\\"', '\\"') + '"'
    return format_value(v)


# no shrinking: each example is a subprocess of a few seconds; the failing input is printed as is
@settings(max_examples=6, deadline=None, derandomize=True, phases=(Phase.explicit, Phase.generate))
@given(st.sampled_from(keys_of("oscillator")[:12]), scalars)
def test_cli_random_override_exit_2_one_line_or_runs(tmp_path_factory, key, value):
    """Through the console entry point: exit 2 with one line, or a valid run (exit 0/1), never a traceback."""
    out = tmp_path_factory.mktemp("cli") / "o"
    sec, k = key
    p = subprocess.run([sys.executable, "-m", "wm_casadi", "run", str(ROOT / "configs" / "duffing.toml"),
                        "--out", str(out), "--no-plots", "--no-progress", "--set", "hb.harmonics=1",
                        "--set", "hb.points=16", "--set", "continuation.omega_max=1.5",
                        "--set", f"{sec}.{k}={_toml(value)}"], capture_output=True, text=True, cwd=ROOT,
                       env={**__import__("os").environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert "Traceback" not in p.stderr, p.stderr
    if p.returncode == 2:
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("wm-casadi: error: "), p.stderr
        assert not out.exists()
    else:
        assert p.returncode in (0, 1), p.stderr
        assert (out / "summary.json").exists()
