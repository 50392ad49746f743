"""A design problem: :class:`DesignProblem` (the model, its HB discretisations, the design box, speed grids).

It maps designs to parameter vectors and to the normalised NLP variables, verifies
designs (:mod:`wm_casadi.design.verification`), builds the speed grids, the fold
sections and the warm starts, and solves the simultaneous NLP
(:mod:`wm_casadi.design.simultaneous`).

Narrow resonances: the undamped natural frequencies of the linearised
suspension with the Jenkins elements slipping (and stuck) are put on the grid
(for the start design, the slipping ones for every corner of the design box, and
after every solve for its design). An under-damped friction design has an
unbounded fully-slipping resonance there; off the grid the NLP would walk into it.
"""
from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import asdict

import casadi as ca
import numpy as np
import scipy.linalg

from ..config import RunConfig
from ..continuation import ContinuationSettings, solve_fixed
from ..hb import HarmonicBalance
from ..linearize import linearize
from ..postprocess import local_maxima
from . import simultaneous
from .grid import _branch_guess, _outside, _unique
from .sections import branch_sections
from .settings import DesignSettings, parse_design
from .verification import Verification, combine_cases, verify_design

#: verifications kept by :meth:`DesignProblem.verify` (~0.4 MB each on the 2D problems), the oldest dropped
VERIFY_MEMO = 32


class DesignProblem:
    """A design problem: the model, its HB discretisation and the ``[design]`` settings.

    Parameters
    ----------
    config : RunConfig
        Model, HB and continuation settings; ``raw["design"]`` is parsed here.
    settings : DesignSettings, optional
        Overrides the parsed ``[design]`` section.
    """

    def __init__(self, config: RunConfig, settings: DesignSettings | None = None):
        self.config = config
        self.settings = settings or parse_design(config)
        self.definition, self.model = config.build()
        self.hb = HarmonicBalance(self.model, config.hb)
        s = self.settings
        hs = config.hb
        if (s.nlp_harmonics and s.nlp_harmonics != hs.harmonics) or (s.nlp_points and s.nlp_points != hs.points):
            hs = dataclasses.replace(hs, harmonics=s.nlp_harmonics or hs.harmonics, points=s.nlp_points or hs.points)
            self.hb_nlp = HarmonicBalance(self.model, hs)
        else:
            self.hb_nlp = self.hb
        self.free = list(s.free)
        self.lo = np.array([s.free[n][0] for n in self.free])
        self.hi = np.array([s.free[n][1] for n in self.free])
        self.idx = [self.model.param_index(n) for n in self.free]
        self.cont = ContinuationSettings(**{**asdict(config.continuation), "omega_min": s.omega_min,
                                            "omega_max": s.omega_max,
                                            "max_points": min(config.continuation.max_points,
                                                              max(s.verify_max_points, 2))})
        self.mechanism = self.model.mechanism
        h = self.hb_nlp
        self.n_s = s.surrogate_points or (h.N if h.settings.quadrature == "uniform" else 64 * h.H)
        self.fine = config.output.fine_points
        self._funcs = {}
        self.evaluations = 0  # continuation evaluations spent by verify()
        self._verified = collections.OrderedDict()  # the last VERIFY_MEMO verifications
        self._verified_case = collections.OrderedDict()  # the last single-case ones (verify(case=k))
        self.verify_repeats = 0  # verifications answered from them
        self.jacobians_reused = 0  # HB evaluations of the reduced NLP answered by its tracker's memo

    # -------------------------------------------------------- parameters
    @property
    def cases(self) -> list:
        """The load cases (``[[design.cases]]``: name and ``[params]`` overrides); empty: one condition."""
        return self.settings.cases

    def case_index(self, name) -> int | None:
        """Index in :attr:`cases` of the load case called ``name`` (None if there is none)."""
        names = [c["name"] for c in self.cases]
        return names.index(name) if name in names else None

    def p_of(self, design: dict, case: int | None = None) -> np.ndarray:
        """Parameter vector of ``design`` (in load case ``case``, an index of :attr:`cases`; None: ``[params]``)."""
        if case is None:
            return self.model.with_params(**design)
        return self.model.with_params(**{**self.cases[case]["params"], **design})

    def to_u(self, design: dict) -> np.ndarray:
        v = np.array([design[n] for n in self.free])
        span = np.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        return (v - self.lo) / span

    def from_u(self, u) -> dict:
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        return {n: float(self.lo[i] + u[i] * (self.hi[i] - self.lo[i])) for i, n in enumerate(self.free)}

    # -------------------------------------------------------- verification
    def verify(self, design: dict, limits: dict | None = None, max_points: int | None = None,
               hb: HarmonicBalance | None = None, case: int | None = None) -> Verification:
        """Full continuation of ``design`` with the exact model; verified maxima and feasibility.

        ``max_points`` (optional) lowers the point cap of this continuation (DE members);
        ``hb`` replaces the ``[hb]`` discretisation (the NLP's own, for its grid refinement).
        With load cases, every case is continued and the worst case is returned, its
        ``cases`` holding the per-case verifications (:func:`combine_cases`); ``case`` (an
        index of :attr:`cases`) continues that case alone and returns its verification (a
        bisection that only needs to tell the side of one case's jump). A later verification
        of every case takes that case's continuation over instead of repeating it.
        See :func:`~wm_casadi.design.verification.verify_design`.
        """
        if case is not None and not self.cases:
            raise ValueError(f"verify: case = {case} given but the problem has no [[design.cases]]")
        if case is not None and (isinstance(case, bool) or not isinstance(case, (int, np.integer))
                                 or not 0 <= case < len(self.cases)):
            raise ValueError(f"verify: case = {case!r}: must be an index 0..{len(self.cases) - 1} of the "
                             f"{len(self.cases)} [[design.cases]] (case_index(name) gives it by name)")
        key = self._verify_key(design, limits, max_points, hb)
        if key is not None and key in self._verified:
            # the same design, limits and discretisation again (e.g. the far side of a located
            # jump, then the NLP's result there): the continuation would give the same bits
            self._verified.move_to_end(key)
            self.verify_repeats += 1
            return self._verified[key] if case is None else self._verified[key].cases[case]
        if case is not None:
            got = self._verified_case.get((key, case)) if key is not None else None
            if got is not None:
                self._verified_case.move_to_end((key, case))
                self.verify_repeats += 1
                return got
            got = verify_design(self, design, limits, max_points, hb, case=case)
            if key is not None:
                self._memo(self._verified_case, (key, case), got)
            return got
        if not self.cases:
            ver = verify_design(self, design, limits, max_points, hb)
        else:
            one = []
            for k in range(len(self.cases)):
                got = self._verified_case.pop((key, k), None) if key is not None else None
                if got is not None:
                    self.verify_repeats += 1
                one.append(got if got is not None else verify_design(self, design, limits, max_points, hb, case=k))
            ver = combine_cases(one, [c["name"] for c in self.cases], limits if limits is not None
                                else self.settings.limits)
        if key is not None:
            self._memo(self._verified, key, ver)
        return ver

    @staticmethod
    def _memo(memo, key, value):
        memo[key] = value
        memo.move_to_end(key)
        while len(memo) > VERIFY_MEMO:
            memo.popitem(last=False)

    def _verify_key(self, design, limits, max_points, hb):
        """The identity of a verification: the design and limits to the bit, the point cap and the
        discretisation; None for an HB other than the problem's own (e.g. the converged check's)."""
        if hb is not None and hb is not self.hb and hb is not self.hb_nlp:
            return None
        lim = self.settings.limits if limits is None else limits
        bits = lambda d: tuple(sorted((k, float(v).hex()) for k, v in d.items()))  # noqa: E731
        return bits(design), bits(lim), None if not max_points else int(max_points), hb is self.hb_nlp and hb is not self.hb

    # ------------------------------------------------------------- grids
    def natural_frequencies(self, design: dict, stuck: bool = True) -> np.ndarray:
        """Undamped natural frequencies (rad/s) of the linearised suspension at ``design``.

        Jenkins elements slipping (stiffness K) and, with ``stuck``, stuck (K_stuck),
        about the static equilibrium (its least-squares Newton also serves a gravity-free
        mechanism); zero modes and frequencies outside the design speed range are dropped.
        """
        lin = linearize(self.model, p=self.p_of(design))
        out = []
        for K in ([lin.K, lin.K_stuck] if lin.has_hysteresis and stuck else [lin.K]):
            lam = scipy.linalg.eigvals(K, lin.M).real
            scale = max(float(np.max(np.abs(lam))), 1e-300)
            out += [math.sqrt(v) for v in lam if v > 1e-9 * scale]
        s = self.settings
        return np.array(sorted(w for w in out if s.omega_min <= w <= s.omega_max))

    def resonance_speeds(self, designs, stuck: bool = True) -> list:
        """Windows of ``resonance_width`` around the natural frequencies of each design."""
        w = self.settings.resonance_width
        if w <= 0:
            return []
        out = []
        for d in designs:
            for f in self.natural_frequencies(d, stuck):
                out += [f * (1 - w), f, f * (1 + w)]
        return _unique(out, 0.0, np.inf, 1e-9).tolist() if out else []

    def corners(self) -> list:
        """The corners of the design box (none beyond 6 free parameters: 2^n continuations)."""
        nf = len(self.free)
        if nf > 6:
            return []
        out = []
        for bits in range(2 ** nf):
            out.append({n: float(self.hi[i] if bits >> i & 1 else self.lo[i]) for i, n in enumerate(self.free)})
        return out

    def missing_resonances(self, grid, design: dict) -> list:
        """Natural frequencies of ``design`` not within resonance_width / 10 of a grid speed."""
        w = self.settings.resonance_width
        if w <= 0:
            return []
        g = np.asarray(grid, float)
        return [f for f in self.natural_frequencies(design) if np.min(np.abs(g - f)) > 0.1 * w * f]

    def initial_grid(self, ver: Verification) -> np.ndarray:
        s = self.settings
        g = list(np.linspace(s.omega_min, s.omega_max, s.grid_points))
        if ver is not None and ver.table is not None and len(ver.table["omega"]):
            g += self._windows(ver, s.peak_width)
        if ver is not None:
            # the start's resonances, and the corners' fully slipping ones: where an
            # under-damped design's response is unbounded (the stuck ones are damped by slip)
            g += self.resonance_speeds([ver.design]) + self.resonance_speeds(self.corners(), stuck=False)
        return _unique(g, s.omega_min, s.omega_max)

    def _windows(self, ver: Verification, width: float) -> list:
        s = self.settings
        tab = ver.table
        cols = ["F_total"] + [f"max_{d}" for d in s.limits]
        centres = []
        for c in cols:
            for pk in local_maxima(tab, c, min_rel=0.5)[:3]:
                centres.append(pk["omega"])
        out = []
        for om in centres:
            out += list(om * (1.0 + np.linspace(-width, width, s.peak_points)))
        return out

    def refine(self, grid: np.ndarray, ver: Verification, level: int) -> np.ndarray:
        """Grid plus windows (narrowed with ``level``) around the verified peaks and the peak speeds."""
        s = self.settings
        g = list(grid) + self._windows(ver, s.peak_width / 2 ** level)
        tab = ver.table
        for c in ["F_total"] + [f"max_{d}" for d in s.limits]:
            for pk in local_maxima(tab, c, min_rel=0.5)[:3]:
                g.append(pk["omega"])
        g += [r.omega for r in ver.refined_peaks]
        return _unique(g, s.omega_min, s.omega_max)

    def sections(self, ver: Verification, limits: dict | None = None) -> tuple:
        """Section points (:class:`Section`) at the folded peaks of a verification in the NLP's HB.

        Returns (sections, speed intervals in rad/s where fixed speeds are dropped,
        evaluations); see :func:`branch_sections`.
        """
        s = self.settings
        fr = ver.response
        if not s.fold_sections or fr is None or fr.hb is not self.hb_nlp or ver.table is None:
            return [], [], 0
        limits = s.limits if limits is None else limits
        cols = {c: ver.table[c] for c in ["F_total"] + [f"max_{d}" for d in limits]}
        return branch_sections(fr, cols, s.fold_sections, s.fold_window, s.fold_margin)

    def sectioned(self, grid, ver: Verification, limits: dict | None = None, extra=()) -> tuple:
        """The sections of ``ver`` (:meth:`sections`) and ``grid`` without the fixed speeds they replace.

        ``extra`` are further (lo, hi) speed intervals (rad/s) to drop. Returns (grid, sections,
        dropped intervals of the sections, evaluations).
        """
        secs, drop, e = self.sections(ver, limits)
        return _outside(grid, drop + list(extra)), secs, drop, e

    def warm_start(self, fr, grid, design) -> tuple:
        """HB coefficients on the grid from a branch (interpolated, then Newton-polished).

        Returns (X (n_x x n_grid), evaluations).
        """
        p = self.p_of(design)
        hb = self.hb_nlp
        X = np.zeros((hb.n_x, len(grid)))
        evals = 0
        for i, w in enumerate(grid):
            x0 = _branch_guess(fr, float(w), hb)
            r = solve_fixed(hb, float(w), x0, p)
            evals += r.evaluations
            X[:, i] = r.x if r.success else x0
        return X, evals

    # ------------------------------------------------------------- the NLP
    def point_function(self, smooth: bool) -> ca.Function:
        """SX Function (X, Omega, p, eps) -> (R, qs, Fs) of one NLP point (cached).

        See :func:`wm_casadi.design.simultaneous.point_function`.
        """
        return simultaneous.point_function(self, smooth)

    def solve_nlp(self, grid, X0, design0, limits=None, t_scale=None, eps=None, sections=(),
                  warm=None) -> dict:
        """One IPOPT solve of the simultaneous NLP on ``grid`` (rad/s) from ``X0`` and ``design0``.

        See :func:`wm_casadi.design.simultaneous.solve_nlp` for the arguments and the result.
        """
        return simultaneous.solve_nlp(self, grid, X0, design0, limits, t_scale, eps, sections, warm)
