"""Jenkins element: return-map march against closed-form and event-based exact references."""
import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from wm_casadi.hb import quadrature
from wm_casadi.jenkins import (JenkinsDamper, jenkins_clip_function, jenkins_energy_per_cycle,
                               jenkins_first_harmonic, jenkins_force, jenkins_march_function, march)


# ------------------------------------------------------------------ exact reference
def _first_up_crossing(g, a, b, n=4000):
    """First tau in (a, b] where g goes from negative to >= 0 (refined by brentq), else None."""
    tt = np.linspace(a, b, n + 1)
    gg = np.array([g(t) for t in tt])
    idx = np.nonzero((gg[:-1] < 0) & (gg[1:] >= 0))[0]
    if not idx.size:
        return None
    i = idx[0]
    return brentq(g, tt[i], tt[i + 1], xtol=1e-15, rtol=1e-15)


class ExactJenkins:
    """Exact periodic Jenkins force for a smooth 2 pi-periodic elongation s(tau).

    Independent of the return map: the period is split at the transition angles.
    If max s - min s <= 2 muN/kd the element never slips and f = kd (s - mean s).
    Otherwise, at the global maximum of s the force is +muN (the slider can only
    have been pushed up to s_max - muN/kd, and it cannot be above that), so the
    cycle starts there in stick with f = muN + kd (s - s_max) and proceeds:

    * stick from (s0, f0 = sigma muN): f = f0 + kd (s - s0). It ends when
      s = s0 - 2 sigma muN/kd (f reaches -sigma muN: slip in -sigma), or when s
      passes s0 again in direction sigma (f back at sigma muN: slip in sigma).
    * slip in sigma: f = sigma muN until sigma s' turns negative (an extremum of
      s), where it sticks with s0 = s(tau), f0 = sigma muN.
    """

    def __init__(self, s, ds, kd, muN):
        self.s, self.ds, self.kd, self.muN = s, ds, kd, muN
        r = muN / kd
        tt = np.linspace(0.0, 2 * np.pi, 4001)
        ss = s(tt)
        i = int(np.argmax(ss))
        a, b = tt[max(i - 1, 0)], tt[min(i + 1, len(tt) - 1)]
        t_max = brentq(ds, a, b, xtol=1e-15) if ds(a) > 0 > ds(b) else tt[i]
        s_max = s(t_max)
        self.segments = []  # (tau_a, tau_b, kind, sigma, s0)
        if s_max - ss.min() <= 2 * r:
            mean = quad(s, 0, 2 * np.pi, epsabs=1e-14, limit=200)[0] / (2 * np.pi)
            self.t0 = 0.0
            self.segments.append((0.0, 2 * np.pi, "stuck-mean", 0, mean))
            self.transitions = []
            return
        self.t0 = t_max
        end = t_max + 2 * np.pi
        t, kind, sig, s0 = t_max, "stick", 1, s_max
        self.transitions = []
        while t < end - 1e-12:
            if kind == "stick":
                g_opp = lambda u, s0=s0, sig=sig: -sig * (s(u) - (s0 - 2 * sig * r))
                g_same = lambda u, s0=s0, sig=sig: sig * (s(u) - s0)
                cand = [(_first_up_crossing(g_opp, t + 1e-7, end), -sig),
                        (_first_up_crossing(g_same, t + 1e-7, end), sig)]
                cand = [c for c in cand if c[0] is not None]
                if not cand:
                    self.segments.append((t, end, "stick", sig, s0))
                    break
                tn, new_sig = min(cand)
                self.segments.append((t, tn, "stick", sig, s0))
                self.transitions.append((tn % (2 * np.pi), "slip+" if new_sig > 0 else "slip-"))
                t, kind, sig = tn, "slip", new_sig
            else:
                tn = _first_up_crossing(lambda u, sig=sig: -sig * ds(u), t + 1e-7, end)
                if tn is None:
                    self.segments.append((t, end, "slip", sig, None))
                    break
                self.segments.append((t, tn, "slip", sig, None))
                self.transitions.append((tn % (2 * np.pi), "stick"))
                t, kind, s0 = tn, "stick", s(tn)

    def _piece(self, seg, u):
        a, b, kind, sig, s0 = seg
        if kind == "stuck-mean":
            return self.kd * (self.s(u) - s0)
        if kind == "slip":
            return sig * self.muN + 0.0 * u
        return sig * self.muN + self.kd * (self.s(u) - s0)

    def force(self, tau):
        tau = np.atleast_1d(np.asarray(tau, float))
        u = self.t0 + np.mod(tau - self.t0, 2 * np.pi)
        out = np.empty_like(u)
        for seg in self.segments:
            m = (u >= seg[0]) & (u <= seg[1])
            out[m] = self._piece(seg, u[m])
        return out

    def harmonics(self, H):
        """[a0, b1, a1, ..., bH, aH]: mean, sine and cosine coefficients (HB layout)."""
        out = np.zeros(2 * H + 1)
        for seg in self.segments:
            a, b = seg[0], seg[1]
            f = lambda u, seg=seg: float(self._piece(seg, np.array([u]))[0])
            out[0] += quad(f, a, b, epsabs=1e-11, epsrel=1e-11, limit=200)[0] / (2 * np.pi)
            for h in range(1, H + 1):
                out[2 * h - 1] += quad(lambda u: f(u) * np.sin(h * u), a, b, epsabs=1e-11,
                                       epsrel=1e-11, limit=200)[0] / np.pi
                out[2 * h] += quad(lambda u: f(u) * np.cos(h * u), a, b, epsabs=1e-11,
                                   epsrel=1e-11, limit=200)[0] / np.pi
        return out


def sampled_harmonics(f, tau, w, H):
    """Galerkin projection of samples with quadrature weights (HB layout)."""
    out = np.zeros(2 * H + 1)
    out[0] = np.dot(w, f) / (2 * np.pi)
    for h in range(1, H + 1):
        out[2 * h - 1] = np.dot(w, f * np.sin(h * tau)) / np.pi
        out[2 * h] = np.dot(w, f * np.cos(h * tau)) / np.pi
    return out


def s231(t):
    return 0.1 * np.sin(t) + 0.2 * np.cos(t) + 0.3 * np.sin(2 * t) + 0.4 * np.cos(2 * t)


def ds231(t):
    return 0.1 * np.cos(t) - 0.2 * np.sin(t) + 0.6 * np.cos(2 * t) - 0.8 * np.sin(2 * t)


KD231, MU231 = 500.0, 100.0


@pytest.fixture(scope="module")
def exact231():
    return ExactJenkins(s231, ds231, KD231, MU231)


# ------------------------------------------------------------------ single harmonic
@pytest.mark.parametrize("A,kd,muN", [(1.0, 10.0, 2.0), (0.05, 4000.0, 100.0),
                                      (0.3, 500.0, 100.0), (2.0, 1.0, 0.1)])
def test_single_harmonic_formulas_against_march(A, kd, muN):
    n = 8192
    tau, w = quadrature(n, "uniform")
    f = jenkins_force(A * np.cos(tau), kd, muN)
    c = sampled_harmonics(f, tau, w, 1)
    a1, b1 = jenkins_first_harmonic(A, kd, muN)
    # the march on n points misses the extremum of s by <= A (2 pi/n)^2 / 8
    tol = 4 * kd * A * (2 * np.pi / n) ** 2 + 1e-12
    assert abs(c[2] - a1) < tol
    assert abs(c[1] - b1) < tol
    assert abs(c[0]) < tol
    # energy per cycle: closed form, -pi A b1, and the loop integral of f ds
    E = jenkins_energy_per_cycle(A, kd, muN)
    assert E == pytest.approx(4 * muN * (A - muN / kd), rel=1e-14)
    assert E == pytest.approx(-np.pi * A * b1, rel=1e-12)
    loop = np.dot(w, f * (-A * np.sin(tau)))
    assert loop == pytest.approx(E, rel=0, abs=2 * np.pi * tol * A + 1e-12)
    # and the independent event-based reference
    ex = ExactJenkins(lambda t: A * np.cos(t), lambda t: -A * np.sin(t), kd, muN)
    h = ex.harmonics(1)
    assert h[2] == pytest.approx(a1, rel=1e-9, abs=1e-12)
    assert h[1] == pytest.approx(b1, rel=1e-9, abs=1e-12)


def test_fully_stuck_element_is_a_spring_about_the_mean():
    kd, muN, A, off = 1000.0, 100.0, 0.05, 0.37  # A < muN/kd = 0.1
    tau, w = quadrature(256, "uniform")
    s = off + A * np.cos(tau) + 0.3 * A * np.sin(2 * tau)
    assert s.max() - s.min() < 2 * muN / kd
    f = jenkins_force(s, kd, muN)
    np.testing.assert_allclose(f, kd * (s - s.mean()), rtol=0, atol=1e-10)
    a1, b1 = jenkins_first_harmonic(A, kd, muN)
    assert (a1, b1) == (kd * A, 0.0)
    assert jenkins_energy_per_cycle(A, kd, muN) == 0.0
    c = sampled_harmonics(f, tau, w, 2)
    np.testing.assert_allclose(c, [0, 0, kd * A, 0.3 * kd * A, 0], atol=1e-9)
    # Gauss weights give the weighted mean as offset
    tg, wg = quadrature(64, "gauss")
    sg = off + A * np.cos(tg)
    fg = jenkins_force(sg, kd, muN, weights=wg)
    np.testing.assert_allclose(fg, kd * (sg - np.average(sg, weights=wg)), atol=1e-10)
    assert JenkinsDamper(kd, muN).slip_amplitude == pytest.approx(0.1)


# ------------------------------------------------------------------ thesis eq. 2.31
def test_eq231_exact_reference_is_consistent(exact231):
    ex = exact231
    kinds = [k for _, k in ex.transitions]
    # alternating stick/slip, and both slip directions occur
    assert len(kinds) >= 4 and kinds.count("stick") == len(kinds) // 2
    assert "slip+" in kinds and "slip-" in kinds
    tt = np.linspace(0, 2 * np.pi, 20001)
    f = ex.force(tt)
    assert np.abs(f).max() <= MU231 * (1 + 1e-12)
    assert f.max() == pytest.approx(MU231) and f.min() == pytest.approx(-MU231)
    # continuity of the force across every transition
    for t, _ in ex.transitions:
        fl, fr = ex.force(t - 1e-9)[0], ex.force(t + 1e-9)[0]
        assert abs(fl - fr) < 1e-5


@pytest.mark.parametrize("n", [512, 4096])
def test_eq231_march_against_exact_transitions(exact231, n):
    tau, w = quadrature(n, "uniform")
    f = jenkins_force(s231(tau), KD231, MU231)
    fe = exact231.force(tau)
    # the march misses an extremum of s between samples by <= max|s''| dtau^2 / 8
    dt = 2 * np.pi / n
    s2max = 0.22 + 4 * 0.5
    bound = KD231 * s2max * dt ** 2 / 8
    err = np.abs(f - fe).max()
    assert err <= bound
    he = exact231.harmonics(5)
    hm = sampled_harmonics(f, tau, w, 5)
    # coefficients inherit that error; the trapezoid of a kinked function adds O(dt^2)
    assert np.abs(hm - he).max() <= 2 * bound
    if n == 4096:
        assert np.abs(hm - he).max() < 2e-3  # N, i.e. < 2e-5 muN


def test_eq231_march_converges_second_order(exact231):
    he = exact231.harmonics(5)
    errs = []
    for n in (256, 1024, 4096):
        tau, w = quadrature(n, "uniform")
        errs.append(np.abs(sampled_harmonics(jenkins_force(s231(tau), KD231, MU231), tau, w, 5) - he).max())
    # 4x more points: error / 16 for a second-order scheme (allow a factor 2 of slack)
    assert errs[1] < errs[0] / 8 and errs[2] < errs[1] / 8


@pytest.mark.parametrize("n,tol", [(64, 1.5), (512, 2e-2)])
def test_uniform_and_gauss_quadratures_agree(exact231, n, tol):
    """Both quadratures converge to the exact harmonics; for a force with kinks neither is
    spectral, so they agree only to their O(N^-2) accuracy. Measured (max over the first
    five harmonics, f ~ 100 N): N = 64: uniform 0.28 N, Gauss 0.64 N off the exact values,
    0.76 N apart; N = 512: 8.5e-3, 8.8e-3 and 4.7e-3 N. (N = 1024 would be slower only
    because numpy's leggauss is O(N^3).)"""
    he = exact231.harmonics(5)
    res = {}
    for kind in ("uniform", "gauss"):
        tau, w = quadrature(n, kind)
        f = jenkins_force(s231(tau), KD231, MU231, weights=w)
        res[kind] = sampled_harmonics(f, tau, w, 5)
        assert np.abs(res[kind] - he).max() < tol
    assert np.abs(res["uniform"] - res["gauss"]).max() < tol


# ------------------------------------------------------------------ CasADi march and AD
def _random_signal(rng, n, amp=1.0):
    tau = 2 * np.pi * np.arange(n) / n
    s = np.zeros(n)
    for h in range(1, 4):
        s += amp / h * (rng.normal() * np.sin(h * tau) + rng.normal() * np.cos(h * tau))
    return s


@pytest.mark.parametrize("weights", [False, True])
def test_casadi_march_equals_numpy(weights):
    rng = np.random.default_rng(1)
    n = 97
    w = tuple(rng.uniform(0.5, 1.5, n)) if weights else None
    fun = jenkins_march_function(n, w)
    for kd, muN, amp in [(3.0, 1.0, 1.0), (500.0, 100.0, 0.5), (10.0, 100.0, 1.0)]:
        s = _random_signal(rng, n, amp)
        f_ca = np.asarray(fun(s, kd, muN)).ravel()
        f_np = jenkins_force(s, kd, muN, weights=None if w is None else np.array(w))
        np.testing.assert_allclose(f_ca, f_np, rtol=0, atol=1e-12 * max(muN, 1))


@pytest.mark.parametrize("weights", [False, True])
def test_march_and_clip_functions_are_the_unrolled_return_map(weights):
    """The march and its saturation flags, built as a mapaccum of one step, are the return map
    unrolled sample by sample (MODEL.md eq. 2.31): the same SX operations, so the same bits."""
    rng = np.random.default_rng(3)
    n = 61
    w = tuple(rng.uniform(0.5, 1.5, n)) if weights else None
    s_sym, kd_sym, mu_sym = ca.SX.sym("s", n), ca.SX.sym("kd"), ca.SX.sym("mu")
    wn = None if w is None else np.array(w) / np.sum(w)
    mean = ca.sum1(s_sym) / n if w is None else ca.dot(ca.DM(wn), s_sym)
    ref = ca.Function("ref", [s_sym, kd_sym, mu_sym],
                      [ca.vertcat(*march([s_sym[j] for j in range(n)], kd_sym, mu_sym, ca.fmin, ca.fmax, mean))])
    fun, clip = jenkins_march_function(n, w), jenkins_clip_function(n, w)
    for kd, muN, amp in [(3.0, 1.0, 1.0), (500.0, 100.0, 0.5), (10.0, 100.0, 1.0)]:
        s = _random_signal(rng, n, amp)
        f = np.asarray(fun(s, kd, muN)).ravel()
        assert np.array_equal(f, np.asarray(ref(s, kd, muN)).ravel())
        # flags: step t < n of the settling sweep (t = 0 the start value), n + j of the kept one
        m = float(ca.Function("m", [s_sym], [mean])(s))
        pre = [kd * (s[0] - m)]
        g = min(max(pre[0], -muN), muN)
        for t in range(1, 2 * n):
            j = t % n
            pre.append(g + kd * (s[j] - s[j - 1]))
            g = min(max(pre[-1], -muN), muN)
        flags = np.asarray(clip(s, kd, muN)).ravel()
        expect = np.abs(np.array(pre)) > muN
        assert np.array_equal(flags.astype(bool), expect)
        assert expect.any() or amp * kd < muN


def test_march_ad_derivative_equals_finite_differences():
    rng = np.random.default_rng(7)
    n = 64
    fun = jenkins_march_function(n)
    s_sym, kd_sym, mu_sym = ca.SX.sym("s", n), ca.SX.sym("kd"), ca.SX.sym("mu")
    f = fun(s_sym, kd_sym, mu_sym)
    jac = ca.Function("j", [s_sym, kd_sym, mu_sym],
                      [ca.jacobian(f, ca.vertcat(s_sym, kd_sym, mu_sym))])
    kd, muN = 3.0, 1.0
    s = _random_signal(rng, n)
    # a point away from kinks: no pre-clip trial value within 1e-4 of +-muN
    fm = jenkins_force(s, kd, muN)
    trial = np.roll(fm, 1) + kd * (s - np.roll(s, 1))
    margin = np.abs(np.abs(trial) - muN).min()
    assert margin > 1e-4
    assert np.any(np.abs(fm) == muN) and np.any(np.abs(fm) < muN)  # both slip and stick
    J = np.asarray(jac(s, kd, muN))
    h = 1e-7
    v = np.concatenate([s, [kd, muN]])
    Jfd = np.zeros_like(J)
    for i in range(n + 2):
        e = np.zeros(n + 2)
        e[i] = h
        fp = jenkins_force((v + e)[:n], (v + e)[n], (v + e)[n + 1])
        fmn = jenkins_force((v - e)[:n], (v - e)[n], (v - e)[n + 1])
        Jfd[:, i] = (fp - fmn) / (2 * h)
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=1e-6 * np.abs(J).max())
    assert np.abs(J).max() > 0.5  # derivatives are not trivially zero
