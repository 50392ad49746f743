"""The Jenkins element: a spring kd in series with a Coulomb slider of slip load muN.

Over a sampled period the force follows the return map (MODEL.md section 3)

    f_j = clip(f_{j-1} + kd (s_j - s_{j-1}), -muN, muN),

marched over the samples twice: the first pass settles the hysteresis, the
second is kept. The march starts from ``kd (s_0 - mean(s))`` so that an
element that never slips carries ``kd (s - mean(s))`` (the undetermined
slider offset is taken as zero). The march is written with ``fmin``/``fmax``
so it lives inside a CasADi graph and is differentiable by AD (the derivative
is the piecewise one: ``kd`` while stuck, zero while slipping).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np


def march(s, kd, muN, fmin, fmax, mean):
    """Steady-state Jenkins force samples of the slider displacements ``s`` (two sweeps of the return map).

    ``fmin``/``fmax`` are the clip operations (exact or smoothed), ``mean`` the period mean of ``s``.
    """
    n = len(s)
    f = fmin(fmax(kd * (s[0] - mean), -muN), muN)
    out = [None] * n
    for sweep in range(2):
        for j in range(n):
            if sweep or j:
                f = fmin(fmax(f + kd * (s[j] - s[j - 1]), -muN), muN)
            if sweep:
                out[j] = f
    return out


_march = march


def period_mean(s, n_points: int, weights):
    """Quadrature mean of the SX samples ``s`` (uniform if ``weights`` is None)."""
    if weights is None:
        return ca.sum1(s) / n_points
    w = np.asarray(weights, dtype=float)
    return ca.dot(ca.DM(w / w.sum()), s)


_period_mean = period_mean


@lru_cache(maxsize=64)
def jenkins_march_function(n_points: int, weights: tuple | None = None) -> ca.Function:
    """SX Function ``(s[N], kd, muN) -> f[N]``: steady-state Jenkins force samples.

    Parameters
    ----------
    n_points : int
        Number of samples N over one period (in time order; need not be uniform).
    weights : tuple of float, optional
        Quadrature weights of the samples for the period mean; uniform if None.
    """
    s = ca.SX.sym("s", n_points)
    kd = ca.SX.sym("kd")
    muN = ca.SX.sym("muN")
    mean = _period_mean(s, n_points, weights)
    f = _march([s[j] for j in range(n_points)], kd, muN, ca.fmin, ca.fmax, mean)
    return ca.Function("jenkins_march", [s, kd, muN], [ca.vertcat(*f)],
                       ["s", "kd", "muN"], ["f"])


@lru_cache(maxsize=64)
def jenkins_clip_function(n_points: int, weights: tuple | None = None) -> ca.Function:
    """SX Function ``(s[N], kd, muN) -> clipped[2N]``: 1 where the return map saturates.

    Entry t < N is step t of the settling pass (t = 0: the start value), entry
    N + j step j of the kept pass. With the march's derivative being
    ``kd (e_j - e_c)`` after the last saturation c (or ``kd (e_j - mean)`` if
    there was none), these flags give the exact Jacobian of the march cheaply.
    """
    s = ca.SX.sym("s", n_points)
    kd = ca.SX.sym("kd")
    muN = ca.SX.sym("muN")
    mean = _period_mean(s, n_points, weights)
    flags = []
    f = None
    for sweep in range(2):
        for j in range(n_points):
            pre = kd * (s[0] - mean) if (sweep == 0 and j == 0) else f + kd * (s[j] - s[j - 1])
            flags.append(ca.fabs(pre) > muN)
            f = ca.fmin(ca.fmax(pre, -muN), muN)
    return ca.Function("jenkins_clip", [s, kd, muN], [ca.vertcat(*flags)], ["s", "kd", "muN"], ["clipped"])


def jenkins_force(s, kd: float, muN: float, weights=None) -> np.ndarray:
    """Steady-state Jenkins force over one sampled period.

    Parameters
    ----------
    s : array_like, shape (N,)
        Elongation samples over one period in time order, m.
    kd : float
        Stiffness of the spring in series with the slider, N/m (>= 0).
    muN : float
        Slip load of the slider, N (>= 0).
    weights : array_like, optional
        Quadrature weights of the samples, used for the period mean that fixes
        the offset of a never-slipping element; uniform if omitted.

    Returns
    -------
    np.ndarray, shape (N,)
        Force f (tension positive), N, from the second pass of the return map.

    Examples
    --------
    >>> import numpy as np
    >>> tau = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    >>> f = jenkins_force(0.1 * np.cos(tau), kd=1000.0, muN=50.0)
    >>> float(f.max())
    50.0
    """
    s = np.asarray(s, dtype=float).ravel()
    if kd < 0 or muN < 0:
        raise ValueError(f"kd = {kd}, muN = {muN}: both must be >= 0")
    mean = float(np.average(s, weights=weights))
    clip_lo = lambda a, b: np.minimum(a, b)  # noqa: E731
    clip_hi = lambda a, b: np.maximum(a, b)  # noqa: E731
    return np.array(_march(list(s), kd, muN, clip_lo, clip_hi, mean), dtype=float)


def jenkins_first_harmonic(A: float, kd: float, muN: float):
    """Single-harmonic describing function of the Jenkins element for s = A cos(tau).

    Returns
    -------
    (a1, b1) : tuple of float
        Cosine and sine Fourier coefficients of the force, N: f ~ a1 cos tau + b1 sin tau.
        Fully stuck (A <= muN/kd): (kd A, 0).
    """
    if kd == 0.0:
        return 0.0, 0.0
    if A <= muN / kd:
        return kd * A, 0.0
    beta = np.arccos(1.0 - 2.0 * muN / (kd * A))
    a1 = kd * A / np.pi * (beta - 0.5 * np.sin(2 * beta))
    b1 = -4.0 * muN / np.pi * (1.0 - muN / (kd * A))
    return float(a1), float(b1)


def jenkins_energy_per_cycle(A: float, kd: float, muN: float) -> float:
    """Energy dissipated per cycle for s = A cos(tau), J: 4 muN (A - muN/kd), zero if stuck."""
    if kd == 0.0 or A <= muN / kd:
        return 0.0
    return 4.0 * muN * (A - muN / kd)


@dataclass(frozen=True)
class JenkinsDamper:
    """A Jenkins dry-friction damper.

    Attributes
    ----------
    kd : float
        Series stiffness, N/m.
    muN : float
        Slip load, N.
    """

    kd: float
    muN: float

    def force(self, s, weights=None) -> np.ndarray:
        """Steady-state force samples for sampled elongations over one period, N."""
        return jenkins_force(s, self.kd, self.muN, weights)

    def first_harmonic(self, A: float):
        """(a1, b1) for s = A cos(tau); see :func:`jenkins_first_harmonic`."""
        return jenkins_first_harmonic(A, self.kd, self.muN)

    @property
    def slip_amplitude(self) -> float:
        """Amplitude above which the element slips, m."""
        return self.muN / self.kd if self.kd > 0 else np.inf
