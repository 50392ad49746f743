"""Optimal suspension design: min over the design of max over speed of F_total (MODEL.md section 7).

Formulation (simultaneous, on a speed grid)
-------------------------------------------
One NLP, solved by IPOPT (MUMPS) through ``casadi.nlpsol``, whose unknowns are
the free design parameters (normalised to [0, 1] within their bounds), an
epigraph variable t for the objective and the harmonic-balance coefficients
X_i at every speed Omega_i of a grid:

    min  t
    s.t. R(X_i, Omega_i, p) = 0                       HB equations at every grid speed
         F_total(X_i, Omega_i, p) <= t                 epigraph of the max over speed
         |q_j(tau_k; X_i)| <= limit_j                  displacement limits (samples, incl. the mean)

The simultaneous form was chosen over nesting ``rootfinder`` because the
gravity-free drum models have near-singular HB Jacobians (a mechanism,
MODEL.md section 1) and friction residuals with kinks: a nested Newton solve
can fail in the middle of a line search, whereas IPOPT only needs the
residual to vanish at its solution; the NLP stays sparse (one block per grid
speed, coupled only by p and t) and every derivative comes from CasADi's AD.

F_total = sqrt(sum_c A(F_c)^2) uses the amplitude A = max_tau |F - mean|,
which is not smooth. Two smooth surrogates: ``"harmonic"`` (first-harmonic
amplitude, exact for linear models with one harmonic) and ``"samples"``
(epigraph variables a_c >= +-(F_c(tau_k) - mean) on a fine uniform phase
grid, the sampled max; for Jenkins elements the force is re-marched there).

The peak must not fall between grid points: after every NLP solve the
optimum is verified by a full continuation with the exact model
(:func:`wm_casadi.continuation.frequency_response`); while the verified
max F_total exceeds the NLP's t by more than ``verify_tol`` (or a verified
displacement breaks its limit) speeds around the verified peaks are added and
the NLP is re-solved, warm-started from the verified branch. Reported numbers
are always the verified ones, and the verified maxima are searched between the
continuation's points (:func:`wm_casadi.postprocess.refine_peaks`).

Folds: where the verified branch folds at a peak (stick/slip jumps) a speed has
several HB solutions and a fixed-speed point, minimising t, is free to sit on the
lower one; refining the speed grid never closes that gap. Around every verified
peak of F_total or of a limited displacement on or near a fold,
:func:`branch_sections` adds section points whose speed is an NLP variable in
[omega_min, omega_max], each pinned to the branch by the pseudo-arc-length
condition n_j . ((X_j, Omega_j / omega_scale) - z_j) = 0, z_j a point of the
verified branch (in the NLP's discretisation and scaling), n_j the branch's unit
tangent there; they span the stretch around the peak within ``fold_window`` of it,
on both sides of the turning point, and are warm-started at z_j. The hyperplane
cuts the branch transversally at z_j, so a local solver stays on the branch near
z_j, and as the design changes the intersection moves along the branch with it;
a section point never needs to jump, so it cannot escape to another sheet the way
a fixed-speed point can. Fixed speeds between the folds near such a peak (widened
by ``fold_margin``) are dropped: a fixed-speed point there sits on one sheet, and
once a fold moves past its speed that sheet ends, which stops IPOPT at a spurious
optimum (measured on opt_2d_friction_gravity: folds of the NLP optimum's branch
within 1e-4 of grid speeds). Sections are rebuilt from every new verification.
Limitation: the hyperplanes are fixed during one solve; a friction branch turns
sharply at its stick/slip kinks and, as the design changes, such a turn slides
through a section point until the branch is tangent to its hyperplane (measured:
|n . t| falls from 0.93 to 0.3 within a 0.1 % change of kd and muN). The section point
then folds with respect to the design and stops IPOPT as well. Both obstructions
are detected after the solve (a fold of the verified branch on a grid speed, a
section with |n . t| < 0.25) and treated as not converged: the grid and the
sections are rebuilt and the NLP re-solved, so convergence may need more
refinements, and the optimum found is local (the polish and ``--starts`` remain).

Narrow resonances: the undamped natural frequencies of the linearised
suspension with the Jenkins elements slipping (and stuck) are put on the grid
(for the start design, the slipping ones for every corner of the design box, and
after every solve for its design). An under-damped friction design has an
unbounded fully-slipping resonance there; off the grid the NLP would walk into it.

Polish: the exact friction model's max over speed is rippled (the AFT quantises
the stick/slip instants to the collocation points) and a speed grid adds its own
ripple, so the NLP may stop a few per cent short of the verified optimum. With
``polish = n`` a bounded Nelder-Mead on the verified objective (at most n full
continuations) starts from the NLP's design; it only replaces it by a design
that verifies better and feasible, and its evaluations are counted.

Dry friction: the Jenkins return map clip(z, -muN, muN) is non-smooth. Inside
the NLP it may be replaced by the smooth saturation
0.5 (sqrt((z + muN)^2 + d^2) - sqrt((z - muN)^2 + d^2)), d = eps muN, which
is exact for eps -> 0; the homotopy ``smoothing = [eps_1, ..., eps_n]`` solves
in that order, each warm-started from the previous, then (``exact_final``)
once more with the exact element. The verification always uses the exact one.

Model evaluations (the currency of the benchmark): one evaluation of the HB
equations (residual and/or their derivatives) at one design and one speed.
IPOPT: grid points x (constraint + Jacobian + Hessian calls); continuation:
its residual-and-Jacobian evaluations.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.linalg

from . import interrupt
from .config import RunConfig, from_dict, read_toml, apply_overrides
from .continuation import (RPM, ContinuationSettings, _Counter, _null_direction, bordered_tangent,
                           frequency_response, solve_fixed)
from .errors import ConfigError
from .hb import HarmonicBalance, basis, quadrature
from .jenkins import _march, _period_mean
from .linearize import linearize
from .postprocess import local_maxima, refine_peaks, response_table

#: parameters that may be design variables (MODEL.md section 7)
DESIGNABLE = ("k", "c", "kd", "muN", "theta_k", "theta_c", "kg1", "kg2", "kg3")


# ---------------------------------------------------------------- settings
@dataclass
class DesignSettings:
    """The ``[design]`` section of a config.

    Attributes
    ----------
    free : dict
        Free parameter -> (lower, upper) bound, in the parameter's unit
        (``[design.free] c = [10.0, 1000.0]``).
    start : dict
        Starting value of each free parameter (default: ``[params]``, clipped into the bounds).
    thesis : dict
        A reference design (parameter -> value) evaluated and plotted for comparison.
    limits : dict
        DOF name -> limit on max_tau |q_j(tau)| including the mean (m or rad).
    omega_min, omega_max : float
        Speed range of the max, rad/s.
    grid_points : int
        Uniform speeds of the first grid (>= 3); windows around the start's peaks are added.
    peak_points : int
        Speeds added in a window around every (verified) peak (>= 1).
    peak_width : float
        Relative half width of a peak window (halved at every refinement).
    resonance_width : float
        Relative half width of the 3-speed window put on every undamped natural frequency
        of the linearised suspension, Jenkins elements slipping and stuck (0: none). The
        fully slipping resonances are where an under-damped friction design's response is
        unbounded; they are narrow, move with the design and would fall between grid speeds.
        Put on the first grid for the start design and the corners of the design box, and
        after every NLP solve for its design (re-solved when they were missing).
    surrogate : str
        ``"harmonic"`` or ``"samples"`` (see the module doc).
    nlp_harmonics, nlp_points : int
        Harmonics and collocation points of the HB inside the NLP (0: those of ``[hb]``).
        Fewer make a much cheaper NLP (the 3-DOF exact-geometry model at H = 3 with 64
        points needs gigabytes and tens of minutes per IPOPT solve; at H = 1, 32 points,
        seconds); the verification and the polish always use ``[hb]``, and the NLP's
        grid is refined against a verification in its own discretisation.
    surrogate_points : int
        Uniform phases of the sampled surrogates and displacement limits (>= 8); 0: the
        collocation points (uniform quadrature; no extra march), else 64 H.
    smoothing : list of float
        Homotopy of the Jenkins smoothing eps (fractions of muN), in order; empty: exact only.
    exact_final : bool
        After the smoothing homotopy, solve once more with the exact Jenkins element.
    refine_peaks : bool
        Search the verified maxima of F_total and of the limited displacements between
        continuation points (bounded scalar search in Omega with the HB re-solved).
    polish : int
        After the NLP loop, at most this many verified evaluations of a bounded
        Nelder-Mead search on the verified objective from the NLP's design (0: none). The
        exact friction model's max over speed is rippled at the 0.1-1 % level (the AFT
        quantises the stick/slip instants) and the NLP grid adds its own ripple, so the NLP
        can stop short of the verified optimum; the polish only keeps a design that verifies
        better and feasible.
    fold_sections : int
        Section points (speed free, pinned to the verified branch by a pseudo-arc-length
        hyperplane; see the module doc) put around every verified peak of F_total or of a
        limited displacement that lies on or near a fold of the branch, about half on either
        side of the peak in arc length (0: none; fixed speeds only).
    fold_window : float
        The sections of a peak span the stretch of branch around it where its column stays
        within this fraction of the peak value.
    fold_margin : float
        Fixed speeds are dropped from the speed interval spanned by the folds near a folded
        peak, widened by this relative margin: a fixed-speed point there sits on one sheet
        of the fold, and when the fold moves past its speed that sheet ends, which stops
        the NLP at a spurious optimum (see the module doc).
    verify_tol : float
        Relative excess of the verified max F_total over the NLP's value that triggers a refinement.
    feasibility_tol : float
        Relative excess of a verified displacement over its limit still counted feasible.
    max_refinements : int
        Grid refinements (re-solves) after the first NLP.
    verify_max_points : int
        Cap on the points of a verification continuation (an unbounded resonance of an
        underdamped design would otherwise run to ``continuation.max_points``).
    max_iter : int
        IPOPT iterations per solve.
    tol : float
        IPOPT tolerance.
    hessian : str
        ``"exact"`` (AD) or ``"limited-memory"``.
    print_level : int
        IPOPT print level (0 silent .. 12).
    seed : int
        Seed of the multi-start points and of the baseline.
    baseline_maxiter, baseline_popsize : int
        Differential evolution generations and population multiplier (kept small: each
        member costs a full continuation).
    baseline_max_points : int
        Cap on the continuation points of one DE member (0: ``verify_max_points``). An
        under-damped member's unbounded resonance otherwise runs to the cap; a member stopped
        by it counts as incomplete (penalised). The DE's best is verified with the full cap.
    pareto_dofs : list of str
        DOFs whose limit the Pareto sweep replaces by the swept clearance (default: the
        DOFs with the largest limit).
    """

    free: dict
    limits: dict
    start: dict = field(default_factory=dict)
    thesis: dict = field(default_factory=dict)
    omega_min: float = 1.0
    omega_max: float = 150.0
    grid_points: int = 30
    peak_points: int = 9
    peak_width: float = 0.08
    resonance_width: float = 0.005
    surrogate: str = "samples"
    nlp_harmonics: int = 0
    nlp_points: int = 0
    surrogate_points: int = 0
    smoothing: list = field(default_factory=list)
    exact_final: bool = True
    refine_peaks: bool = True
    polish: int = 0
    fold_sections: int = 9
    fold_window: float = 0.05
    fold_margin: float = 0.01
    verify_tol: float = 0.005
    feasibility_tol: float = 1e-3
    max_refinements: int = 4
    verify_max_points: int = 5000
    max_iter: int = 300
    tol: float = 1e-8
    hessian: str = "exact"
    print_level: int = 0
    seed: int = 1
    baseline_maxiter: int = 8
    baseline_popsize: int = 6
    baseline_max_points: int = 0
    pareto_dofs: list = field(default_factory=list)

    def to_dict(self):
        return asdict(self)


_SCALARS = {
    "omega_min": float, "omega_max": float, "grid_points": int, "peak_points": int, "peak_width": float,
    "resonance_width": float, "surrogate": str, "surrogate_points": int, "exact_final": bool,
    "nlp_harmonics": int, "nlp_points": int,
    "refine_peaks": bool, "polish": int, "fold_sections": int, "fold_window": float,
    "fold_margin": float, "verify_tol": float,
    "feasibility_tol": float, "max_refinements": int, "verify_max_points": int, "max_iter": int, "tol": float, "hessian": str,
    "print_level": int, "seed": int, "baseline_maxiter": int, "baseline_popsize": int,
    "baseline_max_points": int,
}
_TABLES = ("free", "limits", "start", "thesis")
_LISTS = ("smoothing", "pareto_dofs")


def _num(key, v, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
        raise ConfigError(f"design.{key} = {v!r}: must be {'an integer' if integer else 'a number'}")
    if not math.isfinite(float(v)):
        raise ConfigError(f"design.{key} = {v!r}: must be finite")
    return int(v) if integer else float(v)


def parse_design(config: RunConfig) -> DesignSettings:
    """Validate the ``[design]`` section of ``config`` (ConfigError naming the key)."""
    doc = config.raw.get("design")
    if not doc:
        raise ConfigError("design: missing [design] section (free parameters, limits, speed range)")
    definition, model = config.build()
    allowed = set(_SCALARS) | set(_TABLES) | set(_LISTS)
    for key in doc:
        if key not in allowed:
            raise ConfigError(f"design.{key}: unknown key; allowed: {', '.join(sorted(allowed))}")
    out = {}
    for key, typ in _SCALARS.items():
        if key not in doc:
            continue
        v = doc[key]
        if typ is str:
            if not isinstance(v, str):
                raise ConfigError(f"design.{key} = {v!r}: must be a string")
        elif typ is bool:
            if not isinstance(v, bool):
                raise ConfigError(f"design.{key} = {v!r}: must be true or false")
        else:
            v = _num(key, v, integer=typ is int)
        out[key] = v
    for key in _TABLES + _LISTS:
        if key in doc:
            ok = isinstance(doc[key], dict) if key in _TABLES else isinstance(doc[key], list)
            if not ok:
                raise ConfigError(f"design.{key}: must be a {'table' if key in _TABLES else 'list'}")
    free = {}
    specs = definition.params
    for name, b in doc.get("free", {}).items():
        if name not in specs or name not in DESIGNABLE:
            cand = [n for n in DESIGNABLE if n in specs]
            raise ConfigError(f"design.free.{name}: not a design parameter of model kind "
                              f"{config.kind!r}; allowed: {', '.join(cand)}")
        if not isinstance(b, list) or len(b) != 2:
            raise ConfigError(f"design.free.{name} = {b!r}: must be [lower, upper]")
        lo = specs[name].check(_num(f"free.{name}", b[0]), "design.free")
        hi = specs[name].check(_num(f"free.{name}", b[1]), "design.free")
        if lo > hi:
            raise ConfigError(f"design.free.{name} = [{lo:g}, {hi:g}]: infeasible bounds, lower > upper")
        free[name] = (lo, hi)
    if not free:
        raise ConfigError("design.free: no free parameter; give e.g. c = [10.0, 1000.0]")
    limits = {}
    for d, v in doc.get("limits", {}).items():
        if d not in model.dofs:
            raise ConfigError(f"design.limits.{d}: unknown DOF; the model's DOFs are {', '.join(model.dofs)}")
        v = _num(f"limits.{d}", v)
        if v <= 0:
            raise ConfigError(f"design.limits.{d} = {v:g}: must be > 0")
        limits[d] = v
    start = {}
    for name, v in doc.get("start", {}).items():
        if name not in free:
            raise ConfigError(f"design.start.{name}: not a free parameter ({', '.join(free)})")
        v = _num(f"start.{name}", v)
        lo, hi = free[name]
        if not lo <= v <= hi:
            raise ConfigError(f"design.start.{name} = {v:g}: outside its bounds [{lo:g}, {hi:g}]")
        start[name] = v
    for name, (lo, hi) in free.items():
        start.setdefault(name, float(min(max(definition.values[name], lo), hi)))
    thesis = {}
    for name, v in doc.get("thesis", {}).items():
        if name not in specs:
            raise ConfigError(f"design.thesis.{name}: unknown parameter of model kind {config.kind!r}")
        thesis[name] = specs[name].check(_num(f"thesis.{name}", v), "design.thesis")
    smoothing = []
    for i, v in enumerate(doc.get("smoothing", [])):
        v = _num(f"smoothing[{i}]", v)
        if v <= 0:
            raise ConfigError(f"design.smoothing[{i}] = {v:g}: must be > 0 (the exact element is exact_final)")
        smoothing.append(v)
    pareto_dofs = []
    for d in doc.get("pareto_dofs", []):
        if d not in limits:
            raise ConfigError(f"design.pareto_dofs: {d!r} has no limit in design.limits")
        pareto_dofs.append(d)
    s = DesignSettings(free=free, limits=limits, start=start, thesis=thesis, smoothing=smoothing,
                       pareto_dofs=pareto_dofs, **out)
    _check_settings(s, model)
    return s


def _check_settings(s: DesignSettings, model) -> None:
    if not 0 < s.omega_min < s.omega_max:
        raise ConfigError(f"design.omega_min = {s.omega_min:g}, design.omega_max = {s.omega_max:g}: "
                          "need 0 < omega_min < omega_max (rad/s)")
    for key, lo in (("grid_points", 3), ("peak_points", 1), ("max_iter", 1), ("baseline_maxiter", 1),
                    ("baseline_popsize", 2)):
        if getattr(s, key) < lo:
            raise ConfigError(f"design.{key} = {getattr(s, key)}: must be >= {lo}")
    for key in ("max_refinements", "print_level", "seed", "baseline_max_points", "polish", "nlp_harmonics",
                "nlp_points", "fold_sections"):
        if getattr(s, key) < 0:
            raise ConfigError(f"design.{key} = {getattr(s, key)}: must be >= 0")
    if s.surrogate_points and s.surrogate_points < 8:
        raise ConfigError(f"design.surrogate_points = {s.surrogate_points}: must be >= 8 (or 0 for automatic)")
    for key in ("peak_width", "verify_tol", "feasibility_tol", "tol"):
        if getattr(s, key) <= 0:
            raise ConfigError(f"design.{key} = {getattr(s, key):g}: must be > 0")
    if not 0 < s.fold_window < 1:
        raise ConfigError(f"design.fold_window = {s.fold_window:g}: must be in (0, 1)")
    if not 0 <= s.fold_margin < 0.5:
        raise ConfigError(f"design.fold_margin = {s.fold_margin:g}: must be in [0, 0.5)")
    if not 0 <= s.resonance_width < 0.5:
        raise ConfigError(f"design.resonance_width = {s.resonance_width:g}: must be in [0, 0.5)")
    if s.surrogate not in ("harmonic", "samples"):
        raise ConfigError(f"design.surrogate = {s.surrogate!r}: must be 'harmonic' or 'samples'")
    if s.hessian not in ("exact", "limited-memory"):
        raise ConfigError(f"design.hessian = {s.hessian!r}: must be 'exact' or 'limited-memory'")
    if not model.n_force:
        raise ConfigError(f"model {model.name!r} has no cabinet force: nothing to optimise")


# ------------------------------------------------------------------ problem
@dataclass
class Verification:
    """A design evaluated by a full continuation with the exact model.

    Attributes
    ----------
    design : dict
        Free parameter -> value.
    max_total_force_N, max_total_force_rpm : float
        Verified max F_total over the branch and where it occurs.
    max_peak_force_N : float
        Verified max of the peak resultant max_tau |F(tau)|, N.
    max_displacement : dict
        DOF -> verified max_tau |q| over the branch (m or rad).
    max_mean : dict
        DOF -> largest |mean| over the branch.
    feasible : bool
        Complete branch and every displacement within limit (1 + feasibility_tol).
    complete : bool
        The continuation reached omega_max.
    message : str
        Continuation message plus infeasibility reasons.
    evaluations : int
        Model evaluations of the continuation.
    response, table : FrequencyResponse, dict
        Branch and output columns.
    refined_peaks : list of RefinedPeak
        Maxima of F_total and of the limited displacements searched between
        continuation points (``refine_peaks``); the maxima above include them.
    """

    design: dict
    max_total_force_N: float
    max_total_force_rpm: float
    max_peak_force_N: float
    max_displacement: dict
    max_mean: dict
    feasible: bool
    complete: bool
    message: str
    evaluations: int
    wall_time: float
    response: object = None
    table: dict = None
    refined_peaks: list = field(default_factory=list)

    def violation(self, limits) -> float:
        """Largest relative excess of a displacement over its limit (0 if none)."""
        return max([0.0] + [self.max_displacement[d] / v - 1.0 for d, v in limits.items()])

    def summary(self, limits) -> dict:
        return {
            "design": dict(self.design), "max_total_force_N": self.max_total_force_N,
            "max_total_force_rpm": self.max_total_force_rpm, "max_peak_force_N": self.max_peak_force_N,
            "max_displacement": {d: {"value": self.max_displacement[d], "limit": limits.get(d),
                                     "max_abs_mean": self.max_mean[d]} for d in self.max_displacement},
            "feasible": self.feasible, "branch_complete": self.complete, "message": self.message,
            "continuation_evaluations": self.evaluations, "continuation_time_s": self.wall_time,
        }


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
        self.mechanism = "mechanism" in str(self.model.info.get("warning", ""))
        h = self.hb_nlp
        self.n_s = s.surrogate_points or (h.N if h.settings.quadrature == "uniform" else 64 * h.H)
        self.fine = config.output.fine_points
        self._funcs = {}
        self.evaluations = 0  # continuation evaluations spent by verify()

    # -------------------------------------------------------- parameters
    def p_of(self, design: dict) -> np.ndarray:
        return self.model.with_params(**design)

    def to_u(self, design: dict) -> np.ndarray:
        v = np.array([design[n] for n in self.free])
        span = np.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        return (v - self.lo) / span

    def from_u(self, u) -> dict:
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        return {n: float(self.lo[i] + u[i] * (self.hi[i] - self.lo[i])) for i, n in enumerate(self.free)}

    # -------------------------------------------------------- verification
    def verify(self, design: dict, limits: dict | None = None, max_points: int | None = None,
               hb: HarmonicBalance | None = None) -> Verification:
        """Full continuation of ``design`` with the exact model; verified maxima and feasibility.

        ``max_points`` (optional) lowers the point cap of this continuation (DE members);
        ``hb`` replaces the ``[hb]`` discretisation (the NLP's own, for its grid refinement).
        """
        limits = self.settings.limits if limits is None else limits
        t0 = time.perf_counter()
        cont = self.cont
        if max_points:
            cont = copy.copy(cont)
            cont.max_points = max(2, min(int(max_points), cont.max_points))
        fr = frequency_response(hb or self.hb, cont, p=self.p_of(design))
        self.evaluations += fr.n_evaluations
        tab = response_table(fr, self.fine)
        m = self.model
        if len(fr):
            i = int(np.argmax(tab["F_total"]))
            fmax, frpm, fpk = float(tab["F_total"][i]), float(tab["rpm"][i]), float(np.max(tab["F_peak"]))
        else:
            fmax = frpm = fpk = float("nan")
        maxd = {d: float(np.max(tab[f"max_{d}"])) if len(fr) else float("nan") for d in m.dofs}
        # the continuation resolves a sharp (stick/slip) peak only to its step: search between its points
        refined = []
        if len(fr) and self.settings.refine_peaks:
            for col in ["F_total"] + [f"max_{d}" for d in limits]:
                refined += refine_peaks(fr, tab, col, self.fine)
        for r in refined:
            if r.column == "F_total" and r.value > fmax:
                fmax, frpm = r.value, r.rpm
            elif r.column != "F_total":
                d = r.column[4:]
                maxd[d] = max(maxd[d], r.value)
        ev_refine = sum(r.evaluations for r in refined)
        self.evaluations += ev_refine
        maxm = {d: float(np.max(np.abs(tab[f"mean_{d}"]))) if len(fr) else float("nan") for d in m.dofs}
        msgs = [fr.message]
        complete = bool(fr.success)
        if not complete:
            reached = float(np.max(fr.omega)) if len(fr) else self.cont.omega_min
            why = ("the gravity-free nonlinear suspension is a mechanism, MODEL.md section 1" if self.mechanism
                   else "e.g. an unbounded resonance of an underdamped design")
            msgs.append(f"the branch could not be continued over the whole speed range (reached "
                        f"{reached:.5g} rad/s = {reached * RPM:.1f} rpm; {why}): the design is NOT "
                        "verified beyond the speed reached and counts as infeasible")
        elif fr.gaps:
            msgs.append(f"{len(fr.gaps)} gap(s) in the branch: the maxima exclude the skipped stretches")
        tol = self.settings.feasibility_tol
        for d, v in limits.items():
            if not maxd[d] <= v * (1 + tol):
                why = "mean offset" if maxm[d] > v else "displacement"
                msgs.append(f"max |{d}| = {maxd[d]:.5g} exceeds its limit {v:g} ({why})")
        feasible = complete and all(maxd[d] <= v * (1 + tol) for d, v in limits.items())
        return Verification(dict(design), fmax, frpm, fpk, maxd, maxm, feasible, complete,
                            "; ".join(msgs), fr.n_evaluations + ev_refine,
                            time.perf_counter() - t0, fr, tab, refined)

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
            evals += r.iterations + 1
            X[:, i] = r.x if r.success else x0
        return X, evals

    # ------------------------------------------------------------- the NLP
    def point_function(self, smooth: bool) -> ca.Function:
        """SX Function (X, Omega, p, eps) -> (R, qs, Fs): residual, limited-DOF samples, force surrogate data.

        ``Fs`` is the (n_c x 2) first-harmonic coefficients (``harmonic``) or the
        (n_c x n_s) deviations from the mean (``samples``).
        """
        key = bool(smooth)
        if key in self._funcs:
            return self._funcs[key]
        hb, m = self.hb_nlp, self.model
        x = ca.SX.sym("X", hb.n_x)
        om = ca.SX.sym("Omega")
        p = ca.SX.sym("p", hb.n_p)
        eps = ca.SX.sym("eps")
        weights = None if hb.settings.quadrature == "uniform" else hb.weights
        sig = _signals(hb, x, om, p, hb.tau, weights, eps if smooth else None)
        R = ca.vec(ca.mtimes(sig["r"], ca.DM(hb._projection()))) / ca.DM(hb.r_scale)
        if self.n_s == hb.N and hb.settings.quadrature == "uniform":
            fine = sig  # the collocation samples themselves: no second march of the friction forces
        else:
            tau_s = quadrature(self.n_s, "uniform")[0]
            fine = _signals(hb, x, om, p, tau_s, None, eps if smooth else None)
        rows = [m.dofs.index(d) for d in self.settings.limits]
        qs = fine["q"][rows, :] if rows else ca.SX(0, self.n_s)
        if self.settings.surrogate == "harmonic":
            E0, _, _ = basis(1, hb.tau)
            w = hb.weights / np.pi
            P1 = np.vstack([E0[1] * w, E0[2] * w]).T  # (N x 2): s1, c1 projections
            Fs = ca.mtimes(sig["F"], ca.DM(P1))
        else:
            F = fine["F"]
            Fs = F - ca.repmat(ca.sum2(F) / self.n_s, 1, self.n_s)
        f = ca.Function("design_point", [x, om, p, eps], [R, qs, Fs], ["X", "Omega", "p", "eps"],
                        ["R", "q", "F"])
        self._funcs[key] = f
        return f

    def solve_nlp(self, grid, X0, design0, limits=None, t_scale=None, eps=None, sections=(),
                  warm=None) -> dict:
        """One IPOPT solve on ``grid`` (rad/s) from coefficients ``X0`` and ``design0``.

        Parameters
        ----------
        eps : float or None
            Jenkins smoothing (fraction of muN); None: exact element.
        sections : list of Section
            Points whose speed is an NLP variable in [omega_min, omega_max], each held on
            its section hyperplane and warm-started from its ``y0``.
        warm : dict, optional
            ``sol["warm"]`` of a solve on the same grid (the previous smoothing stage):
            its primal point and multipliers start this solve with a small barrier
            parameter. Started from the default barrier (mu = 0.1) IPOPT first pushes the
            converged point away from its active bounds, which on the 4-DOF 3D model ran
            into a divergent restoration.

        Returns
        -------
        dict with design, t (N), X (fixed speeds), sections (warm starts updated to the
        solution), status, success, iterations, time, evaluations, active.
        """
        s = self.settings
        limits = s.limits if limits is None else limits
        hb, m = self.hb_nlp, self.model
        sections = list(sections)
        ng, ns = len(grid), len(sections)
        npt = ng + ns
        nx, nf, nc = hb.n_x, len(self.free), m.n_force
        F_ref = float(t_scale or 1.0)
        smooth = eps is not None and m.n_hyst > 0
        e = 0.0 if eps is None else float(eps)
        fp = self.point_function(smooth)
        # one map over the fixed speeds (Omega a constant) and one over the sections (Omega a variable)
        fmap = fp.map(ng, "serial")
        smap = fp.map(ns, "serial") if ns else None
        oscale = np.array([c.omega_scale for c in sections])
        Om = ca.DM(np.asarray(grid, float)).T

        def points(Xf, Xs, Ws, pp):
            out = fmap(Xf, Om, pp, e)
            if not ns:
                return out
            return [ca.horzcat(a, b) for a, b in zip(out, smap(Xs, Ws * ca.DM(oscale).T, pp, e))]

        u = ca.MX.sym("u", nf)
        t = ca.MX.sym("t")
        X = ca.MX.sym("X", nx, ng)
        Xs = ca.MX.sym("Xs", nx, ns)
        Ws = ca.MX.sym("Ws", 1, ns)  # section speeds, in units of omega_scale
        samples = s.surrogate == "samples"
        A = ca.MX.sym("A", nc, npt) if samples else ca.MX(0, npt)
        Sel = np.zeros((hb.n_p, nf))
        for j, i in enumerate(self.idx):
            Sel[i, j] = 1.0
        base = np.array(self.model.param_values, float)
        base[self.idx] = 0.0
        p = ca.DM(base) + ca.mtimes(ca.DM(Sel), ca.DM(self.lo) + ca.DM(self.hi - self.lo) * u)
        R, Q, Fs = points(X, Xs, Ws, p)
        g, lbg, ubg, kinds = [], [], [], []

        def add(expr, lb, ub, kind):
            expr = ca.vec(expr)
            n = expr.numel()
            g.append(expr)
            lbg.append(np.broadcast_to(lb, n).astype(float) if np.ndim(lb) else np.full(n, lb, float))
            ubg.append(np.broadcast_to(ub, n).astype(float) if np.ndim(ub) else np.full(n, ub, float))
            kinds.append((kind, n))

        add(R, 0.0, 0.0, "hb")
        if ns:
            Nrm = ca.DM(np.array([c.n for c in sections]).T)  # (n_x + 1) x ns
            Z = ca.DM(np.array([c.z for c in sections]).T)
            add(ca.sum1(Nrm * (ca.vertcat(Xs, Ws) - Z)), 0.0, 0.0, "section")
        nl = len(limits)
        if nl:
            # sampled max underestimates a harmonic of order H by up to 1 - cos(pi H / n_s): tighten by it
            shrink = math.cos(math.pi * hb.H / self.n_s)
            lim = np.array([limits[d] for d in limits]) * shrink
            Qr = ca.reshape(Q, nl, self.n_s * npt)
            scaled = Qr / ca.repmat(ca.DM(lim), 1, self.n_s * npt)
            add(scaled, -1.0, 1.0, "limit")
        if samples:
            Fr = ca.reshape(Fs, nc, self.n_s * npt) / F_ref
            Arep = ca.kron(A, ca.DM.ones(1, self.n_s))
            add(Arep - Fr, 0.0, np.inf, "amp")
            add(Arep + Fr, 0.0, np.inf, "amp")
            tot = ca.sum1(A ** 2)
        else:
            Fh = ca.reshape(Fs, nc * 2, npt) / F_ref
            tot = ca.sum1(Fh ** 2)
        add(t ** 2 - tot, 0.0, np.inf, "objective")
        w = ca.vertcat(u, t, ca.vec(A), ca.vec(X), ca.vec(Xs), ca.vec(Ws))
        nw = w.numel()
        lbw = np.full(nw, -np.inf)
        ubw = np.full(nw, np.inf)
        lbw[:nf], ubw[:nf] = 0.0, 1.0
        lbw[nf] = 0.0
        if ns:
            lbw[nw - ns:] = s.omega_min / oscale
            ubw[nw - ns:] = s.omega_max / oscale
        nlp = {"x": w, "f": t, "g": ca.vertcat(*g)}
        opts = {"ipopt.linear_solver": "mumps", "ipopt.tol": s.tol, "ipopt.max_iter": s.max_iter,
                "ipopt.print_level": s.print_level, "print_time": False, "ipopt.sb": "yes",
                "ipopt.hessian_approximation": s.hessian, "ipopt.mu_strategy": "adaptive",
                "ipopt.acceptable_tol": 1e-6, "ipopt.acceptable_iter": 10}
        nlbg = sum(len(v) for v in lbg)
        warm = warm if warm is not None and len(warm["w"]) == nw and len(warm["lam_g"]) == nlbg else None
        if warm is not None:
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                         "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_slack_bound_push": 1e-9,
                         "ipopt.warm_start_mult_bound_push": 1e-9})
        solver = ca.nlpsol("design", "ipopt", nlp, opts)
        # warm start: the surrogate at the start defines t and A
        Ys0 = np.array([c.y0 for c in sections]).T.reshape(nx + 1, ns)
        fs0 = [np.asarray(v) for v in points(X0, Ys0[:nx], Ys0[nx:], self.p_of(design0))]
        if samples:
            A0 = _amp_from(fs0[2], nc, npt, self.n_s) / F_ref
            t0v = float(np.sqrt(np.max(np.sum(A0 ** 2, axis=0))))
        else:
            Fh0 = fs0[2].reshape(nc * 2, npt, order="F") / F_ref
            A0 = np.zeros((0, npt))
            t0v = float(np.sqrt(np.max(np.sum(Fh0 ** 2, axis=0))))
        w0 = np.concatenate([self.to_u(design0), [t0v * 1.001], A0.ravel(order="F"),
                             np.asarray(X0).ravel(order="F"), Ys0[:nx].ravel(order="F"), Ys0[nx]])
        args = {}
        if warm is not None:
            w0 = np.array(warm["w"], float)
            args = {"lam_x0": warm["lam_x"], "lam_g0": warm["lam_g"]}
        t_start = time.perf_counter()
        sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg), **args)
        interrupt.check()  # CasADi ends IPOPT on Ctrl-C/SIGTERM but swallows it: stop the command (issue 13)
        wall = time.perf_counter() - t_start
        st = solver.stats()
        wv = np.asarray(sol["x"]).ravel()
        gv = np.asarray(sol["g"]).ravel()
        design = self.from_u(wv[:nf])
        calls = sum(int(st.get(k, 0) or 0) for k in ("n_call_nlp_g", "n_call_nlp_jac_g", "n_call_nlp_hess_l"))
        na = int(A.numel())
        Xo = wv[nf + 1 + na:nf + 1 + na + nx * ng].reshape(nx, ng, order="F")
        Xso = wv[nf + 1 + na + nx * ng:nw - ns].reshape(nx, ns, order="F")
        Wso = wv[nw - ns:]
        sections = [dataclasses.replace(c, y0=np.append(Xso[:, j], Wso[j])) for j, c in enumerate(sections)]
        omegas = np.concatenate([np.asarray(grid, float), Wso * oscale])
        # which constraints are active at the solution
        active = []
        for j, n in enumerate(self.free):
            if wv[j] <= 1e-6:
                active.append(f"{n} at lower bound {self.lo[j]:g}")
            elif wv[j] >= 1 - 1e-6:
                active.append(f"{n} at upper bound {self.hi[j]:g}")

        def where(k):
            return f"{omegas[k] * RPM:.1f} rpm" + (" (section)" if k >= ng else "")

        off = 0
        for kind, n in kinds:
            if kind == "limit":
                vals = np.abs(gv[off:off + n]).reshape(nl, self.n_s * npt, order="F")
                for r, d in enumerate(limits):
                    if vals[r].max() >= 1 - 1e-4:
                        active.append(f"|{d}| <= {limits[d]:g} at {where(int(np.argmax(vals[r])) // self.n_s)}")
            off += n
        tv = wv[nf] * F_ref
        # speeds where the epigraph is active (the peaks the design balances)
        if samples:
            Ft = np.sqrt(np.sum(wv[nf + 1:nf + 1 + na].reshape(nc, npt, order="F") ** 2, axis=0)) * F_ref
        else:
            Fh = np.asarray(points(Xo, Xso, Wso[None, :], self.p_of(design))[2])
            Ft = np.sqrt(np.sum(Fh.reshape(nc * 2, npt, order="F") ** 2, axis=0))
        active += [f"F_total = max at {where(k)}" for k in np.where(Ft >= tv * (1 - 1e-4))[0]]
        status = st.get("return_status", "unknown")
        return {"design": design, "t": float(tv), "X": Xo, "sections": sections, "status": status,
                "success": bool(st.get("success")), "iterations": int(st.get("iter_count", 0)), "time_s": wall,
                "evaluations": int(calls) * npt, "active": active, "grid_points": ng, "section_points": ns,
                "F_total_grid": Ft, "omega_points": omegas, "eps": eps,
                "warm": {"w": wv, "lam_x": np.asarray(sol["lam_x"]).ravel(), "lam_g": np.asarray(sol["lam_g"]).ravel()}}


def _amp_from(Fs, nc, ng, ns):
    """max_k |F_c(tau_k) - mean| per component and grid point from the mapped output."""
    # map stacks each point's (nc x ns) block horizontally: column i ns + k
    F = np.asarray(Fs).reshape(nc, ng, ns)
    return np.max(np.abs(F), axis=2)


@dataclass
class Section:
    """An NLP point whose speed is free, pinned to a verified branch by a pseudo-arc-length section.

    The point y = (X, w), w = Omega / omega_scale (the continuation's scaled coordinates,
    X the scaled coefficients of the NLP's HB), satisfies n . (y - z) = 0: the hyperplane
    through the branch point z normal to the branch's unit tangent n there.

    Attributes
    ----------
    z : np.ndarray
        Branch point (X, w), length n_x + 1.
    n : np.ndarray
        Unit tangent of the branch at z, same coordinates.
    omega_scale : float
        rad/s per unit of w.
    column : str
        Output column whose peak it resolves (``F_total`` or ``max_<dof>``).
    y0 : np.ndarray
        Warm start (X, w): z, or the last NLP solution on this section.
    """

    z: np.ndarray
    n: np.ndarray
    omega_scale: float
    column: str
    y0: np.ndarray

    @property
    def omega(self) -> float:
        """Speed of the warm start, rad/s."""
        return float(self.y0[-1] * self.omega_scale)


def _folds_near(fr, omega: float, width: float = 0.05) -> list:
    """Folds of the branch ``fr`` within relative speed ``width`` of ``omega`` (rad/s)."""
    return [f for f in (fr.folds or ()) if abs(f.omega / omega - 1.0) <= width]


def branch_sections(fr, columns: dict, count: int, window: float, margin: float = 0.01,
                    width: float = 0.05) -> tuple:
    """Sections around the peaks of ``columns`` that lie on or near a fold of the branch ``fr``.

    Parameters
    ----------
    fr : FrequencyResponse
        The verified branch, in the NLP's HB discretisation.
    columns : dict
        Column name -> values along the branch (one per point of ``fr``), e.g. ``F_total``.
    count : int
        Sections per peak: the peak point and count // 2 on either side, evenly spaced in
        arc length over the stretch where the column stays >= (1 - window) x the peak.
    window : float
        Relative drop from the peak value that bounds the stretch.
    margin : float
        Relative widening of the multi-valued speed interval returned for each peak.
    width : float
        A peak is folded when the branch runs backwards there (dOmega/ds <= 0) or a fold
        lies within this relative speed of it.

    Returns
    -------
    (list of Section, list of (float, float), int)
        The sections (one per branch point, shared by columns); for each folded peak the
        speed interval (rad/s) spanned by the folds near it, widened by ``margin`` on both
        sides, where fixed speeds are to be dropped (they would block the NLP, see the
        module doc); the HB Jacobian evaluations spent on the tangents.
    """
    if count <= 0 or len(fr) < 3:
        return [], [], 0
    oscale = fr.settings.omega_scale or (fr.settings.omega_max - fr.settings.omega_min)
    F = _Counter(fr.hb, fr.p, oscale)
    Y = np.hstack([fr.x, fr.omega[:, None] / oscale])
    seg = fr.segment if fr.segment is not None and len(fr.segment) == len(fr) else np.zeros(len(fr), int)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Y, axis=0), axis=1))])
    chosen = {}
    drop = []
    for col, v in columns.items():
        v = np.asarray(v, float)
        top = float(np.nanmax(v))
        peaks = [i for i in range(1, len(v) - 1) if v[i] >= v[i - 1] and v[i] > v[i + 1] and v[i] >= 0.5 * top]
        for i in sorted(peaks, key=lambda i: -v[i])[:3]:
            if fr.tangent_omega[i] > 0 and not _folds_near(fr, fr.omega[i], width):
                continue  # one solution at this speed: a fixed-speed point sees the peak
            floor = (1.0 - window) * v[i]
            a = b = i
            while a > 0 and seg[a - 1] == seg[i] and v[a - 1] >= floor:
                a -= 1
            while b < len(v) - 1 and seg[b + 1] == seg[i] and v[b + 1] >= floor:
                b += 1
            m = count // 2
            targets = np.concatenate([np.linspace(s[a], s[i], m + 1)[:-1], [s[i]],
                                      np.linspace(s[i], s[b], m + 1)[1:]])
            for st in targets:
                j = a + int(np.argmin(np.abs(s[a:b + 1] - st)))
                chosen.setdefault(j, col)
            # the multi-valued speeds: between the folds near the peak
            near = [f.omega for f in _folds_near(fr, fr.omega[i], width)
                    if seg[min(f.index, len(fr) - 1)] == seg[i]]
            om = near + [float(fr.omega[i])] if near else list(fr.omega[a:b + 1])
            drop.append((min(om) * (1.0 - margin), max(om) * (1.0 + margin)))
    out = []
    for j in sorted(chosen):
        # the continuation's tangent: null vector of [dR/dX, dR/dw], oriented along the branch
        lo, hi = max(j - 1, 0), min(j + 1, len(fr) - 1)
        sec = Y[hi] - Y[lo]
        sec /= max(np.linalg.norm(sec), 1e-300)
        _, Jx, Jo = F(Y[j])
        with np.errstate(invalid="ignore", divide="ignore"):
            t = bordered_tangent(np.hstack([Jx, Jo[:, None]]), sec)
        if not np.all(np.isfinite(t)):
            t = sec  # a corner of the piecewise-smooth branch: the secant is the tangent there
        if t @ sec < 0:
            t = -t
        out.append(Section(Y[j].copy(), t, float(oscale), chosen[j], Y[j].copy()))
    return out, drop, len(out)


def _fold_note(ver: Verification, width: float = 0.05) -> str:
    """Why a refined grid may not close the gap: the response folds near its verified peak."""
    fr = ver.response
    if fr is None or not fr.folds or not math.isfinite(ver.max_total_force_rpm):
        return ""
    near = _folds_near(fr, ver.max_total_force_rpm / RPM, width)
    if not near:
        return ""
    return (f" (the verified response folds near its peak, e.g. at {near[0].rpm:.1f} rpm: there are several "
            "solutions at those speeds; fold sections (fold_sections) pin NLP points to the branch there, "
            "but a section or a fixed speed meeting a fold can stop the NLP short of the optimum)")


def _fold_stops(grid, fr, rel: float = 1e-3) -> list:
    """Fixed speeds of ``grid`` (rad/s) within ``rel`` of a fold of the branch ``fr``.

    A fixed-speed point on a sheet of a fold cannot follow the design once the fold
    passes its speed (the sheet ends there): an NLP optimum with a fold on a grid speed
    may be that obstruction rather than a minimum.
    """
    folds = np.array([f.omega for f in (fr.folds if fr is not None else ())])
    if not len(folds):
        return []
    return [float(w) for w in grid if np.min(np.abs(folds / w - 1.0)) <= rel]


def _section_stops(hb, sections, p, cos_min: float = 0.25) -> list:
    """Speeds (rad/s) of the NLP's section points where the branch is nearly tangent to the section.

    There the section point folds with respect to the design (it cannot follow a further
    change), so the NLP may have stopped on that obstruction rather than at a minimum.
    """
    out = []
    for c in sections:
        t = _null_direction(_Counter(hb, p, c.omega_scale), c.y0)
        if abs(float(c.n @ t)) < cos_min:
            out.append(float(c.y0[-1] * c.omega_scale))
    return out


def _outside(grid, intervals):
    """The speeds of ``grid`` outside every (lo, hi) of ``intervals`` (rad/s)."""
    g = np.asarray(grid, float)
    keep = np.ones(len(g), bool)
    for lo, hi in intervals:
        keep &= (g < lo) | (g > hi)
    return g[keep]


def _interp_columns(grid, X, new):
    """Columns of X (one per speed of the sorted ``grid``) interpolated linearly onto ``new``."""
    g = np.asarray(grid, float)
    return np.vstack([np.interp(new, g, row) for row in np.asarray(X)])


def _branch_guess(fr, w: float, hb: HarmonicBalance) -> np.ndarray:
    """HB coefficients of ``hb`` at speed ``w`` (rad/s) from a branch ``fr``.

    Linear interpolation on the first stretch of the branch that crosses ``w`` (its nearest
    point if none does); a branch with more harmonics is truncated (harmonic-major layout:
    its first n_x entries are the lower harmonics), one with fewer padded with zeros.
    """
    xs = fr.x[:, :hb.n_x]
    if xs.shape[1] < hb.n_x:
        xs = np.hstack([xs, np.zeros((xs.shape[0], hb.n_x - xs.shape[1]))])
    om = fr.omega
    if not len(om):
        return hb.zero()
    for j in range(len(om) - 1):
        a, b = om[j], om[j + 1]
        if min(a, b) <= w <= max(a, b) and a != b:
            f = (w - a) / (b - a)
            return (1 - f) * xs[j] + f * xs[j + 1]
    return xs[int(np.argmin(np.abs(om - w)))].copy()


def _unique(g, lo, hi, rel=1e-6):
    g = np.sort(np.clip(np.asarray(g, float), lo, hi))
    keep = [g[0]]
    for v in g[1:]:
        if v - keep[-1] > rel * max(1.0, abs(v)):
            keep.append(v)
    return np.array(keep)


def _smooth_march_function(n: int, weights) -> ca.Function:
    """SX Function (s[N], kd, muN, eps) -> f[N]: the Jenkins return map with a smooth saturation.

    clip(z, -m, m) becomes smin(smax(z, -m), m) with smax(a, b) = (a + b + sqrt((a - b)^2 + d^2)) / 2,
    d = eps m: exact as eps -> 0, and C-infinity for eps > 0.
    """
    s = ca.SX.sym("s", n)
    kd, mu, eps = ca.SX.sym("kd"), ca.SX.sym("muN"), ca.SX.sym("eps")
    d2 = (eps * mu) ** 2
    smax = lambda a, b: 0.5 * (a + b + ca.sqrt((a - b) ** 2 + d2))  # noqa: E731
    smin = lambda a, b: 0.5 * (a + b - ca.sqrt((a - b) ** 2 + d2))  # noqa: E731
    mean = _period_mean(s, n, weights)
    f = _march([s[j] for j in range(n)], kd, mu, smin, smax, mean)
    return ca.Function("jenkins_march_smooth", [s, kd, mu, eps], [ca.vertcat(*f)])


def _signals(hb: HarmonicBalance, x, omega, p, tau, weights, eps):
    """Signals of :meth:`HarmonicBalance.signals`, with the smoothed Jenkins map when eps is given."""
    if eps is None:
        return hb.signals(x, omega, p, tau, weights)
    smooth = _smooth_march_function(len(tau), weights)
    return hb.signals(x, omega, p, tau, weights, march=lambda s, kd, mu: smooth(s, kd, mu, eps))


# ------------------------------------------------------------------ driver
@dataclass
class DesignResult:
    """Outcome of :func:`optimize`.

    Attributes
    ----------
    success : bool
        IPOPT converged, the verified peak agrees with the NLP's to ``verify_tol``
        and the verified design is feasible.
    message : str
        What happened (IPOPT status, refinements, verification, infeasibility).
    design : dict
        The best verified design (free parameter -> value); the start if nothing better.
    verified : Verification
        Its full-continuation verification (the reported numbers).
    start : Verification
        The starting design, verified.
    solves : list of dict
        Every IPOPT solve: status, iterations, time, grid size, eps, NLP objective.
    evaluations : dict
        Model evaluations: ``nlp`` (IPOPT calls x grid points), ``continuation``
        (warm starts and verifications), ``total``.
    wall_time : float
        Seconds.
    limits : dict
        Displacement limits used.
    """

    success: bool
    message: str
    design: dict
    verified: Verification
    start: Verification
    solves: list
    evaluations: dict
    wall_time: float
    limits: dict

    def to_dict(self) -> dict:
        v = self.verified
        last = self.solves[-1] if self.solves else {}
        return {
            "success": self.success, "message": self.message, "design": dict(self.design),
            "max_total_force_N": v.max_total_force_N, "max_total_force_rpm": v.max_total_force_rpm,
            "max_peak_force_N": v.max_peak_force_N,
            "max_displacement": {d: {"value": v.max_displacement[d], "limit": self.limits.get(d),
                                     "max_abs_mean": v.max_mean[d],
                                     "active": (d in self.limits and v.max_displacement[d]
                                                >= self.limits[d] * (1 - 1e-3))}
                                 for d in v.max_displacement},
            "feasible": v.feasible, "verified_over_whole_range": v.complete, "verification": v.message,
            "active_constraints": last.get("active", []),
            "nlp_max_total_force_N": last.get("t"),
            # no solve: the NLP was skipped (unverifiable start), which is not an IPOPT status
            "ipopt": {"status": last.get("status", "not run"),
                      "iterations": sum(s["iterations"] for s in self.solves),
                      "time_s": sum(s["time_s"] for s in self.solves), "solves": len(self.solves)},
            "solves": [{k: s[k] for k in ("status", "iterations", "time_s", "grid_points", "section_points", "eps",
                                          "t", "evaluations")} for s in self.solves],
            "model_evaluations": dict(self.evaluations),
            "wall_time_s": self.wall_time,
            "start": self.start.summary(self.limits),
        }


def _best(cands, limits):
    feas = [c for c in cands if c.feasible and math.isfinite(c.max_total_force_N)]
    if feas:
        return min(feas, key=lambda c: c.max_total_force_N)
    ok = [c for c in cands if math.isfinite(c.max_total_force_N)] or cands
    return min(ok, key=lambda c: (not c.complete, c.violation(limits), c.max_total_force_N))


def optimize(problem: DesignProblem, start: dict | None = None, limits: dict | None = None,
             log=None) -> DesignResult:
    """Solve the min-max design NLP with grid refinement until the verified peak agrees.

    Parameters
    ----------
    problem : DesignProblem
    start : dict, optional
        Starting design (default ``settings.start``).
    limits : dict, optional
        Displacement limits (default ``settings.limits``), e.g. for the Pareto sweep.
    log : callable, optional
        Called with progress lines.
    """
    t0 = time.perf_counter()
    s = problem.settings
    limits = dict(s.limits if limits is None else limits)
    say = log or (lambda msg: None)
    ev0 = problem.evaluations
    design = dict(s.start if start is None else start)
    ver0 = problem.verify(design, limits)
    say(f"start {_fmt(design)}: max F_total {ver0.max_total_force_N:.6g} N ({ver0.message[:60]})")
    cands = [ver0]
    solves = []
    nlp_evals = 0
    ws_evals = 0

    def result(success, message):
        best = _best(cands, limits)
        n = 0
        if s.polish and best.complete and solves:
            found, n = polish(problem, best, limits, s.polish)
            cands.extend(found)
            new = _best(cands, limits)
            if new is not best and new.feasible:
                say(f"  polish ({n} verified evaluations): {_fmt(new.design)} max F_total "
                    f"{new.max_total_force_N:.6g} N (NLP design {best.max_total_force_N:.6g} N)")
                message += (f"; polished by {n} verified evaluations (Nelder-Mead): "
                            f"{best.max_total_force_N:.6g} -> {new.max_total_force_N:.6g} N")
            else:
                message += f"; polish ({n} verified evaluations) found no better feasible design"
            best = new
        ev = {"nlp": nlp_evals, "continuation": problem.evaluations - ev0 + ws_evals}
        ev["total"] = ev["nlp"] + ev["continuation"]
        ev["polish_verifications"] = n
        if not best.feasible and limits:
            # is a limit attainable at all? the least any verified design reached
            low = {d: min(c.max_displacement.get(d, float("inf")) for c in cands) for d in limits}
            bad = [f"max |{d}| >= {low[d]:.4g} (limit {limits[d]:g})" for d in limits
                   if low[d] > limits[d] * (1 + s.feasibility_tol)]
            if bad:
                message += (f"; of the {len(cands)} designs verified none met " + ", ".join(bad)
                            + ": the limit may be unattainable within the bounds")
        return DesignResult(success, message, dict(best.design), best, ver0, solves, ev,
                            time.perf_counter() - t0, limits)

    if not len(ver0.response.omega):
        return result(False, f"no solution at the starting design: {ver0.message}")
    if problem.mechanism and not ver0.complete:
        # an optimum could never be verified over the range: do not spend an NLP on it
        return result(False, "the starting design cannot be verified: " + ver0.message + "; the NLP is not "
                      "attempted because no design of this gravity-free nonlinear model can be verified over "
                      "the speed range (use the linearised model, which the thesis's numbers match, or "
                      "gravity = true)")
    F_ref = ver0.max_total_force_N if math.isfinite(ver0.max_total_force_N) and ver0.max_total_force_N > 0 else 1.0
    # grid windows and warm start in the NLP's own discretisation (a richer branch truncated
    # to fewer harmonics is not a solution of the poorer one)
    ver0_g = ver0 if problem.hb_nlp is problem.hb else problem.verify(design, limits, hb=problem.hb_nlp)
    grid, secs, drop, e = problem.sectioned(problem.initial_grid(ver0_g), ver0_g, limits)
    ws_evals += e
    X, e = problem.warm_start(ver0_g.response, grid, design)
    ws_evals += e
    hyst = problem.model.n_hyst > 0
    seq = list(s.smoothing) if hyst else []
    if not seq or s.exact_final:
        seq.append(None)
    msg = []
    full = True  # run the whole smoothing homotopy (first solve, and restarts from the start design)
    for level in range(s.max_refinements + 1):
        sol = None
        for eps in (seq if full else seq[-1:]):
            # the next smoothing stage on the same grid starts from this one's primal-dual point
            sol = problem.solve_nlp(grid, X, design, limits, F_ref, eps, secs, warm=sol["warm"] if sol else None)
            nlp_evals += sol["evaluations"]
            solves.append(sol)
            say(f"  IPOPT {sol['status']} ({sol['iterations']} it, {sol['time_s']:.2f} s, {len(grid)} speeds"
                f"{f' + {len(secs)} fold sections' if secs else ''}{'' if eps is None else f', eps {eps:g}'}): "
                f"{_fmt(sol['design'])} t = {sol['t']:.6g} N")
            if sol["status"] in ("Infeasible_Problem_Detected", "Restoration_Failed", "Invalid_Number_Detected"):
                break
            X, design, secs = sol["X"], sol["design"], sol["sections"]
        miss = problem.missing_resonances(grid, sol["design"]) if sol["success"] else []
        miss = list(_outside(miss, drop))  # inside a fold the sections stand for the fixed speeds
        if miss and level < s.max_refinements:
            # the NLP moved a (narrow, possibly unbounded) resonance off the grid: put it on and re-solve
            say("  natural frequencies of the NLP design off the grid: "
                + ", ".join(f"{w:.4g}" for w in miss) + " rad/s; re-solving with them")
            new = _outside(_unique(list(grid) + problem.resonance_speeds([sol["design"]]), s.omega_min,
                                   s.omega_max), drop)
            X, grid = _interp_columns(grid, sol["X"], new), new
            design = sol["design"]
            full = False
            continue
        ver = problem.verify(sol["design"], limits)
        cands.append(ver)
        # the grid is judged in the NLP's own discretisation (nlp_harmonics / nlp_points)
        ver_g = ver if problem.hb_nlp is problem.hb else problem.verify(sol["design"], limits, hb=problem.hb_nlp)
        gap = ver_g.max_total_force_N / sol["t"] - 1.0 if sol["t"] > 0 else float("inf")
        say(f"  verified: max F_total {ver.max_total_force_N:.6g} N at {ver.max_total_force_rpm:.1f} rpm"
            + ("" if ver_g is ver else f" (NLP's H = {problem.hb_nlp.H}: {ver_g.max_total_force_N:.6g} N)")
            + f" (gap {100 * gap:+.3f} %), feasible {ver.feasible}")
        if sol["status"] == "Infeasible_Problem_Detected":
            return result(False, "IPOPT: infeasible problem detected: no design within the bounds satisfies "
                                 "the displacement limits " + _fmt(limits) + "; best verified design written")
        if not sol["success"] and sol["status"] != "Solved_To_Acceptable_Level":
            return result(False, f"IPOPT failed ({sol['status']}); best verified design written")
        if not ver.complete and problem.mechanism:
            return result(False, "optimum found by the NLP on the speed grid, but " + ver.message)
        if not ver.complete and len(ver.response.omega):
            # the branch stops where the design fails (e.g. unbounded resonance): resolve that speed
            top = float(np.max(ver.response.omega))
            if any(abs(top - w) <= 1e-6 * top for w in grid) and level:
                return result(False, "the verified branch of the NLP optimum stops at a grid speed "
                                     f"({top:.5g} rad/s): " + ver.message + "; best verified design written")
            grid = _unique(list(grid) + list(top * (1 + np.linspace(-0.01, 0.01, s.peak_points))),
                           s.omega_min, s.omega_max)
            grid, secs, drop, e = problem.sectioned(grid, ver0_g, limits)
            X, e2 = problem.warm_start(ver0_g.response, grid, ver0.design)
            ws_evals += e + e2
            design = dict(ver0.design)
            full = True
            continue
        stops = _fold_stops(grid, ver_g.response)
        if stops:
            say("  a fold of the verified branch sits on the fixed speed(s) "
                + ", ".join(f"{w * RPM:.2f}" for w in stops) + " rpm: the NLP may be stopped there")
        tangent = _section_stops(problem.hb_nlp, sol["sections"], problem.p_of(sol["design"]))
        if tangent:
            say("  the branch is tangent to the section(s) at " + ", ".join(f"{w * RPM:.2f}" for w in tangent)
                + " rpm: the NLP may be stopped there")
            stops = stops + tangent
        if gap <= s.verify_tol and ver_g.violation(limits) <= s.feasibility_tol and not stops:
            msg.append(f"converged after {level} refinement(s): verified peak within "
                       f"{100 * max(gap, 0):.3f} % of the NLP's")
            best = _best(cands, limits)
            ok = best.feasible
            if not ok:
                msg.append("but the verified design is infeasible: " + best.message)
            return result(ok, "; ".join(msg))
        # the branch has moved with the design: new sections through its points
        grid, secs, drop, e = problem.sectioned(problem.refine(grid, ver_g, level + 1), ver_g, limits,
                                                [(w * (1 - 1e-3), w * (1 + 1e-3)) for w in stops])
        full = False
        X, e2 = problem.warm_start(ver_g.response, grid, sol["design"])
        ws_evals += e + e2
        design = sol["design"]
    if not cands[-1].complete:
        return result(False, "the verified branch of the last NLP optimum is incomplete: " + cands[-1].message)
    return result(False, f"verified peak still {100 * gap:.3f} % above the NLP's after "
                         f"{s.max_refinements} refinements" + _fold_note(ver_g) + "; best verified design written")


def _penalised(ver: Verification, limits: dict, F_ref: float) -> float:
    """Verified max F_total plus F_ref (10 v + 100 incomplete), v the largest relative excess."""
    return _force(ver) + F_ref * (10.0 * ver.violation(limits) + (0.0 if ver.complete else 100.0))


def _force(ver: Verification) -> float:
    """Verified max F_total, 1e6 N where there is none (no branch)."""
    return ver.max_total_force_N if math.isfinite(ver.max_total_force_N) else 1e6


def polish(problem: DesignProblem, start: Verification, limits: dict, budget: int) -> tuple:
    """Bounded Nelder-Mead on the verified objective from ``start`` (at most ``budget`` verifications).

    The objective is the verified max F_total plus the baseline's penalty
    F_start (10 v + 100 incomplete), v the largest relative displacement excess.

    Returns
    -------
    (list of Verification, int)
        Every design verified, and their number.
    """
    from scipy.optimize import minimize

    F0 = start.max_total_force_N
    found = []

    def obj(u):
        ver = problem.verify(problem.from_u(u), limits)
        found.append(ver)
        return _penalised(ver, limits, F0)

    u0 = problem.to_u(start.design)
    n = len(u0)
    simplex = [u0]
    for i in range(n):
        u = u0.copy()
        # 5 % of the box, inward from a bound
        u[i] += 0.05 if u[i] <= 0.5 else -0.05
        simplex.append(u)
    minimize(obj, u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * n,
             options={"maxfev": int(budget), "initial_simplex": np.array(simplex), "xatol": 1e-4,
                      "fatol": 1e-4 * max(F0, 1e-12)})
    return found, len(found)


def perturbations(problem: DesignProblem, design: dict, steps=(0.01, 0.03), limits: dict | None = None) -> list:
    """KKT sanity of a verified optimum: ``design`` moved by +-step of its box along each parameter.

    Moves that would leave the box are skipped (a parameter at a bound moves inward only).

    Returns
    -------
    list of Verification
        One per move, in the order step, parameter, sign.
    """
    u0 = problem.to_u(design)
    out = []
    for step in steps:
        for i in range(len(u0)):
            for sgn in (-1.0, 1.0):
                u = u0.copy()
                u[i] += sgn * step
                if 0.0 <= u[i] <= 1.0:
                    out.append(problem.verify(problem.from_u(u), limits))
    return out


def _fmt(d: dict) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in d.items())


# --------------------------------------------------------------- baseline
@dataclass
class BaselineResult:
    """Differential evolution on continuation-evaluated max F_total (the thesis used a GA).

    Attributes
    ----------
    design : dict
        Best member.
    objective : float
        Its penalised objective, N.
    verified : Verification
        Its verification (the same continuation, repeated for the record).
    evaluations : int
        Model evaluations (sum over the continuations of all members).
    continuations : int
        Members evaluated.
    wall_time : float
        Seconds.
    message : str
        scipy's message and the cost bound used.
    trace : list of dict
        Per generation: continuations, model evaluations and seconds so far, best objective (N).
    target_reached : dict or None
        With a ``target``: the trace entry of the first generation whose best objective was
        at or below it (None if never).
    """

    design: dict
    objective: float
    verified: Verification
    evaluations: int
    continuations: int
    wall_time: float
    message: str
    trace: list = field(default_factory=list)
    target_reached: dict | None = None

    def to_dict(self, limits) -> dict:
        return {"design": self.design, "objective_N": self.objective,
                "max_total_force_N": self.verified.max_total_force_N,
                "max_total_force_rpm": self.verified.max_total_force_rpm, "feasible": self.verified.feasible,
                "model_evaluations": self.evaluations, "continuations": self.continuations,
                "wall_time_s": self.wall_time, "message": self.message, "target_reached": self.target_reached}


def baseline(problem: DesignProblem, limits: dict | None = None, maxiter: int | None = None,
             popsize: int | None = None, seed: int | None = None, target: float | None = None,
             max_points: int | None = None) -> BaselineResult:
    """``scipy.optimize.differential_evolution`` with a displacement penalty.

    The cost is bounded: ``maxiter`` generations of ``popsize * n_free`` members
    (``baseline_maxiter``, ``baseline_popsize`` of the settings), no polishing,
    one process, and at most ``baseline_max_points`` continuation points per member.
    Penalty: F_ref (10 v + 100 incomplete), v the largest relative displacement excess.
    With ``target`` (N) the search stops at the first generation whose best objective is
    at or below it (evaluations-to-target, for the benchmark). ``max_points`` overrides
    ``baseline_max_points``.
    """
    from scipy.optimize import differential_evolution

    s = problem.settings
    limits = s.limits if limits is None else limits
    maxiter = s.baseline_maxiter if maxiter is None else maxiter
    popsize = s.baseline_popsize if popsize is None else popsize
    seed = s.seed if seed is None else seed
    t0 = time.perf_counter()
    ev0 = problem.evaluations
    count = {"n": 0}
    ref = {"F": None}
    cap = (s.baseline_max_points if max_points is None else max_points) or None
    trace = []
    hit = {"at": None}

    def obj(u):
        count["n"] += 1
        ver = problem.verify(problem.from_u(u), limits, max_points=cap)
        if ref["F"] is None:
            ref["F"] = _force(ver)
        return _penalised(ver, limits, ref["F"])

    n = len(problem.free)
    x0 = problem.to_u(s.start)

    def generation(intermediate_result):
        e = {"continuations": count["n"], "model_evaluations": problem.evaluations - ev0,
             "wall_time_s": time.perf_counter() - t0, "best_objective_N": float(intermediate_result.fun)}
        trace.append(e)
        if target is not None and e["best_objective_N"] <= target and hit["at"] is None:
            hit["at"] = e
            return True
        return False

    res = differential_evolution(obj, [(0.0, 1.0)] * n, maxiter=maxiter, popsize=popsize, seed=seed,
                                 polish=False, tol=1e-6, x0=x0, init="sobol" if n > 1 else "latinhypercube",
                                 updating="immediate", workers=1, callback=generation)
    evals = problem.evaluations - ev0
    wall = time.perf_counter() - t0
    design = problem.from_u(res.x)
    ver = problem.verify(design, limits)
    return BaselineResult(design, float(res.fun), ver, evals, count["n"], wall,
                          f"{res.message} (bounded: maxiter = {maxiter}, popsize = {popsize} x {n} free, "
                          f"no polishing, one process, <= {cap or problem.cont.max_points} continuation points "
                          "per member)"
                          + ("" if target is None else f"; target {target:.6g} N "
                             + ("reached" if hit["at"] else "not reached")), trace, hit["at"])


# ------------------------------------------------------------- multi-start
def _worker(doc, source, start, limits):
    cfg = from_dict(doc, source=source)
    prob = DesignProblem(cfg)
    r = optimize(prob, start=start, limits=limits)
    d = r.to_dict()
    d["start_design"] = start
    return d


def start_points(problem: DesignProblem, n: int) -> list:
    """The configured start plus n - 1 scrambled-Sobol points inside the bounds (seeded)."""
    from scipy.stats import qmc

    pts = [dict(problem.settings.start)]
    if n > 1:
        u = qmc.Sobol(len(problem.free), scramble=True, seed=problem.settings.seed).random(n - 1)
        pts += [problem.from_u(0.05 + 0.9 * ui) for ui in u]
    return pts


def multistart(problem: DesignProblem, n: int, workers: int | None = None, limits=None) -> tuple:
    """Run :func:`optimize` from ``n`` starts in separate processes (CasADi/IPOPT are not thread-safe).

    Returns (best DesignResult re-verified here, list of per-start dicts).
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    pts = start_points(problem, n)
    workers = max(1, min(len(pts), workers or os.cpu_count() or 1))
    doc, src = problem.config.raw, problem.config.source
    lim = problem.settings.limits if limits is None else limits
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        runs = list(ex.map(_worker, [doc] * len(pts), [src] * len(pts), pts, [lim] * len(pts)))
    ok = [r for r in runs if r["feasible"] and math.isfinite(r["max_total_force_N"] or math.nan)]
    pick = min(ok or runs, key=lambda r: r["max_total_force_N"] if r["max_total_force_N"] is not None else math.inf)
    return pick, runs


# ------------------------------------------------------------------ Pareto
def pareto(problem: DesignProblem, clearances, start: dict | None = None, log=None, verified=()) -> list:
    """epsilon-constraint sweep: the optimum for each clearance (m) of the ``pareto_dofs``.

    Sequential, from the loosest clearance to the tightest. Each solve starts from the best
    design verified so far (the configured start, every solve's start and optimum) that
    already meets the new clearance, or from the one closest to meeting it (``verified``:
    Verifications already at hand, e.g. of the start and the optimum, reused rather than
    recomputed). Started from the previous optimum, which a tighter
    clearance makes infeasible, the friction NLP wandered with a growing dual infeasibility
    (measured: opt_2d_friction at 22 mm, > 10 min and 4 GB without converging, against 37 s
    to 299.4 N from the configured start, which meets 22 mm).
    """
    s = problem.settings
    dofs = s.pareto_dofs or [d for d, v in s.limits.items() if v == max(s.limits.values())]
    out = []
    first = dict(s.start if start is None else start)
    # verified designs with complete branches; the configured start is one (often the
    # well-damped corner that meets tight clearances) even when the sweep starts elsewhere
    seeds = [first] + ([dict(s.start)] if dict(s.start) != first else [])
    known = {tuple(sorted(v.design.items())): v for v in verified}
    pool = [v for v in (known.get(tuple(sorted(d.items()))) or problem.verify(d, dict(s.limits)) for d in seeds)
            if v.complete]
    for L in sorted(clearances, reverse=True):
        lim = dict(s.limits)
        for d in dofs:
            lim[d] = float(L)
        cur = first
        if pool:
            excess = lambda v: max(v.max_displacement[d] / lim[d] - 1.0 for d in lim)  # noqa: E731
            ok = [v for v in pool if excess(v) <= s.feasibility_tol]
            pick = min(ok, key=lambda v: v.max_total_force_N) if ok else min(pool, key=excess)
            cur = dict(pick.design)
        r = optimize(problem, start=cur, limits=lim, log=log)
        pool += [v for v in (r.start, r.verified) if v.complete and math.isfinite(v.max_total_force_N)]
        out.append({"clearance_m": float(L), "dofs": dofs, "success": r.success, "message": r.message,
                    "design": r.design, "max_total_force_N": r.verified.max_total_force_N,
                    "max_total_force_rpm": r.verified.max_total_force_rpm, "feasible": r.verified.feasible,
                    "max_displacement": r.verified.max_displacement, "evaluations": r.evaluations["total"],
                    "start": cur})
    return out


# ------------------------------------------------------------------ output
def plot_design(path, curves, limits, dofs, title=""):
    """Displacement maxima and F_total vs rpm for labelled verifications ``curves``: [(label, Verification)]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import save_figure

    lim_dofs = [d for d in dofs if d in limits] or list(dofs[:2])
    fig, axes = plt.subplots(1, len(lim_dofs) + 1, figsize=(4.2 * (len(lim_dofs) + 1), 3.8))
    styles = ["-", "--", ":", "-."]
    for k, (label, v) in enumerate(curves):
        if v is None or v.table is None or not len(v.table["omega"]):
            continue
        tab = v.table
        for a, d in zip(axes[:-1], lim_dofs):
            a.plot(tab["rpm"], tab[f"max_{d}"] * 1e3, styles[k % 4], label=label)
        axes[-1].plot(tab["rpm"], tab["F_total"], styles[k % 4],
                      label=f"{label}: max {v.max_total_force_N:.1f} N")
    for a, d in zip(axes[:-1], lim_dofs):
        if d in limits:
            a.axhline(limits[d] * 1e3, color="k", lw=0.8, label="limit")
        a.set_xlabel("speed, rpm")
        a.set_ylabel(f"max |{d}|, mm")
        a.legend(fontsize=7)
    axes[-1].set_xlabel("speed, rpm")
    axes[-1].set_ylabel("F_total, N")
    axes[-1].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    p = save_figure(fig, path)
    plt.close(fig)
    return p


def plot_pareto(path, points, title=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.8))
    L = [p["clearance_m"] * 1e3 for p in points]
    F = [p["max_total_force_N"] for p in points]
    ax.plot(L, F, "o-")
    for p, x, y in zip(points, L, F):
        if not p["feasible"]:
            ax.plot(x, y, "rx", ms=10)
    ax.set_xlabel("clearance limit, mm")
    ax.set_ylabel("verified min max F_total, N")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    pth = save_figure(fig, path)
    plt.close(fig)
    return pth


def load_design_config(path, overrides=()) -> RunConfig:
    """Read a config with a ``[design]`` section (the run loader ignores that section)."""
    doc = apply_overrides(read_toml(path), overrides)
    return from_dict(doc, source=str(path))


def run_design(config: RunConfig, out_dir, starts: int = 1, with_baseline: bool = False,
               pareto_clearances=None, plots: bool = True, log=None) -> dict:
    """Everything ``wm-casadi optimize`` does; writes ``design.json`` (+ plots) into ``out_dir``.

    Returns the design.json document; its ``success`` decides the exit code.
    """
    from .io import write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prob = DesignProblem(config)
    s = prob.settings
    t0 = time.perf_counter()
    res = optimize(prob, log=log)
    doc = res.to_dict()
    if starts > 1:
        pick, runs = multistart(prob, starts)
        doc["multistart"] = [{"start": r["start_design"], "design": r["design"], "success": r["success"],
                              "max_total_force_N": r["max_total_force_N"], "feasible": r["feasible"],
                              "model_evaluations": r["model_evaluations"]["total"]} for r in runs]
        if (pick["feasible"] and pick["max_total_force_N"] < res.verified.max_total_force_N * (1 - 1e-6)
                or not res.verified.feasible and pick["feasible"]):
            ver = prob.verify(pick["design"])
            res = DesignResult(pick["success"], pick["message"] + f" (best of {starts} starts)", ver.design,
                               ver, res.start, res.solves, res.evaluations, res.wall_time, res.limits)
            doc.update({k: v for k, v in pick.items() if k not in ("start_design", "start")})
            doc["message"] = res.message
    thesis = prob.verify(s.thesis) if s.thesis else None
    if thesis is not None:
        doc["thesis_design"] = thesis.summary(s.limits)
        doc["optimum_vs_thesis_N"] = res.verified.max_total_force_N - thesis.max_total_force_N
    if with_baseline:
        b = baseline(prob)
        doc["baseline"] = b.to_dict(s.limits)
        doc["comparison"] = {
            "ipopt": {"max_total_force_N": doc["max_total_force_N"], "wall_time_s": doc["wall_time_s"],
                      "model_evaluations": doc["model_evaluations"]["total"]},
            "differential_evolution": {"max_total_force_N": b.verified.max_total_force_N,
                                       "wall_time_s": b.wall_time, "model_evaluations": b.evaluations}}
    if pareto_clearances:
        # the optimum and the configured start are verified already
        pts = pareto(prob, pareto_clearances, start=res.design, log=log, verified=[res.verified, res.start])
        doc["pareto"] = pts
        if plots:
            plot_pareto(out / "pareto.png", pts, f"{Path(config.source).name}: Pareto front (epsilon-constraint)")
    if not res.verified.complete and prob.mechanism:
        doc["warning"] = ("NOT VERIFIED over the whole speed range: the gravity-free nonlinear model is a "
                          "mechanism whose branch cannot be continued; numbers cover the speeds reached only")
    doc["model"] = {"kind": config.kind, **prob.definition.opts}
    doc["hb"] = asdict(config.hb)
    doc["settings"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.to_dict().items()}
    doc["evaluation_unit"] = ("one evaluation of the HB equations (residual and/or derivatives) at one "
                              "design and one speed; IPOPT: grid points x (g + jac_g + hess_l calls)")
    doc["total_wall_time_s"] = time.perf_counter() - t0
    if plots:
        curves = [("optimum", res.verified), ("start", res.start)] + ([("thesis", thesis)] if thesis else [])
        plot_design(out / "design.png", curves, s.limits, prob.model.dofs,
                    f"{Path(config.source).name}: verified responses (optimum vs start vs thesis design)")
    write_json(out / "design.json", doc)
    return doc
