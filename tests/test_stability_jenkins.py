"""The Jenkins monodromy (stability.JenkinsMonodromy) against independent references: the
time-domain shooting monodromy of the same equations with the damper forces as states
(verify.periodic_orbit), and the closed-form multipliers of a stuck Jenkins oscillator."""
import math
from pathlib import Path

import numpy as np
import pytest

from wm_casadi import HarmonicBalance, HBSettings, build_model
from wm_casadi.config import load_config
from wm_casadi.continuation import frequency_response, solve_fixed
from wm_casadi.postprocess import amplitude
from wm_casadi.stability import JenkinsMonodromy, StabilitySettings, branch_stability, make_analyser
from wm_casadi.timesim import TimeIntegrator, initial_state_from_hb
from wm_casadi.verify import VerifySettings, _state_scale, periodic_orbit

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def main_job():
    """The README's main job (configs/2d_friction.toml): its model, HB discretisation and branch."""
    cfg = load_config(CONFIGS / "2d_friction.toml")
    _, model = cfg.build()
    hb = HarmonicBalance(model, cfg.hb)
    return model, hb, frequency_response(hb, cfg.continuation)


@pytest.fixture(scope="module")
def main_job_stability(main_job):
    """The main job's branch stability as ``run`` computes it: the analyser and its result."""
    _, hb, fr = main_job
    an = make_analyser(hb)
    return an, branch_stability(fr, hill=an)


def _shoot(hb, integ, x, om, iters=2):
    """Time-domain monodromy (finite differences of event-located integrations) at an HB state."""
    st = initial_state_from_hb(hb, x, om)
    amp = amplitude(hb.sample(x, om, n_fine=256)["q"])
    return periodic_orbit(integ, om, st, _state_scale(hb.model, integ, st, om, amp),
                          VerifySettings(rtol=1e-10, shooting_iters=iters, shooting_tol=1e-7))


def _lift(hb_from, hb_to, x):
    """Scaled unknowns of ``hb_to`` with the harmonics of ``x`` (higher ones zero)."""
    Xm = np.zeros((hb_to.n_dof, 2 * hb_to.H + 1))
    X = hb_from.coefficient_matrix(x)
    Xm[:, :X.shape[1]] = X
    return hb_to.scale(Xm.ravel(order="F"))


def _time_switches(integ, state, om):
    """Stick/slip transitions per element over one period of the time-domain orbit."""
    r = integ.run(state, 2 * math.pi / om, om, rtol=1e-11)
    return sorted((e.element, e.kind) for e in r.events)


def test_main_job_labels_and_multipliers_match_shooting(main_job):
    """configs/2d_friction.toml (the README's main job): at 24 points spread over its branch the
    monodromy's label equals the shooting's wherever the shooting's max|mu| is outside 1 +- 1e-3,
    and max|mu| agrees to 1e-3, on the orbit re-solved at H = 15 (the HB truncation at H = 3
    moves max|mu| by up to ~1e-2 near the friction resonance; see the H = 3 check below).

    Where the HB orbit and the time-domain orbit through its state do not have the same
    stick/slip transitions (a nearly grazing slip that one has and the other has not), they
    are different orbits with different multipliers: such points are counted, not compared."""
    model, hb3, fr = main_job
    assert fr.success and len(fr) > 400
    hb = HarmonicBalance(model, HBSettings(harmonics=15, points=1024))
    jm3, jm = JenkinsMonodromy(hb3), JenkinsMonodromy(hb)
    integ = TimeIntegrator(model, fr.p)
    rows, grazing = [], []
    for i in np.linspace(0, len(fr) - 1, 24).astype(int):
        om = float(fr.omega[i])
        r = solve_fixed(hb, om, _lift(hb3, hb, fr.x[i]), fr.p)
        if not r.success:
            continue
        # the H = 15 state is on the time-domain orbit to ~1e-9 at most points; where it is not,
        # shooting Newton refines it (except where a stuck damper's free offset makes the
        # orbit one of a family and the shooting equations singular: the better one is kept)
        mono = _shoot(hb, integ, r.x, om, iters=0)
        if mono.return_error > 1e-7:
            mono = min(mono, _shoot(hb, integ, r.x, om, iters=2), key=lambda m: m.return_error)
        assert mono.return_error < 1e-4, (om, mono.message)
        m15 = jm.analyse(r.x, om, fr.p)
        if sorted((w.element, w.kind) for w in m15.switches) != _time_switches(integ, mono.state, om):
            grazing.append(om)
            continue
        ref = float(np.max(np.abs(mono.multipliers)))
        rows.append((om, ref, m15, jm3.analyse(fr.x[i], om, fr.p)))
    dmax = max(abs(np.max(np.abs(m15.multipliers)) - ref) for _, ref, m15, _ in rows)
    print(f"compared {len(rows)} points, {len(grazing)} with another switch sequence {grazing}, "
          f"max |max|mu| - shooting| = {dmax:.2e}")
    assert len(rows) >= 20 and len(grazing) <= 2, (len(rows), grazing)
    decided = [(om, ref, m15, m3) for om, ref, m15, m3 in rows if abs(ref - 1.0) > 1e-3]
    labels = {("unstable" if ref > 1 else "stable") for _, ref, _, _ in decided}
    assert labels == {"stable", "unstable"}        # both kinds are checked
    for om, ref, m15, m3 in decided:
        assert m15.label == ("unstable" if ref > 1 else "stable"), (om, ref, m15.label)
    for om, ref, m15, _ in rows:
        assert abs(np.max(np.abs(m15.multipliers)) - ref) < 1e-3, (om, ref)
    # the main job itself (H = 3): the label holds at all but at most one decided point
    wrong3 = [om for om, ref, _, m3 in decided if m3.label != ("unstable" if ref > 1 else "stable")]
    assert len(wrong3) <= 1, wrong3
    # the stuck ends of the branch (dampers never slip, no viscous damping) are neutral
    for om, ref, m15, m3 in rows:
        if om < 5.0 or om > 100.0:
            assert m3.label == m15.label == "neutral" and abs(ref - 1.0) < 1e-3


OSC = dict(m=1.0, c=0.02, k=1.0, kd=1.0, muN=0.1)


def _osc(H=5, N=256, **kw):
    _, model = build_model("oscillator", {**OSC, **kw})
    return HarmonicBalance(model, HBSettings(harmonics=H, points=N))


def test_stuck_jenkins_oscillator_is_neutral_with_the_linear_multipliers():
    hb = _osc(F=0.01)                     # amplitude ~0.005 m: kd A << muN, never slips
    om = 0.8
    x = solve_fixed(hb, om).x
    r = JenkinsMonodromy(hb).analyse(x, om)
    assert r.label == "neutral" and r.stable and bool(r.never_slipping[0]) and not r.switches
    # closed form: the free slider offset (multiplier 1) and exp(lambda T), m l^2 + c l + k + kd = 0
    lam = np.roots([OSC["m"], OSC["c"], OSC["k"] + OSC["kd"]])
    ref = np.concatenate([[1.0], np.exp(lam * 2 * math.pi / om)])
    got = r.multipliers
    assert np.max(np.abs(np.sort_complex(got) - np.sort_complex(ref))) < 1e-9
    # undamped: every multiplier on the unit circle
    hb0 = _osc(F=0.01, c=0.0)
    r0 = JenkinsMonodromy(hb0).analyse(solve_fixed(hb0, om).x, om)
    assert r0.label == "neutral" and r0.n_neutral == 3
    assert np.max(np.abs(np.abs(r0.multipliers) - 1.0)) < 1e-9


def test_slipping_jenkins_oscillator_below_resonance_is_stable_as_shooting_says():
    # below resonance the higher harmonics of the stick/slip orbit matter: max|mu| at 0.3 rad/s
    # is 1.4e-2 off the shooting's at H = 5, 2e-3 at H = 9, 5e-4 at H = 15 (the HB orbit's
    # truncation error, converging slowly because of the kinks at the switches)
    hb = _osc(H=9, N=256, F=0.3)
    integ = TimeIntegrator(hb.model)
    jm = JenkinsMonodromy(hb)
    for om in (0.3, 0.6):
        x = solve_fixed(hb, om).x
        r = jm.analyse(x, om)
        assert len(r.switches) == 4 and not r.never_slipping[0]    # slip+, stick, slip-, stick
        assert r.label == "stable" and r.n_neutral == 0
        mono = _shoot(hb, integ, x, om, iters=3)
        assert mono.success, mono.message
        ref = float(np.max(np.abs(mono.multipliers)))
        assert ref < 0.999 and abs(np.max(np.abs(r.multipliers)) - ref) < 4e-3, (om, ref)
    # the old AFT-Jacobian Hill's method is not a stability test here (MODEL.md section 8)
    assert make_analyser(hb).__class__ is JenkinsMonodromy


def test_monodromy_is_converged_in_the_step():
    hb = _osc(F=0.3)
    x = solve_fixed(hb, 0.6).x
    a = JenkinsMonodromy(hb).analyse(x, 0.6)
    b = JenkinsMonodromy(hb, StabilitySettings(step=0.02)).analyse(x, 0.6)
    assert b.steps > 5 * a.steps
    assert np.max(np.abs(np.sort_complex(a.multipliers) - np.sort_complex(b.multipliers))) < 1e-8


def test_stuck_orbits_take_longer_steps_at_the_same_accuracy(main_job, monkeypatch):
    """Orbits with every damper stuck (the main job below 5 rad/s) integrate with steps longer
    than step / rho where their state matrix varies little over the period
    (JenkinsMonodromy._stuck_step_factor): several times fewer steps, multipliers within 1e-9 of
    a fine-step integration; a slipping orbit keeps its steps and its multipliers."""
    import wm_casadi.stability as stm

    _, hb, fr = main_job
    idx = [int(np.argmin(np.abs(fr.omega - om))) for om in (1.0, 1.7, 2.6, 4.5, 12.0)]
    xs, oms = [fr.x[i] for i in idx], [float(fr.omega[i]) for i in idx]
    got = JenkinsMonodromy(hb).analyse_many(xs, oms, fr.p)
    monkeypatch.setattr(stm, "STUCK_MAX_FACTOR", 1.0)
    plain = JenkinsMonodromy(hb).analyse_many(xs, oms, fr.p)
    fine = JenkinsMonodromy(hb, StabilitySettings(step=0.04)).analyse_many(xs, oms, fr.p)
    assert all(np.all(g.never_slipping) for g in got[:4]) and not np.all(got[4].never_slipping)
    assert got[0].steps < plain[0].steps / 5 and all(g.steps < p.steps for g, p in zip(got[:4], plain[:4]))
    for g, f in zip(got[:4], fine[:4]):
        assert g.label == f.label
        assert max(np.min(np.abs(f.multipliers - m)) for m in g.multipliers) < 1e-9
    # (to round-off: the step exponentials' scaling is shared by the batch)
    assert got[4].steps == plain[4].steps and np.max(np.abs(got[4].multipliers - plain[4].multipliers)) < 1e-12


def test_step_exponentials_equal_scipy_expm():
    """stability._expm_taylor (Paterson-Stockmeyer, each matrix scaled by its own norm, in chunks)
    equals scipy.linalg.expm on a stack mixing norms from 0 to 30 (0 to 7 squarings), more
    matrices than one chunk."""
    import scipy.linalg

    import wm_casadi.stability as stm

    rng = np.random.default_rng(3)
    n = stm._EXPM_CHUNK + 77
    A = rng.standard_normal((n, 8, 8)) * np.geomspace(1e-3, 4.0, n)[rng.permutation(n), None, None]
    A[5] = 0.0
    got = stm._expm_taylor(A)
    ref = np.array([scipy.linalg.expm(a) for a in A])
    err = np.max(np.abs(got - ref), axis=(1, 2)) / np.max(np.abs(ref), axis=(1, 2))
    assert np.max(err) < 1e-13 and np.array_equal(got[5], np.eye(8))


def test_spectral_radius_equals_the_largest_eigenvalue_modulus():
    """stability._spectral_radius (eigenproblems only where a power-norm bound allows a larger
    radius) returns max |eigenvalue| over each row of phases, the same numbers as computing all:
    non-normal matrices, radii nearly equal over a row, a zero matrix."""
    import wm_casadi.stability as stm

    rng = np.random.default_rng(7)
    P, k, m = 40, 16, 8
    V = rng.standard_normal((P, 1, m, m)) * np.geomspace(1.0, 1e3, m)         # ill-conditioned bases
    D = rng.standard_normal((P, k, m, m)) * (1.0 + 0.01 * rng.standard_normal((P, k, 1, 1)))
    A = V @ np.triu(D) @ np.linalg.inv(V)
    A[3] = 0.0
    A[4, 5] = 1e3 * np.eye(m)[::-1]
    ref = np.max(np.abs(np.linalg.eigvals(A)), axis=(1, 2))
    np.testing.assert_array_equal(stm._spectral_radius(A), ref)


def test_ordered_products_of_runs_equal_the_plain_products():
    """stability._ordered_products (all orbits' step matrices multiplied level by level at once)
    gives each run's product M_{K-1} ... M_0, for runs of odd and even lengths, one of length 1."""
    import wm_casadi.stability as stm

    rng = np.random.default_rng(5)
    counts = np.array([1, 2, 3, 7, 8, 33, 64, 65])
    M = np.eye(8) + 0.3 * rng.standard_normal((int(counts.sum()), 8, 8))
    off = np.cumsum(counts) - counts
    refs = []
    for o, c in zip(off, counts):
        ref = np.eye(8)
        for k in range(o, o + c):
            ref = M[k] @ ref
        refs.append(ref)
    few = stm._ordered_products(M, counts)                       # run by run
    many = stm._ordered_products(np.concatenate([M, M]), np.concatenate([counts, counts]))   # all levels at once
    np.testing.assert_array_equal(many[:len(counts)], few)
    for g, ref in zip(few, refs):
        assert np.max(np.abs(g - ref)) < 1e-12 * np.max(np.abs(ref))


@pytest.mark.parametrize("bad", [dict(method="shooting"), dict(neutral_tol=0.0), dict(step=-1.0),
                                 dict(scan=-0.1)])
def test_stability_settings_reject_bad_values(bad):
    from wm_casadi.errors import ConfigError

    with pytest.raises(ConfigError, match="stability."):
        StabilitySettings(**bad)


def test_run_locates_the_whole_parametric_zone_of_the_viscous_gravity_drum():
    """configs/2d_viscous.toml (gravity on): the parametric instability lies inside a few long
    continuation steps; the scan and the bisection put its ends at 238-239 and 311-314 rpm
    (time-domain monodromy confirms 27 rad/s = 258 rpm unstable, test_verify.py) and every
    row between them is unstable."""
    from wm_casadi.run import run

    cfg = load_config(CONFIGS / "2d_viscous.toml")
    res = run(cfg, progress=False)
    t = res.table
    b = [x for x in res.summary["bifurcations"] if x["detected_by"] == "stability"]
    ns = [x for x in b if x["kind"] == "neimark-sacker"]
    assert len(ns) == 1 and 238.0 <= ns[0]["rpm"] <= 239.0
    assert ns[0]["n_unstable_before"] == 0 and ns[0]["n_unstable_after"] == 2
    end = [x for x in b if x["n_unstable_after"] == 0]
    assert len(end) == 1 and end[0]["kind"] == "period-doubling" and 311.0 <= end[0]["rpm"] <= 314.0
    inside = (t["rpm"] > ns[0]["rpm"] + 0.01) & (t["rpm"] < end[0]["rpm"] - 0.01)
    outside = (t["rpm"] < ns[0]["rpm"] - 0.01) | (t["rpm"] > end[0]["rpm"] + 0.01)
    assert inside.sum() >= 10 and np.all(t["stable"][inside] == 0) and np.all(t["stable"][outside] == 1)
    assert res.summary["solver"]["branch_points"] == len(t["rpm"]) > res.summary["solver"]["continuation_points"]
    assert res.summary["solver"]["collocation_points"] == 64
    assert int(np.sum(t["inserted"])) == res.summary["stability"]["inserted_points"] > 0


def test_batched_monodromy_equals_the_single_point_one(main_job):
    """JenkinsMonodromy.analyse_many (what branch_stability uses: every CasADi evaluation, root
    search, step exponential and eigenproblem shared by all points) gives each point's result
    of analyse: multipliers, switches, steps and label."""
    _, hb, fr = main_job
    # stuck, slipping near both resonances, stuck again
    idx = [int(np.argmin(np.abs(fr.omega - om))) for om in (3.0, 11.3, 12.0, 16.9, 17.5, 27.0)]
    xs, oms = [fr.x[i] for i in idx], [float(fr.omega[i]) for i in idx]
    jm = JenkinsMonodromy(hb)
    many = jm.analyse_many(xs, oms)
    assert {m.label for m in many} >= {"stable", "neutral"} and any(m.switches for m in many)
    for x, om, m in zip(xs, oms, many):
        one = jm.analyse(x, om)
        assert one.label == m.label and one.steps == m.steps
        assert [(w.element, w.kind) for w in one.switches] == [(w.element, w.kind) for w in m.switches]
        assert np.allclose([w.tau for w in one.switches], [w.tau for w in m.switches], rtol=0, atol=1e-12)
        # (multipliers of equal modulus, e.g. on the unit circle, may come in another order)
        assert np.max(np.abs(np.sort_complex(one.multipliers) - np.sort_complex(m.multipliers))) < 1e-10
        assert abs(one.growth - m.growth) < 1e-10


def test_location_agrees_with_plain_bisection(main_job, main_job_stability):
    """The location of label changes (regula falsi where the crossing modulus is smooth, batched
    over changes) finds the changes that plain bisection on the secant finds, to within the
    bracket width: on the main job's branch, same changes (unstable counts on either side) and
    speeds within 2 * 2**-8 of a continuation step."""
    import wm_casadi.stability as stm

    _, _, fr = main_job
    an, got = main_job_stability

    def bisection(a, b, la, lb, solve, y_of, unanalysed, iters, mono, threshold):
        lo, hi, lo_pt, hi_pt = 0.0, 1.0, a, b
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            yl, yh = y_of(lo_pt), y_of(hi_pt)
            rc = solve(mid, yl + (mid - lo) / (hi - lo) * (yh - yl))
            if not rc.success:
                break
            m = yield unanalysed(rc)
            if (stm.label_of(m.res), m.res.n_unstable) == la:
                lo, lo_pt = mid, m
            else:
                hi, hi_pt = mid, m
        return lo_pt, hi_pt

    orig = stm._locate
    try:
        stm._locate = bisection
        ref = branch_stability(fr, hill=an)
    finally:
        stm._locate = orig
    a = [b for b in got.bifurcations if b.detected_by == "stability"]
    r = [b for b in ref.bifurcations if b.detected_by == "stability"]
    assert len(a) == len(r) > 10
    step = np.max(np.abs(np.diff(fr.omega)))
    for x, y in zip(sorted(a, key=lambda b: b.omega), sorted(r, key=lambda b: b.omega)):
        assert (x.n_unstable_before, x.n_unstable_after) == (y.n_unstable_before, y.n_unstable_after)
        assert abs(x.omega - y.omega) <= 2 * 2.0 ** -8 * step, (x.omega, y.omega)
    assert np.array_equal(got.stable, ref.stable)
    assert len(got.refined_stable) == len(ref.refined_stable)


def test_scan_skip_above_parametric_resonance_keeps_the_hidden_zones(main_job, main_job_stability):
    """The scan leaves out steps between fully stuck, neutral orbits whose frozen frequencies are
    below 0.45 Omega at both ends (no parametric resonance of the undamped stuck suspension is
    possible there). On the main job this finds exactly what scanning every long step finds:
    the same label changes, among them the two parametric zones of the stuck suspension
    (period doublings at ~241-259 and ~291-313 rpm; the upper one inside a continuation step
    with neutral ends: found by the scan only), at speeds within their brackets, with fewer
    scanned points."""
    import wm_casadi.stability as stm

    _, _, fr = main_job
    an, got = main_job_stability
    orig = stm.PARAMETRIC_FREE
    try:
        stm.PARAMETRIC_FREE = 0.0          # every long step scanned
        ref = branch_stability(fr, hill=an)
    finally:
        stm.PARAMETRIC_FREE = orig
    assert got.scanned < ref.scanned - 30
    a = [b for b in got.bifurcations if b.detected_by == "stability"]
    r = [b for b in ref.bifurcations if b.detected_by == "stability"]
    assert [(b.kind, b.n_unstable_before, b.n_unstable_after) for b in a] == \
        [(b.kind, b.n_unstable_before, b.n_unstable_after) for b in r]
    for x, y in zip(a, r):
        lo, hi = sorted((got.response.omega[x.index - 1], got.response.omega[x.index]))
        lo2, hi2 = sorted((ref.response.omega[y.index - 1], ref.response.omega[y.index]))
        assert abs(x.omega - y.omega) <= (hi - lo) + (hi2 - lo2) + 1e-12, (x.omega, y.omega)
    pd = [b for b in a if b.kind == "period-doubling" and 240.0 < b.rpm < 315.0]
    assert [(b.n_unstable_before, b.n_unstable_after) for b in pd] == [(0, 1), (1, 0), (0, 1), (1, 0)]
    # the upper zone lies between two neutral continuation points: only the scan can see it
    b0, b1 = pd[2:]
    k = int(np.searchsorted(fr.omega[300:], b0.omega)) + 300
    assert fr.omega[k - 1] < b0.omega < b1.omega < fr.omega[k]
    assert got.stable[k - 1] == got.stable[k] == 2
    np.testing.assert_array_equal(got.stable, ref.stable)
    # the rule itself: both ends neutral, every element stuck, frequency below 0.45
    idx = {"hi": len(fr) - 1, "slip": int(np.argmin(np.abs(fr.omega - 12.0))), "low": 0}
    res = dict(zip(idx, an.analyse_many([fr.x[i] for i in idx.values()], [fr.omega[i] for i in idx.values()], fr.p)))
    assert res["hi"].frequency < 0.45 and res["low"].frequency > 10.0
    assert stm._no_parametric_resonance(res["hi"], res["hi"])
    assert not stm._no_parametric_resonance(res["hi"], res["low"])     # stuck, but resonances possible
    assert not stm._no_parametric_resonance(res["hi"], res["slip"])    # a slipping (damped) end


def test_location_indicators_change_sign_where_the_label_does():
    """The indicators that place the location's trials (stability._indicator_mode / _indicator):
    the pair collision at -1 is -(1 + cos theta) on the unit circle and (r + 1/r)/2 - 1 off it, and
    is chosen for neutral <-> unstable only when it changes sign between the ends; the slip margin
    for stable <-> neutral only when a damper is stuck at the neutral end and slips at the other."""
    import types

    import wm_casadi.stability as stm

    def res(mu, label, n_un, margin=None):
        return types.SimpleNamespace(multipliers=np.asarray(mu, complex), label=label, n_unstable=n_un,
                                     slip_margin=None if margin is None else np.asarray(margin, float))

    th = 2.9
    circ = res([np.exp(1j * th), np.exp(-1j * th), 1.0, 0.3], "neutral", 0)
    assert stm._pd_collision(circ, 1e-4) == pytest.approx(-(1 + math.cos(th)), abs=1e-14)
    off = res([-1.05, -1 / 1.05, 1.0, 0.3], "unstable", 1)
    assert stm._pd_collision(off, 1e-4) == pytest.approx((1.05 + 1 / 1.05) / 2 - 1, abs=1e-14)
    la, lb = ("neutral", 0), ("unstable", 1)
    assert stm._indicator_mode(circ, off, la, lb, True, 1e-4) == "collision"
    g = [stm._indicator(r, la, lb, True, math.log1p(1e-4), "collision", 1e-4) for r in (circ, off)]
    assert g[0] < 0 < g[1]
    # a fold-type crossing (+1) gives no sign change of the collision: the modulus is used
    fold = res([1.05, 1 / 1.05, 1.0, 0.3], "unstable", 1)
    assert stm._indicator_mode(circ, fold, la, lb, True, 1e-4) == "modulus"
    # slip margin: stuck (< 0) at the neutral end, slipping (> 0) at the stable end
    stuck = res([1.0, 0.9, 0.5], "neutral", 0, [-0.2, 0.1])
    slip = res([0.95, 0.9, 0.5], "stable", 0, [0.05, 0.1])
    assert stm._indicator_mode(stuck, slip, ("neutral", 0), ("stable", 0), True, 1e-4) == "margin"
    assert stm._indicator(stuck, ("neutral", 0), ("stable", 0), True, 1e-4, "margin") == pytest.approx(-0.2)
    assert stm._indicator(slip, ("neutral", 0), ("stable", 0), True, 1e-4, "margin") == pytest.approx(0.05)
    assert stm._indicator_mode(slip, stuck, ("stable", 0), ("neutral", 0), True, 1e-4) == "margin"
    # neutral without a stuck damper (a multiplier reaching the circle from inside): modulus
    near = res([0.99995, 0.9, 0.5], "neutral", 0, [0.01, 0.1])
    assert stm._indicator_mode(near, slip, ("neutral", 0), ("stable", 0), True, 1e-4) == "modulus"
    # from a stable side the modulus aims at 1 - neutral_tol, where the label first changes
    un2 = res([1.01, 1.01, 0.5], "unstable", 2)
    at = res([1 - 1e-4, 1 - 1e-4, 0.5], "neutral", 0)
    assert abs(stm._indicator(at, ("stable", 0), ("unstable", 2), True, math.log1p(1e-4))) < 1e-8
    assert stm._indicator(un2, ("stable", 0), ("unstable", 2), True, math.log1p(1e-4)) > 0
