"""Resource bounds checked before anything is built: HB discretisations and run-up lengths.

Memory of a harmonic-balance build. The residual's Jacobian is assembled by AD
through N collocation samples of n_x = n_dof (2H + 1) unknowns each, and the
CasADi graph (SX, or the dense intermediates of the MX graph) holds of the order
of ``N n_x**2`` entries. Measured peak resident memory of ``run`` on this code
(duffing: H = 10, 20, 40; 2d_friction: H = 3, 6, 12) is ``~150 MB + 600..850 B x
N n_x**2``; :func:`hb_memory_estimate` uses 900 B per entry, an upper bound. With
H = 1000 (N = 8004, one DOF) that is 29 TB, which is refused at once instead of
dying with MemoryError after a minute.

With the chain-rule Jacobian (``hb.jacobian = "chain"``, the default beyond one DOF or from
H = 4) the whole-graph AD Jacobian is not built, and the same runs measure much less
(2026-12-24): Duffing H = 40 / N = 324 225 MB and H = 60 / N = 484 503 MB (~57 B per entry of
``N n_x**2`` above ~100 MB), the 2D friction drum at H = 12 / N = 512 145 MB (~15 B), the 3D
drum with gravity at H = 12 / N = 512, a whole run, 342 MB (~12 B). :func:`run_memory_estimate`
uses 120 B per entry for that path. The refusal (:func:`check_hb`) keeps the 900 B bound,
which covers every path (AD Jacobians, Hill's matrices of located transitions); the smaller
estimate only decides whether the run's second process may build the model too
(:mod:`wm_casadi.worker`), where an overestimate costs time, not a run.

The limit is the memory available on this machine (``MemAvailable`` of
``/proc/meminfo``, else the physical memory) times :data:`MEMORY_FRACTION`; the
environment variable ``WM_CASADI_MEMORY_LIMIT_GB`` replaces it.
"""
from __future__ import annotations

import math
import os

from .errors import ConfigError

#: bytes per entry of N n_x**2 (measured 600..850, see the module docstring)
BYTES_PER_ENTRY = 900.0
#: bytes per entry of N n_x**2 with the chain-rule Jacobian (measured 12..57, see the module docstring)
CHAIN_BYTES_PER_ENTRY = 120.0
#: fixed part: Python, CasADi, numpy, matplotlib
BASE_BYTES = 200e6
#: share of the available memory one command may plan to use
MEMORY_FRACTION = 0.8
#: run-up bounds: revolutions of the drum and output samples (n_dof x samples arrays)
MAX_RUNUP_REVOLUTIONS = 50_000
MAX_RUNUP_SAMPLES = 5_000_000


def available_memory() -> float:
    """Bytes of memory this process may plan to use (see the module docstring)."""
    env = os.environ.get("WM_CASADI_MEMORY_LIMIT_GB")
    if env:
        try:
            v = float(env)
        except ValueError:
            raise ConfigError(f"WM_CASADI_MEMORY_LIMIT_GB = {env!r}: must be a number of GB > 0") from None
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"WM_CASADI_MEMORY_LIMIT_GB = {env!r}: must be a number of GB > 0")
        return v * 1e9
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return MEMORY_FRACTION * float(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    try:
        return MEMORY_FRACTION * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 8e9


def hb_memory_estimate(n_dof: int, harmonics: int, points: int, mean: bool = True,
                       bytes_per_entry: float = BYTES_PER_ENTRY) -> float:
    """Upper estimate of the peak memory (bytes) of building and running one HB discretisation.

    Parameters
    ----------
    n_dof : int
        Degrees of freedom of the model.
    harmonics : int
        H.
    points : int
        Collocation points N per period (as used, i.e. after the automatic choice).
    mean : bool
        Whether the zeroth harmonic is balanced.
    bytes_per_entry : float
        Bytes per entry of ``N n_x**2`` (:data:`BYTES_PER_ENTRY`, or :data:`CHAIN_BYTES_PER_ENTRY`).
    """
    n_x = n_dof * (2 * harmonics + 1 - (0 if mean else 1))
    return BASE_BYTES + bytes_per_entry * float(points) * float(n_x) ** 2


def run_memory_estimate(cfg) -> float:
    """Estimate of the peak memory (bytes) of ``wm-casadi run`` on ``cfg`` as it is run by default
    (the chain-rule Jacobian where :class:`~wm_casadi.hb.HarmonicBalance` picks it), not a bound
    for every path: for that, :func:`check_hb`."""
    s = cfg.hb
    n = _n_dof(cfg)
    per = CHAIN_BYTES_PER_ENTRY if s.jacobian_mode(n) == "chain" else BYTES_PER_ENTRY
    return hb_memory_estimate(n, s.harmonics, s.n_points, s.mean, per)


def _n_dof(cfg) -> int:
    """DOFs of a config's model without building it (the definition classes know them)."""
    known = {"oscillator": 1, "2d": 3, "2d-linear": 2, "3d": 6, "3d-linear": 6}
    if cfg.kind in known:
        return known[cfg.kind]
    return int(cfg.build()[1].n_dof)  # other kinds: build (cheap next to an HB build)


def check_hb(cfg, limit: float | None = None) -> float:
    """ConfigError unless the HB discretisation of ``cfg`` fits in memory; returns the estimate (bytes).

    The message gives the estimate, the limit and the largest ``hb.harmonics`` that fits.
    """
    lim = available_memory() if limit is None else limit
    s = cfg.hb
    n = _n_dof(cfg)
    est = hb_memory_estimate(n, s.harmonics, s.n_points, s.mean)
    if est > lim:
        def fits(h):
            pts = s.points if s.points and s.points >= 2 * h + 1 else max(64, 4 * (2 * h + 1))
            return hb_memory_estimate(n, h, pts, s.mean) <= lim

        lo, hi = 0, s.harmonics  # the largest H that fits, by bisection (H may be huge)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        H = lo
        raise ConfigError(
            f"hb.harmonics = {s.harmonics}, hb.points = {s.n_points}: the HB build of {n * (2 * s.harmonics + 1)} "
            f"unknowns needs about {est / 1e9:.3g} GB, more than the {lim / 1e9:.3g} GB available "
            f"(limit: {MEMORY_FRACTION:g} x MemAvailable, or WM_CASADI_MEMORY_LIMIT_GB); "
            f"hb.harmonics <= {H} fits")
    return est


def check_runup(settings) -> dict:
    """ConfigError unless a run-up ramp is of a bounded length; returns its revolutions and samples.

    The ramp turns the drum ``(omega_start + omega_end) / 2 * seconds / (2 pi)`` times and
    is sampled :attr:`~wm_casadi.runup.RunupSettings.samples_per_rev` times per revolution
    of the top speed.
    """
    revs = 0.5 * (settings.omega_start + settings.omega_end) * settings.seconds / (2 * math.pi)
    samples = settings.seconds * settings.omega_end / (2 * math.pi) * settings.samples_per_rev
    if revs > MAX_RUNUP_REVOLUTIONS:
        raise ConfigError(f"runup: --to-rpm/--seconds give {revs:.4g} drum revolutions, more than the "
                          f"{MAX_RUNUP_REVOLUTIONS} allowed; shorten the ramp or lower the speeds")
    if samples > MAX_RUNUP_SAMPLES:
        raise ConfigError(f"runup: --to-rpm/--seconds give {samples:.4g} output samples, more than the "
                          f"{MAX_RUNUP_SAMPLES} allowed; shorten the ramp or lower the speeds")
    return {"revolutions": revs, "samples": samples}
