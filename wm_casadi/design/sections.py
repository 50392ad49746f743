"""Fold sections: NLP points whose speed is free, pinned to the verified branch.

Folds: where the verified branch folds at a peak (stick/slip jumps) a speed has
several HB solutions and a fixed-speed point, minimising t, is free to sit on the
lower one; refining the speed grid never closes that gap. Around every verified
peak of F_total or of a limited displacement on or near a fold,
:func:`branch_sections` adds section points whose speed is an NLP variable in
[omega_min, omega_max], each pinned to the branch by the pseudo-arc-length
condition n_j . ((X_j, Omega_j / omega_scale) - z_j) = 0, z_j a point of the
verified branch (in the NLP's discretisation and scaling), n_j the branch's unit
tangent there; they span the stretch around the peak within ``fold_window`` of it,
on both sides of the turning point, and are warm-started at z_j. The hyperplane
cuts the branch transversally at z_j, so a local solver stays on the branch near
z_j, and as the design changes the intersection moves along the branch with it;
a section point never needs to jump, so it cannot escape to another sheet the way
a fixed-speed point can. Fixed speeds between the folds near such a peak (widened
by ``fold_margin``) are dropped: a fixed-speed point there sits on one sheet, and
once a fold moves past its speed that sheet ends, which stops IPOPT at a spurious
optimum (measured on opt_2d_friction_gravity: folds of the NLP optimum's branch
within 1e-4 of grid speeds). Sections are rebuilt from every new verification.
Limitation: the hyperplanes are fixed during one solve; a friction branch turns
sharply at its stick/slip kinks and, as the design changes, such a turn slides
through a section point until the branch is tangent to its hyperplane (measured:
|n . t| falls from 0.93 to 0.3 within a 0.1 % change of kd and muN). The section point
then folds with respect to the design and stops IPOPT as well. Both obstructions
are detected after the solve (a fold of the verified branch on a grid speed, a
section with |n . t| < 0.25) and treated as not converged: the grid and the
sections are rebuilt and the NLP re-solved, so convergence may need more
refinements, and the optimum found is local (the polish and ``--starts`` remain).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..continuation import RPM, Counter, bordered_tangent, null_direction
from .verification import Verification


@dataclass
class Section:
    """An NLP point whose speed is free, pinned to a verified branch by a pseudo-arc-length section.

    The point y = (X, w), w = Omega / omega_scale (the continuation's scaled coordinates,
    X the scaled coefficients of the NLP's HB), satisfies n . (y - z) = 0: the hyperplane
    through the branch point z normal to the branch's unit tangent n there.

    Attributes
    ----------
    z : np.ndarray
        Branch point (X, w), length n_x + 1.
    n : np.ndarray
        Unit tangent of the branch at z, same coordinates.
    omega_scale : float
        rad/s per unit of w.
    column : str
        Output column whose peak it resolves (``F_total`` or ``max_<dof>``).
    y0 : np.ndarray
        Warm start (X, w): z, or the last NLP solution on this section.
    """

    z: np.ndarray
    n: np.ndarray
    omega_scale: float
    column: str
    y0: np.ndarray

    @property
    def omega(self) -> float:
        """Speed of the warm start, rad/s."""
        return float(self.y0[-1] * self.omega_scale)


def _folds_near(fr, omega: float, width: float = 0.05) -> list:
    """Folds of the branch ``fr`` within relative speed ``width`` of ``omega`` (rad/s)."""
    return [f for f in (fr.folds or ()) if abs(f.omega / omega - 1.0) <= width]


def branch_sections(fr, columns: dict, count: int, window: float, margin: float = 0.01,
                    width: float = 0.05) -> tuple:
    """Sections around the peaks of ``columns`` that lie on or near a fold of the branch ``fr``.

    Parameters
    ----------
    fr : FrequencyResponse
        The verified branch, in the NLP's HB discretisation.
    columns : dict
        Column name -> values along the branch (one per point of ``fr``), e.g. ``F_total``.
    count : int
        Sections per peak: the peak point and count // 2 on either side, evenly spaced in
        arc length over the stretch where the column stays >= (1 - window) x the peak.
    window : float
        Relative drop from the peak value that bounds the stretch.
    margin : float
        Relative widening of the multi-valued speed interval returned for each peak.
    width : float
        A peak is folded when the branch runs backwards there (dOmega/ds <= 0) or a fold
        lies within this relative speed of it.

    Returns
    -------
    (list of Section, list of (float, float), int)
        The sections (one per branch point, shared by columns); for each folded peak the
        speed interval (rad/s) spanned by the folds near it, widened by ``margin`` on both
        sides, where fixed speeds are to be dropped (they would block the NLP, see the
        module doc); the HB Jacobian evaluations spent on the tangents.
    """
    if count <= 0 or len(fr) < 3:
        return [], [], 0
    oscale = fr.settings.omega_scale or (fr.settings.omega_max - fr.settings.omega_min)
    F = Counter(fr.hb, fr.p, oscale)
    Y = np.hstack([fr.x, fr.omega[:, None] / oscale])
    seg = fr.segment if fr.segment is not None and len(fr.segment) == len(fr) else np.zeros(len(fr), int)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Y, axis=0), axis=1))])
    chosen = {}
    drop = []
    for col, v in columns.items():
        v = np.asarray(v, float)
        top = float(np.nanmax(v))
        peaks = [i for i in range(1, len(v) - 1) if v[i] >= v[i - 1] and v[i] > v[i + 1] and v[i] >= 0.5 * top]
        for i in sorted(peaks, key=lambda i: -v[i])[:3]:
            if fr.tangent_omega[i] > 0 and not _folds_near(fr, fr.omega[i], width):
                continue  # one solution at this speed: a fixed-speed point sees the peak
            floor = (1.0 - window) * v[i]
            a = b = i
            while a > 0 and seg[a - 1] == seg[i] and v[a - 1] >= floor:
                a -= 1
            while b < len(v) - 1 and seg[b + 1] == seg[i] and v[b + 1] >= floor:
                b += 1
            m = count // 2
            targets = np.concatenate([np.linspace(s[a], s[i], m + 1)[:-1], [s[i]],
                                      np.linspace(s[i], s[b], m + 1)[1:]])
            for st in targets:
                j = a + int(np.argmin(np.abs(s[a:b + 1] - st)))
                chosen.setdefault(j, col)
            # the multi-valued speeds: between the folds near the peak
            near = [f.omega for f in _folds_near(fr, fr.omega[i], width)
                    if seg[min(f.index, len(fr) - 1)] == seg[i]]
            om = near + [float(fr.omega[i])] if near else list(fr.omega[a:b + 1])
            drop.append((min(om) * (1.0 - margin), max(om) * (1.0 + margin)))
    out = []
    for j in sorted(chosen):
        # the continuation's tangent: null vector of [dR/dX, dR/dw], oriented along the branch
        lo, hi = max(j - 1, 0), min(j + 1, len(fr) - 1)
        sec = Y[hi] - Y[lo]
        sec /= max(np.linalg.norm(sec), 1e-300)
        _, Jx, Jo = F(Y[j])
        with np.errstate(invalid="ignore", divide="ignore"):
            t = bordered_tangent(np.hstack([Jx, Jo[:, None]]), sec)
        if not np.all(np.isfinite(t)):
            t = sec  # a corner of the piecewise-smooth branch: the secant is the tangent there
        if t @ sec < 0:
            t = -t
        out.append(Section(Y[j].copy(), t, float(oscale), chosen[j], Y[j].copy()))
    return out, drop, len(out)


def _fold_note(ver: Verification, width: float = 0.05) -> str:
    """Why a refined grid may not close the gap: the response folds near its verified peak."""
    fr = ver.response
    if fr is None or not fr.folds or not math.isfinite(ver.max_total_force_rpm):
        return ""
    near = _folds_near(fr, ver.max_total_force_rpm / RPM, width)
    if not near:
        return ""
    return (f" (the verified response folds near its peak, e.g. at {near[0].rpm:.1f} rpm: there are several "
            "solutions at those speeds; fold sections (fold_sections) pin NLP points to the branch there, "
            "but a section or a fixed speed meeting a fold can stop the NLP short of the optimum)")


def _fold_stops(grid, fr, rel: float = 1e-3) -> list:
    """Fixed speeds of ``grid`` (rad/s) within ``rel`` of a fold of the branch ``fr``.

    A fixed-speed point on a sheet of a fold cannot follow the design once the fold
    passes its speed (the sheet ends there): an NLP optimum with a fold on a grid speed
    may be that obstruction rather than a minimum.
    """
    folds = np.array([f.omega for f in (fr.folds if fr is not None else ())])
    if not len(folds):
        return []
    return [float(w) for w in grid if np.min(np.abs(folds / w - 1.0)) <= rel]


def _section_stops(hb, sections, p, cos_min: float = 0.25) -> list:
    """Speeds (rad/s) of the NLP's section points where the branch is nearly tangent to the section.

    There the section point folds with respect to the design (it cannot follow a further
    change), so the NLP may have stopped on that obstruction rather than at a minimum.
    """
    out = []
    for c in sections:
        t = null_direction(Counter(hb, p, c.omega_scale), c.y0)
        if abs(float(c.n @ t)) < cos_min:
            out.append(float(c.y0[-1] * c.omega_scale))
    return out
