"""Two-dimensional drum model (MODEL.md section 1, thesis Chapter 3).

The drum (tub) moves in its plane with q = (x, y, theta): centre displacement
(m, x horizontal, y vertical up) and rocking angle (rad). Four resilient
elements join drum points at radius R to cabinet points at radius R + L, all
aimed at the drum centre at rest:

    element   kind     attachment angle phi (from +x)
    k1        spring   theta_k
    k2        spring   pi - theta_k
    d3        damper   pi + theta_c
    d4        damper   -theta_c

Every element is built from its vectors (drum point P, cabinet point Q, unit
vector n from P to Q, elongation s = |Q - P| - L); its scalar force f (tension
positive) acts on the drum as f n with moment (P - centre) x (f n). The
equations of motion are written as residuals "forces minus inertia".

Two model kinds:

* :class:`Drum2D` (``kind = "2d"``): the exact geometry.
* :class:`Drum2DLinear` (``kind = "2d-linear"``): the small-angle model
  (thesis eq. 3.10). Each element acts along its rest direction n_i with the
  projected elongation s_i = -n_i . (x, y). With gravity off theta decouples
  (no element has a first-order lever arm) and is dropped: the DOFs are
  ``(x, y)``. With gravity on the spring preload adds the geometric stiffness
  and couples theta with x, so the DOFs are ``(x, y, theta)``.

Gravity (``[model] gravity``, default true): the weight M_t g acts along -y
and the springs carry the preload T = M_t g / (2 sin theta_k) each, so the
drawn configuration is the static equilibrium (free length L0 = L - T/k).
The element table is mirror-symmetric about the y axis by construction, so
the static balance always has this closed-form solution (equal tensions,
forces through the centre hence no moment); ``linearize.static_equilibrium``
checks it numerically. Dampers carry no static load.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import ConfigError
from ..model import Model, OptionSpec, ParamSpec, SymbolicModel

#: typical drum-centre displacement used to scale the HB unknowns, m
X_REF = 0.01

_POS = dict(lower=0.0, lower_open=True)
_NONNEG = dict(lower=0.0)
_ANGLE = dict(lower=0.0, upper=90.0, lower_open=True, upper_open=True)

PARAMS_2D = {
    "m1": ParamSpec("m1", 40.0, "kg", "tub (drum) mass", **_POS),
    "m2": ParamSpec("m2", 6.0, "kg", "unbalance (laundry) mass", **_POS),
    "e": ParamSpec("e", 0.1, "m", "eccentricity of the unbalance", **_NONNEG),
    "J1": ParamSpec("J1", 1.25, "kg m^2", "tub moment of inertia about its centre", **_POS),
    "R": ParamSpec("R", 0.3, "m", "radius of the drum attachment points", **_POS),
    "L": ParamSpec("L", 0.5, "m", "element length at rest", **_POS),
    "theta_k": ParamSpec("theta_k", 45.0, "deg", "spring attachment angle", **_ANGLE),
    "theta_c": ParamSpec("theta_c", 45.0, "deg", "damper attachment angle", **_ANGLE),
    "k": ParamSpec("k", 4000.0, "N/m", "stiffness of each spring", **_NONNEG),
    "c": ParamSpec("c", 200.0, "N s/m", "viscous coefficient of each damper", **_NONNEG),
    "kd": ParamSpec("kd", 4000.0, "N/m", "Jenkins series stiffness of each damper", **_NONNEG),
    "muN": ParamSpec("muN", 100.0, "N", "Jenkins slip load of each damper", **_NONNEG),
    "g": ParamSpec("g", 9.81, "m/s^2", "gravitational acceleration (used if gravity = true)",
                   **_NONNEG),
}

OPTIONS_2D = {
    "damper": OptionSpec("damper", "viscous", ("viscous", "jenkins", "both"),
                         "damper law: viscous c, Jenkins (kd, muN), or both in parallel"),
    "gravity": OptionSpec("gravity", True, None,
                          "weight on the drum with spring preload (false = thesis)"),
}


# ----------------------------------------------------------------- vectors
def _e(phi):
    """Unit vector at angle phi (rad)."""
    return ca.vertcat(ca.cos(phi), ca.sin(phi))


def _t(phi):
    """Unit vector at angle phi + pi/2 (rad), the tangent of a circle."""
    return ca.vertcat(-ca.sin(phi), ca.cos(phi))


def _cross(a, b):
    """z component of the planar cross product a x b."""
    return a[0] * b[1] - a[1] * b[0]


class Stage:
    """Names intermediate quantities of the build.

    Off (the model itself): returns each expression unchanged. On (the
    readable equations for ``eom``): records the definition and returns a
    fresh named symbol of the same shape, so the equations print in terms of
    element lengths, directions and forces instead of one expanded expression.
    Vector components are named ``<name>_x``, ``_y``, ``_z`` (or by ``comps``),
    matrix entries ``<name>_<row><col>`` (1-based).
    """

    def __init__(self, on: bool):
        self.on = on
        self.defs = []  # (name, symbol, expression)

    def __call__(self, name, expr, comps=None):
        if not self.on:
            return expr
        expr = ca.SX(expr)
        r, c = expr.shape
        if r * c == 1:
            sym = ca.SX.sym(name)
        elif c == 1:
            comps = comps or ("x", "y", "z")[:r]
            # a constant component (e.g. the axial 0 of a radial direction) stays a number
            sym = ca.vertcat(*[expr[i] if expr[i].is_constant() else ca.SX.sym(f"{name}_{comps[i]}")
                               for i in range(r)])
        else:
            sym = ca.SX(r, c)
            for i in range(r):
                for j in range(c):
                    sym[i, j] = ca.SX.sym(f"{name}_{i + 1}{j + 1}")
        self.defs.append((name, sym, expr))
        return sym

    def expand(self, e):
        """Substitute every named quantity back (latest first): the full expression."""
        for _, sym, expr in reversed(self.defs):
            keep = [i for i in range(sym.numel()) if ca.vec(sym)[i].is_symbolic()]
            e = ca.substitute(e, ca.vec(sym)[keep], ca.vec(expr)[keep])
        return e

    def definitions(self):
        """[(name, symbol, expression)], each expression in terms of earlier names.

        Constant entries of a vector are their own value in ``symbol`` (not a name).
        """
        return list(self.defs)


@dataclass
class Element:
    """Kinematics of one resilient element (symbolic).

    Attributes
    ----------
    name, kind : str
        Label (``"k1"``, ``"d3"``, ...) and ``"spring"`` or ``"damper"``.
    arm : ca.SX
        Vector from the drum centre to the drum point P, m.
    n : ca.SX
        Unit vector from the drum point towards the cabinet point.
    s : ca.SX
        Elongation, m.
    sdot : ca.SX
        Elongation rate, m/s.
    """

    name: str
    kind: str
    arm: ca.SX
    n: ca.SX
    s: ca.SX
    sdot: ca.SX

    def load(self, f):
        """Force (N, 2-vector) and moment (N m) on the drum of an element force f (tension > 0)."""
        F = f * self.n
        return F, _cross(self.arm, F)

    def preload(self, T):
        """Load of a constant tension T (exact geometry: the same as :meth:`load`)."""
        return self.load(T)


def element(name, kind, phi, q, qd, R, L, stage) -> Element:
    """Exact element kinematics: P = (x, y) + R e(phi + theta), Q = (R + L) e(phi)."""
    c, cd = q[0:2], qd[0:2]
    th, thd = q[2], qd[2]
    arm = stage(f"r_{name}", R * _e(phi + th))
    d = stage(f"d_{name}", (R + L) * _e(phi) - (c + arm))
    ell = stage(f"l_{name}", ca.norm_2(d))
    n = stage(f"n_{name}", d / ell)
    s = stage(f"s_{name}", ell - L)
    sdot = 0
    if kind == "damper":
        Pd = cd + R * thd * _t(phi + th)
        # the drum point moving towards the cabinet shortens the element
        sdot = stage(f"sdot_{name}", -ca.dot(Pd, n))
    return Element(name, kind, arm, n, s, sdot)


@dataclass
class LinearElement:
    """Small-displacement element acting along its rest direction.

    Attributes
    ----------
    name, kind : str
        As in :class:`Element`.
    n, t : ca.SX
        Rest direction (drum to cabinet) and its normal (rotated +90 deg).
    u : ca.SX
        Displacement of the drum point, (x, y) + R theta t (m).
    s, sdot : ca.SX
        Projected elongation -n . (x, y) (m) and its rate (m/s).
    R, L : ca.SX
        Radius and rest length, m.
    theta : ca.SX
        Rocking angle (0 when theta is not a DOF), rad.
    stage : Stage
        Namer of intermediate quantities (see :class:`Stage`).
    """

    name: str
    kind: str
    n: ca.SX
    t: ca.SX
    u: ca.SX
    s: ca.SX
    sdot: ca.SX
    R: ca.SX
    L: ca.SX
    theta: ca.SX
    stage: Stage

    def load(self, f):
        """Force (N) and moment (N m) of a first-order element force f along n."""
        return f * self.n, 0  # n passes through the centre: no first-order lever arm

    def preload(self, T):
        """Force and moment of a constant tension T, to first order in the displacement.

        The rest force T n plus the geometric-stiffness terms from turning the
        element, dn = -(I - n n^T) u / L, and from the lever arm R theta t.
        """
        n = self.n
        dn = self.stage(f"dn_{self.name}",
                        -(self.u - n * ca.dot(n, self.u)) / self.L)
        F = T * (n + dn)
        M = _cross(self.R * n, T * dn) + _cross(self.R * self.theta * self.t, T * n)
        return F, M


def linear_element(name, kind, phi, q, qd, R, L, with_theta, stage) -> LinearElement:
    """Rest-direction element; theta enters only through the drum-point displacement."""
    n = stage(f"n_{name}", _e(phi))
    th = q[2] if with_theta else 0
    # t and u only enter the preload terms, which exist for springs with theta as a DOF
    if with_theta and kind == "spring":
        t = stage(f"t_{name}", _t(phi))
        u = stage(f"u_{name}", q[0:2] + R * th * t)
    else:
        t, u = _t(phi), q[0:2] + R * th * _t(phi)
    # t is normal to n, so the rocking does not change the projected elongation
    s = stage(f"s_{name}", -ca.dot(n, q[0:2]))
    sdot = stage(f"sdot_{name}", -ca.dot(n, qd[0:2])) if kind == "damper" else 0
    return LinearElement(name, kind, n, t, u, s, sdot, R, L, th, stage)


# ------------------------------------------------------------------ models
class _Drum2DBase(Model):
    params = PARAMS_2D
    options = OPTIONS_2D
    default_omega = (1.0, 150.0)
    linear = False

    def validate(self):
        v = self.values
        if self.opts["gravity"]:
            T = self.preload()
            # a coil spring carries the weight only with a positive free length L0 = L - T/k
            if T > 0 and v["k"] * v["L"] <= T:
                raise ConfigError(
                    f"params.k = {v['k']:g}: with model.gravity = true the springs must carry "
                    f"the weight (preload T = {T:.4g} N each) with a positive free length "
                    f"L0 = L - T/k, so k must exceed T/L = {T / v['L']:.4g} N/m; "
                    "raise k or set model.gravity = false")

    # numeric helpers ---------------------------------------------------
    def preload(self) -> float:
        """Spring preload T per spring for the static balance, N (0 with gravity off)."""
        v = self.values
        if not self.opts["gravity"]:
            return 0.0
        return (v["m1"] + v["m2"]) * v["g"] / (2.0 * math.sin(math.radians(v["theta_k"])))

    def _jenkins(self):
        return self.opts["damper"] in ("jenkins", "both")

    def _viscous(self):
        return self.opts["damper"] in ("viscous", "both")

    # symbolic build ----------------------------------------------------
    def _assemble(self, dofs, q, qd, qdd, tau, om, P, stage, fh=None):
        """Residual, cabinet force and hysteretic inputs, with ``stage`` naming the steps.

        ``fh`` reuses the Jenkins force symbols of an earlier build, so the
        readable form and the model share every input symbol.
        """
        gravity = self.opts["gravity"]
        with_theta = len(dofs) == 3
        pi, deg = math.pi, math.pi / 180
        thk = stage("phi_k1", P["theta_k"] * deg)
        thc = P["theta_c"] * deg
        table = [("k1", "spring", thk), ("k2", "spring", pi - thk),
                 ("d3", "damper", pi + thc), ("d4", "damper", -thc)]
        Mt = stage("M_t", P["m1"] + P["m2"])
        J = stage("J", P["J1"] + P["m2"] * P["e"] ** 2) if with_theta else None
        R, L = P["R"], P["L"]
        els = []
        for nm, kind, phi in table:
            phi = phi if nm == "k1" else stage(f"phi_{nm}", phi)
            if self.linear:
                els.append(linear_element(nm, kind, phi, q, qd, R, L, with_theta, stage))
            else:
                els.append(element(nm, kind, phi, q, qd, R, L, stage))

        T = stage("T", Mt * P["g"] / (2 * ca.sin(thk))) if gravity else 0
        jenk = self._jenkins()
        dampers = [el for el in els if el.kind == "damper"]
        # one named symbol per Jenkins element, so the equations say which damper's force it is
        if fh is None:
            fh = ca.vertcat(*[ca.SX.sym(f"f_J_{el.name}") for el in dampers]) if jenk else ca.SX.sym("f_J", 0)
        F = ca.SX.zeros(2)
        Mz = 0
        for el in els:
            if el.kind == "spring":
                # k (l - L0) with L0 = L - T/k, written as T + k s: defined for every k
                # (validate() rejects L0 <= 0); the linear model keeps T separate because
                # its preload acts through the turning of the element (geometric stiffness)
                f = stage(f"f_{el.name}", P["k"] * el.s + (0 if self.linear else T))
                Fi, Mi = el.load(f)
                if self.linear and gravity:
                    Fp, Mp = el.preload(T)
                    Fi, Mi = Fi + Fp, Mi + Mp
            else:
                f = 0
                if self._viscous():
                    f = f + P["c"] * el.sdot
                if jenk:
                    f = f + fh[dampers.index(el)]
                f = stage(f"f_{el.name}", f)
                Fi, Mi = el.load(f)
            if with_theta and not isinstance(Mi, (int, float)):
                Mi = stage(f"M_{el.name}", Mi)
            F, Mz = F + Fi, Mz + Mi
        cabinet = -F  # reaction of the elements on the (fixed) cabinet

        # unbalance turned with the tub; the small-angle model uses the rest direction
        ang = tau if self.linear else tau - q[2]
        Fu = stage("F_u", P["m2"] * P["e"] * om ** 2 * ca.vertcat(ca.sin(ang), ca.cos(ang)))
        forces = [F[0] + Fu[0], F[1] + Fu[1] - (Mt * P["g"] if gravity else 0)]
        inertia = [Mt * qdd[0], Mt * qdd[1]]
        if with_theta:
            forces.append(Mz)
            inertia.append(J * qdd[2])
        residual = ca.vertcat(*[f - a for f, a in zip(forces, inertia)])
        if jenk:
            s_h = ca.vertcat(*[el.s for el in dampers])
            kd = ca.vertcat(*[P["kd"] for _ in dampers])
            mu = ca.vertcat(*[P["muN"] for _ in dampers])
        else:
            s_h = kd = mu = ca.SX(0, 1)
        return dict(residual=residual, cabinet=cabinet, fh=fh, s_h=s_h, kd=kd, muN=mu,
                    forces=forces, inertia=inertia)

    def build(self) -> SymbolicModel:
        gravity = self.opts["gravity"]
        with_theta = (not self.linear) or gravity
        dofs = ("x", "y", "theta") if with_theta else ("x", "y")
        q, qd, qdd, tau, om, p, names, values, P = self._symbols(dofs)
        parts = self._assemble(dofs, q, qd, qdd, tau, om, P, Stage(False))
        readable = self._readable(dofs, q, qd, qdd, tau, om, P, parts["fh"])

        v = self.values
        jenk = self._jenkins()
        Tn = self.preload()
        k_ref = max(2 * v["k"] + (2 * v["kd"] if jenk else 0.0), v["m1"] + v["m2"])
        f_ref = k_ref * X_REF
        # rotations scaled so that one unit moves the attachment points by X_REF
        dof_scale = np.array([X_REF, X_REF, X_REF / v["R"]][: len(dofs)])
        force_scale = np.array([f_ref, f_ref, f_ref * v["R"]][: len(dofs)])
        info = {
            "total_mass_kg": v["m1"] + v["m2"],
            "inertia_kg_m2": v["J1"] + v["m2"] * v["e"] ** 2,
            "damper": self.opts["damper"],
            "gravity": gravity,
            "elements": [{"name": nm, "kind": kk, "angle_deg": round(math.degrees(a), 12)}
                         for (nm, kk), a in zip((("k1", "spring"), ("k2", "spring"),
                                                 ("d3", "damper"), ("d4", "damper")),
                                                self._angles())],
            "spring_preload_N": Tn,
            "spring_free_length_m": (v["L"] - Tn / v["k"]) if gravity else v["L"],
            "jenkins_elements": int(parts["fh"].numel()),
        }
        ignored = []
        if not self._viscous():
            ignored.append("c")
        if not jenk:
            ignored += ["kd", "muN"]
        if not gravity:
            ignored.append("g")
        info["ignored_params"] = ignored
        if not gravity and not self.linear:
            info["warning"] = ("gravity off: the unpreloaded suspension is a mechanism "
                               "(zero-stiffness rocking path); balance the mean harmonic")
        if not with_theta:
            info["theta_dropped"] = "gravity off: theta decouples in the small-angle model"
        return SymbolicModel(
            name=self.kind, dofs=dofs, dof_units=("m", "m", "rad")[: len(dofs)],
            q=q, qd=qd, qdd=qdd, tau=tau, omega=om, p=p,
            param_names=names, param_values=values,
            residual=parts["residual"], fh=parts["fh"], s_h=parts["s_h"],
            kd=parts["kd"], muN=parts["muN"],
            force_components=("F_x", "F_y"), cabinet_force=parts["cabinet"],
            dof_scale=dof_scale, force_scale=force_scale, info=info, readable=readable,
        )

    def _readable(self, dofs, q, qd, qdd, tau, om, P, fh):
        """Equations in terms of named element quantities (SX, for ``eom``)."""
        st = Stage(True)
        parts = self._assemble(dofs, q, qd, qdd, tau, om, P, st, fh)
        eqs = [(d, ca.SX(a), ca.SX(f)) for d, a, f in zip(dofs, parts["inertia"], parts["forces"])]
        hyst = [(parts["fh"][i].name(), f"s_{nm}") for i, nm in enumerate(("d3", "d4")[: parts["fh"].numel()])]
        return {"definitions": st.definitions(), "equations": eqs, "hysteretic": hyst}

    def _angles(self):
        v = self.values
        tk, tc = math.radians(v["theta_k"]), math.radians(v["theta_c"])
        return [tk, math.pi - tk, math.pi + tc, -tc]


class Drum2D(_Drum2DBase):
    """Exact-geometry 2D drum model, DOFs (x, y, theta) in (m, m, rad)."""

    kind = "2d"
    description = "2D drum: x, y, theta; two springs, two dampers, turned unbalance"
    linear = False


class Drum2DLinear(_Drum2DBase):
    """Small-angle 2D drum model (thesis eq. 3.10).

    DOFs are (x, y) with gravity off (theta decouples) and (x, y, theta) with
    gravity on (the preload's geometric stiffness couples theta with x).
    """

    kind = "2d-linear"
    description = "linearised 2D drum (thesis eq. 3.10): elements along their rest directions"
    linear = True
