"""Benchmark against the peer harmonic-balance code pyHarm (issue 17).

Both codes solve the same problems side by side in one process: the Duffing
oscillator (H = 1, 7), the Jenkins oscillator (H = 1, 5) and chains of 8 and 16
masses with cubic springs or Jenkins elements (H = 3), all written as
``[model] kind = "chain"`` problems (a 1-mass chain is the oscillator). Forcing
F cos(Omega t) with an amplitude independent of Omega, as in pyHarm's own
textbook problems.

Method
------
wm_casadi
    ``frequency_response`` (pseudo-arc-length, Newton with CasADi Jacobians),
    tolerance ``tol`` on the scaled residual norm |R| / F.
pyHarm
    ``Maestro`` with its FRF analysis (tangent predictor, arc-length corrector,
    scipy ``hybr`` solver, "acceptance" step-size rule), the linear part as one
    substructure (M, C, K matrices), the nonlinear elements as its
    ``CubicSpring`` and ``Jenkins`` connectors, ``CosinusForcing`` at the forced
    DOFs; ``residual_tolerance`` = tol * F on its residual (physical units). Its constant step ``ds`` is set
    from the arc length of the wm_casadi branch in pyHarm's (unscaled)
    coordinates divided by wm_casadi's point count, so both place about the same
    number of points (rescaled by the count ratio and rerun, at most twice, while
    the counts differ by more than 10 %; only the last run is reported).
    hybr's ``xtol`` stays at scipy's default unless ``--pyharm-xtol`` is given (a point above the residual tolerance is
    rejected by pyHarm and retried with a smaller step). pyHarm is run once untimed first (numba compiles its
    kernels on the first call and caches them), then timed.

Both branches are then checked by the same independent numpy code: the
residual of every point (AFT on the same N uniform phases, the linear part from
matrices assembled here from the problem description, the Jenkins force by the
numpy return map) as |R| / F; and the peak amplitude of the forced DOF
(max over the phase of |q - q0|, 512 phases) against a reference: the closed
form of the single-harmonic balance for H = 1 (Duffing: backbone and 90 deg
phase; Jenkins: the describing function, MODEL.md section 3), otherwise
wm_casadi with an 8x smaller maximum step (the same H and N).

CPU time is ``time.process_time()`` of the continuation alone (model/system
build listed apart, imports excluded; for wm_casadi the build includes the first Jacobian call,
which builds its AD Functions), BLAS limited to one thread for both; the least of ``--repeat``
timed runs of each code (default 3, alternating).

Run: ``python benchmarks/bench_peers.py [--only NAME] [--cross-corners] [--repeat R] [--markdown BENCHMARKS.md]``.
pyHarm is optional (``pip install "wm_casadi[peers]"``); without it only
wm_casadi runs and the table says so.
"""
from __future__ import annotations

import argparse
import datetime
import logging
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import brentq, minimize_scalar
from threadpoolctl import threadpool_limits

from wm_casadi import build_model
from wm_casadi.continuation import ContinuationSettings, frequency_response
from wm_casadi.hb import HarmonicBalance, HBSettings, basis
from wm_casadi.jenkins import jenkins_first_harmonic, jenkins_force

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Peers: pyHarm side by side (issue 17)"
BEGIN, END = "<!-- bench_peers.py table: begin -->", "<!-- bench_peers.py table: end -->"
TOL = 1e-9          # wm_casadi: |R| / F; pyHarm: residual_tolerance = TOL * F
FINE = 512          # phases for the amplitudes


@dataclass
class Problem:
    """A chain problem: n masses (ground - m1 - ... - mn), linear links, elements, forcing."""

    name: str
    masses: int
    params: dict
    elements: list
    forced: list
    H: int
    N: int
    omega: tuple
    reference: str = "dense"     # "duffing1", "jenkins1" (closed forms) or "dense"
    cont: dict = field(default_factory=dict)

    def model(self):
        return build_model("chain", self.params, {"masses": self.masses, "ground": "first",
                                                  "forced": self.forced, "elements": self.elements})

    def matrices(self):
        """M, C, K of the linear links assembled from the description (not from wm_casadi)."""
        n, p = self.masses, self.params
        M = p.get("m", 1.0) * np.eye(n)
        K, C = np.zeros((n, n)), np.zeros((n, n))
        for A, v in ((K, p.get("k", 1.0)), (C, p.get("c", 0.01))):
            A[0, 0] += v                              # m1 to ground
            for i in range(n - 1):
                A[i, i] += v
                A[i + 1, i + 1] += v
                A[i, i + 1] -= v
                A[i + 1, i] -= v
        return M, C, K

    def force(self):
        f = np.zeros(self.masses)
        f[[d - 1 for d in self.forced]] = self.params["F"]
        return f


def chain_problem(name, n, kind, H, N, omega, F=0.002):
    """The shipped chain configs' pattern with n masses (cubic on every link, or Jenkins at every second mass)."""
    if kind == "cubic":
        els = [{"type": "cubic", "dofs": [1], "k3": 0.5}]
        els += [{"type": "cubic", "dofs": [i + 1, i], "k3": 0.5} for i in range(1, n)]
    else:
        els = [{"type": "jenkins", "dofs": [i], "kd": 0.2, "muN": 0.002} for i in range(2, n + 1, 2)]
    return Problem(name, n, dict(m=1.0, k=1.0, c=0.02, F=F), els, [n], H, N, omega)


DUFF = dict(m=1.0, c=0.05, k=1.0, F=0.18)                     # configs/duffing.toml
DUFF_EL = [{"type": "cubic", "dofs": [1], "k3": 0.1}]
JENK = dict(m=1.0, c=0.02, k=1.0, F=0.3)                      # configs/jenkins_oscillator.toml
JENK_EL = [{"type": "jenkins", "dofs": [1], "kd": 1.0, "muN": 0.1}]

PROBLEMS = [
    Problem("Duffing H=1", 1, DUFF, DUFF_EL, [1], 1, 64, (0.1, 3.0), "duffing1"),
    Problem("Duffing H=7", 1, DUFF, DUFF_EL, [1], 7, 64, (0.1, 3.0)),
    Problem("Jenkins H=1", 1, JENK, JENK_EL, [1], 1, 256, (0.1, 3.0), "jenkins1"),
    Problem("Jenkins H=5", 1, JENK, JENK_EL, [1], 5, 256, (0.1, 3.0)),
    chain_problem("chain8 cubic H=3", 8, "cubic", 3, 32, (0.05, 1.0)),
    chain_problem("chain16 cubic H=3", 16, "cubic", 3, 32, (0.05, 0.6)),
    chain_problem("chain8 Jenkins H=3", 8, "jenkins", 3, 64, (0.05, 1.0)),
    chain_problem("chain16 Jenkins H=3", 16, "jenkins", 3, 64, (0.05, 0.6)),
]


# ------------------------------------------------------------------ independent checks
class Checker:
    """Residual |R| / F and amplitudes of physical coefficient matrices (n x 2H+1), numpy only."""

    def __init__(self, prob: Problem):
        self.prob = prob
        self.M, self.C, self.K = prob.matrices()
        self.f = prob.force()
        H, N = prob.H, prob.N
        self.tau = 2 * np.pi * np.arange(N) / N
        self.E0, self.E1, self.E2 = basis(H, self.tau)
        # Galerkin projection: mean, and 2 x mean of r sin(h tau), r cos(h tau)
        self.P = 2.0 * self.E0.T / N
        self.P[:, 0] /= 2.0
        self.Ef = basis(H, 2 * np.pi * np.arange(FINE) / FINE)[0]

    def residual(self, X, om):
        q, qd, qdd = X @ self.E0, om * X @ self.E1, om ** 2 * X @ self.E2
        r = np.outer(self.f, np.cos(self.tau)) - self.M @ qdd - self.C @ qd - self.K @ q
        for e in self.prob.elements:
            i = e["dofs"][0] - 1
            s = q[i] - (q[e["dofs"][1] - 1] if len(e["dofs"]) == 2 else 0.0)
            f = e["k3"] * s ** 3 if e["type"] == "cubic" else jenkins_force(s, e["kd"], e["muN"])
            r[i] -= f
            if len(e["dofs"]) == 2:
                r[e["dofs"][1] - 1] += f
        return np.linalg.norm(r @ self.P) / self.prob.params["F"]

    def amplitude(self, X, dof):
        q = X[dof] @ self.Ef
        return float(np.max(np.abs(q - X[dof, 0])))


def duffing1_peak(m, c, k, k3, F):
    """Peak amplitude of the single-harmonic Duffing balance, m: phase 90 deg, on the backbone.

    At the peak c w A = F and m w^2 = k + 3/4 k3 A^2; eliminate w and solve for A.
    """
    g = lambda A: (c * A) ** 2 * (k + 0.75 * k3 * A * A) / m - F * F  # noqa: E731
    return brentq(g, 1e-12, 1e6)


def jenkins1_peak(m, c, k, kd, muN, F):
    """Peak amplitude of the single-harmonic Jenkins oscillator, m, from the describing function.

    For s = A cos(tau) the element gives a1 cos + b1 sin; the balance
    |k A + a1 - m w^2 A + i (c w A - b1)| = F has a solution at amplitude A iff the
    minimum over w of the left side is <= F; the peak is the largest such A.
    """
    def gap(A):
        a1, b1 = jenkins_first_harmonic(A, kd, muN)
        w0 = math.sqrt(max((k * A + a1) / (m * A), 1e-12))
        res = minimize_scalar(lambda w: math.hypot(k * A + a1 - m * w * w * A, c * w * A - b1),
                              bounds=(0.2 * w0, 2.0 * w0), method="bounded", options={"xatol": 1e-13})
        return res.fun - F
    hi = F / 1e-3
    lo = F / (k + kd)                 # static deflection: a solution exists
    while gap(hi) <= 0:
        hi *= 2
    return brentq(gap, lo, hi, xtol=1e-14)


# ------------------------------------------------------------------ wm_casadi
def run_wm(prob: Problem, step_factor=1.0, extra=None):
    _, model = prob.model()
    t = time.process_time()
    hb = HarmonicBalance(model, HBSettings(harmonics=prob.H, points=prob.N))
    # the Jacobian Functions are built on first use (symbolic AD and expansion, Duffing H = 1:
    # 15 of 31 ms): system build, like pyHarm's numba compilation, which its untimed run pays
    hb.jacobian(hb.zero(), prob.omega[0])
    build = time.process_time() - t
    base = ContinuationSettings()
    cs = ContinuationSettings(omega_min=prob.omega[0], omega_max=prob.omega[1], tol=TOL,
                              step=base.step / step_factor, step_max=base.step_max / step_factor,
                              **{**(CONT_EXTRA if extra is None else extra), **prob.cont})
    t = time.process_time()
    fr = frequency_response(hb, cs)
    cpu = time.process_time() - t
    X = [hb.coefficient_matrix(x) for x in fr.x]
    return {"X": X, "omega": fr.omega, "cpu": cpu, "build": build, "ok": fr.success,
            "folds": len(fr.folds), "message": fr.message, "jac": fr.n_evaluations, "rej": fr.rejected_steps}


# ------------------------------------------------------------------ pyHarm
def pyharm_available():
    try:
        import pyHarm  # noqa: F401
        return True
    except ImportError:
        return False


PYHARM_XTOL = None   # hybr's relative step tolerance; None = scipy's default 1.49e-8
REPEAT = 3           # timed runs of each code per problem (--repeat); the least CPU is reported
CONT_EXTRA = {}      # wm_casadi continuation settings for every problem (--cross-corners)


def pyharm_input(prob: Problem, ds: float):
    M, C, K = prob.matrices()
    cons = {}
    for d in prob.forced:
        cons[f"force_{d}"] = {"type": "CosinusForcing", "connect": {"sub1": [d - 1]}, "dirs": [0],
                              "amp": prob.params["F"]}
    for idx, e in enumerate(prob.elements, start=1):
        i = e["dofs"][0] - 1
        # one node: to ground; two nodes of the same substructure: "INTERNAL" names the second
        connect = {"sub1": [i]} if len(e["dofs"]) == 1 else {"sub1": [i], "INTERNAL": [e["dofs"][1] - 1]}
        if e["type"] == "cubic":
            cons[f"el_{idx}"] = {"type": "CubicSpring", "connect": connect, "dirs": [0], "k": e["k3"]}
        else:  # slip load mu N0
            cons[f"el_{idx}"] = {"type": "Jenkins", "connect": connect, "dirs": [0],
                                 "mu": e["muN"], "N0": 1.0, "k": e["kd"]}
    return {
        "analysis": {"FRF": {
            "study": "frf", "puls_inf": prob.omega[0], "puls_sup": prob.omega[1],
            "ds0": ds, "ds_min": 1e-10 * ds, "ds_max": ds, "sign_ds": 1, "verbose": False,
            "stepsizer": "acceptance", "predictor": "tangent", "corrector": "arc_length",
            "preconditioner": "nopreconditioner", "stopper": "bounds", "solver": "scipyroot",
            "solver_options": {"residual_tolerance": TOL * prob.params["F"],
                               "root": {"method": "hybr",
                                        "options": {} if PYHARM_XTOL is None else {"xtol": PYHARM_XTOL}}},
        }},
        "system": {"type": "Base", "nh": prob.H, "nti": prob.N},
        "substructures": {"sub1": {"matrix": {"M": M, "K": K, "C": C}, "ndofs": 1}},
        "connectors": cons,
    }


def pyharm_layout(maestro, n, H):
    """(rows, cols, dofs) mapping pyHarm's unknowns into (n x 2H+1) coefficient matrices."""
    edf = maestro.system.expl_dofs
    rows, cols = [], []
    for idx, r in edf.iterrows():
        h = int(r["harm"])
        rows.append(int(r["node_num"]))
        cols.append(0 if h == 0 else (2 * h - 1 if r["cs"] == "s" else 2 * h))
    return np.array(edf.index), np.array(rows), np.array(cols)


def to_pyharm(prob, X, om, layout):
    """wm_casadi coefficient matrix -> pyHarm unknown vector (x..., omega)."""
    idx, rows, cols = layout
    v = np.zeros(len(idx) + 1)
    v[idx] = X[rows, cols]
    v[-1] = om
    return v


def run_pyharm(prob: Problem, ds: float, timed=True):
    import pyHarm

    logging.disable(logging.WARNING)   # its per-point INFO/WARNING lines would dominate the output
    t = time.process_time()
    maestro = pyHarm.Maestro(pyharm_input(prob, ds))
    build = time.process_time() - t
    t = time.process_time()
    maestro.operate()
    cpu = time.process_time() - t
    logging.disable(logging.NOTSET)
    sols = [s for s in maestro.nls["FRF"].SolList if s.flag_accepted]
    idx, rows, cols = pyharm_layout(maestro, prob.masses, prob.H)
    X = []
    for s in sols:
        A = np.zeros((prob.masses, 2 * prob.H + 1))
        A[rows, cols] = s.x[idx]
        X.append(A)
    om = np.array([s.x[-1] for s in sols])
    reached = bool(len(om) and om.max() >= prob.omega[1] * (1 - 1e-6))
    return {"X": X, "omega": om, "cpu": cpu, "build": build, "ok": reached,
            "all": len(maestro.nls["FRF"].SolList), "maestro": maestro}


def arc_length_pyharm_coords(prob, wm, maestro):
    layout = pyharm_layout(maestro, prob.masses, prob.H)
    Y = np.array([to_pyharm(prob, X, om, layout) for X, om in zip(wm["X"], wm["omega"])])
    return float(np.sum(np.linalg.norm(np.diff(Y, axis=0), axis=1)))


# ------------------------------------------------------------------ driver
def summary(chk, res, ref_peak, dof):
    r = [chk.residual(X, om) for X, om in zip(res["X"], res["omega"])]
    pk = max(chk.amplitude(X, dof) for X in res["X"]) if res["X"] else float("nan")
    return {"points": len(res["X"]), "res_max": max(r) if r else float("nan"),
            "peak": pk, "peak_err": abs(pk - ref_peak) / ref_peak}


def reference_peak(prob, chk, dof):
    if prob.reference == "duffing1":
        p = prob.params
        return duffing1_peak(p["m"], p["c"], p["k"], prob.elements[0]["k3"], p["F"]), "closed form (H=1)"
    if prob.reference == "jenkins1":
        p, e = prob.params, prob.elements[0]
        return jenkins1_peak(p["m"], p["c"], p["k"], e["kd"], e["muN"], p["F"]), "describing function (H=1)"
    dense = run_wm(prob, step_factor=8.0, extra={})  # the reference at the default settings
    return max(chk.amplitude(X, dof) for X in dense["X"]), f"wm_casadi step/8 ({len(dense['X'])} pts)"


def bench(prob: Problem, have_pyharm: bool):
    chk = Checker(prob)
    dof = prob.forced[0] - 1
    ref, ref_kind = reference_peak(prob, chk, dof)
    wm = run_wm(prob)
    row = {"name": prob.name, "n_x": prob.masses * (2 * prob.H + 1), "ref": ref_kind,
           "wm": dict(summary(chk, wm, ref, dof), cpu=wm["cpu"], build=wm["build"], ok=wm["ok"],
                      jac=wm["jac"], rej=wm["rej"])}
    if have_pyharm:
        # untimed first run: numba compiles (and caches) pyHarm's kernels; also gives the layout
        first = run_pyharm(prob, ds=0.5 * (prob.omega[1] - prob.omega[0]))
        ds = arc_length_pyharm_coords(prob, wm, first["maestro"]) / max(len(wm["X"]) - 1, 1)
        ph = run_pyharm(prob, ds)
        for _ in range(2):
            # pyHarm's step control and norm differ: rescale ds until the counts match within 10 %
            if abs(len(ph["X"]) - len(wm["X"])) <= 0.1 * len(wm["X"]):
                break
            ds *= len(ph["X"]) / len(wm["X"])
            ph = run_pyharm(prob, ds)
        for _ in range(REPEAT - 1):
            # the same runs again, alternating: the least CPU of each (pyHarm's varied by up to 50 %
            # from run to run on this shared machine, e.g. 0.085-0.126 s on Duffing H = 1)
            ph["cpu"] = min(ph["cpu"], run_pyharm(prob, ds)["cpu"])
            row["wm"]["cpu"] = min(row["wm"]["cpu"], run_wm(prob)["cpu"])
        row["ph"] = dict(summary(chk, ph, ref, dof), cpu=ph["cpu"], build=ph["build"], ok=ph["ok"],
                         ds=ds, tried=ph["all"])
        row["ratio"] = row["wm"]["cpu"] / ph["cpu"]
    else:
        for _ in range(REPEAT - 1):
            row["wm"]["cpu"] = min(row["wm"]["cpu"], run_wm(prob)["cpu"])
    return row


def fmt_rows(rows, have):
    head = ("| problem | n_x | reference peak | wm pts | wm Jacobians/pt | wm rejected | wm CPU s | wm max res/F "
            "| wm peak err |"
            + (" pyHarm pts (tried) | pyHarm CPU s | pyHarm max res/F | pyHarm peak err | CPU ratio wm/pyHarm |"
               if have else ""))
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        w = r["wm"]
        s = (f"| {r['name']} | {r['n_x']} | {r['ref']} | {w['points']} | {w['jac'] / max(w['points'], 1):.1f} | "
             f"{w['rej']} | {w['cpu']:.3f} | {w['res_max']:.1e} | "
             f"{w['peak_err']:.1e}{'' if w['ok'] else ' (not finished)'} |")
        if have:
            p = r["ph"]
            s += (f" {p['points']} ({p['tried']}) | {p['cpu']:.3f} | {p['res_max']:.1e} | "
                  f"{p['peak_err']:.1e}{'' if p['ok'] else ' (not finished)'} | {r['ratio']:.2f} |")
        lines.append(s)
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", help="run only problems whose name contains this (repeatable)")
    ap.add_argument("--pyharm-xtol", type=float, default=None,
                    help="hybr xtol for pyHarm (default scipy's 1.49e-8; points above the residual "
                         "tolerance are rejected by pyHarm and retried with a smaller step)")
    ap.add_argument("--markdown", help="replace the peers section of this Markdown file with the table")
    ap.add_argument("--repeat", type=int, default=3,
                    help="timed runs of each code per problem, alternating; the least CPU time is reported (default 3)")
    ap.add_argument("--cross-corners", action="store_true",
                    help="wm_casadi with continuation.cross_corners = true (off by default)")
    args = ap.parse_args(argv)
    global PYHARM_XTOL, REPEAT
    PYHARM_XTOL = args.pyharm_xtol
    if args.repeat < 1:
        ap.error(f"--repeat {args.repeat}: must be at least 1")
    REPEAT = args.repeat
    if args.cross_corners:
        CONT_EXTRA["cross_corners"] = True
    have = pyharm_available()
    if not have:
        print("pyHarm not installed (pip install 'wm_casadi[peers]' or pip install pyharm-os): "
              "running wm_casadi only", file=sys.stderr)
    probs = [p for p in PROBLEMS if not args.only or any(o in p.name for o in args.only)]
    rows = []
    t0 = time.time()
    load0 = os.getloadavg()[0]
    with threadpool_limits(1):
        for p in probs:
            r = bench(p, have)
            rows.append(r)
            print(fmt_rows([r], have).splitlines()[-1], flush=True)
    table = fmt_rows(rows, have)
    print()
    print(table)
    if args.markdown:
        import casadi

        ver = ""
        if have:
            from importlib.metadata import version
            ver = f", pyHarm-os {version('pyHarm-os')}"
        head = (f"`python benchmarks/bench_peers.py` on {datetime.date.today()}, {os.cpu_count()} cores "
                f"({platform.machine()}, shared with other jobs), Python {platform.python_version()}, "
                f"casadi {casadi.__version__}, numpy {np.__version__}{ver}; whole script {time.time() - t0:.0f} s; "
                f"1-min load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end. "
                "CPU = process time of the continuation only, BLAS on one thread; see the script's docstring "
                "for the method.")
        path = Path(args.markdown)
        text = path.read_text()
        # only the generated part between the markers is replaced: notes below it stay
        block = f"{BEGIN}\n{head}\n\n{table}\n{END}"
        if BEGIN in text and END in text:
            a, b = text.index(BEGIN), text.index(END) + len(END)
            text = text[:a] + block + text[b:]
        else:
            text = text.rstrip() + f"\n\n{SECTION}\n\n{block}\n"
        path.write_text(text)


if __name__ == "__main__":
    main()
