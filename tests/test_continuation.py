"""Continuation against closed forms: the single-harmonic Duffing curve (thesis eq. 2.10)."""
import numpy as np
import pytest

from wm_casadi import ContinuationSettings, HarmonicBalance, HBSettings, build_model, frequency_response
from wm_casadi.continuation import newton

DUFFING = dict(m=1.0, k=1.0, c=0.05, k3=0.1, F=0.18)


def duffing_h1_amplitudes(omega, m, k, c, k3, F):
    """Real positive roots A of [(k - m w^2) A + 3/4 k3 A^3]^2 + (c w A)^2 = F^2."""
    a = k - m * omega ** 2
    b = 0.75 * k3
    # in z = A^2: b^2 z^3 + 2ab z^2 + (a^2 + c^2 w^2) z - F^2 = 0
    roots = np.roots([b * b, 2 * a * b, a * a + (c * omega) ** 2, -F * F])
    z = roots[(abs(roots.imag) < 1e-9 * max(1, abs(roots).max())) & (roots.real > 0)].real
    return np.sqrt(np.sort(z))


@pytest.fixture(scope="module")
def duffing_h1():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    return frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0))


def test_duffing_h1_equals_closed_form_along_whole_branch(duffing_h1):
    fr = duffing_h1
    assert fr.success, fr.message
    worst = 0.0
    n_multi = 0
    for i, om in enumerate(fr.omega):
        C = fr.coefficients(i)
        A = np.hypot(C[0, 1], C[0, 2])
        ref = duffing_h1_amplitudes(om, **DUFFING)
        n_multi += len(ref) == 3
        worst = max(worst, np.min(np.abs(ref - A)) / A)
        assert abs(C[0, 0]) < 1e-12  # odd nonlinearity: no mean
    assert worst < 1e-6, worst
    # the branch passes through the three-solution region, i.e. both folds
    assert n_multi > 10
    assert len(fr.folds) == 2
    assert [f.kind for f in fr.folds] == ["turn back", "turn forward"]


def test_fold_speeds_match_closed_form(duffing_h1):
    # folds of the closed-form curve: where the number of real roots changes
    om = np.linspace(1.0, 1.4, 40001)
    n = np.array([len(duffing_h1_amplitudes(w, **DUFFING)) for w in om])
    edges = om[np.nonzero(np.diff(n))[0]]
    lo, hi = edges.min(), edges.max()
    got = sorted(f.omega for f in duffing_h1.folds)
    assert got[0] == pytest.approx(lo, abs=2e-3)
    assert got[1] == pytest.approx(hi, abs=2e-3)


def test_branch_points_keep_residual_and_iterations(duffing_h1):
    fr = duffing_h1
    assert len(fr.residual) == len(fr.omega) == len(fr.newton_iters)
    assert np.all(fr.residual < 1e-8)
    assert np.all(fr.newton_iters >= 0)
    assert fr.omega[0] == pytest.approx(0.1) and fr.omega[-1] == pytest.approx(3.0)


def test_arclength_sphere_method_gives_same_curve():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.1, omega_max=3.0, method="arclength"))
    assert fr.success and len(fr.folds) == 2
    for i in range(0, len(fr), 7):
        A = np.hypot(*fr.coefficients(i)[0, 1:3])
        assert np.min(abs(duffing_h1_amplitudes(fr.omega[i], **DUFFING) - A)) / A < 1e-6


def test_failure_returns_partial_branch_and_names_the_speed():
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    # one Newton iteration allowed per step: the corrector cannot converge, and the branch
    # creeps on by kink steps (converged to round-off) until the point cap, here 400 (the
    # default 20000 took 50-160 s to reach the same end)
    s = ContinuationSettings(omega_min=0.1, omega_max=3.0, max_iters=2, tol=1e-14, step=0.2, step_min=0.1,
                             max_points=400)
    fr = frequency_response(hb, s)
    assert not fr.success
    assert "rad/s" in fr.message and "rpm" in fr.message
    assert len(fr) >= 1  # what was computed is kept


def test_newton_levenberg_marquardt_on_singular_system():
    # G(y) = (y0^2, y1 - 1): singular Jacobian at the root y0 = 0
    def fun(y):
        return np.array([y[0] ** 2, y[1] - 1.0]), np.array([[2 * y[0], 0.0], [0.0, 1.0]])

    r = newton(fun, np.array([1.0, 0.0]), tol=1e-10, max_iters=100)
    assert r.success and abs(r.x[1] - 1.0) < 1e-9 and abs(r.x[0]) < 1e-4


def test_newton_without_broyden_takes_the_same_steps_with_residual_trials():
    """``fun_r`` with ``broyden=False`` (the corner step's candidate solves): the iterates of plain
    damped Newton to the bit, the line search's rejected trials by residuals instead of Jacobians."""
    def fun(y):  # atan overshoots from 1.5: the line search halves the first steps
        return (np.array([np.arctan(y[0]), y[1] ** 3 + y[1]]),
                np.array([[1.0 / (1.0 + y[0] ** 2), 0.0], [0.0, 3.0 * y[1] ** 2 + 1.0]]))

    calls = {"jacobian": 0, "residual": 0}

    def with_jacobian(y):
        calls["jacobian"] += 1
        return fun(y)

    def residual(y):
        calls["residual"] += 1
        return fun(y)[0]

    plain = newton(with_jacobian, np.array([1.5, 2.0]))
    n_plain = calls["jacobian"]
    calls.update(jacobian=0, residual=0)
    trials = newton(with_jacobian, np.array([1.5, 2.0]), fun_r=residual, broyden=False)
    assert plain.success and trials.success and trials.broyden_steps == 0
    assert trials.x.tobytes() == plain.x.tobytes() and trials.iterations == plain.iterations
    # a trial accepted after a halving gets its Jacobian then: fewer, not one fewer per residual
    assert calls["residual"] > 0 and calls["jacobian"] < n_plain
    assert trials.evaluations == calls["jacobian"]


def test_restart_is_backfilled_so_the_speed_range_is_covered(monkeypatch):
    """A corrector that fails at every step (and no corner step past it) makes the branch restart
    past the highest speed reached: the restarted branch is followed backwards below the gap
    (issue 18, item 5), and without the backfill the range between is not covered. (The real
    case this was written for, configs/2d_friction_thesis.toml leaving its branch at 31.81 rad/s,
    was a 158-degree stick/slip corner that the continuation now follows.)"""
    import dataclasses

    from wm_casadi.continuation import _Tracer

    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    cs = ContinuationSettings(omega_min=0.1, omega_max=1.2)
    _blocked_once(monkeypatch, 0.5)
    monkeypatch.setattr(_Tracer, "pass_corner", lambda self, *a, **k: False)
    fr = frequency_response(hb, cs)
    assert fr.success and len(fr.gaps) == 1
    g = fr.gaps[0]
    assert g.backfilled and g.omega_to > g.omega_from and "blocked corner" in g.reason
    new = fr.omega[fr.segment == 1]
    assert new[0] < g.omega_from and np.any(np.isclose(new, g.omega_to))
    # every residual is converged on the backfilled piece too, and on the closed-form curve
    assert np.all(fr.residual[fr.segment == 1] < 1e-8)
    for w, x in zip(fr.omega[fr.segment == 1], fr.x[fr.segment == 1]):
        A = float(np.hypot(*hb.coefficient_matrix(x)[0, 1:3]))
        assert np.min(np.abs(duffing_h1_amplitudes(w, **DUFFING) - A)) < 1e-6 * max(A, 1.0)

    _blocked_once(monkeypatch, 0.5)  # a fresh block for the second run
    off = frequency_response(hb, dataclasses.replace(cs, backfill=0))
    assert len(off.gaps) == 1 and not off.gaps[0].backfilled
    assert off.omega[off.segment == 1][0] == pytest.approx(off.gaps[0].omega_to)
    assert len(fr) > len(off)


def one_unknown_hb(residual, jacobian, x0=0.0):
    """A one-unknown stand-in for :class:`HarmonicBalance` with the given ``residual(x, omega, p)``
    and ``jacobian(x, omega, p) -> (R, dR/dx, dR/domega)``, starting from ``x0``."""
    from types import SimpleNamespace

    return SimpleNamespace(model=SimpleNamespace(param_values=np.zeros(0)), n_x=1, n_dof=1,
                           settings=SimpleNamespace(mean=False), zero=lambda: np.array([x0]),
                           jacobian=jacobian, residual_fast=residual)


def corner_hb(slope):
    """A one-unknown stand-in for :class:`HarmonicBalance` whose branch is x = 1 - |w - w_c| / slope
    (w = Omega / 3 rad/s, w_c = 2/3): a corner at 2 rad/s that turns the branch (in the scaled
    (x, w) plane the continuation steps in with ``omega_scale = 3``) by 180 - 2 atan(slope)
    degrees, 127 for slope 0.5. Continuous and piecewise linear, like a Jenkins residual at a
    stick/slip switch."""
    wc = 2.0 / 3.0

    def residual(x, omega, p):
        return np.array([x[0] - 1.0 + abs(omega / 3.0 - wc) / slope])

    def jacobian(x, omega, p):
        side = 1.0 if omega / 3.0 >= wc else -1.0
        return residual(x, omega, p), np.array([[1.0]]), np.array([side / (3.0 * slope)])

    return one_unknown_hb(residual, jacobian)


def test_tangent_just_past_a_sharp_corner_points_away_from_it():
    """A step that lands on the next piece just past a corner turning the branch by more than
    90 degrees: the secant from the last point runs mostly along the incoming piece, and the
    tangent oriented by it points back into the corner, off the branch (every later prediction
    then fails). The determinant orientation carries across the corner."""
    from wm_casadi.continuation import _Tracer

    hb = corner_hb(0.5)
    tr = _Tracer(hb, ContinuationSettings(omega_min=0.5, omega_max=3.5, omega_scale=3.0), None, None)
    corner = np.array([1.0, 2.0 / 3.0])
    t_in, t_out = np.array([2.0, 1.0]) / np.sqrt(5.0), np.array([-2.0, 1.0]) / np.sqrt(5.0)
    a, ds = 1e-5, 0.9e-5  # the plane t_in . (y - yk) = ds cuts the outgoing piece 1.7e-6 past the corner
    tr.y, tr.t, tr.ds = corner - a * t_in, t_in, ds
    b = (a - ds) / -float(t_in @ t_out)
    ok, rc, yn, tn, _ = tr.correct(corner + b * t_out)
    assert ok and np.allclose(yn, corner + b * t_out, atol=1e-12)
    assert float(tn @ t_out) > 0.999 and tn[-1] > 0
    # and the branch goes on from there
    tr.y, tr.t = yn, tn
    ok, rc, y2, t2, _ = tr.correct(yn + ds * tn)
    assert ok and float((y2 - yn) @ t_out) > 0


def test_branch_point_of_a_smooth_branch_is_passed_straight():
    """R = x (w - w_c): the branch x = 0 crosses the branch w = w_c at a branch point, where
    det [dR/dy; t] changes sign along x = 0. The tangent line does not turn there, so the
    determinant orientation (used only at corners) must not reverse the continuation."""
    wc = 0.7  # w = 0.7 (2.1 rad/s) falls between two steps: on a step det = 0 and there is no sign to test

    def residual(x, omega, p):
        return np.array([x[0] * (omega / 3.0 - wc)])

    def jacobian(x, omega, p):
        return residual(x, omega, p), np.array([[omega / 3.0 - wc]]), np.array([x[0] / 3.0])

    hb = one_unknown_hb(residual, jacobian)
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.5, omega_max=3.5, omega_scale=3.0))
    assert fr.success and not fr.gaps and not fr.folds and fr.reoriented == 0
    assert np.all(np.diff(fr.omega) > 0) and np.all(fr.x == 0.0)
    # a straight line is followed without a rejected step (a tangent reversed at the branch
    # point is rejected by max_angle, halved down and left by a kink step)
    assert fr.rejected_steps == 0 and fr.kinks == 0


def test_a_45_degree_corner_is_crossed_at_the_step_that_saw_it():
    """corner_hb(2.414) turns the branch by 45 degrees at 2 rad/s (not a fold). The turn does not
    shrink with the step, so halving down to 100 step_min approached the corner by halves of the
    distance left: 11 rejections, 19 points and 56 evaluations (the 8-mass Jenkins chain: 116
    rejections for 137 points). With ``cross_corners`` the second step that sees the same turn
    crosses it."""
    slope = 2.414
    hb = corner_hb(slope)
    off = frequency_response(hb, ContinuationSettings(omega_min=0.5, omega_max=3.5, omega_scale=3.0))
    assert off.success and off.crossed == 0 and off.rejected_steps >= 10 and off.kinks == 1  # the default
    fr = frequency_response(hb, ContinuationSettings(omega_min=0.5, omega_max=3.5, omega_scale=3.0,
                                                     cross_corners=True))
    assert fr.success and not fr.gaps, fr.message
    assert fr.crossed == 1 and fr.kinks == 0 and fr.rejected_steps <= 2 and fr.n_evaluations <= 20
    x, w = fr.x[:, 0], fr.omega / 3.0
    assert np.allclose(x, 1.0 - np.abs(w - 2.0 / 3.0) / slope, atol=1e-12, rtol=0)
    assert np.all(np.diff(w) > 0) and w[-1] == pytest.approx(3.5 / 3.0)


def test_cross_corners_must_be_a_boolean():
    from wm_casadi.config import ConfigError

    with pytest.raises(ConfigError, match="continuation.cross_corners = 'yes': must be true or false"):
        ContinuationSettings(cross_corners="yes")


def test_crossed_corner_refuses_curvature_another_sheet_and_another_start():
    """The rule of _Tracer.crossed_corner on hand-made geometry in three dimensions: a corner at the
    origin between the incoming direction t_in and the outgoing t_out (45 degrees apart)."""
    from wm_casadi.continuation import _Tracer

    tr = _Tracer(corner_hb(2.414), ContinuationSettings(omega_min=0.5, omega_max=3.5, omega_scale=3.0),
                 None, None)
    t_in = np.array([1.0, 0.0, 0.0])
    t_out = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    ds = 0.01
    yk = -0.3 * ds * t_in

    def on_out(dist):  # the point of the outgoing piece whose plane distance from yk is dist
        return t_out * (dist - 0.3 * ds) / float(t_out @ t_in)

    y0, yn = on_out(2 * ds), on_out(ds)
    tr.turned = (yk, 2 * ds, t_out, y0)
    assert tr.crossed_corner(yk, t_in, ds, yn, t_out)
    # the same step from another start
    tr.turned = (yk.copy(), 2 * ds, t_out, y0)
    assert not tr.crossed_corner(yk, t_in, ds, yn, t_out)
    # curvature: the longer step turned twice as far
    t_far = np.array([0.0, 1.0, 0.0])
    tr.turned = (yk, 2 * ds, t_far, y0)
    assert not tr.crossed_corner(yk, t_in, ds, yn, t_out)
    # another sheet: both points on a line parallel to the outgoing piece, 0.2 ds off it
    off = np.array([0.0, 0.0, 0.2 * ds])
    tr.turned = (yk, 2 * ds, t_out, y0 + off)
    assert not tr.crossed_corner(yk, t_in, ds, yn + off, t_out)
    # a turn past 90 degrees is left to the orientation rules
    t_back = np.array([-1.0, 1.0, 0.0]) / np.sqrt(2.0)
    tr.turned = (yk, 2 * ds, t_back, y0)
    assert not tr.crossed_corner(yk, t_in, ds, yn, t_back)


def z_hb(s=10.0, x1=0.0, x2=0.02, w1=0.7):
    """A one-unknown stand-in for :class:`HarmonicBalance` whose branch is Omega / 3 = g(x), g
    continuous and piecewise linear with slopes +s, -s, +s (corners at x1 and x2): in the scaled
    plane (``omega_scale = 3``) two corners that are also folds, each turning the branch by
    180 - 2 atan(1 / s) degrees (168.6 for s = 10). Returns (hb, g)."""
    def g(x):
        return w1 + s * min(x - x1, 0.0) - s * min(max(x - x1, 0.0), x2 - x1) + s * max(x - x2, 0.0)

    def dg(x):
        return s if x < x1 else (-s if x < x2 else s)

    def residual(x, omega, p):
        return np.array([omega / 3.0 - g(x[0])])

    def jacobian(x, omega, p):
        return residual(x, omega, p), np.array([[-dg(x[0])]]), np.array([1.0 / 3.0])

    return one_unknown_hb(residual, jacobian, x0=-0.05), g


def test_a_corner_that_turns_the_branch_back_by_more_than_150_degrees_is_followed():
    """At each corner of z_hb the plane ahead misses the outgoing piece and a fixed-speed step
    beyond the corner finds nothing near; the one-sided null direction that leaves the corner is
    told from the incoming one by the orientation det [dR/dy; t], not by its angle (measured on
    the 3D drum with gravity, H = 5, N = 256: a 158-degree corner at 14.5029 rad/s, where the
    angle test left a gap to 16.36 rad/s)."""
    hb, g = z_hb()
    fr = frequency_response(hb, ContinuationSettings(omega_min=1.5, omega_max=2.4, omega_scale=3.0),
                            x0=np.array([-0.05]))
    assert fr.success and not fr.gaps, fr.message
    x = fr.x[:, 0]
    assert x[0] < 0.0 and x[-1] > 0.02 and np.all(np.diff(x) > 0)  # along the Z, never back
    assert np.any((x > 1e-3) & (x < 0.02 - 1e-3))  # the middle piece, traversed with Omega falling
    assert np.allclose(fr.omega / 3.0, [g(v) for v in x], atol=1e-9)
    assert len(fr.folds) == 2 and fr.kinks == 2


def test_the_sphere_root_on_a_piece_turned_back_past_154_degrees_is_kept(monkeypatch):
    """The sphere corrector's root at cos < -0.9 to the incoming tangent is either the branch we
    came along or a piece that a corner turned back: the orientation tells which."""
    from wm_casadi import continuation
    from wm_casadi.continuation import _Tracer

    hb, g = z_hb()
    monkeypatch.setattr(continuation, "_kink_step", lambda *a: None)  # the sphere alone answers
    tr = _Tracer(hb, ContinuationSettings(omega_min=1.5, omega_max=2.4, omega_scale=3.0), None, None)
    corner = np.array([0.0, 0.7])
    t_in, t_out = np.array([1.0, 10.0]) / np.sqrt(101.0), np.array([1.0, -10.0]) / np.sqrt(101.0)
    a, ds = 1e-6, 5e-5  # ds < 100 step_min: a sharp turn is taken for a kink
    yk = corner - a * t_in
    tr.y, tr.t, tr.ds = yk, t_in, ds
    b = float(np.roots([1.0, 2.0 * a * float(t_in @ t_out), a * a - ds * ds]).max())  # |yk - (corner + b t_out)| = ds
    y_out = corner + b * t_out
    ok, rc, yn, tn, _ = tr.correct(y_out)
    assert ok and np.allclose(yn, y_out, atol=1e-12) and float(tn @ t_out) > 0.999
    # from a start on the incoming piece the sphere's root there is refused
    ok_back, *_ = tr.correct(yk - ds * t_in)
    assert not ok_back


def _blocked_once(monkeypatch, w_block):
    """Make the corrector fail at every step from the first branch point past ``w_block`` (scaled
    speed), as it does at a corner of a Jenkins residual that it cannot step over (measured: the 3D
    drum with gravity at 5.69 and 10.26 rad/s). Returns the marked point's holder."""
    from wm_casadi.continuation import _Tracer

    mark = {}
    correct = _Tracer.correct

    def blocked(self, yp):
        if "y" not in mark and self.y[-1] > w_block:
            mark["y"] = self.y
        if mark.get("y") is self.y:
            return False, SimpleNamespace(success=False, message="blocked corner"), None, None, None
        return correct(self, yp)

    from types import SimpleNamespace

    monkeypatch.setattr(_Tracer, "correct", blocked)
    return mark


def test_a_corner_the_corrector_cannot_pass_is_passed_by_a_fixed_speed_step(monkeypatch):
    """Before, the step halved to step_min and the branch restarted past the corner (a gap)."""
    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    cs = ContinuationSettings(omega_min=0.1, omega_max=1.2)
    mark = _blocked_once(monkeypatch, 0.5)
    fr = frequency_response(hb, cs)
    assert "y" in mark and fr.success and not fr.gaps and fr.corners == 1, fr.message
    w_k = mark["y"][-1] * (cs.omega_max - cs.omega_min)  # the speed scale when omega_scale = 0
    i = int(np.flatnonzero(np.isclose(fr.omega, w_k, rtol=1e-12, atol=0))[0])
    assert fr.omega[i + 1] == pytest.approx(w_k * (1 + 1e-5), rel=1e-12)  # the fixed-speed step
    # every point, the corner's neighbours included, is on the closed-form curve
    for w, x in zip(fr.omega, fr.x):
        A = float(np.hypot(*hb.coefficient_matrix(x)[0, 1:3]))
        assert np.min(np.abs(duffing_h1_amplitudes(w, **DUFFING) - A)) < 1e-6 * max(A, 1.0)


def test_a_fixed_speed_step_onto_another_sheet_is_not_taken(monkeypatch):
    """The point beyond the corner must lie on a curve through the last one (its distance scales
    with the speed step): a solution at a finite distance is another sheet, and the branch restarts
    as before, with a gap."""
    from wm_casadi.continuation import NewtonResult, _Tracer

    _, model = build_model("oscillator", DUFFING)
    hb = HarmonicBalance(model, HBSettings(harmonics=1, points=16))
    cs = ContinuationSettings(omega_min=0.1, omega_max=1.2)
    mark = _blocked_once(monkeypatch, 0.5)
    fixed = _Tracer.fixed

    def far_sheet(self, x_guess, w):
        r = fixed(self, x_guess, w)
        if "y" in mark and abs(w / mark["y"][-1] - 1) < 1e-3:  # the corner step's speeds only
            return NewtonResult(r.x + 0.3, r.success, r.message, r.iterations, r.residual, r.lm_steps)
        return r

    monkeypatch.setattr(_Tracer, "fixed", far_sheet)
    fr = frequency_response(hb, cs)
    assert fr.corners == 0 and len(fr.gaps) == 1 and "blocked corner" in fr.gaps[0].reason


def test_shipped_3d_drum_with_gravity_at_h3_has_no_gap():
    """configs/3d_friction.toml with gravity at H = 3 (located transitions): no gap and the 30 folds
    that N = 512 confirms (BENCHMARKS.md, issue 17). Asking the orientation before the angle rule at
    a corner where more than two pieces meet closed this branch on itself near 5.28 rad/s (two gaps,
    23 folds)."""
    from pathlib import Path

    from wm_casadi.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "3d_friction.toml",
                      ["model.gravity=true", "hb.harmonics=3"])
    _, model = cfg.build()
    fr = frequency_response(HarmonicBalance(model, cfg.hb), cfg.continuation)
    assert fr.success and not fr.gaps, fr.message
    assert len(fr.folds) == 30


def test_broyden_solves_from_one_lu_equal_solves_of_the_updated_matrix():
    """_InverseUpdates (Sherman-Morrison on one LU) against np.linalg.solve of the explicitly
    Broyden-updated matrix, and its transposed solves, after up to 8 updates."""
    from wm_casadi.continuation import _InverseUpdates

    rng = np.random.default_rng(3)
    n = 60
    A = rng.standard_normal((n, n)) + 8.0 * np.eye(n)
    inv = _InverseUpdates(A)
    assert inv.ok
    for _ in range(8):
        s, y = rng.standard_normal(n), rng.standard_normal(n)
        inv.update(s, y)
        A = A + np.outer(y - A @ s, s) / (s @ s)
        v = rng.standard_normal(n)
        assert np.allclose(inv.solve(v), np.linalg.solve(A, v), rtol=1e-9, atol=1e-12)
        assert np.allclose(inv.solve_t(v), np.linalg.solve(A.T, v), rtol=1e-9, atol=1e-12)
    assert inv.ok


def test_oriented_tangent_gives_the_null_vector_and_the_sign_of_its_determinant():
    """oriented_tangent: dR/dy t = 0, |t| = 1, t . t_ref > 0, and the sign of det [dR/dy; t] equal
    to numpy's slogdet of that matrix, for both orientations of the reference."""
    from wm_casadi.continuation import oriented_tangent

    rng = np.random.default_rng(4)
    for n in (3, 20, 57):
        J = rng.standard_normal((n, n + 1))
        for t_ref in (rng.standard_normal(n + 1), -rng.standard_normal(n + 1)):
            t, o = oriented_tangent(J, t_ref)
            assert np.linalg.norm(J @ t) < 1e-10 and abs(np.linalg.norm(t) - 1.0) < 1e-12
            assert t @ t_ref > 0
            assert o == np.linalg.slogdet(np.vstack([J, t[None, :]]))[0]
