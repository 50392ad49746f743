"""The located Jenkins Jacobian in C gives the bits of the numpy and scipy assembly."""
from pathlib import Path

import numpy as np
import pytest

import wm_casadi.hb as hbmod
from wm_casadi import compiled
from wm_casadi.config import load_config
from wm_casadi.continuation import ContinuationSettings, frequency_response
from wm_casadi.hb import HarmonicBalance, HBSettings
from wm_casadi.jenkins import jenkins_located_jacobian_matrix
from wm_casadi.jenkins_kernel import located_product

ROOT = Path(__file__).resolve().parents[1]


def _sparse_path(s, f, trace, kd, muN, Ws, Wm):
    G, g = jenkins_located_jacobian_matrix(s, s, f, trace, kd, muN)
    ne, N = s.shape
    return G @ np.concatenate([Ws, Wm], axis=1).reshape(2 * ne * N, -1), g


def _same_bits(a, b):
    return np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


@pytest.fixture(scope="module")
def branch_inputs():
    """Every located-march input of a 2D friction branch with gravity (sticking, slipping, turns, onsets)."""
    cfg = load_config(ROOT / "configs" / "opt_2d_friction_gravity.toml")
    _, model = cfg.build()
    hb = HarmonicBalance(model, cfg.hb)
    seen = []
    real = hbmod.located_product

    def record(s, f, trace, kd, muN, Ws, Wm, policy="auto"):
        seen.append(tuple(np.array(v, copy=True) for v in (s, f, trace, kd, muN, Ws, Wm)))
        return real(s, f, trace, kd, muN, Ws, Wm, policy)

    hbmod.located_product = record
    try:
        fr = frequency_response(hb, ContinuationSettings(omega_min=1.0, omega_max=40.0))
    finally:
        hbmod.located_product = real
    assert len(fr) > 50
    return seen


def test_located_product_has_the_bits_of_the_sparse_assembly_on_a_branch(branch_inputs):
    if located_product(*branch_inputs[0]) is None:
        pytest.skip("no C compiler: the numpy path is the only one")
    onsets = 0
    for args in branch_inputs:
        got = located_product(*args)
        assert got is not None  # no row of a real branch is longer than the sorted bound
        dF, g = _sparse_path(*args)
        assert _same_bits(got[0], dF) and _same_bits(got[1], g)
        s, f, trace, kd, muN = args[:5]
        N = s.shape[1]
        pre = f[:, np.arange(N) - 1] + kd[:, None] * (s - s[:, np.arange(N) - 1])
        onsets += int(((trace[:, 4 * N:5 * N] < 0.5) & (np.abs(pre) > muN[:, None])).sum())
    assert onsets > 0  # located slip onsets (the rows copied from their neighbours) were exercised


def test_located_product_on_random_traces_equals_the_sparse_path_or_declines():
    """Saturation flags, turns and onsets at random: duplicate columns in most rows; a row over
    16 entries is declined (the caller then takes the sparse path), every other result is exact."""
    import wm_casadi.jenkins_kernel as jk

    if jk._functions("auto") is None:
        pytest.skip("no C compiler: the numpy path is the only one")
    rng = np.random.default_rng(7)
    exact = declined = 0
    for trial in range(300):
        ne, N, nx = int(rng.integers(1, 4)), int(rng.choice([4, 8, 16, 64])), int(rng.integers(1, 7))
        trace = np.zeros((ne, 6 * N))
        trace[:, :4 * N] = rng.random((ne, 4 * N)) < rng.uniform(0.02, 0.4)
        trace[:, 4 * N:5 * N] = rng.random((ne, N)) < 0.3
        trace[:, 5 * N:] = rng.random((ne, N))
        s, f = rng.normal(size=(ne, N)), rng.normal(size=(ne, N)) * 0.5
        kd, muN = rng.uniform(0.5, 3.0, ne), rng.uniform(0.1, 2.0, ne)
        Ws, Wm = rng.normal(size=(ne, N, nx)), rng.normal(size=(ne, N, nx))
        got = located_product(s, f, trace, kd, muN, Ws, Wm)
        if got is None:
            declined += 1
            continue
        dF, g = _sparse_path(s, f, trace, kd, muN, Ws, Wm)
        assert _same_bits(got[0], dF) and _same_bits(got[1], g), trial
        exact += 1
    assert exact >= 100 and declined > 0, (exact, declined)


def test_the_numpy_path_without_a_compiler_gives_the_same_jacobian(monkeypatch, tmp_path):
    cfg = load_config(ROOT / "configs" / "opt_2d_friction_gravity.toml")
    _, model = cfg.build()
    hb = HarmonicBalance(model, HBSettings(harmonics=3, points=64, jenkins="located"))
    x0 = np.random.default_rng(1).normal(size=hb.n_x) * 2.0
    here = [a.copy() for a in hb.jacobian(x0, 17.0)]
    # the same HB with the C path declined: the sparse assembly
    monkeypatch.setattr(hbmod, "located_product", lambda *a, **k: None)
    sparse = [a.copy() for a in hb.jacobian(x0, 17.0)]
    assert all(_same_bits(a, b) for a, b in zip(here, sparse))
    # no compiler: a warning, the numpy path, and the same Jacobian
    import wm_casadi.jenkins_kernel as jk

    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setattr(jk, "_lib", {})
    monkeypatch.setattr(compiled, "_warned", set())
    with pytest.warns(RuntimeWarning, match="jenkins_located_product runs in numpy"):
        assert jk.located_product(np.zeros((1, 4)), np.zeros((1, 4)), np.zeros((1, 24)), np.ones(1), np.ones(1),
                                  np.zeros((1, 4, 2)), np.zeros((1, 4, 2))) is None
    assert compiled.status()["jenkins_located_product"].startswith("numpy (no C compiler")


def _march_inputs(rng, N):
    tau = 2 * np.pi * np.arange(N) / N
    amp, ph = rng.uniform(0.1, 3.0), rng.uniform(0, 2 * np.pi)
    noise = rng.choice([0.0, 0.01, 0.3])
    s = amp * np.sin(tau + ph) + noise * rng.normal(size=N) + rng.normal()
    m = amp * np.cos(tau + ph) + noise * rng.normal(size=N)
    if rng.random() < 0.15:
        m[rng.integers(N)] = 0.0  # a slope exactly zero at a sample
    return s, m, rng.uniform(0.1, 5.0), rng.uniform(0.01, 3.0) * rng.choice([1.0, 1e-3, 1e3])


@pytest.mark.parametrize("N", [4, 16, 128])
def test_the_hand_written_located_march_has_the_bits_of_the_loop_function(N):
    """The C loop of ``located_march`` against the loop Function (virtual machine) on random
    inputs: sticking throughout, slipping throughout, and between (turns and onsets in the intervals)."""
    import casadi as ca

    from wm_casadi.jenkins import jenkins_located_march_loop
    from wm_casadi.jenkins_kernel import located_march

    if compiled.compiler() is None:
        pytest.skip("no C compiler: the generated code is the only one")
    hand = located_march(N)
    # with a compiler the hand-written loop is the one in use (the load check passed)
    assert compiled.status()["jenkins_located_march"].endswith("(hand-written C)")
    ref = jenkins_located_march_loop(N)
    rng = np.random.default_rng(N)
    seen = set()
    for _ in range(2000 if N < 128 else 500):
        args = [ca.DM(v) for v in _march_inputs(rng, N)]
        a, b = hand.call(args), ref.call(args)
        assert all(_same_bits(np.array(x.nonzeros()), np.array(y.nonzeros())) for x, y in zip(a, b))
        tr = np.array(b[2]).ravel()
        seen.update({("turn", bool(tr[4 * N:5 * N].any())), ("saturated", bool(tr[1:2 * N].any())),
                     ("onset", bool(np.any(np.array(b[1]) != np.array(b[0]))))})
    assert {("turn", True), ("saturated", True), ("saturated", False), ("onset", True)} <= seen


def test_a_hand_written_external_that_differs_is_not_used(tmp_path, monkeypatch):
    """c_external checks the bits at load: a source off in one constant is refused with a warning
    (the caller then compiles the generated code); policy "never" builds nothing; a cached library
    that does not load is built again."""
    import wm_casadi.jenkins_kernel as jk
    from wm_casadi.jenkins import jenkins_located_march_loop

    if compiled.compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("WM_CASADI_CACHE", str(tmp_path))
    monkeypatch.setattr(compiled, "_warned", set())
    f = jenkins_located_march_loop(16)
    src = jk._MARCH_SOURCE.replace("@N@", "16").replace("@H@", repr(2 * np.pi / 16))
    assert compiled.c_external(f, src, jk._march_trials(16), "never") is None
    good = compiled.c_external(f, src, jk._march_trials(16))
    assert good is not None and compiled.status()["jenkins_located_march"].endswith("(hand-written C)")
    # a library in the cache that does not load is built again
    other = src + "/* another */\n"
    broken = compiled.c_library_path("jenkins_located_march", other)
    broken.parent.mkdir(parents=True, exist_ok=True)
    broken.write_bytes(b"truncated")
    assert compiled.c_external(f, other, jk._march_trials(16)) is not None and broken.stat().st_size > 1000
    assert compiled.status()["jenkins_located_march"] == "compiled (hand-written C)"
    bad = src.replace("(0.5 * d) * cen", "(0.5000001 * d) * cen")
    assert bad != src
    with pytest.warns(RuntimeWarning, match="differs from the generated code's in its bits"):
        assert compiled.c_external(f, bad, jk._march_trials(16)) is None
    assert compiled.status()["jenkins_located_march"].startswith("generated C (output f_eff differs")
