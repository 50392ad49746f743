"""Output quantities of harmonic-balance solutions (MODEL.md section 6).

- amplitude A(a) = max_tau |a(tau) - a0| with a0 the period mean,
- max |q_j(tau)| including the mean (what displacement limits apply to),
- force transmitted to the cabinet by component, the total
  F_tot = sqrt(sum_c A(F_c)^2) (the thesis's metric) and the peak resultant
  max_tau |F(tau)| (what the cabinet feels).

Signals are evaluated on a fine uniform phase grid (hysteretic forces are
re-marched there) and the maxima refined by a parabola through the three
samples around the largest one, so values do not depend on the collocation grid.
"""
from __future__ import annotations

import math

import numpy as np

from .continuation import RPM, FrequencyResponse


def refined_max(a: np.ndarray) -> np.ndarray:
    """Maximum of periodic samples along the last axis, refined by a parabola.

    Parameters
    ----------
    a : np.ndarray, shape (..., M)
        Uniform samples of a periodic function over one period.
    """
    a = np.asarray(a, float)
    j = np.argmax(a, axis=-1)
    ym = np.take_along_axis(a, ((j - 1) % a.shape[-1])[..., None], -1)[..., 0]
    y0 = np.take_along_axis(a, j[..., None], -1)[..., 0]
    yp = np.take_along_axis(a, ((j + 1) % a.shape[-1])[..., None], -1)[..., 0]
    den = ym - 2 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = np.where(den < 0, -(yp - ym) ** 2 / (8 * den), 0.0)
    # a kink (e.g. a friction force at its slip limit) is not a parabola: never refine past it
    corr = np.clip(corr, 0.0, np.maximum(np.abs(yp - y0), np.abs(ym - y0)))
    return y0 + corr


def amplitude(a: np.ndarray, mean: np.ndarray | None = None) -> np.ndarray:
    """A(a) = max |a - mean| over the last axis (mean of the samples if not given)."""
    a = np.asarray(a, float)
    m = a.mean(axis=-1) if mean is None else np.asarray(mean, float)
    return refined_max(np.abs(a - m[..., None]))


def response_table(fr: FrequencyResponse, fine_points: int = 512) -> dict:
    """Per-point output columns of a frequency response.

    Returns
    -------
    dict of str -> np.ndarray
        ``omega`` (rad/s), ``rpm``, per DOF ``mean_<d>``, ``amp_<d>``,
        ``max_<d>`` (m or rad); for models with cabinet forces ``F_<c>``
        amplitudes, ``F_total`` and ``F_peak`` (N); ``residual``, ``newton_iters``,
        ``segment`` (continuation segment; a new one starts after every gap).
    """
    hb = fr.hb
    m = hb.model
    n = len(fr)
    cols = {"omega": fr.omega.copy(), "rpm": fr.omega * RPM}
    if n == 0:
        for d in m.dofs:
            cols[f"mean_{d}"] = cols[f"amp_{d}"] = cols[f"max_{d}"] = np.zeros(0)
        for c in m.force_components:
            cols[c] = np.zeros(0)
        if m.n_force:
            cols["F_total"] = cols["F_peak"] = np.zeros(0)
        cols["residual"] = np.zeros(0)
        cols["newton_iters"] = np.zeros(0, int)
        cols["segment"] = np.zeros(0, int)
        return cols
    f = hb.sampler(fine_points).map(n)
    q, qd, s_h, f_h, F = (np.asarray(v) for v in f(fr.x.T, fr.omega[None, :], fr.p))
    M = fine_points
    q = q.reshape(m.n_dof, n, M)  # map concatenates horizontally: (n_dof, n*M)
    X0 = np.array([fr.coefficients(i)[:, 0] for i in range(n)])  # (n, n_dof)
    for j, d in enumerate(m.dofs):
        cols[f"mean_{d}"] = X0[:, j]
        cols[f"amp_{d}"] = amplitude(q[j], X0[:, j])
        cols[f"max_{d}"] = refined_max(np.abs(q[j]))
    if m.n_force:
        F = F.reshape(m.n_force, n, M)
        amps = []
        for j, c in enumerate(m.force_components):
            a = amplitude(F[j])
            cols[c] = a
            amps.append(a)
        cols["F_total"] = np.sqrt(np.sum(np.square(amps), axis=0))
        cols["F_peak"] = refined_max(np.sqrt(np.sum(F ** 2, axis=0)))
    cols["residual"] = fr.residual.copy()
    cols["newton_iters"] = fr.newton_iters.copy()
    cols["segment"] = (np.zeros(n, int) if fr.segment is None or len(fr.segment) != n
                       else fr.segment.copy())
    return cols


def peaks(cols: dict, names) -> dict:
    """Global maximum of each column with the speed where it occurs."""
    out = {}
    for k in names:
        v = cols.get(k)
        if v is None or len(v) == 0:
            continue
        i = int(np.nanargmax(v))
        out[k] = {"value": float(v[i]), "omega": float(cols["omega"][i]), "rpm": float(cols["rpm"][i])}
    return out


def local_maxima(cols: dict, name: str, min_rel: float = 0.02) -> list:
    """Local maxima of a column along the branch (interior points), largest first."""
    v = np.asarray(cols[name], float)
    out = []
    for i in range(1, len(v) - 1):
        if v[i] >= v[i - 1] and v[i] > v[i + 1]:
            out.append({"value": float(v[i]), "omega": float(cols["omega"][i]), "rpm": float(cols["rpm"][i])})
    if len(v) >= 2 and v[-1] > v[-2]:
        out.append({"value": float(v[-1]), "omega": float(cols["omega"][-1]), "rpm": float(cols["rpm"][-1]),
                    "at_range_end": True})
    top = max((o["value"] for o in out), default=0.0)
    out = [o for o in out if o["value"] >= min_rel * top]
    return sorted(out, key=lambda o: -o["value"])
