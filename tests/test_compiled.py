"""Compiled per-sample Functions (wm_casadi.compiled): same numbers as CasADi's virtual machine,
a disk cache, and every failure path falling back to the virtual machine."""
import shutil

import casadi as ca
import numpy as np
import pytest

from wm_casadi import compiled as C
from wm_casadi.config import load_config
from wm_casadi.errors import ConfigError
from wm_casadi.hb import HarmonicBalance

needs_cc = pytest.mark.skipif(C.compiler() is None, reason="no C compiler on this machine")


@pytest.fixture(autouse=True)
def fresh(tmp_path, monkeypatch):
    """A private cache directory and no in-process memo of loaded libraries."""
    monkeypatch.setenv("WM_CASADI_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(C, "_loaded", {})
    monkeypatch.setattr(C, "_status", {})
    monkeypatch.setattr(C, "_warned", set())
    return tmp_path / "cache"


def _sample_function(name="probe"):
    x = ca.SX.sym("x", 3)
    y = ca.SX.sym("y", 2)
    out = ca.vertcat(ca.sin(x[0]) * ca.exp(y[1]) + x[1] ** 3 / (1 + y[0] ** 2),
                     ca.fmin(ca.fmax(x[2] + 2 * y[0], -0.3), 0.3), ca.sqrt(x[0] ** 2 + x[1] ** 2 + 1e-3))
    return ca.Function(name, [x, y], [out, ca.jacobian(out, x)], ["x", "y"], ["f", "J"])


def _same(f, g):
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.standard_normal(3), rng.standard_normal(2)
        for u, v in zip(f(a, b), g(a, b)):
            assert np.array_equal(np.asarray(u), np.asarray(v))   # bit for bit, not to a tolerance


@needs_cc
def test_compiled_function_gives_the_same_bits_and_is_cached_on_disk(fresh, monkeypatch):
    f = _sample_function()
    g = C.compiled(f, "always")
    assert g is not f and C.is_compiled(g)
    assert C.status()["probe"] == "compiled"
    _same(f, g)
    libs = list(fresh.glob("probe_*.so"))
    assert len(libs) == 1
    assert not list(fresh.glob(".build-*"))              # the build directory is gone
    # a new process (no memo) loads the library without running the compiler
    monkeypatch.setattr(C, "_loaded", {})

    def no_compiler(*a, **k):
        raise AssertionError("the compiler ran although the library is cached")

    monkeypatch.setattr(C.subprocess, "run", no_compiler)
    h = C.compiled(f, "always")
    assert C.status()["probe"] == "cached"
    _same(f, h)


def test_policies_and_threshold():
    f = _sample_function()
    assert f.n_instructions() < C.MIN_INSTRUCTIONS
    assert C.compiled(f, "auto") is f                   # too small to pay for a build
    assert C.compiled(f, "never") is f
    with pytest.raises(ConfigError, match="hb.compile"):
        C.compiled(f, "fast")
    with pytest.raises(ConfigError, match="hb.compile = 'fast'"):
        load_config("configs/duffing.toml", ["hb.compile='fast'"])


def test_no_compiler_falls_back_with_a_warning(monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    f = _sample_function()
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        g = C.compiled(f, "always")
    assert g is f
    assert "virtual machine" in C.status()["probe"]


@needs_cc
def test_failing_build_falls_back(monkeypatch, fresh):
    monkeypatch.setenv("CC", shutil.which("false"))
    with pytest.warns(RuntimeWarning, match="failed"):
        g = C.compiled(_sample_function(), "always")
    assert not C.is_compiled(g)
    assert not list(fresh.glob("*.so")) and not list(fresh.glob(".build-*"))


@needs_cc
def test_unwritable_cache_falls_back(monkeypatch, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("WM_CASADI_CACHE", str(blocker / "cache"))
    with pytest.warns(RuntimeWarning, match="not writable"):
        g = C.compiled(_sample_function(), "always")
    assert not C.is_compiled(g)


@needs_cc
def test_broken_cached_library_is_rebuilt(fresh):
    """A library in the cache that does not load (another platform sharing the cache, a full
    disk) is built again."""
    f = _sample_function()
    lib = C.library_path(f)
    lib.parent.mkdir(parents=True)
    lib.write_bytes(b"truncated")
    g = C.compiled(f, "always")
    assert C.status()["probe"] == "compiled"
    _same(f, g)
    assert lib.stat().st_size > 1000


@needs_cc
def test_3d_drum_jacobian_and_stability_state_identical_compiled_and_not():
    """The two large per-sample Functions of the 3D drum with gravity (chain Jacobian, Jenkins
    monodromy state) compiled and in the virtual machine: the same bits."""
    from wm_casadi.stability import JenkinsMonodromy

    out = {}
    for pol in ("never", "auto"):
        cfg = load_config("configs/3d_friction.toml", ["model.gravity=true", "hb.harmonics=1",
                                                        "hb.points=32", f"hb.compile='{pol}'"])
        _, m = cfg.build()
        hb = HarmonicBalance(m, cfg.hb)
        rng = np.random.default_rng(3)
        x = 0.1 * rng.standard_normal(hb.n_x)
        jac = [np.array(v) for v in hb.jacobian(x, 17.0, m.param_values)]
        st = JenkinsMonodromy._functions(hb)["state"]
        args = [0.01 * rng.standard_normal(st.size_in(i)) for i in range(st.n_in())]
        args[4], args[5], args[6] = 17.0, m.param_values, np.array([0.0, 1.0, -1.0, 0.0])
        out[pol] = jac + [np.array(v) for v in st.call([ca.DM(a) for a in args])]
        assert C.is_compiled(st) == (pol == "auto")
    # the state function bit for bit; the Jacobian's DFT sums, expanded to SX without the
    # compiled part and MX around it, add in another order: round-off
    for a, b in zip(out["never"][:3], out["auto"][:3]):
        assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(a))
    for a, b in zip(out["never"][3:], out["auto"][3:]):
        assert np.array_equal(a, b)


@needs_cc
@pytest.mark.parametrize("jenkins", ["sampled", "located"])
def test_output_sampler_compiled_gives_the_virtual_machine_bits(jenkins):
    """hb.output_sampler with its maps and Jenkins marches compiled (the located march as loops)
    and hb.sampler with hb.compile = "never" (the virtual machine): the same q, F and F_eff bit
    for bit, with dampers that slip."""
    hbs = {}
    for pol in ("auto", "never"):
        cfg = load_config("configs/2d_friction.toml", [f"hb.jenkins='{jenkins}'", f"hb.compile='{pol}'"])
        _, m = cfg.build()
        hbs[pol] = HarmonicBalance(m, cfg.hb)
    g, f = hbs["auto"].output_sampler(64), hbs["never"].sampler(64)
    assert g.name_out() == ["q", "F", "F_eff"]
    assert any(C.is_compiled(h) for h in g.find_functions())
    assert not any(C.is_compiled(h) for h in f.find_functions())
    rng = np.random.default_rng(5)
    for _ in range(5):
        x = 3.0 * rng.standard_normal(hbs["auto"].n_x)
        ref = dict(zip(f.name_out(), f(x, 12.0, m.param_values)))
        assert np.max(np.abs(np.asarray(ref["f_h"]))) == pytest.approx(100.0)   # at the slip load muN
        for k, v in zip(g.name_out(), g(x, 12.0, m.param_values)):
            assert np.array_equal(np.asarray(v), np.asarray(ref[k]))


@needs_cc
def test_interrupt_during_the_build_leaves_no_library(fresh, monkeypatch):
    """Ctrl-C while the compiler runs: the interrupt goes on to the caller (the CLI exits 130),
    and neither a library nor the build directory is left in the cache."""
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(C.subprocess, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        C.compiled(_sample_function(), "always")
    assert not list(fresh.glob("*.so")) and not list(fresh.glob(".build-*"))


_C_SOURCE = "double twice(double x) { return 2.0 * x; }\n"


def _twice(lib):
    import ctypes

    lib.twice.restype, lib.twice.argtypes = ctypes.c_double, [ctypes.c_double]
    return lib.twice(1.25)


@needs_cc
def test_c_library_is_built_once_cached_and_rebuilt_when_broken(fresh):
    lib = C.c_library("probe_c", _C_SOURCE)
    assert _twice(lib) == 2.5 and C.status()["probe_c"] == "compiled"
    (so,) = fresh.glob("probe_c_*.so")
    assert C.c_library("probe_c", _C_SOURCE) is lib and C.status()["probe_c"] == "cached"
    # a new process finds it on disk; a truncated one is built again
    C._loaded.clear()
    assert _twice(C.c_library("probe_c", _C_SOURCE)) == 2.5 and C.status()["probe_c"] == "cached"
    # a library in the cache that does not load is built again (a source never loaded in this
    # process: the dynamic loader would hand back a library it has loaded already)
    other = _C_SOURCE + "/* another */\n"
    broken = C.c_library_path("probe_c", other)
    assert broken != so
    broken.write_bytes(b"truncated")
    assert _twice(C.c_library("probe_c", other)) == 2.5 and C.status()["probe_c"] == "compiled"
    assert broken.stat().st_size > 1000


def test_c_library_failure_paths_return_none_with_the_reason(monkeypatch, fresh, tmp_path):
    assert C.c_library("probe_c", _C_SOURCE, "never") is None
    with pytest.raises(ConfigError, match="hb.compile"):
        C.c_library("probe_c", _C_SOURCE, "sometimes")
    monkeypatch.setenv("CC", shutil.which("false"))
    with pytest.warns(RuntimeWarning, match="probe_c runs in numpy, not compiled: false failed"):
        assert C.c_library("probe_c", _C_SOURCE) is None
    assert C.status()["probe_c"].startswith("numpy (false failed")
    assert not list(fresh.glob("*.so")) and not list(fresh.glob(".build-*"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        assert C.c_library("probe_c", _C_SOURCE) is None
