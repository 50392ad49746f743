"""Locating a jump of the verified max between designs, and its cut (wm_casadi.design.edges)."""
from pathlib import Path

import numpy as np
import pytest

from wm_casadi.design import DesignProblem, load_design_config
from wm_casadi.design.edges import SEARCH_REACH, locate_edge, locate_jump, merged


class _V:
    def __init__(self, F, rpm):
        self.max_total_force_N, self.max_total_force_rpm = F, rpm
        self.complete, self.feasible, self.gap_near_max = True, True, False


class _Problem:
    """A verified max that jumps across a plane: on the plane's far side a tongue peak is the max."""

    free = ["a", "b", "c"]

    def __init__(self, normal, point, jump=80.0):
        self.n = np.asarray(normal, float) / np.linalg.norm(normal)
        self.c = np.asarray(point, float)
        self.jump = jump
        self.calls = 0

    def from_u(self, u):
        return dict(zip(self.free, np.asarray(u, float)))

    def verify(self, design, limits=None):
        self.calls += 1
        u = np.array([design[k] for k in self.free])
        smooth = 300.0 + 20.0 * u[0] + 10.0 * u[1] ** 2 - 5.0 * u[2]
        if self.n @ (u - self.c) >= 0:
            return _V(smooth, 180.0)  # broad peak
        return _V(smooth + self.jump, 156.0)  # the tongue, attached


def _plane_distance(pb, u):
    return abs(pb.n @ (np.asarray(u) - pb.c))


def test_a_planar_jump_is_located_with_its_normal():
    pb = _Problem([0.6, 0.8, 0.3], [0.5, 0.5, 0.5])
    u_a, u_b = np.array([0.7, 0.7, 0.55]), np.array([0.35, 0.3, 0.45])
    v_a, v_b = pb.verify(pb.from_u(u_a)), pb.verify(pb.from_u(u_b))
    edge, better = locate_edge(pb, {}, u_a, v_a, u_b, v_b, tol=1e-5, offset=0.05)
    assert edge is not None
    # the kept-side end lies on the plane to the bracket width and on the kept side
    assert _plane_distance(pb, edge.u) <= 1e-5
    assert edge.margin(u_a) > 0 and edge.margin(u_b) < 0
    # three edge points span the plane: its normal, pointing into the kept side
    assert len(edge.points) == 3
    assert np.allclose(edge.normal, pb.n, atol=1e-3)
    assert edge.crossed_N > edge.kept_N + 70
    # the kept end is nearer the edge than the start, and the smooth max falls that way
    assert better is edge.verification and better.max_total_force_N < v_a.max_total_force_N  # nearer the edge


def test_a_shift_that_leaves_the_box_is_taken_the_other_way():
    # the edge point at a = 0 (a lower bound): the sideways search must shift inward
    pb = _Problem([0.0, 1.0, 0.2], [0.0, 0.5, 0.5])
    u_a, u_b = np.array([0.0, 0.8, 0.5]), np.array([0.0, 0.2, 0.5])
    edge, _ = locate_edge(pb, {}, u_a, pb.verify(pb.from_u(u_a)), u_b, pb.verify(pb.from_u(u_b)), tol=1e-5,
                          offset=0.05)
    assert edge is not None and len(edge.points) == 3
    assert all(p.min() >= 0.0 and p.max() <= 1.0 for p in edge.points)
    assert np.allclose(edge.normal, pb.n, atol=1e-3)


def test_an_edge_whose_sideways_searches_fail_takes_its_tangents_from_earlier_points_of_its_jump():
    """A step that grazes the edge (IPOPT sliding along an earlier cut past where it fits) finds no
    edge point sideways: its own cut would be normal to the step, nearly across the edge. The
    earlier edge's points of the same jump give the missing tangents, so the cut is the plane's."""
    pb = _Problem([0.0, 1.0, 0.3], [0.5, 0.5, 0.5])
    u_a, u_b = np.array([0.3, 0.8, 0.5]), np.array([0.3, 0.2, 0.5])
    first, _ = locate_edge(pb, {}, u_a, pb.verify(pb.from_u(u_a)), u_b, pb.verify(pb.from_u(u_b)), tol=1e-5,
                           offset=0.05)
    assert first.tangents_found == 2
    along = np.cross(pb.n, [0.0, 0.0, 1.0])
    along /= np.linalg.norm(along)
    ua2 = first.u + 0.1 * along + 0.002 * pb.n
    ub2 = ua2 + 0.3 * along - 0.02 * pb.n

    class _Blind(_Problem):
        def verify(self, design, limits=None):
            v = super().verify(design, limits)
            u = np.array([design[k] for k in self.free])
            off = (u - ua2) - ((u - ua2) @ (ub2 - ua2)) / ((ub2 - ua2) @ (ub2 - ua2)) * (ub2 - ua2)
            v.complete = bool(np.linalg.norm(off) < 1e-3)  # only along the step itself
            return v

    blind = _Blind(pb.n, pb.c)
    second, _ = locate_edge(blind, {}, ua2, blind.verify(blind.from_u(ua2)), ub2, blind.verify(blind.from_u(ub2)),
                            tol=1e-5, offset=0.05)
    assert second is not None and second.tangents_found == 0 and _plane_distance(pb, second.u) <= 1e-5
    assert abs(second.normal @ pb.n) < 0.2  # the step's own plane: nearly across the edge
    fixed = merged(second, [first], 1e-5)
    assert np.allclose(fixed.normal, pb.n, atol=1e-3)
    assert len(fixed.points) == 3 and fixed.margin(ua2) > 0 and fixed.margin(ub2) < 0
    # located with the earlier edge at hand, the same (the projection of the trial is blind here)
    again, _ = locate_edge(blind, {}, ua2, blind.verify(blind.from_u(ua2)), ub2, blind.verify(blind.from_u(ub2)),
                           tol=1e-5, offset=0.05, earlier=[first])
    assert np.allclose(again.normal, pb.n, atol=1e-3)

    class _Projectable(_Blind):
        def verify(self, design, limits=None):
            v = super().verify(design, limits)
            u = np.array([design[k] for k in self.free])
            r = (u - ub2) - ((u - ub2) @ pb.n) * pb.n
            v.complete = v.complete or bool(np.linalg.norm(r) < 1e-3)  # and along the normal through the trial
            return v

    proj = _Projectable(pb.n, pb.c)
    third, better = locate_edge(proj, {}, ua2, proj.verify(proj.from_u(ua2)), ub2, proj.verify(proj.from_u(ub2)),
                                tol=1e-5, offset=0.05, earlier=[first])
    # the trial projected back onto the edge: a second point of it near where the step went
    p = third.points[1]
    assert _plane_distance(pb, p) <= 1e-5 and np.linalg.norm(p - (ub2 - ((ub2 - pb.c) @ pb.n) * pb.n)) < 1e-4
    assert np.allclose(third.normal, pb.n, atol=1e-3)
    # the smooth max grows with a (20 N per box): the projected design is worse, the kept end stays the candidate
    assert better is third.verification and p[0] > third.u[0]
    # an edge of another jump (another peak across) lends no points
    other = _Problem(pb.n, pb.c)
    other_first, _ = locate_edge(other, {}, u_a, other.verify(other.from_u(u_a)), u_b,
                                 other.verify(other.from_u(u_b)), tol=1e-5, offset=0.05)
    other_first.crossed_rpm = 120.0
    assert merged(second, [other_first], 1e-5) is second


def test_a_jump_down_gives_the_better_design_and_no_cut():
    pb = _Problem([1.0, 0.0, 0.0], [0.5, 0.5, 0.5], jump=-80.0)
    # starting on the tongue side (here lower... no: jump < 0 makes the far side the lower one)
    u_a, u_b = np.array([0.8, 0.5, 0.5]), np.array([0.2, 0.5, 0.5])
    v_a = pb.verify(pb.from_u(u_a))
    edge, better = locate_edge(pb, {}, u_a, v_a, u_b, pb.verify(pb.from_u(u_b)), tol=1e-4)
    assert edge is None
    assert better is not None and better.max_total_force_N < v_a.max_total_force_N - 70


def test_a_continuous_max_is_no_jump():
    pb = _Problem([1.0, 0.0, 0.0], [0.5, 0.5, 0.5], jump=0.0)
    u_a, u_b = np.array([0.5001, 0.5, 0.5]), np.array([0.4999, 0.5, 0.5])
    found, count = locate_jump(pb, {}, u_a, pb.verify(pb.from_u(u_a)), u_b, pb.verify(pb.from_u(u_b)),
                               tol=1e-6, jump_rel=0.02)
    assert found is None and count > 0


@pytest.mark.parametrize("tol", [1e-3, 1e-5])
def test_the_bracket_costs_one_verification_per_halving(tol):
    pb = _Problem([1.0, 0.0, 0.0], [0.5, 0.5, 0.5])
    u_a, u_b = np.array([0.9, 0.5, 0.5]), np.array([0.1, 0.5, 0.5])
    found, count = locate_jump(pb, {}, u_a, pb.verify(pb.from_u(u_a)), u_b, pb.verify(pb.from_u(u_b)),
                               tol=tol, jump_rel=0.02)
    assert found is not None
    assert count == int(np.ceil(np.log2(0.8 / tol)))
    assert np.max(np.abs(found[2] - found[0])) <= tol


ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_detaching_tongue_of_the_2d_gravity_drum_is_bracketed_between_the_scanned_designs():
    """opt_2d_friction_gravity at H = 3, N = 128 (located), k 6000, kd 200 000: the verified max is
    407.7 N at muN 123 (a stick/slip tongue at 16.36 rad/s) and 375.0 N at muN 124 (the broad peak
    at 18.7 rad/s: the tongue has detached). The bracket must lie between them, its crossed side on
    the tongue, and its kept side on the broad peak's smooth curve through the verified values at
    muN 124 and 126 (independent full continuations)."""
    prob = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction_gravity.toml",
                                            ["hb.points=128", "hb.jenkins='located'"]))

    def at(mu):
        d = {"k": 6000.0, "muN": mu, "kd": 200000.0}
        return prob.to_u(d), prob.verify(d)

    (u124, v124), (u123, v123), (_, v126) = at(124.0), at(123.0), at(126.0)
    assert v123.max_total_force_N > 400 and v124.max_total_force_N < 380
    found, _ = locate_jump(prob, {}, u124, v124, u123, v123, tol=2.5e-4, jump_rel=0.02)
    assert found is not None
    ua, va, ub, vb = found
    mu_a, mu_b = prob.from_u(ua)["muN"], prob.from_u(ub)["muN"]
    assert 123.0 < mu_b < mu_a < 124.0 and mu_a - mu_b <= 2.5e-4 * (300.0 - 10.0) * 1.0001
    assert vb.max_total_force_N > 400 and abs(vb.max_total_force_rpm - v123.max_total_force_rpm) < 2.0
    slope = (v126.max_total_force_N - v124.max_total_force_N) / 2.0
    assert va.max_total_force_N == pytest.approx(v124.max_total_force_N + slope * (mu_a - 124.0), abs=0.5)


def test_a_gap_that_skipped_the_neck_of_a_tongue_is_bridged_and_the_tongue_verified(monkeypatch):
    """opt_2d_friction_gravity, k 6000, muN 123.615, kd 200 000: the continuation stalls at the
    narrow neck of the tongue and restarts past it (16.117 -> 16.246 rad/s, ends 304 / 307 N),
    which hid the tongue (a false optimum of 374.5 N, BENCHMARKS.md). The branch after the restart,
    followed backwards, meets the branch before the gap; the verified max is the tongue's, between
    the gap-free verifications of muN 123.6 and 123.65 (independent full continuations)."""
    from wm_casadi.continuation import bridge_gap

    prob = DesignProblem(load_design_config(ROOT / "configs" / "opt_2d_friction_gravity.toml",
                                            ["hb.points=128", "hb.jenkins='located'"]))
    v = prob.verify({"k": 6000.0, "muN": 123.615, "kd": 200000.0})
    v_lo, v_hi = (prob.verify({"k": 6000.0, "muN": mu, "kd": 200000.0}) for mu in (123.6, 123.65))
    assert [len(w.response.gaps) for w in (v_lo, v_hi)] == [0, 0]
    gaps = v.response.gaps
    assert len(gaps) == 1 and 16.0 < gaps[0].omega_from < gaps[0].omega_to < 16.3
    b = bridge_gap(v.response, gaps[0])
    assert b is not None and b.omega.min() < gaps[0].omega_from
    assert np.allclose(b.x[0], v.response.x[gaps[0].index - 1]) and np.allclose(b.x[-1], v.response.x[gaps[0].index])
    spent = []
    assert bridge_gap(v.response, gaps[0], max_points=len(b) // 2, spent=spent) is None  # not met that soon
    assert len(spent) == 1 and spent[0] > len(b) // 2  # a failed bridge has evaluated too: counted
    assert not v.gap_near_max and "bridged" in v.message
    assert v.max_total_force_N > 400.0
    mid = v_lo.max_total_force_N + (v_hi.max_total_force_N - v_lo.max_total_force_N) * 0.3
    assert v.max_total_force_N == pytest.approx(mid, rel=1e-3)
    assert abs(v.max_total_force_rpm - v_lo.max_total_force_rpm) < 1.0
    # a gap that cannot be bridged leaves the max a lower bound: the tongue is missed
    monkeypatch.setattr("wm_casadi.design.verification.bridge_gap", lambda fr, gap, spent=None: None)
    # (a new problem: the first one's memo would answer with the bridged verification)
    w = DesignProblem(prob.config, prob.settings).verify({"k": 6000.0, "muN": 123.615, "kd": 200000.0})
    assert w.gap_near_max and w.max_total_force_N < 380.0


def test_a_gap_next_to_the_max_makes_the_max_a_lower_bound():
    """A branch whose continuation skipped a stretch next to its max (the narrow neck of a tongue
    about to detach) does not verify its max; a gap far below the max does not matter."""
    from types import SimpleNamespace

    from wm_casadi.design.verification import GAP_REL, _gap_near

    om = np.linspace(10.0, 20.0, 11)
    F = np.array([100, 150, 180, 300, 370, 380, 375, 300, 200, 150, 100], float)
    tab = {"omega": om, "F_total": F}
    fr = SimpleNamespace(omega=om)
    near, far = SimpleNamespace(omega_from=14.0, omega_to=15.0), SimpleNamespace(omega_from=11.0, omega_to=12.0)
    assert _gap_near(fr, tab, near, float(F.max()))
    assert not _gap_near(fr, tab, far, float(F.max()))
    assert 180.0 < (1 - GAP_REL) * 380.0 < 300.0  # the far gap's ends (150, 180 N) are below the threshold
    # such a design is never a kept end of a jump's bracket
    from wm_casadi.design.edges import _kept

    a, b = _V(380.0, 180.0), _V(405.0, 156.0)
    v = _V(379.0, 180.0)
    assert _kept(v, a, b)
    v.gap_near_max = True
    assert not _kept(v, a, b)


def test_a_design_verified_without_gap_beats_one_whose_max_may_hide_in_a_gap():
    from wm_casadi.design.verification import _better

    clean, low_gapped = _V(380.0, 180.0), _V(374.5, 180.0)
    clean.gap_near_max, low_gapped.gap_near_max = False, True
    assert _better(clean, low_gapped) and not _better(low_gapped, clean)
    other = _V(379.0, 180.0)
    other.gap_near_max = False
    assert _better(other, clean) and not _better(other, clean, rel=0.01)


def test_a_jump_into_designs_whose_max_may_hide_in_a_gap_is_bracketed():
    """Beyond the plane the verification has a gap next to its max and reports a lower bound that
    is *below* the kept side's (the hidden tongue): the bracket must still end at the plane."""

    class _Gapped(_Problem):
        def verify(self, design, limits=None):
            v = super().verify(design, limits)
            if v.max_total_force_rpm == 156.0:
                v = _V(v.max_total_force_N - 120.0, 179.0)  # the broad peak's value, the tongue skipped
                v.gap_near_max = True
            return v

    pb = _Gapped([1.0, 0.0, 0.0], [0.5, 0.5, 0.5])
    u_a, u_b = np.array([0.9, 0.5, 0.5]), np.array([0.1, 0.5, 0.5])
    edge, _ = locate_edge(pb, {}, u_a, pb.verify(pb.from_u(u_a)), u_b, pb.verify(pb.from_u(u_b)), tol=1e-5)
    assert edge is not None
    assert _plane_distance(pb, edge.u) <= 1e-5
    assert np.allclose(edge.normal, pb.n, atol=1e-3)


def test_sideways_searches_stay_near_the_edge():
    """A step that crosses the edge at a shallow angle: the line shifted sideways into the kept side
    meets the edge only 0.6 of the box further on. That point would give a secant across the box, not
    the local tangent, and designs that far away are the expensive ones to verify: the search stops
    at SEARCH_REACH (measured on the 2D drum with gravity: 17 300 of 178 500 evaluations on two
    designs 0.6 and 1.3 of the box away whose search found nothing). The tangent it would have given
    is then missing, and the cut is the step's plane until an earlier edge of the same jump lends it."""

    class _Recording(_Problem):
        def verify(self, design, limits=None):
            self.seen.append(np.array([design[k] for k in self.free]))
            return super().verify(design, limits)

    pb = _Recording([1.0, 0.0, 0.0], [0.5, 0.5, 0.5])
    pb.seen = []
    u_a, u_b = np.array([0.51, 0.0, 0.5]), np.array([0.49, 0.6, 0.5])
    offset = 0.02
    edge, _ = locate_edge(pb, {}, u_a, pb.verify(pb.from_u(u_a)), u_b, pb.verify(pb.from_u(u_b)), tol=1e-5,
                          offset=offset)
    assert edge is not None and _plane_distance(pb, edge.u) <= 1e-5
    far = max(float(np.max(np.abs(u - edge.u))) for u in pb.seen[2:])
    assert far <= SEARCH_REACH + offset + 1e-9
    # the other shift (across the step, in the plane) finds the edge at once: one tangent of two
    assert edge.tangents_found == 1
    assert abs(edge.normal @ edge.direction) > 0.99
