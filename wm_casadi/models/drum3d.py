"""Three-dimensional (6-DOF) drum model of MODEL.md section 2 (thesis Chapter 4).

Generalised coordinates q = (x, y, z, theta1, theta2, theta3): drum-centre
displacement in the inertial frame F0 (u1 = drum/roll axis, u2 lateral,
u3 vertical up), m, and the IFB 1-2-3 rotation angles about u1, u2, u3, rad.

Eight resilient elements in the planes u1 = +-Lr (dampers A-D below the axis
at angle theta_c, springs E-H above it at theta_k), each pointing at the drum
axis at rest. For every element, with s its drum-frame attachment point and Q
the cabinet point (the same with R replaced by R + L, fixed in F0):

    P = r_W + C s,   P' = r_W' + omega x (C s),   d = Q - P,   l = |d|,
    n = d / l,   elongation e = l - L,   e' = -P'.n,   F = f n,   M = (C s) x F

with f = k e (+ preload T) for springs, f = c e' (viscous) and/or the Jenkins
force f_h(e) (dry friction) for dampers. A rotating unbalance m2 at drum-frame
position (e1, -e_d sin Omega t, e_d cos Omega t), an optional front gasket
(springs kg1..3 at drum point (Lg, 0, 0)) and gravity complete the loads, and
Newton-Euler in F0 gives

    M_t r_W''        = sum F + F_g + F_u - M_t g u3
    J alpha + omega x (J omega) = sum M + M_g + M_u,       J = C J^d C^T.

The residual is forces minus inertia: three translational rows (N) then three
rotational rows (N m), all in F0 components.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import ConfigError
from ..model import Model, OptionSpec, ParamSpec, SymbolicModel
from ..rotation import U1, U2, U3, kinematics, rodrigues, rotation_matrix, time_derivative
from .drum2d import Stage

#: element labels in the order of MODEL.md section 2's table
DAMPERS = ("A", "B", "C", "D")
SPRINGS = ("E", "F", "G", "H")

_POS = dict(lower=0.0, lower_open=True)
_NONNEG = dict(lower=0.0)
_ANGLE = dict(lower=0.0, upper=90.0, lower_open=True, upper_open=True)


def _p(name, default, unit, doc, **rng):
    return ParamSpec(name, default, unit, doc, **rng)


class Drum3D(Model):
    """6-DOF drum on four springs and four dampers in two planes (thesis Table 4.1 defaults).

    Parameters (``[params]``) are per element: each of the four springs has
    stiffness ``k``, each of the four dampers ``c`` (viscous) and/or ``kd``,
    ``muN`` (Jenkins). ``J1``, ``J2`` are the empty-tub moments of inertia; the
    laundry adds ``m2 e_d^2`` to the roll and ``m2 e1^2`` to the pitch/yaw
    inertia. ``Lg`` defaults to ``Lr`` when not given.

    Options (``[model]``): ``damper`` in {"viscous", "jenkins", "both"}
    ("both" puts a viscous damper and a Jenkins element in parallel in every
    damper position) and ``gravity`` (weight along -u3 carried by preloaded
    springs; the rest configuration stays the static equilibrium).
    """

    kind = "3d"
    description = "3D drum (6 DOF: x, y, z, theta1..3), 4 springs + 4 dampers in two planes, gasket"
    params = {
        "m1": _p("m1", 40.0, "kg", "drum (tub) mass", **_POS),
        "m2": _p("m2", 6.0, "kg", "unbalanced laundry mass", **_POS),
        "e1": _p("e1", 0.1, "m", "axial (u1) position of the unbalance"),
        "e_d": _p("e_d", 0.1, "m", "radial eccentricity of the unbalance", **_NONNEG),
        "J1": _p("J1", 1.25, "kg m^2", "roll (u1) moment of inertia of the empty tub", **_POS),
        "J2": _p("J2", 14.0, "kg m^2", "pitch/yaw (u2, u3) moment of inertia of the empty tub", **_POS),
        "R": _p("R", 0.3, "m", "radius of the drum-side attachment points", **_POS),
        "L": _p("L", 0.5, "m", "element length at rest", **_POS),
        "Lr": _p("Lr", 0.3, "m", "axial offset of the two element planes (u1 = +-Lr)", **_POS),
        "theta_k": _p("theta_k", 45.0, "deg", "spring angle above the horizontal", **_ANGLE),
        "theta_c": _p("theta_c", 45.0, "deg", "damper angle below the horizontal", **_ANGLE),
        "k": _p("k", 2000.0, "N/m", "stiffness of each spring", **_NONNEG),
        "c": _p("c", 100.0, "N s/m", "viscous coefficient of each damper", **_NONNEG),
        "kd": _p("kd", 2000.0, "N/m", "Jenkins series stiffness of each damper", **_NONNEG),
        "muN": _p("muN", 50.0, "N", "Jenkins slip load of each damper", **_NONNEG),
        "kg1": _p("kg1", 0.0, "N/m", "gasket stiffness along u1", **_NONNEG),
        "kg2": _p("kg2", 0.0, "N/m", "gasket stiffness along u2", **_NONNEG),
        "kg3": _p("kg3", 0.0, "N/m", "gasket stiffness along u3", **_NONNEG),
        "Lg": _p("Lg", 0.3, "m", "axial position of the gasket point (default: Lr)"),
        "g": _p("g", 9.81, "m/s^2", "gravitational acceleration (used when gravity = true)", **_NONNEG),
    }
    options = {
        "damper": OptionSpec("damper", "viscous", ("viscous", "jenkins", "both"),
                             "damper law: viscous, Jenkins dry friction, or both in parallel"),
        "gravity": OptionSpec("gravity", True, None,
                              "weight along -u3 with spring preload (false reproduces the thesis)"),
    }
    default_omega = (1.0, 150.0)

    DOFS = ("x", "y", "z", "theta1", "theta2", "theta3")
    DOF_UNITS = ("m", "m", "m", "rad", "rad", "rad")

    def __init__(self, params=None, options=None):
        params = dict(params or {})
        # the gasket sits on the front element plane unless placed explicitly
        if "Lg" not in params and "Lr" in params:
            params["Lg"] = params["Lr"]
        super().__init__(params, options)

    def preload(self) -> float:
        """Tension T of each spring at the static equilibrium q = 0, N (0 with gravity off)."""
        v = self.values
        if not self.opts["gravity"]:
            return 0.0
        return (v["m1"] + v["m2"]) * v["g"] / (4.0 * math.sin(math.radians(v["theta_k"])))

    def validate(self):
        v = self.values
        T = self.preload()
        # a coil spring carries its share of the weight only with a positive free length
        if T > 0.0 and v["k"] * v["L"] <= T:
            raise ConfigError(
                f"params.k = {v['k']:g}: with model.gravity = true each spring carries the "
                f"preload T = {T:.4g} N and needs a positive free length L0 = L - T/k, so k "
                f"must exceed T/L = {T / v['L']:.4g} N/m; raise k or set model.gravity = false")

    # ------------------------------------------------------------------ geometry
    @staticmethod
    def attachment_points(R, L, Lr, theta_k, theta_c):
        """Drum-side points s (drum frame) and cabinet points Q (F0) of the elements, m.

        Parameters
        ----------
        R, L, Lr : float or ca.SX
            Attachment radius, element length and plane offset, m.
        theta_k, theta_c : float or ca.SX
            Spring and damper angles, rad.

        Returns
        -------
        dict
            label -> (s, Q) as 3 x 1 expressions, for labels "A".."H".
        """
        out = {}
        rows = [("A", +1, -1, theta_c, -1), ("B", +1, +1, theta_c, -1),
                ("C", -1, -1, theta_c, -1), ("D", -1, +1, theta_c, -1),
                ("E", +1, -1, theta_k, +1), ("F", +1, +1, theta_k, +1),
                ("G", -1, -1, theta_k, +1), ("H", -1, +1, theta_k, +1)]
        for lab, sx, sy, ang, sz in rows:
            out[lab] = tuple(ca.vertcat(sx * Lr, sy * rad * ca.cos(ang), sz * rad * ca.sin(ang))
                             for rad in (R, R + L))
        return out

    # --------------------------------------------------------------------- build
    def _assemble(self, q, qd, qdd, tau, om, P, stage, fh=None):
        """Residual, cabinet force and Jenkins inputs, with ``stage`` naming the steps.

        With the stage off (the model) the rotation kinematics are CasADi's AD
        of C (``rotation.kinematics``). With it on (the readable form for
        ``eom``) the angular velocity is written as the IFB 1-2-3 composition
        omega = theta3' u3 + theta2' R3 u2 + theta1' R3 R2 u1 (what [omega]x =
        C' C^T reduces to, but as a short expression) and alpha is its AD time
        derivative; ``tests/test_eom.py`` checks that both forms give the same
        residual.
        """
        damper = self.opts["damper"]
        gravity = bool(self.opts["gravity"])
        viscous = damper in ("viscous", "both")
        jenkins = damper in ("jenkins", "both")

        r, rd, rdd = q[0:3], qd[0:3], qdd[0:3]
        th, thd, thdd = q[3:6], qd[3:6], qdd[3:6]
        if stage.on:
            C = rotation_matrix(th)
            w = (thd[2] * U3 + thd[1] * ca.mtimes(rodrigues(U3, th[2]), U2)
                 + thd[0] * ca.mtimes([rodrigues(U3, th[2]), rodrigues(U2, th[1]), U1]))
            alpha = time_derivative(w, th, thd, thdd)
        else:
            C, w, alpha = kinematics(th, thd, thdd)
        C = stage("C", C)
        w = stage("omega", w)
        alpha = stage("alpha", alpha)

        m1, m2, e1, ed = P["m1"], P["m2"], P["e1"], P["e_d"]
        Mt = stage("M_t", m1 + m2)
        deg = math.pi / 180.0
        th_k, th_c = P["theta_k"] * deg, P["theta_c"] * deg
        g = P["g"] if gravity else ca.SX(0)
        # symmetric preload of each spring so that q = 0 is the static equilibrium
        # (4 T sin(theta_k) = M_t g); written as f = k e + T, which equals
        # k (l - L0) with free length L0 = L - T/k and stays valid for k -> 0
        T = stage("T", Mt * g / (4.0 * ca.sin(th_k))) if gravity else ca.SX(0)

        pts = self.attachment_points(P["R"], P["L"], P["Lr"], th_k, th_c)
        if fh is None:  # (an earlier build's symbols are reused so both forms share the inputs)
            fh = ca.vertcat(*[ca.SX.sym(f"f_J_{lab}") for lab in DAMPERS]) if jenkins else ca.SX.sym("f_h", 0)
        F_sum = ca.SX.zeros(3)
        M_sum = ca.SX.zeros(3)
        s_h = []
        for lab in DAMPERS + SPRINGS:
            s_d, Q = pts[lab]
            arm = stage(f"r_{lab}", ca.mtimes(C, s_d))
            Pt = r + arm
            d = stage(f"d_{lab}", Q - Pt)
            ell = stage(f"l_{lab}", ca.norm_2(d))
            n = stage(f"n_{lab}", d / ell)
            elong = stage(f"s_{lab}", ell - P["L"])
            if lab in SPRINGS:
                f = P["k"] * elong + T
            else:
                f = ca.SX(0)
                if viscous:
                    Pv = stage(f"v_{lab}", rd + ca.cross(w, arm))
                    # the drum point moving toward the cabinet shortens the element
                    f = f + P["c"] * stage(f"sdot_{lab}", -ca.dot(Pv, n))
                if jenkins:
                    j = DAMPERS.index(lab)
                    f = f + fh[j]
                    s_h.append(elong)
            f = stage(f"f_{lab}", f)
            F = f * n
            F_sum = F_sum + F
            M_sum = M_sum + stage(f"M_{lab}", ca.cross(arm, F))

        # gasket: linear springs at the front centre, measured from its rest position
        sG = ca.vertcat(P["Lg"], 0, 0)
        armG = stage("r_G", ca.mtimes(C, sG))
        kg = ca.vertcat(P["kg1"], P["kg2"], P["kg3"])
        F_g = stage("F_g", -kg * (r + armG - sG))
        M_g = stage("M_g", ca.cross(armG, F_g))

        # unbalance: laundry turning at Omega relative to the tub (motor on the tub)
        su = ca.vertcat(e1, ed * ca.cos(math.pi / 2 + tau), ed * ca.sin(math.pi / 2 + tau))
        Fud = m2 * ed * om ** 2 * ca.vertcat(0, ca.cos(math.pi / 2 + tau), ca.sin(math.pi / 2 + tau))
        F_u = stage("F_u", ca.mtimes(C, Fud))
        M_u = stage("M_u", ca.cross(stage("r_u", ca.mtimes(C, su)), F_u))

        Jd = ca.diag(ca.vertcat(stage("J_d1", P["J1"] + m2 * ed ** 2), stage("J_d2", P["J2"] + m2 * e1 ** 2),
                                stage("J_d3", P["J2"] + m2 * e1 ** 2)))
        J = stage("J", ca.mtimes([C, Jd, C.T]))
        Jw = stage("h", ca.mtimes(J, w))

        forces = ca.vertcat(F_sum + F_g + F_u - Mt * g * ca.DM(U3), M_sum + M_g + M_u)
        inertia = ca.vertcat(Mt * rdd, ca.mtimes(J, alpha) + ca.cross(w, Jw))
        residual = forces - inertia
        cabinet = -(F_sum + F_g)
        if jenkins:
            s_h = ca.vertcat(*s_h)
            kd_v = ca.repmat(P["kd"], 4, 1)
            mu_v = ca.repmat(P["muN"], 4, 1)
        else:
            s_h = kd_v = mu_v = ca.SX(0, 1)
        return dict(residual=residual, cabinet=cabinet, fh=fh, s_h=s_h, kd=kd_v, muN=mu_v,
                    forces=forces, inertia=inertia)

    def build(self) -> SymbolicModel:
        q, qd, qdd, tau, om, p, names, values, P = self._symbols(self.DOFS)
        damper = self.opts["damper"]
        gravity = bool(self.opts["gravity"])
        jenkins = damper in ("jenkins", "both")
        parts = self._assemble(q, qd, qdd, tau, om, P, Stage(False))
        st = Stage(True)
        staged = self._assemble(q, qd, qdd, tau, om, P, st, parts["fh"])
        readable = {"definitions": st.definitions(),
                    "equations": [(d, staged["inertia"][i], staged["forces"][i]) for i, d in enumerate(self.DOFS)],
                    "hysteretic": [(staged["fh"][i].name(), f"s_{lab}")
                                   for i, lab in enumerate(DAMPERS[: staged["fh"].numel()])]}
        v = self.values
        dof_scale, force_scale = self._scales(v, jenkins)
        info = self._info(v, gravity, damper)
        return SymbolicModel(
            name="3d", dofs=self.DOFS, dof_units=self.DOF_UNITS,
            q=q, qd=qd, qdd=qdd, tau=tau, omega=om, p=p,
            param_names=names, param_values=values,
            residual=parts["residual"], fh=parts["fh"], s_h=parts["s_h"], kd=parts["kd"], muN=parts["muN"],
            force_components=("F_x", "F_y", "F_z"), cabinet_force=parts["cabinet"],
            dof_scale=dof_scale, force_scale=force_scale, info=info, readable=readable,
        )

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _scales(v, jenkins):
        """Typical DOF sizes (0.01 m / 0.01 rad) and matching force and moment sizes.

        Residual rows are scaled by the restoring load of a 0.01 displacement
        through all elements (4 springs, 4 dampers' stiffness if Jenkins, the
        gasket); moments by the same stiffness times the squared lever arm.
        The floor keeps the scale positive for all-zero stiffnesses.
        """
        x_ref = 0.01
        k_sum = 4.0 * v["k"] + (4.0 * v["kd"] if jenkins else 0.0) + max(v["kg1"], v["kg2"], v["kg3"])
        k_sum = max(k_sum, (v["m1"] + v["m2"]) * 1.0)
        arm2 = v["R"] ** 2 + v["Lr"] ** 2
        f_ref = k_sum * x_ref
        m_ref = k_sum * arm2 * x_ref
        return (np.array([x_ref] * 6),
                np.array([f_ref] * 3 + [m_ref] * 3))

    def _info(self, v, gravity, damper):
        info = {
            "total_mass_kg": v["m1"] + v["m2"],
            "J1_effective_kg_m2": v["J1"] + v["m2"] * v["e_d"] ** 2,
            "J2_effective_kg_m2": v["J2"] + v["m2"] * v["e1"] ** 2,
            "damper": damper,
            "gravity": gravity,
            "gasket": any(v[n] > 0.0 for n in ("kg1", "kg2", "kg3")),
        }
        T = self.preload()
        info["spring_preload_N"] = T
        info["spring_free_length_m"] = v["L"] - T / v["k"] if T > 0.0 else v["L"]
        ignored = []
        if damper == "viscous":
            ignored += ["kd", "muN"]
        elif damper == "jenkins":
            ignored += ["c"]
        if not gravity:
            ignored.append("g")
            info["warning"] = ("gravity off: the unpreloaded suspension is a mechanism (zero "
                               "stiffness along the axial translation x and the roll theta1); "
                               "balance the mean harmonic")
        if ignored:
            info["ignored_params"] = ignored
        return info


class Drum3DLinear(Drum3D):
    """Small-angle 3D drum model, gravity off: the 3D counterpart of thesis eq. 3.10.

    Every element acts along its rest direction n_i (from the drum point s_i to
    the cabinet point, radial in the u2-u3 plane) at its rest point, with the
    projected elongation e_i = -n_i . (r_W + theta x s_i) of the first-order
    displacement of its drum point, theta = (theta1, theta2, theta3) the small
    rotation vector. The unbalance keeps its drum-frame direction (C = I), the
    inertia is J^d and the gyroscopic term (second order) is dropped.

    The elements carry no axial component (n_i . u1 = 0) and no first-order
    lever about the drum axis ((s_i x n_i) . u1 = 0), and the unbalance exerts
    neither an axial force nor a roll moment, so the axial translation x and the
    roll theta1 are unforced and decouple (a gasket kg1 gives x a stiffness but
    no load): the DOFs are (y, z, theta2, theta3). These are exactly the
    nonlinear gravity-free model's zero-stiffness directions (MODEL.md section 1),
    which the small-angle model removes at first order; its M, C, K equal the AD
    linearisation of :class:`Drum3D` about q = 0 on these DOFs.

    Only ``gravity = false`` (the thesis's model): with gravity the preload's
    geometric stiffness couples the axial and roll motions back in; use
    ``kind = "3d"`` for the physical model.
    """

    kind = "3d-linear"
    description = ("linearised 3D drum, gravity off: elements along their rest directions; "
                   "DOFs y, z, theta2, theta3 (x and theta1 decouple)")
    options = {
        "damper": Drum3D.options["damper"],
        "gravity": OptionSpec("gravity", False, None,
                              "must be false: the small-angle 3D model is the thesis's gravity-free one"),
    }
    DOFS = ("y", "z", "theta2", "theta3")
    DOF_UNITS = ("m", "m", "rad", "rad")

    def validate(self):
        if self.opts["gravity"]:
            raise ConfigError("model.gravity = true: kind '3d-linear' is the gravity-free small-angle "
                              "model (allowed: false); use kind = '3d' for the preloaded physical model")

    def _assemble(self, q, qd, qdd, tau, om, P, stage, fh=None):
        """Residual rows (y, z, theta2, theta3), cabinet force and Jenkins inputs; ``stage`` names the steps."""
        damper = self.opts["damper"]
        viscous = damper in ("viscous", "both")
        jenkins = damper in ("jenkins", "both")
        zero = ca.SX(0)
        r, rd = ca.vertcat(zero, q[0], q[1]), ca.vertcat(zero, qd[0], qd[1])
        th, thd = ca.vertcat(zero, q[2], q[3]), ca.vertcat(zero, qd[2], qd[3])

        m2, e1, ed = P["m2"], P["e1"], P["e_d"]
        Mt = stage("M_t", P["m1"] + m2)
        deg = math.pi / 180.0
        pts = self.attachment_points(P["R"], P["L"], P["Lr"], P["theta_k"] * deg, P["theta_c"] * deg)
        if fh is None:  # (an earlier build's symbols are reused so both forms share the inputs)
            fh = ca.vertcat(*[ca.SX.sym(f"f_J_{lab}") for lab in DAMPERS]) if jenkins else ca.SX.sym("f_h", 0)
        F_sum, M_sum, s_h = ca.SX.zeros(3), ca.SX.zeros(3), []
        for lab in DAMPERS + SPRINGS:
            s_d, Q = pts[lab]
            n = stage(f"n_{lab}", (Q - s_d) / P["L"])  # the rest length |Q - s| is L by construction
            elong = stage(f"s_{lab}", -ca.dot(n, r + ca.cross(th, s_d)))
            if lab in SPRINGS:
                f = P["k"] * elong
            else:
                f = ca.SX(0)
                if viscous:
                    f = f + P["c"] * stage(f"sdot_{lab}", -ca.dot(n, rd + ca.cross(thd, s_d)))
                if jenkins:
                    f = f + fh[DAMPERS.index(lab)]
                    s_h.append(elong)
            f = stage(f"f_{lab}", f)
            F = f * n
            F_sum = F_sum + F
            M_sum = M_sum + ca.cross(s_d, F)

        sG = ca.vertcat(P["Lg"], 0, 0)
        kg = ca.vertcat(P["kg1"], P["kg2"], P["kg3"])
        F_g = stage("F_g", -kg * (r + ca.cross(th, sG)))
        M_g = ca.cross(sG, F_g)

        su = ca.vertcat(e1, ed * ca.cos(math.pi / 2 + tau), ed * ca.sin(math.pi / 2 + tau))
        F_u = stage("F_u", m2 * ed * om ** 2 * ca.vertcat(0, ca.cos(math.pi / 2 + tau), ca.sin(math.pi / 2 + tau)))
        M_u = stage("M_u", ca.cross(su, F_u))
        J2 = stage("J_d2", P["J2"] + m2 * e1 ** 2)
        # rows y, z (u2, u3 forces) and theta2, theta3 (u2, u3 moments)
        forces = [F_sum[1] + F_g[1] + F_u[1], F_sum[2] + F_g[2] + F_u[2],
                  M_sum[1] + M_g[1] + M_u[1], M_sum[2] + M_g[2] + M_u[2]]
        inertia = [Mt * qdd[0], Mt * qdd[1], J2 * qdd[2], J2 * qdd[3]]
        residual = ca.vertcat(*[f - a for f, a in zip(forces, inertia)])
        cabinet = -(F_sum + F_g)
        if jenkins:
            s_h = ca.vertcat(*s_h)
            kd_v, mu_v = ca.repmat(P["kd"], 4, 1), ca.repmat(P["muN"], 4, 1)
        else:
            s_h = kd_v = mu_v = ca.SX(0, 1)
        return dict(residual=residual, cabinet=cabinet, fh=fh, s_h=s_h, kd=kd_v, muN=mu_v,
                    forces=forces, inertia=inertia)

    def build(self) -> SymbolicModel:
        q, qd, qdd, tau, om, p, names, values, P = self._symbols(self.DOFS)
        damper = self.opts["damper"]
        jenkins = damper in ("jenkins", "both")
        parts = self._assemble(q, qd, qdd, tau, om, P, Stage(False))
        st = Stage(True)
        staged = self._assemble(q, qd, qdd, tau, om, P, st, parts["fh"])
        readable = {"definitions": st.definitions(),
                    "equations": [(d, ca.SX(staged["inertia"][i]), ca.SX(staged["forces"][i]))
                                  for i, d in enumerate(self.DOFS)],
                    "hysteretic": [(staged["fh"][i].name(), f"s_{lab}")
                                   for i, lab in enumerate(DAMPERS[: staged["fh"].numel()])]}
        residual, fh, s_h, kd_v, mu_v, cabinet = (parts[k] for k in ("residual", "fh", "s_h", "kd", "muN",
                                                                     "cabinet"))
        v = self.values
        dof_scale, force_scale = self._scales(v, jenkins)
        info = self._info(v, False, damper)
        info.pop("warning", None)
        info["dofs_dropped"] = ("gravity off: the axial translation x and the roll theta1 decouple "
                                "in the small-angle model (unforced, no first-order coupling)")
        info["dof_motions"] = {"y": "lateral", "z": "bounce", "theta2": "pitch", "theta3": "yaw"}
        return SymbolicModel(
            name=self.kind, dofs=self.DOFS, dof_units=self.DOF_UNITS,
            q=q, qd=qd, qdd=qdd, tau=tau, omega=om, p=p,
            param_names=names, param_values=values,
            residual=residual, fh=fh, s_h=s_h, kd=kd_v, muN=mu_v,
            force_components=("F_x", "F_y", "F_z"), cabinet_force=cabinet,
            dof_scale=dof_scale[[1, 2, 4, 5]], force_scale=force_scale[[1, 2, 4, 5]], info=info,
            readable=readable,
        )
