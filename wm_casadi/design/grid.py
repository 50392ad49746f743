"""Speed grids and HB coefficients on them: sorted unique speeds, dropped intervals, interpolation."""
from __future__ import annotations

import numpy as np

from ..hb import HarmonicBalance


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
