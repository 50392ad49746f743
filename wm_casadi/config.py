"""Run configurations: TOML files with sections [model], [params], [hb], [continuation], [output].

Every key is validated; an unknown key, a wrong type or a value out of range
raises :class:`~wm_casadi.errors.ConfigError` whose message names the key and
the allowed range. ``--set section.key=value`` overrides are applied before
validation, with the value parsed as a TOML value (``3``, ``1e-3``, ``true``,
``"jenkins"``; bare words are taken as strings).
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

from .continuation import ContinuationSettings
from .errors import ConfigError
from .hb import HBSettings

SECTIONS = ("model", "params", "hb", "continuation", "output", "design", "elements")
#: sections that are lists of tables (``[[elements]]``, model kind "chain") rather than tables
LIST_SECTIONS = ("elements",)
#: largest continuation speed, rad/s (about 95 000 rpm; MODEL.md: drums run below 150 rad/s)
MAX_OMEGA = 1e4
#: largest number of branch points one continuation may store
MAX_POINTS = 1_000_000


@dataclass
class OutputSettings:
    """What a run writes.

    Attributes
    ----------
    plots : bool
        Write PNG plots.
    fine_points : int
        Uniform phases per period used to evaluate amplitudes and peaks of the
        output signals (>= 16); hysteretic forces are re-marched on this grid.
    clearance : float
        Drum clearance, m: a mean offset beyond it is reported as a warning.
    max_mean_angle : float
        Mean rocking angle, rad, beyond which a warning is reported.
    stability : str
        Hill's stability of every point: ``"auto"`` (stability column; bifurcations
        located by bisection except for models with Jenkins elements, where they are
        listed at the branch points), ``"full"`` (always locate) or ``"off"``.
    backbone : bool
        Also compute the nonlinear modes (EPMC, :mod:`wm_casadi.modes`): their backbones
        are drawn over the response (``backbone.png``, ``backbone.csv``) and each mode's
        single-nonlinear-mode peak prediction is reported beside the FRF peak.
    damping_amplitude : float
        Modal amplitude (m, or rad for a rotational modal DOF) at which the damping ratio
        of ``damping_mode`` is reported (summary ``modal_damping``; study metric and sweep
        column ``damping_ratio``); 0 (default) = off.
    damping_mode : str
        The mode for ``damping_amplitude``: eom's number, name or motion (``bounce``,
        ``lateral``, ...); empty: the lowest stiff mode.
    """

    plots: bool = True
    fine_points: int = 512
    clearance: float = 0.06
    max_mean_angle: float = 0.1
    stability: str = "auto"
    backbone: bool = False
    damping_amplitude: float = 0.0
    damping_mode: str = ""

    def __post_init__(self):
        if not isinstance(self.backbone, bool):
            raise ConfigError(f"output.backbone = {self.backbone!r}: must be true or false")
        v = self.damping_amplitude
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"output.damping_amplitude = {v!r}: must be a finite number >= 0 (m or rad; 0 = off)")
        if not isinstance(self.damping_mode, (str, int)) or isinstance(self.damping_mode, bool):
            raise ConfigError(f"output.damping_mode = {self.damping_mode!r}: must be a mode number or name")
        self.damping_mode = str(self.damping_mode)
        if self.stability not in ("auto", "full", "off"):
            raise ConfigError(f"output.stability = {self.stability!r}: must be 'auto', 'full' or 'off'")
        if not isinstance(self.plots, bool):
            raise ConfigError(f"output.plots = {self.plots!r}: must be true or false")
        if isinstance(self.fine_points, bool) or not isinstance(self.fine_points, int) or self.fine_points < 16:
            raise ConfigError(f"output.fine_points = {self.fine_points!r}: must be an integer >= 16")
        for k in ("clearance", "max_mean_angle"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"output.{k} = {v!r}: must be a finite number > 0")


@dataclass
class RunConfig:
    """A validated run configuration.

    Attributes
    ----------
    kind : str
        Model kind (``[model] kind``).
    options : dict
        Other ``[model]`` options (damper, gravity, ...).
    params : dict
        ``[params]`` as given (validated by the model definition).
    hb : HBSettings
    continuation : ContinuationSettings
    output : OutputSettings
    raw : dict
        The merged TOML document (after overrides).
    source : str
        Path of the config file, or "<dict>".
    """

    kind: str
    options: dict
    params: dict
    hb: HBSettings
    continuation: ContinuationSettings
    output: OutputSettings
    raw: dict
    source: str = "<dict>"

    def build(self):
        """(definition, SymbolicModel) of this config's model."""
        from .models import build_model

        return build_model(self.kind, self.params, self.options)

    def resolved(self) -> dict:
        """Fully resolved configuration (defaults filled in), JSON-serialisable."""
        definition, _ = self.build()
        opts = dict(definition.opts)
        elements = opts.pop("elements", None)
        out = {
            "model": {"kind": self.kind, **opts},
            "params": dict(definition.values),
            "hb": asdict(self.hb),
            "continuation": asdict(self.continuation),
            "output": asdict(self.output),
            "source": self.source,
        }
        if elements is not None:
            out["elements"] = elements
        return out


def parse_value(text: str) -> Any:
    """Parse an override value as TOML; bare words become strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def format_value(v) -> str:
    """A value as TOML text for a ``section.key=value`` override."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    return repr(v)


def override_list(obj, where: str) -> list:
    """Overrides given as a TOML table ``{"section.key" = value}`` or a list of strings -> list of strings."""
    if obj is None:
        return []
    if isinstance(obj, dict):
        return [f"{k}={format_value(v)}" for k, v in obj.items()]
    if isinstance(obj, list) and all(isinstance(s, str) for s in obj):
        return list(obj)
    raise ConfigError(f"{where}: must be a table of section.key = value or a list of 'section.key=value'")


def apply_overrides(doc: dict, overrides: Iterable[str]) -> dict:
    """Apply ``section.key=value`` overrides to a config document (copied).

    Nested tables take more dots: ``design.limits.x=0.06``, ``design.free.k=[3000.0, 8000.0]``.
    """
    doc = copy.deepcopy(doc)
    for item in overrides or ():
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item!r}: must look like section.key=value")
        path, value = item.split("=", 1)
        parts = [k.strip() for k in path.strip().split(".")]
        section = parts[0]
        if section not in SECTIONS:
            raise ConfigError(f"--set {item!r}: unknown section {section!r}; allowed: {', '.join(SECTIONS)}")
        if section in LIST_SECTIONS:
            raise ConfigError(f"--set {item!r}: set element values through their parameters, "
                              "e.g. params.kd_2=0.5 for key kd of element 2")
        node = doc.setdefault(section, {})
        for k in parts[1:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {'.'.join(parts[:parts.index(k) + 1])} is not a table")
        node[parts[-1]] = parse_value(value.strip())
    return doc


def _dataclass_from(cls, section: str, data: dict):
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}: unknown key; allowed: {', '.join(names)}")
    clean = {}
    for k, v in data.items():
        default = names[k].default
        # TOML writes 3 for 3.0; accept integers where floats are expected
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(default, int) and not isinstance(default, bool) and isinstance(v, float) and v.is_integer():
            v = int(v)
        clean[k] = v
    try:
        return cls(**clean)
    except TypeError as exc:  # pragma: no cover - names are checked above
        raise ConfigError(f"{section}: {exc}") from None


def from_dict(doc: dict, source: str = "<dict>", default_omega=None, allow_sections=SECTIONS) -> RunConfig:
    """Validate a config document and return a :class:`RunConfig`."""
    if not isinstance(doc, dict):
        raise ConfigError("config: must be a TOML table")
    unknown = sorted(set(doc) - set(allow_sections))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section; allowed: {', '.join(allow_sections)}")
    for sec, val in doc.items():
        if sec in LIST_SECTIONS:
            if not isinstance(val, list):
                raise ConfigError(f"{sec}: must be a list of tables ([[{sec}]])")
        elif not isinstance(val, dict):
            raise ConfigError(f"{sec}: must be a table ([{sec}])")
    model = dict(doc.get("model", {}))
    from .models import kinds, model_class

    if "kind" not in model:
        raise ConfigError("model.kind: missing; set e.g. kind = \"oscillator\" or \"2d\"")
    kind = model.pop("kind")
    if not isinstance(kind, str):
        raise ConfigError(f"model.kind = {kind!r}: must be a string, one of "
                          + ", ".join(repr(k) for k in kinds()))
    if "elements" in doc:
        # the chain's element list travels with its other structural options
        if kind != "chain":
            raise ConfigError(f"elements: only for model.kind = 'chain', not {kind!r}")
        model["elements"] = doc["elements"]

    cls = model_class(kind)
    params = dict(doc.get("params", {}))
    # the model definition validates params and options (names, types, ranges)
    cls(params, model)
    hb = _dataclass_from(HBSettings, "hb", dict(doc.get("hb", {})))
    cont = dict(doc.get("continuation", {}))
    lo, hi = cls.default_omega if default_omega is None else default_omega
    cont.setdefault("omega_min", float(lo))
    cont.setdefault("omega_max", float(hi))
    continuation = _dataclass_from(ContinuationSettings, "continuation", cont)
    # bounds of what one run may ask for (issue 13): the speeds of any drum, and the number
    # of stored branch points (each a vector of the HB unknowns)
    if continuation.omega_max > MAX_OMEGA:
        raise ConfigError(f"continuation.omega_max = {continuation.omega_max:g}: must be <= {MAX_OMEGA:g} rad/s")
    if continuation.max_points > MAX_POINTS:
        raise ConfigError(f"continuation.max_points = {continuation.max_points}: must be <= {MAX_POINTS}")
    output = _dataclass_from(OutputSettings, "output", dict(doc.get("output", {})))
    return RunConfig(kind=kind, options=model, params=params, hb=hb, continuation=continuation,
                     output=output, raw=doc, source=source)


#: largest input file read (a TOML config of a few kB; a bigger file is a mistake, e.g. a data file)
MAX_INPUT_BYTES = 10 * 2**20


def read_toml(path: str | os.PathLike, what: str = "config file") -> dict:
    """Read a TOML file.

    Raises
    ------
    ConfigError
        With the path on a missing, unreadable or oversized file, a folder, bytes that
        are not UTF-8, or a TOML syntax error.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ConfigError(f"{what} = {path!r}: must be a path (a string)")
    path = Path(path)
    try:
        if path.is_dir():
            raise ConfigError(f"{path}: is a folder, not a {what}")
        size = path.stat().st_size
        if size > MAX_INPUT_BYTES:
            raise ConfigError(f"{path}: {size} bytes, larger than the {MAX_INPUT_BYTES} bytes a {what} may have")
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except PermissionError:
        raise ConfigError(f"{path}: {what} not readable (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file (bytes that are not UTF-8 at offset {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def read_sectioned(path: str | os.PathLike, kind: str, sections: tuple, keys) -> tuple:
    """Read a study/sweep-like TOML file whose first section ``[kind]`` has the allowed ``keys``.

    Returns (document, the ``[kind]`` table); ConfigError naming an unknown section or key.
    """
    doc = read_toml(path)
    unknown = sorted(set(doc) - set(sections))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section in a {kind} file; allowed: {', '.join(sections)}")
    table = doc.get(kind)
    if not isinstance(table, dict):
        raise ConfigError(f"{kind}: missing [{kind}] section")
    bad = sorted(set(table) - set(keys))
    if bad:
        raise ConfigError(f"{kind}.{bad[0]}: unknown key; allowed: {', '.join(sorted(keys))}")
    return doc, table


def load_config(path: str | os.PathLike, overrides: Iterable[str] = (), check_design: bool = False) -> RunConfig:
    """Read, override and validate a run config file.

    ``check_design`` also validates a ``[design]`` section if there is one (``run`` ignores
    it, but a typo there should not wait for ``optimize`` to be found).
    """
    doc = apply_overrides(read_toml(path), overrides)
    cfg = from_dict(doc, source=str(path))
    if check_design and doc.get("design"):
        from .design import parse_design

        parse_design(cfg)
    return cfg
