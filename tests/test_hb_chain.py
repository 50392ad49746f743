"""The chain-rule HB Jacobian equals AD of the whole assembled residual and finite differences."""
import casadi as ca
import numpy as np
import pytest

from wm_casadi import HarmonicBalance, HBSettings, build_model

CASES = [
    ("oscillator", dict(kd=1.0, muN=0.1, F=0.3, c=0.02), {}, 5, 64, "uniform"),
    ("2d", {}, dict(damper="jenkins", gravity=True), 3, 64, "uniform"),
    ("2d", {}, dict(damper="both", gravity=False), 2, 33, "gauss"),
    ("2d-linear", {}, dict(damper="jenkins", gravity=True), 2, 32, "uniform"),
    ("3d", {"e1": 0.1}, dict(damper="jenkins", gravity=True), 1, 16, "uniform"),
    # stick/slip transitions located inside the sample intervals (structured march derivative)
    ("oscillator", dict(kd=1.0, muN=0.1, F=0.3, c=0.02), {}, 3, 32, "located"),
    ("2d", {}, dict(damper="jenkins", gravity=True), 2, 24, "located"),
    ("2d-linear", {}, dict(damper="both", gravity=False), 2, 24, "located"),
    ("3d", {"e1": 0.1}, dict(damper="jenkins", gravity=True), 1, 16, "located"),
    # Jenkins elements on a few DOFs of a chain (the block assembly), one never slipping
    ("chain", dict(F=1.0, c=0.05), dict(masses=4, forced=[4], elements=[
        {"type": "jenkins", "dofs": [2], "kd": 1.0, "muN": 0.5},
        {"type": "jenkins", "dofs": [4, 2], "kd": 2.0, "muN": 1.0},
        {"type": "jenkins", "dofs": [3], "kd": 0.5, "muN": 1e3},
        {"type": "cubic", "dofs": [1, 3], "k3": 0.2}]), 3, 32, "uniform"),
    ("chain", dict(F=1.0, c=0.05), dict(masses=4, forced=[4], elements=[
        {"type": "jenkins", "dofs": [2], "kd": 1.0, "muN": 0.5},
        {"type": "jenkins", "dofs": [4, 2], "kd": 2.0, "muN": 1.0}]), 3, 32, "located"),
    # each element on its own one or two DOFs of 8 (the per-element assembly), one never slipping
    ("chain", dict(F=1.0, c=0.05), dict(masses=8, forced=[8], elements=[
        {"type": "jenkins", "dofs": [2], "kd": 1.0, "muN": 0.5},
        {"type": "jenkins", "dofs": [4, 2], "kd": 2.0, "muN": 1.0},
        {"type": "jenkins", "dofs": [6], "kd": 0.5, "muN": 0.3},
        {"type": "jenkins", "dofs": [7], "kd": 0.5, "muN": 1e3},
        {"type": "jenkins", "dofs": [8], "kd": 0.2, "muN": 0.2}]), 3, 32, "uniform"),
]


@pytest.mark.parametrize("kind,params,opts,H,N,quad", CASES, ids=[f"{c[0]}-{c[2].get('damper', '')}-{c[5]}" for c in CASES])
@pytest.mark.parametrize("mean", [True, False])
def test_chain_equals_ad(kind, params, opts, H, N, quad, mean):
    definition, model = build_model(kind, params, opts)
    jenkins = "located" if quad == "located" else "sampled"
    quad = "uniform" if quad == "located" else quad
    chain = HarmonicBalance(model, HBSettings(harmonics=H, points=N, quadrature=quad, mean=mean, jacobian="chain",
                                              jenkins=jenkins))
    ad = HarmonicBalance(model, HBSettings(harmonics=H, points=N, quadrature=quad, mean=mean, jacobian="ad",
                                           jenkins=jenkins))
    if kind == "chain" and opts["masses"] == 8:
        assert chain._jenkins_elements is not None  # the per-element path, not the block
    rng = np.random.default_rng(3)
    slipping = 0
    for _ in range(3):
        # amplitudes of several scale units: the Jenkins elements stick over part of the period
        x = rng.normal(size=chain.n_x) * 2.0
        om = rng.uniform(0.5, 2.0) if kind in ("oscillator", "chain") else rng.uniform(5.0, 60.0)
        Rc, Jc, Joc = (a.copy() for a in chain.jacobian(x, om))
        Ra, Ja, Joa = (a.copy() for a in ad.jacobian(x, om))
        # the compiled chain graph and the expanded AD graph sum the DFTs in another order
        np.testing.assert_allclose(Rc, Ra, rtol=0, atol=1e-13 * max(1.0, abs(Ra).max()))
        np.testing.assert_allclose(Jc, Ja, rtol=0, atol=1e-10 * max(1.0, abs(Ja).max()))
        np.testing.assert_allclose(Joc, Joa, rtol=0, atol=1e-10 * max(1.0, abs(Joa).max()))
        if model.n_hyst:
            f = np.abs(chain.sample(x, om, n_fine=N)["f_h"])
            mu = np.array(ca.Function("mu", [model.p], [model.muN])(model.param_values)).reshape(-1, 1)
            at_limit = np.isclose(f, mu, rtol=1e-12)
            slipping += int(at_limit.any() and not at_limit.all())
    if model.n_hyst:
        assert slipping  # both branches of the return map (stick and slip) were exercised


def test_chain_matches_finite_differences_2d_jenkins():
    _, model = build_model("2d", {"muN": 30.0}, dict(damper="jenkins", gravity=True))
    hb = HarmonicBalance(model, HBSettings(harmonics=2, points=64, jacobian="chain"))
    x = np.random.default_rng(5).normal(size=hb.n_x) * 2.0
    om = 20.0
    R, J, Jo = (a.copy() for a in hb.jacobian(x, om))
    h = 1e-7
    Jfd = np.array([(hb.residual(x + h * e, om) - hb.residual(x - h * e, om)) / (2 * h) for e in np.eye(hb.n_x)]).T
    # a central difference straddles a stick/slip switch only rarely; compare the columns it does not
    err = np.abs(J - Jfd).max(axis=0)
    assert np.median(err) < 1e-5 * max(1.0, np.abs(J).max())
    Jo_fd = (hb.residual(x, om + 1e-5) - hb.residual(x, om - 1e-5)) / 2e-5
    np.testing.assert_allclose(Jo, Jo_fd, rtol=1e-5, atol=1e-6 * max(1.0, abs(Jo).max()))


def test_products_through_the_2H_lowest_harmonics():
    """The Galerkin tensors factor through the harmonics 0..2H on a uniform grid (not on Gauss
    points, and not when 4H + 1 >= N / 2); the factored chain Jacobian equals the dense one."""
    _, m = build_model("3d", {"e1": 0.1}, dict(damper="jenkins", gravity=True))
    hb = HarmonicBalance(m, HBSettings(harmonics=6, points=64))
    assert hb._Zf is not None
    F, Cs = hb._Zf
    assert F.shape == (64, 25)
    for Z, C in zip(hb._Z, Cs):
        assert np.max(np.abs(F @ C - Z)) <= 1e-13 * np.max(np.abs(Z))
    gauss = HarmonicBalance(build_model("2d", {}, dict(damper="both", gravity=False))[1],
                            HBSettings(harmonics=2, points=33, quadrature="gauss"))
    assert gauss._Zf is None
    assert HarmonicBalance(m, HBSettings(harmonics=4, points=32))._Zf is None      # 17 >= 16: no gain
    rng = np.random.default_rng(5)
    p = m.param_values
    for _ in range(3):
        x = 0.3 * rng.standard_normal(hb.n_x)
        R, J, Jo = (np.array(v) for v in hb.jacobian(x, 12.0, p))
        hb._Zf, keep = None, hb._Zf
        R2, J2, Jo2 = (np.array(v) for v in hb.jacobian(x, 12.0, p))
        hb._Zf = keep
        assert np.max(np.abs(J - J2)) <= 1e-13 * np.max(np.abs(J2))
        assert np.array_equal(Jo, Jo2)


@pytest.mark.parametrize("kind,params,opts", [
    ("3d", {"e1": 0.1}, dict(damper="jenkins", gravity=True)),
    ("chain", dict(F=1.0, c=0.05), dict(masses=4, forced=[4], elements=[
        {"type": "jenkins", "dofs": [2], "kd": 1.0, "muN": 0.5},
        {"type": "jenkins", "dofs": [4, 2], "kd": 2.0, "muN": 1.0}])),
], ids=["3d", "chain"])
def test_the_reordered_located_jacobian_equals_the_plain_one(kind, params, opts, monkeypatch):
    """Above ``REORDER_MIN`` the located march's Jacobian sums over the elements first, with the
    columns in (DOF, harmonic) order: the same matrix as the plain order (checked against AD above).
    At the small amplitude every element sticks the whole period: the mean terms (g_mean), which
    the reordered path adds as one rank-one product per element."""
    _, model = build_model(kind, params, opts)
    settings = HBSettings(harmonics=3, points=32, jenkins="located")
    plain = HarmonicBalance(model, settings)
    plain.jacobian(np.zeros(plain.n_x), 1.0)  # its order is fixed at the first Jacobian
    monkeypatch.setattr(HarmonicBalance, "REORDER_MIN", 0)
    reordered = HarmonicBalance(model, settings)
    rng = np.random.default_rng(11)
    for scale in (2.0, 2.0, 1e-3):
        x = rng.normal(size=plain.n_x) * scale
        om = rng.uniform(0.5, 2.0) if kind == "chain" else rng.uniform(5.0, 60.0)
        Ja = plain.jacobian(x, om)[1].copy()
        Jb = reordered.jacobian(x, om)[1].copy()
        assert not np.array_equal(Ja, Jb) or not Ja.any()  # another summation order...
        np.testing.assert_allclose(Jb, Ja, rtol=0, atol=1e-13 * np.abs(Ja).max())  # ...the same matrix
    assert reordered._located_arrays["bh"] and not plain._located_arrays["bh"]
