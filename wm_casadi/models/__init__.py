"""Model registry: ``[model] kind`` -> model definition class (imported lazily)."""
from __future__ import annotations

import importlib

from ..errors import ConfigError

_REGISTRY = {
    "oscillator": "wm_casadi.models.oscillator:Oscillator",
    "2d": "wm_casadi.models.drum2d:Drum2D",
    "2d-linear": "wm_casadi.models.drum2d:Drum2DLinear",
    "3d": "wm_casadi.models.drum3d:Drum3D",
    "3d-linear": "wm_casadi.models.drum3d:Drum3DLinear",
    "chain": "wm_casadi.models.chain:Chain",
}


def kinds():
    """Model kinds known to the registry."""
    return tuple(_REGISTRY)


def model_class(kind: str):
    """The model definition class for ``kind``; ConfigError if unknown or unavailable."""
    if kind not in _REGISTRY:
        raise ConfigError(f"model.kind = {kind!r}: must be one of " + ", ".join(repr(k) for k in _REGISTRY))
    mod, cls = _REGISTRY[kind].split(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"model.kind = {kind!r}: not available in this installation ({exc})") from None


def build_model(kind: str, params=None, options=None):
    """Instantiate and build a model: returns (definition, SymbolicModel)."""
    definition = model_class(kind)(params, options)
    return definition, definition.build()
