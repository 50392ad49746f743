"""wm_casadi: nonlinear vibration of horizontal-drum washing machines in CasADi.

Pipeline: model (symbolic per-sample equations of motion) -> HarmonicBalance
(frequency-domain equations with AD Jacobians) -> continuation (frequency
response) -> postprocess / plots. See README.md.
"""
from .continuation import (ContinuationSettings, Fold, FrequencyResponse, NewtonResult, frequency_response,
                           newton, solve_fixed)
from .config import RunConfig, load_config
from .errors import ConfigError, ConvergenceError
from .hb import HarmonicBalance, HBSettings, quadrature
from .jenkins import JenkinsDamper, jenkins_first_harmonic, jenkins_force, jenkins_march_function
from .model import Model, ParamSpec, SymbolicModel
from .models import build_model
from .postprocess import amplitude, response_table

__version__ = "0.1.0"

__all__ = [
    "ConfigError", "ConvergenceError", "ContinuationSettings", "Fold", "FrequencyResponse", "HBSettings",
    "HarmonicBalance", "JenkinsDamper", "Model", "NewtonResult", "ParamSpec", "RunConfig", "SymbolicModel",
    "amplitude", "build_model", "frequency_response", "jenkins_first_harmonic", "jenkins_force",
    "jenkins_march_function", "load_config", "newton", "quadrature", "response_table", "solve_fixed",
]
