"""Optimal suspension design: min over the design of max over speed of F_total (MODEL.md section 7).

``wm-casadi optimize``. The package, in the order a run uses it:

- :mod:`~wm_casadi.design.settings`: the ``[design]`` section (:class:`DesignSettings`, :func:`parse_design`).
- :mod:`~wm_casadi.design.problem`: :class:`DesignProblem`, the model, HB discretisations, design box and
  speed grids.
- :mod:`~wm_casadi.design.verification`: a design judged by a full continuation with the exact model
  (:class:`Verification`); reported numbers are always verified ones.
- :mod:`~wm_casadi.design.reduced`: the reduced-space NLP (the default): IPOPT over the design variables
  only, the verified branch's peaks tracked by Newton with implicit-function gradients
  (:mod:`wm_casadi.peaks`).
- :mod:`~wm_casadi.design.edges`: jumps of the verified max between designs (a stick/slip tongue that
  detaches), located by bisection and kept as linear cuts of the reduced NLP (:class:`JumpEdge`).
- :mod:`~wm_casadi.design.simultaneous`: the simultaneous NLP (HB coefficients at every grid speed,
  IPOPT), with the smoothed Jenkins element.
- :mod:`~wm_casadi.design.sections`: fold sections, NLP points pinned to the verified branch at folded peaks.
- :mod:`~wm_casadi.design.grid`: speed-grid helpers.
- :mod:`~wm_casadi.design.optimization`: :func:`optimize`, NLP solves with verification and grid refinement.
- :mod:`~wm_casadi.design.search`: the Nelder-Mead :func:`polish` and the KKT :func:`perturbations`.
- :mod:`~wm_casadi.design.evolution`: the differential-evolution :func:`baseline`.
- :mod:`~wm_casadi.design.starts`: :func:`multistart`.
- :mod:`~wm_casadi.design.front`: the Pareto sweep :func:`pareto`.
- :mod:`~wm_casadi.design.report`: plots.
- :mod:`~wm_casadi.design.runner`: :func:`run_design`, everything ``wm-casadi optimize`` does.

Model evaluations (the currency of the benchmark): one evaluation of the HB
equations (residual and/or their derivatives) at one design and one speed.
IPOPT: grid points x (constraint + Jacobian + Hessian calls); continuation:
its residual-and-Jacobian evaluations.
"""
from .evolution import BaselineResult, baseline
from .front import pareto
from .optimization import DesignResult, optimize
from .problem import DesignProblem
from .reduced import ReducedResult, ReducedSettings, solve_reduced
from .report import plot_design, plot_pareto
from .runner import load_design_config, run_design
from .search import perturbations, polish
from .sections import Section, branch_sections
from .settings import DESIGNABLE, DesignSettings, parse_design
from .starts import multistart, start_points
from .verification import ConvergedVerification, Verification, converged_verification, verify_design

# private helpers of the former single module wm_casadi/design.py, importable from here as before
from .grid import _branch_guess, _interp_columns, _outside, _unique  # noqa: F401
from .optimization import _fmt  # noqa: F401
from .sections import _fold_note, _fold_stops, _folds_near, _section_stops  # noqa: F401
from .settings import _LISTS, _SCALARS, _TABLES, _check_settings, _num  # noqa: F401
from .simultaneous import _amp_from, _signals, _smooth_march_function  # noqa: F401
from .starts import _worker  # noqa: F401
from .verification import _best, _force, _penalised  # noqa: F401

__all__ = [
    "BaselineResult", "DESIGNABLE", "DesignProblem", "DesignResult", "DesignSettings", "Section", "Verification",
    "baseline", "branch_sections", "load_design_config", "multistart", "optimize", "parse_design", "pareto",
    "perturbations", "plot_design", "plot_pareto", "polish", "run_design", "start_points", "verify_design",
]
