"""The ``[design]`` section of a config: :class:`DesignSettings`, :func:`parse_design` and its checks."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from ..config import RunConfig
from ..errors import ConfigError

#: the usual design variables (MODEL.md section 7); any numeric parameter that enters the model's
#: equations may be free (:func:`designable`)
DESIGNABLE = ("k", "c", "kd", "muN", "theta_k", "theta_c", "kg1", "kg2", "kg3")

#: parameters a load case (``[[design.cases]]``) typically sets: the laundry mass and its position
CASE_PARAMS = ("m2", "e", "e1", "e_d")


@dataclass
class DesignSettings:
    """The ``[design]`` section of a config.

    Attributes
    ----------
    formulation : str
        ``"reduced"`` (default): IPOPT over the design variables only, every peak of the
        verified branch tracked by Newton with implicit-function gradients
        (:mod:`wm_casadi.design.reduced`); ``"simultaneous"``: all HB coefficients on a
        speed grid in one NLP (:mod:`wm_casadi.design.simultaneous`); ``"search"``: no NLP,
        the bounded Nelder-Mead on the verified objective alone (``polish`` verified designs;
        no multipliers), for models whose peaks the reduced NLP cannot yet track.
    converged_check : bool
        After the optimum, verify it again with H raised by 2 and N doubled until max
        F_total moves by less than ``converged_tol``; both numbers go into design.json.
    converged_tol : float
        Relative change that counts as converged in the discretisation (-).
    converged_max_harmonics, converged_max_points : int
        Largest H and N the converged check may use for a full continuation.
    neighbour_check : float
        After the optimum, move each free parameter by +- this fraction of the box (the moves
        that stay in it) and verify each design; design.json lists them and says whether one
        is better (0: no check). A check of the optimum's label by the exact model: the NLP's
        peaks cannot see a jump *down* of the verified max next to it (what a better neighbour
        leads to: ``neighbour_restarts``).
    neighbour_restarts : int
        When the neighbour check finds a lower verified max (or a lower bound of one) next to
        the optimum, the NLP is started again from the lowest such neighbour with its trust
        region at the check's step, at most this many times (0: report only). The best verified
        design of all runs is returned; the checks that led to a restart count in the
        evaluations (they are part of the search), the last one does not.
    converged_window_harmonics, converged_window_points : int
        Beyond those, largest H and N of levels that follow only the stretch of the branch
        where F_total is within 10 % of the max (from the last full level's solution lifted to
        the new H; :func:`~wm_casadi.design.verification.converged_verification`); 0: none.
    free : dict
        Free parameter -> (lower, upper) bound, in the parameter's unit
        (``[design.free] c = [10.0, 1000.0]``).
    start : dict
        Starting value of each free parameter (default: ``[params]``, clipped into the bounds).
    thesis : dict
        A reference design (parameter -> value) evaluated and plotted for comparison.
    limits : dict
        DOF name -> limit on max_tau |q_j(tau)| including the mean (m or rad).
    limit_from : dict
        DOF name -> lowest speed (rad/s) at which its limit applies (``[design.limit_from]``;
        default ``omega_min``). For a limit that the rigid-unbalance model cannot judge at low
        speed: below the laundry's satellisation speed sqrt(g / R) the load tumbles instead of
        turning with the drum as one mass, so a response there is not the machine's.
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
        ``"harmonic"`` or ``"samples"`` (see :mod:`wm_casadi.design.simultaneous`).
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
        hyperplane; see :mod:`wm_casadi.design.sections`) put around every verified peak of F_total or of a
        limited displacement that lies on or near a fold of the branch, about half on either
        side of the peak in arc length (0: none; fixed speeds only).
    fold_window : float
        The sections of a peak span the stretch of branch around it where its column stays
        within this fraction of the peak value.
    fold_margin : float
        Fixed speeds are dropped from the speed interval spanned by the folds near a folded
        peak, widened by this relative margin: a fixed-speed point there sits on one sheet
        of the fold, and when the fold moves past its speed that sheet ends, which stops
        the NLP at a spurious optimum (see :mod:`wm_casadi.design.sections`).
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
    stall_iterations : int
        Reduced NLP only: a solve is stopped ("Stalled") when this many IPOPT iterations in
        a row have not lowered its best objective (the largest tracked F_total peak at an
        iterate within the limits and cuts) by ``stall_rel``; the solve then returns that best
        iterate, not its last. On friction problems whose tracked peaks switch and jump,
        L-BFGS can thrash around one value for the rest of ``max_iter`` (0: off, the default:
        a run whose last solve stalls ends without IPOPT's convergence, so not as a success;
        opt_2d_both_gravity sets 25, BENCHMARKS.md has it with 15, 25 and 40).
    stall_rel : float
        Relative improvement of the best objective that counts as progress (-).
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
    cases : list of dict
        Load cases (``[[design.cases]]``): each ``{"name": str, "params": {name: value}}``
        overrides ``[params]`` entries (typically m2, e, and e1 in 3D) for one operating
        condition. The objective is then the worst verified max F_total over all cases,
        subject to every case's displacement limits; each case is verified by its own full
        continuation. Empty: the one operating condition of ``[params]``.
    """

    free: dict
    limits: dict
    limit_from: dict = field(default_factory=dict)
    start: dict = field(default_factory=dict)
    thesis: dict = field(default_factory=dict)
    omega_min: float = 1.0
    omega_max: float = 150.0
    formulation: str = "reduced"
    converged_check: bool = True
    converged_tol: float = 1e-3
    converged_max_harmonics: int = 11
    converged_max_points: int = 4096
    converged_window_harmonics: int = 0
    converged_window_points: int = 0
    neighbour_check: float = 0.02
    neighbour_restarts: int = 2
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
    stall_iterations: int = 0
    stall_rel: float = 1e-4
    tol: float = 1e-8
    hessian: str = "exact"
    print_level: int = 0
    seed: int = 1
    baseline_maxiter: int = 8
    baseline_popsize: int = 6
    baseline_max_points: int = 0
    pareto_dofs: list = field(default_factory=list)
    cases: list = field(default_factory=list)

    def to_dict(self):
        return asdict(self)


_SCALARS = {
    "omega_min": float, "omega_max": float, "formulation": str, "converged_check": bool,
    "converged_tol": float, "converged_max_harmonics": int, "converged_max_points": int,
    "converged_window_harmonics": int, "converged_window_points": int, "neighbour_check": float, "neighbour_restarts": int,
    "grid_points": int, "peak_points": int, "peak_width": float,
    "resonance_width": float, "surrogate": str, "surrogate_points": int, "exact_final": bool,
    "nlp_harmonics": int, "nlp_points": int,
    "refine_peaks": bool, "polish": int, "fold_sections": int, "fold_window": float,
    "fold_margin": float, "verify_tol": float,
    "feasibility_tol": float, "max_refinements": int, "verify_max_points": int, "max_iter": int,
    "stall_iterations": int, "stall_rel": float, "tol": float, "hessian": str,
    "print_level": int, "seed": int, "baseline_maxiter": int, "baseline_popsize": int,
    "baseline_max_points": int,
}
_TABLES = ("free", "limits", "limit_from", "start", "thesis")
_LISTS = ("smoothing", "pareto_dofs", "cases")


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
    allowed_free = designable(definition, model)
    for name, b in doc.get("free", {}).items():
        if name not in allowed_free:
            raise ConfigError(f"design.free.{name}: " + _why_not_free(config, definition, model, name)
                              + f"; allowed for model kind {config.kind!r} with these options: "
                              + ", ".join(allowed_free))
        if not isinstance(b, list) or len(b) != 2:
            raise ConfigError(f"design.free.{name} = {b!r}: must be [lower, upper]")
        lo = specs[name].check(_num(f"free.{name}", b[0]), "design.free")
        hi = specs[name].check(_num(f"free.{name}", b[1]), "design.free")
        if lo > hi:
            raise ConfigError(f"design.free.{name} = [{lo:g}, {hi:g}]: infeasible bounds, lower > upper")
        free[name] = (lo, hi)
    if "Lr" in free and "Lg" in specs and "Lg" not in config.params:
        raise ConfigError("design.free.Lr: the gasket point Lg defaults to Lr only when the model is built; "
                          "with Lr free give params.Lg explicitly (or make Lg free too)")
    if not free:
        raise ConfigError("design.free: no free parameter; give e.g. c = [10.0, 1000.0]")
    cases = _parse_cases(doc.get("cases", []), config, definition, free)
    _check_box(config, free, cases)
    limits = {}
    for d, v in doc.get("limits", {}).items():
        if d not in model.dofs:
            raise ConfigError(f"design.limits.{d}: unknown DOF; the model's DOFs are {', '.join(model.dofs)}")
        v = _num(f"limits.{d}", v)
        if v <= 0:
            raise ConfigError(f"design.limits.{d} = {v:g}: must be > 0")
        limits[d] = v
    limit_from = {}
    for d, v in doc.get("limit_from", {}).items():
        if d not in limits:
            raise ConfigError(f"design.limit_from.{d}: {d!r} has no limit in design.limits")
        limit_from[d] = _num(f"limit_from.{d}", v)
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
    s = DesignSettings(free=free, limits=limits, limit_from=limit_from, start=start, thesis=thesis, smoothing=smoothing,
                       pareto_dofs=pareto_dofs, cases=cases, **out)
    _check_settings(s, model)
    return s


def _check_settings(s: DesignSettings, model) -> None:
    if not 0 < s.omega_min < s.omega_max:
        raise ConfigError(f"design.omega_min = {s.omega_min:g}, design.omega_max = {s.omega_max:g}: "
                          "need 0 < omega_min < omega_max (rad/s)")
    for d, w in s.limit_from.items():
        if not s.omega_min <= w < s.omega_max:
            raise ConfigError(f"design.limit_from.{d} = {w:g}: must be in [omega_min, omega_max) = "
                              f"[{s.omega_min:g}, {s.omega_max:g}) rad/s")
    if s.limit_from and s.formulation == "simultaneous":
        raise ConfigError("design.limit_from: not available with formulation = 'simultaneous' (its grid "
                          "constraints hold at every speed); use 'reduced' or 'search'")
    for key, lo in (("grid_points", 3), ("peak_points", 1), ("max_iter", 1), ("baseline_maxiter", 1),
                    ("baseline_popsize", 2)):
        if getattr(s, key) < lo:
            raise ConfigError(f"design.{key} = {getattr(s, key)}: must be >= {lo}")
    for key in ("max_refinements", "print_level", "seed", "baseline_max_points", "polish", "nlp_harmonics",
                "nlp_points", "fold_sections"):
        if getattr(s, key) < 0:
            raise ConfigError(f"design.{key} = {getattr(s, key)}: must be >= 0")
    if s.stall_iterations and not 2 <= s.stall_iterations <= 10000:
        raise ConfigError(f"design.stall_iterations = {s.stall_iterations}: must be 0 (off) or in [2, 10000]")
    if not 0 <= s.stall_rel < 1:
        raise ConfigError(f"design.stall_rel = {s.stall_rel:g}: must be in [0, 1)")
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
    if s.formulation not in FORMULATIONS:
        raise ConfigError(f"design.formulation = {s.formulation!r}: must be one of "
                          + ", ".join(repr(f) for f in FORMULATIONS))
    if s.cases and s.formulation == "simultaneous":
        raise ConfigError("design.cases: load cases need design.formulation = 'reduced' (one peak tracker per "
                          "case) or 'search' (derivative-free on the verified worst case); the simultaneous NLP "
                          "has one operating condition")
    if s.formulation == "search" and s.polish < 1:
        raise ConfigError("design.polish = 0: design.formulation = 'search' is the bounded Nelder-Mead on the "
                          "verified objective and needs a budget of verified evaluations (design.polish >= 1)")
    if not 0 < s.converged_tol < 0.1:
        raise ConfigError(f"design.converged_tol = {s.converged_tol:g}: must be in (0, 0.1)")
    for key in ("converged_window_harmonics", "converged_window_points"):
        if getattr(s, key) < 0:
            raise ConfigError(f"design.{key} = {getattr(s, key)}: must be >= 0 (0: no windowed levels)")
    if not 0 <= s.neighbour_check <= 0.25:
        raise ConfigError(f"design.neighbour_check = {s.neighbour_check:g}: must be in [0, 0.25] "
                          "(fraction of the box; 0: no check)")
    if not 0 <= s.neighbour_restarts <= 10:
        raise ConfigError(f"design.neighbour_restarts = {s.neighbour_restarts}: must be in [0, 10] "
                          "(NLP runs started again from a better neighbour; 0: none)")
    if s.converged_max_harmonics < 1 or s.converged_max_points < 8:
        raise ConfigError(f"design.converged_max_harmonics = {s.converged_max_harmonics}, "
                          f"design.converged_max_points = {s.converged_max_points}: need >= 1 and >= 8")
    if s.surrogate not in ("harmonic", "samples"):
        raise ConfigError(f"design.surrogate = {s.surrogate!r}: must be 'harmonic' or 'samples'")
    if s.hessian not in ("exact", "limited-memory"):
        raise ConfigError(f"design.hessian = {s.hessian!r}: must be 'exact' or 'limited-memory'")
    if not model.n_force:
        raise ConfigError(f"model {model.name!r} has no cabinet force: nothing to optimise")


#: ``design.formulation``: the reduced-space NLP, the simultaneous NLP, or the derivative-free
#: bounded Nelder-Mead on the verified objective alone (``polish`` verified evaluations)
FORMULATIONS = ("reduced", "simultaneous", "search")


def _used_params(model) -> set:
    """Names of the parameters that enter the model's equations (residual, cabinet force, Jenkins inputs)."""
    import casadi as ca

    expr = ca.vertcat(model.residual, model.cabinet_force, model.s_h, model.kd, model.muN)
    return {n for i, n in enumerate(model.param_names) if ca.depends_on(expr, model.p[i])}


def designable(definition, model) -> list:
    """Parameters of a model (definition, SymbolicModel) that may be free: every one that enters its equations."""
    used = _used_params(model)
    return [n for n in definition.params if n in used]


def _why_not_free(config: RunConfig, definition, model, name: str) -> str:
    if name not in definition.params:
        return f"unknown parameter of model kind {config.kind!r}"
    ignored = model.info.get("ignored_params", [])
    if name in ignored:
        opts = config.options
        if name == "c":
            return (f"ignored with model.damper = {opts.get('damper')!r} (a viscous c needs damper = 'viscous' "
                    "or 'both')")
        if name in ("kd", "muN"):
            return (f"ignored with model.damper = {opts.get('damper')!r} (the Jenkins kd, muN need damper = "
                    "'jenkins' or 'both')")
        if name == "g":
            return "ignored with model.gravity = false"
    return f"does not enter the equations of model kind {config.kind!r} with options {dict(config.options)}"


def _parse_cases(raw, config: RunConfig, definition, free: dict) -> list:
    """``[[design.cases]]``: a list of tables, each an optional ``name`` and ``[params]`` overrides."""
    if not isinstance(raw, list):
        raise ConfigError("design.cases: must be a list of tables ([[design.cases]] name = ..., m2 = ...)")
    specs = definition.params
    out, names = [], set()
    for i, c in enumerate(raw):
        where = f"design.cases[{i}]"
        if not isinstance(c, dict):
            raise ConfigError(f"{where} = {c!r}: must be a table of [params] overrides, e.g. {{name = \"heavy\", "
                              "m2 = 9.0}")
        name = c.get("name", f"case{i + 1}")
        if not isinstance(name, str) or not name or "/" in name:
            raise ConfigError(f"{where}.name = {name!r}: must be a non-empty string without '/'")
        if name in names:
            raise ConfigError(f"{where}.name = {name!r}: used by an earlier case")
        names.add(name)
        params = {}
        for key, v in c.items():
            if key == "name":
                continue
            if key not in specs:
                raise ConfigError(f"{where}.{key}: unknown parameter of model kind {config.kind!r}; a case "
                                  f"overrides [params] entries, typically {', '.join(n for n in CASE_PARAMS if n in specs)}")
            if key in free:
                raise ConfigError(f"{where}.{key}: is a free design parameter (design.free.{key}); a load case "
                                  "may only set parameters that the design does not choose")
            params[key] = specs[key].check(v, where)
        if not params:
            raise ConfigError(f"{where}: sets no parameter; give e.g. m2 = 9.0")
        out.append({"name": name, "params": params})
    if raw and not out:
        raise ConfigError("design.cases: empty list; omit it for the single operating condition of [params]")
    return out


def _check_box(config: RunConfig, free: dict, cases: list) -> None:
    """Every corner of the design box (each load case) must be a valid model (e.g. a spring that can
    carry its gravity preload at the smallest k and the flattest angle)."""
    import itertools

    from ..models import model_class

    cls = model_class(config.kind)
    names = list(free)
    if len(names) <= 10:
        corners = list(itertools.product(*[sorted(set(free[n])) for n in names]))
    else:
        corners = [tuple(free[n][0] for n in names), tuple(free[n][1] for n in names)]
    for case in cases or [{"name": None, "params": {}}]:
        for corner in corners:
            vals = dict(zip(names, corner))
            try:
                cls({**config.params, **case["params"], **vals}, config.options)
            except ConfigError as exc:
                where = f"load case {case['name']!r}, " if case["name"] else ""
                raise ConfigError(f"design.free: {where}corner " + ", ".join(f"{n} = {v:g}" for n, v in vals.items())
                                  + f" of the design box is not a valid model: {exc}") from None
