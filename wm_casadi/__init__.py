"""wm_casadi: nonlinear vibration of horizontal-drum washing machines in CasADi.

Pipeline: model (symbolic per-sample equations of motion) -> HarmonicBalance
(frequency-domain equations with AD Jacobians) -> continuation (frequency
response) -> postprocess / plots. See README.md.
"""
import os as _os

import numpy as _np  # noqa: F401 - load the BLAS libraries first: threadpoolctl limits loaded ones only
import scipy.linalg as _scipy_linalg  # noqa: F401 - scipy ships its own OpenBLAS
from threadpoolctl import threadpool_limits as _threadpool_limits

# The dense matrices here are small (at most a few hundred rows), where a multi-threaded BLAS
# only adds synchronisation: on a busy 2-core machine a 36x512 @ 512x625 product took 90 ms
# with two OpenBLAS threads and 0.45 ms with one, a 112 x 112 eig 0.74 s against 0.04 s.
# WM_CASADI_BLAS_THREADS overrides.
_threadpool_limits(limits=int(_os.environ.get("WM_CASADI_BLAS_THREADS", "1")), user_api="blas")

# The public names are imported on first use (PEP 562): ``wm-casadi`` starts without
# CasADi, so its signal handlers (wm_casadi.interrupt) are in place within a fraction of a
# second instead of after the ~1 s the solver stack takes to import (issue 13).
_EXPORTS = {
    "continuation": ("ContinuationSettings", "Fold", "FrequencyResponse", "NewtonResult", "frequency_response",
                     "newton", "solve_fixed"),
    "config": ("RunConfig", "load_config"),
    "errors": ("ConfigError", "ConvergenceError"),
    "hb": ("HarmonicBalance", "HBSettings", "quadrature"),
    "jenkins": ("JenkinsDamper", "jenkins_first_harmonic", "jenkins_force", "jenkins_march_function"),
    "model": ("Model", "ParamSpec", "SymbolicModel"),
    "models": ("build_model",),
    "postprocess": ("amplitude", "response_table"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}


def __getattr__(name):
    if name in _WHERE:
        import importlib

        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))


__version__ = "0.1.0"

__all__ = [
    "ConfigError", "ConvergenceError", "ContinuationSettings", "Fold", "FrequencyResponse", "HBSettings",
    "HarmonicBalance", "JenkinsDamper", "Model", "NewtonResult", "ParamSpec", "RunConfig", "SymbolicModel",
    "amplitude", "build_model", "frequency_response", "jenkins_first_harmonic", "jenkins_force",
    "jenkins_march_function", "load_config", "newton", "quadrature", "response_table", "solve_fixed",
]
