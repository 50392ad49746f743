"""Generic chain of masses: the textbook and peer-code problems (``[model] kind = "chain"``).

``n`` equal masses m on a line, DOFs x1..xn (m). Built-in linear links:

* neighbours i, i+1 joined by a spring k and a damper c in parallel;
* the end masses tied to ground by the same k, c according to ``[model] ground``:
  ``"first"`` (ground - m1 - ... - mn, the default), ``"last"``, ``"both"``
  (fixed-fixed) or ``"none"``;
* every mass tied to ground by ``k_ground`` and ``c_ground`` (0 by default).

Further elements come from the config's ``[[elements]]`` list, each between two
masses (``dofs = [i, j]``, elongation s = x_i - x_j) or from one mass to
ground (``dofs = [i]``, s = x_i):

=========  ==========================  ======================
type       force f (tension positive)  keys
=========  ==========================  ======================
spring     k s                         k (N/m)
damper     c ds/dt                     c (N s/m)
cubic      k3 s^3                      k3 (N/m^3)
jenkins    Jenkins element (MODEL §3)  kd (N/m), muN (N)
=========  ==========================  ======================

f acts on x_i as -f and on x_j as +f. The values of element n (1-based) are the
defaults of the parameters ``<key>_<n>`` (e.g. ``kd_2``), which ``[params]`` and
``--set params.kd_2=...`` override and studies can vary.

Forcing: ``F cos(Omega t)`` on each DOF listed in ``[model] forced``
(1-based). The amplitude F does **not** depend on the speed Omega, as in the
peers' textbook problems (unlike the drum's unbalance, whose force grows with
Omega^2).

The force on the ground (the "cabinet force" ``F_ground``, N, along +x) is the
sum of the forces of all elements tied to ground.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import casadi as ca
import numpy as np

from ..errors import ConfigError
from ..model import Model, OptionSpec, ParamSpec, SymbolicModel

MAX_MASSES = 2000

#: element types -> their keys and parameter specs (default, unit, doc, bounds)
ELEMENT_TYPES = {
    "spring": {"k": ("N/m", "linear stiffness", dict(lower=0.0))},
    "damper": {"c": ("N s/m", "viscous coefficient", dict(lower=0.0))},
    "cubic": {"k3": ("N/m^3", "cubic stiffness (negative: softening)", {})},
    "jenkins": {"kd": ("N/m", "Jenkins series stiffness", dict(lower=0.0, lower_open=True)),
                "muN": ("N", "Jenkins slip load", dict(lower=0.0))},
}

BASE_PARAMS = {
    "m": ParamSpec("m", 1.0, "kg", "mass of each of the n masses", lower=0.0, lower_open=True),
    "k": ParamSpec("k", 1.0, "N/m", "spring between neighbours (and of the grounded ends)", lower=0.0),
    "c": ParamSpec("c", 0.01, "N s/m", "damper between neighbours (and of the grounded ends)", lower=0.0),
    "k_ground": ParamSpec("k_ground", 0.0, "N/m", "spring from every mass to ground", lower=0.0),
    "c_ground": ParamSpec("c_ground", 0.0, "N s/m", "damper from every mass to ground", lower=0.0),
    "F": ParamSpec("F", 1.0, "N", "force amplitude at each forced DOF (independent of Omega)", lower=0.0),
}

GROUND = ("first", "last", "both", "none")


def _int_list(value: Any, key: str, n: int, lengths: tuple) -> list:
    """A list of distinct 1-based DOF numbers in 1..n of an allowed length, or ConfigError."""
    ok = (isinstance(value, list) and len(value) in lengths
          and all(isinstance(v, int) and not isinstance(v, bool) for v in value))
    if not ok:
        what = " or ".join(str(k) for k in lengths) if len(lengths) < 3 else f"{lengths[0]} to {lengths[-1]}"
        raise ConfigError(f"{key} = {value!r}: must be a list of {what} DOF numbers in 1..{n}")
    for v in value:
        if not 1 <= v <= n:
            raise ConfigError(f"{key} = {value!r}: DOF {v} out of range; must be in 1..{n}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{key} = {value!r}: DOF numbers must be distinct")
    return list(value)



def _link(A: np.ndarray, i: int, j, value: float) -> None:
    """Add a two-point link of stiffness (or damping) ``value`` between DOFs i and j (0-based; j None = ground)."""
    A[i, i] += value
    if j is not None:
        A[j, j] += value
        A[i, j] -= value
        A[j, i] -= value

class Chain(Model):
    """Chain of n masses with linear links, nonlinear ``[[elements]]`` and harmonic forcing.

    Parameters
    ----------
    params : mapping, optional
        ``[params]``: the base parameters (m, k, c, k_ground, c_ground, F) and
        the element parameters ``<key>_<n>``.
    options : mapping, optional
        ``[model]`` options ``masses`` (int >= 1), ``ground`` (one of
        ``GROUND``), ``forced`` (list of 1-based DOFs) and ``elements`` (the
        config's ``[[elements]]`` list of tables).
    """

    kind = "chain"
    description = "chain of n masses: linear neighbour/ground links, cubic and Jenkins elements, F cos(Omega t)"
    params = BASE_PARAMS
    options = {
        "masses": OptionSpec("masses", 2, None, f"number of masses n (1..{MAX_MASSES})"),
        "ground": OptionSpec("ground", "first", GROUND, "end masses tied to ground by k and c"),
        "forced": OptionSpec("forced", [1], None, "DOFs (1-based) forced by F cos(Omega t)"),
        "elements": OptionSpec("elements", [], None, "the [[elements]] list"),
    }
    default_omega = (0.1, 3.0)

    def __init__(self, params: Mapping[str, Any] | None = None, options: Mapping[str, Any] | None = None):
        options = dict(options or {})
        unknown = sorted(set(options) - set(self.options) - {"kind"})
        if unknown:
            raise ConfigError(f"model.{unknown[0]}: unknown model option for kind 'chain'; "
                              f"allowed: kind, {', '.join(self.options)}")
        n = options.get("masses", 2)
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_MASSES:
            raise ConfigError(f"model.masses = {n!r}: must be an integer in [1, {MAX_MASSES}]")
        ground = options.get("ground", "first")
        if ground not in GROUND:
            raise ConfigError(f"model.ground = {ground!r}: must be one of " + ", ".join(repr(g) for g in GROUND))
        forced = _int_list(options.get("forced", [1]), "model.forced", n, tuple(range(1, n + 1)))
        elements = self._check_elements(options.get("elements", []), n)
        # the element values become parameters (instance-level specs: their number depends on the config)
        specs = dict(BASE_PARAMS)
        for i, e in enumerate(elements, start=1):
            for key, (unit, doc, bounds) in ELEMENT_TYPES[e["type"]].items():
                name = f"{key}_{i}"
                specs[name] = ParamSpec(name, e[key], unit, f"element {i} ({e['type']}, dofs {e['dofs']}): {doc}",
                                        **bounds)
        self.params = specs
        self.elements = elements
        # the structural options are checked above; the base class only sees (and checks) none
        self.options = {}
        super().__init__(params, {})
        self.opts = {"masses": n, "ground": ground, "forced": forced,
                     "elements": [dict(e) for e in elements]}
        self._check_held()

    # ------------------------------------------------------------- validation
    @staticmethod
    def _check_elements(elements: Any, n: int) -> list:
        if not isinstance(elements, list) or not all(isinstance(e, dict) for e in elements):
            raise ConfigError("elements: must be a list of tables ([[elements]] with type = ..., dofs = [...])")
        out = []
        for i, e in enumerate(elements, start=1):
            where = f"elements[{i}]"
            typ = e.get("type")
            if typ not in ELEMENT_TYPES:
                raise ConfigError(f"{where}.type = {typ!r}: must be one of "
                                  + ", ".join(repr(t) for t in ELEMENT_TYPES))
            keys = ELEMENT_TYPES[typ]
            bad = sorted(set(e) - {"type", "dofs"} - set(keys))
            if bad:
                raise ConfigError(f"{where}.{bad[0]}: unknown key for a {typ} element; "
                                  f"allowed: type, dofs, {', '.join(keys)}")
            if "dofs" not in e:
                raise ConfigError(f"{where}.dofs: missing; give [i] (to ground) or [i, j] (1-based)")
            dofs = _int_list(e["dofs"], f"{where}.dofs", n, (1, 2))
            clean = {"type": typ, "dofs": dofs}
            for key, (unit, _, bounds) in keys.items():
                if key not in e:
                    raise ConfigError(f"{where}.{key}: missing; a {typ} element needs {', '.join(keys)}")
                clean[key] = ParamSpec(key, 0.0, unit, **bounds).check(e[key], where)
            out.append(clean)
        return out

    def validate(self):
        pass  # cross-checks need the structure; see _check_held

    def stiffness_matrices(self, values: Mapping[str, float] | None = None):
        """Numeric M, K and K_stuck at x = 0: kg and N/m.

        K holds the linear links and spring elements (cubic elements add no
        stiffness at x = 0); K_stuck adds the Jenkins elements' kd (all stuck).
        """
        v = self.values if values is None else values
        n = self.opts["masses"]
        K = self._link_matrix(n, v, "k", "spring")
        Ks = K.copy()
        for idx, e in enumerate(self.elements, start=1):
            if e["type"] == "jenkins":
                _link(Ks, *self._ends(e), v[f"kd_{idx}"])
        return v["m"] * np.eye(n), K, Ks

    def _link_matrix(self, n: int, v, key: str, element_type: str) -> np.ndarray:
        """Stiffness (``key`` = "k", spring elements) or damping ("c", damper elements) matrix of the
        linear links: neighbours, grounded ends, every mass to ground, and the elements of that type."""
        A = np.zeros((n, n))
        for i in range(n - 1):
            _link(A, i, i + 1, v[key])
        for i, _ in self._grounded_ends(n):
            _link(A, i, None, v[key])
        for i in range(n):
            _link(A, i, None, v[f"{key}_ground"])
        for idx, e in enumerate(self.elements, start=1):
            if e["type"] == element_type:
                _link(A, *self._ends(e), v[f"{key}_{idx}"])
        return A

    @staticmethod
    def _ends(e):
        """0-based (i, j) of an element; j None = ground."""
        d = e["dofs"]
        return d[0] - 1, (d[1] - 1 if len(d) == 2 else None)

    def _grounded_ends(self, n: int):
        """[(0-based mass, link name)] of the end masses tied to ground by k, c."""
        left, right = (0, "f_g_1"), (n - 1, f"f_{n}_g")
        return {"first": [left], "last": [right], "both": [left, right], "none": []}[self.opts["ground"]]

    def _response_scale(self, M, Ks, fvec):
        """Typical displacement, m: geometric mean of the static deflection and the linear resonance peak.

        The static deflection alone (the oscillator's choice) makes a lightly damped
        resonance hundreds of scaled units tall, so the continuation needs very many
        steps; the peak alone over-scales the off-resonant parts. Jenkins elements are
        taken as stuck; the peak is capped at 1e4 static deflections (undamped chains).
        """
        n = len(fvec)
        C = self._link_matrix(n, self.values, "c", "damper")
        static = float(np.max(np.abs(np.linalg.solve(Ks, fvec))))
        peak = static
        for lam in np.linalg.eigvalsh(np.linalg.solve(M, Ks))[:20]:
            w = math.sqrt(max(lam, 0.0))
            A = Ks - w * w * M + 1j * w * C
            try:
                peak = max(peak, float(np.max(np.abs(np.linalg.solve(A, fvec)))))
            except np.linalg.LinAlgError:  # undamped and exactly at resonance
                peak = math.inf
        return math.sqrt(static * min(peak, 1e4 * static))

    def _dof_names(self):
        return tuple(f"x{i}" for i in range(1, self.opts["masses"] + 1))

    def _check_held(self):
        M, K, Ks = self.stiffness_matrices()
        ev = np.linalg.eigvalsh(Ks)
        if ev[0] <= 1e-10 * max(ev[-1], 1e-300):
            raise ConfigError(
                f"model.ground = {self.opts['ground']!r}: the chain is not held (its stiffness matrix with "
                "the Jenkins elements stuck is singular); tie it to ground with model.ground = 'first', "
                "params.k > 0, params.k_ground > 0 or an element with dofs = [i]")

    # ---------------------------------------------------------------- build
    def build(self) -> SymbolicModel:
        n = self.opts["masses"]
        dofs = self._dof_names()
        q, qd, qdd, tau, om, p, names, values, P = self._symbols(dofs)
        jenk = [(i, e) for i, e in enumerate(self.elements, start=1) if e["type"] == "jenkins"]
        fh = ca.vertcat(*[ca.SX.sym(f"f_J{i}") for i, _ in jenk]) if jenk else ca.SX(0, 1)
        force = [ca.SX(0) for _ in range(n)]   # element forces on each mass, N
        ground = ca.SX(0)                      # force of the grounded elements on the ground, N
        text = [[] for _ in range(n)]          # readable terms of each equation
        defs = []

        def apply(f, i, j, name):
            """Element force f (tension positive) on DOFs i, j (0-based; j None = ground)."""
            nonlocal ground
            force[i] -= f
            text[i].append(f"- {name}")
            if j is None:
                ground += f
            else:
                force[j] += f
                text[j].append(f"+ {name}")

        def sx(i, j, v):  # elongation (or its rate) between i and j, 0-based
            return v[i] - (0 if j is None else v[j])

        def stxt(i, j, suffix=""):
            return f"x{i + 1}{suffix}" if j is None else f"(x{i + 1}{suffix} - x{j + 1}{suffix})"

        links = [(i, i + 1, f"f_{i + 1}_{i + 2}") for i in range(n - 1)]
        links += [(i, None, name) for i, name in self._grounded_ends(n)]
        for i, j, name in links:
            apply(P["k"] * sx(i, j, q) + P["c"] * sx(i, j, qd), i, j, name)
            defs.append([name, f"k {stxt(i, j)} + c {stxt(i, j, '_dot')}"])
        for i in range(n):
            name = f"fg_{i + 1}"
            apply(P["k_ground"] * q[i] + P["c_ground"] * qd[i], i, None, name)
            defs.append([name, f"k_ground x{i + 1} + c_ground x{i + 1}_dot"])
        s_h, kd, mu, hyst = [], [], [], []
        h = 0
        for idx, e in enumerate(self.elements, start=1):
            i, j = self._ends(e)
            s, sd = sx(i, j, q), sx(i, j, qd)
            typ = e["type"]
            if typ == "spring":
                f, t = P[f"k_{idx}"] * s, f"k_{idx} {stxt(i, j)}"
            elif typ == "damper":
                f, t = P[f"c_{idx}"] * sd, f"c_{idx} {stxt(i, j, '_dot')}"
            elif typ == "cubic":
                f, t = P[f"k3_{idx}"] * s ** 3, f"k3_{idx} {stxt(i, j)}^3"
            else:
                f = fh[h]
                h += 1
                s_h.append(s)
                kd.append(P[f"kd_{idx}"])
                mu.append(P[f"muN_{idx}"])
                hyst.append([str(f), f"s_{idx}"])
                defs.append([f"s_{idx}", stxt(i, j)])
                apply(f, i, j, str(f))
                continue
            name = f"f_e{idx}"
            defs.append([name, t])
            apply(f, i, j, name)
        forced = {d - 1 for d in self.opts["forced"]}
        r = []
        eqs = []
        for i in range(n):
            drive = P["F"] * ca.cos(tau) if i in forced else 0
            r.append(drive + force[i] - P["m"] * qdd[i])
            rhs = " ".join(text[i]) + (" + F cos(Omega t)" if i in forced else "")
            eqs.append([dofs[i], f"m {dofs[i]}_ddot", rhs.lstrip("+ ").replace("- ", "-", 1)
                        if rhs.startswith("- ") else rhs.lstrip("+ ")])
        # scaling: the static deflection under the forcing with the Jenkins elements stuck
        Mn, K, Ks = self.stiffness_matrices()
        fvec = np.zeros(n)
        fvec[list(forced)] = max(self.values["F"], 1e-12)
        x_ref = self._response_scale(Mn, Ks, fvec)
        lam = np.linalg.eigvalsh(Ks) / self.values["m"]
        info = {"natural_frequencies_stuck_rad_s": [float(math.sqrt(max(v, 0.0))) for v in lam[:8]],
                "forcing": "F cos(Omega t), amplitude independent of Omega"}
        return SymbolicModel(
            name="chain", dofs=dofs, dof_units=("m",) * n,
            q=q, qd=qd, qdd=qdd, tau=tau, omega=om, p=p,
            param_names=names, param_values=values,
            residual=ca.vertcat(*r), fh=fh,
            s_h=ca.vertcat(*s_h) if s_h else ca.SX(0, 1),
            kd=ca.vertcat(*kd) if kd else ca.SX(0, 1),
            muN=ca.vertcat(*mu) if mu else ca.SX(0, 1),
            force_components=("F_ground",), cabinet_force=ca.vertcat(ground),
            dof_scale=np.full(n, x_ref), force_scale=np.full(n, max(self.values["F"], 1e-12)),
            info=info,
            readable={"definitions": defs, "equations": eqs, "hysteretic": hyst},
        )
