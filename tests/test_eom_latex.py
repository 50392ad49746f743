"""eom in mathematical notation: LaTeX parsed back equals the residual; compiles; markdown; PNG; CLI."""
from __future__ import annotations

import math
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from latex_eval import Evaluator, LatexError, align_rows
from wm_casadi import notation
from wm_casadi.cli import main
from wm_casadi.eom import eom_report, format_eom, format_latex
from wm_casadi.models import build_model

CASES = [("2d", {}, {"gravity": True, "damper": "both"}),
         ("3d-linear", {"kg2": 300.0}, {"gravity": False, "damper": "both"}),
         ("2d", {"theta_k": 38.0, "theta_c": 52.0}, {"gravity": False, "damper": "jenkins"}),
         ("2d-linear", {}, {"gravity": True, "damper": "both"}),
         ("3d", {}, {"gravity": True, "damper": "both"}),
         ("3d", {"kg1": 500.0, "kg3": 800.0, "e1": 0.05}, {"gravity": False, "damper": "jenkins"})]


def _random_inputs(m, seed):
    """Random state (q, q', q'', tau), speed, the model's parameters and Jenkins forces."""
    rng = np.random.default_rng(seed)
    ins = m.sample_inputs()
    vals = [rng.uniform(-0.4, 0.4, size=x.shape) for x in ins]
    vals[3] = rng.uniform(0.0, 2 * math.pi, size=(1, 1))
    vals[4] = rng.uniform(10.0, 150.0, size=(1, 1))
    vals[5] = m.param_values
    vals[6] = rng.uniform(-100.0, 100.0, size=ins[6].shape)
    return ins, vals


def _evaluate_document(tex, ins, vals):
    """Residual "forces - inertia" per DOF from the document's align* rows.

    A row whose left side is a new symbol defines it (definitions come in order);
    a row whose left side is an expression is an equation of motion.
    """
    env = {}
    for x, v in zip(ins, vals):
        xv, vv = ca.vec(x), np.asarray(v, float).ravel()
        for i in range(xv.numel()):
            env[notation.latex_symbol(xv[i].name())] = float(vv[i])
    ev = Evaluator(env)
    out = []
    for lhs, rhs in align_rows(tex):
        try:
            is_equation = len(ev.tokens(lhs)) > 1
        except LatexError:  # not yet a known symbol: a definition
            is_equation = False
        if is_equation:
            out.append(ev.evaluate(rhs) - ev.evaluate(lhs))
        else:
            ev.define(lhs, ev.evaluate(rhs))
    return np.array(out)


@pytest.mark.parametrize("kind,params,opts", CASES)
def test_latex_parsed_back_equals_the_residual(kind, params, opts):
    d, m = build_model(kind, params, opts)
    tex = format_latex(eom_report(m, d))
    f = ca.Function("r", m.sample_inputs(), [m.residual])
    for seed in range(3):
        ins, vals = _random_inputs(m, seed)
        got = _evaluate_document(tex, ins, vals)
        ref = np.array(f(*vals)).ravel()
        assert got.shape == ref.shape
        # 1e-12 relative to the size of the residual (a few hundred N): round-off only
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(ref))))


def test_latex_uses_thesis_symbols_and_no_redundant_parentheses():
    d, m = build_model("2d", {}, {"gravity": True, "damper": "both"})
    tex = format_latex(eom_report(m, d))
    for s in (r"\mu N", "k_d", r"\Omega", r"\dot{\theta}", r"\ddot{x}", r"\varphi_{k1}", r"\frac{\pi}{180}",
              r"J\,\ddot{\theta} &= M_{k1} + M_{k2} + M_{d3} + M_{d4}",
              r"T &= \frac{M_t\,g}{2\,\sin\varphi_{k1}}", r"l_{k1} &= \sqrt{d_{k1,x}^{2} + d_{k1,y}^{2}}"):
        assert s in tex
    assert "((" not in tex and "sq(" not in tex and "@" not in tex


@pytest.mark.parametrize("kind", ["3d", "3d-linear", "oscillator"])
def test_text_format_is_infix_without_temporaries(kind):
    d, m = build_model(kind, {}, {})
    text = format_eom(eom_report(m, d))
    assert "@" not in text and "sq(" not in text and "(((" not in text
    assert "equations of motion" in text and ("²" in text or "³" in text)


def test_notation_precedence():
    x, y, z = ca.SX.sym("x"), ca.SX.sym("y"), ca.SX.sym("z")
    assert notation.to_text((x + y) * z) == "z*(x + y)"  # symbols, then sums, then functions
    assert notation.to_latex(ca.sin(x) * y) == r"y\,\sin x"
    assert notation.to_text(x - (y - z)) == "x - y + z"
    assert notation.to_text(x / (y * z)) == "x/(y*z)"
    assert notation.to_text(x * x ** 2) == "x³"
    assert notation.to_text(-(x * y)) == "-x*y"
    assert notation.to_text(x * (-y)) == "-x*y"
    assert notation.to_text(ca.sin(x) ** 2) == "sin²(x)"
    assert notation.to_latex(ca.sin(x) ** 2 + ca.cos(x + y)) == r"\sin^{2} x + \cos(x + y)"
    assert notation.to_latex(x / (y + 1)) == r"\frac{x}{y + 1}"
    assert notation.to_text(math.pi / 180 * x) == "pi/180*x"
    assert notation.latex_symbol("theta1_ddot") == r"\ddot{\theta}_1"
    assert notation.latex_symbol("sdot_d3") == r"\dot{s}_{d3}"
    assert notation.latex_symbol("muN") == r"\mu N"
    assert notation.latex_symbol("d_k1_x") == "d_{k1,x}"


@pytest.mark.skipif(shutil.which("pdflatex") is None,
                    reason="pdflatex is not installed (apt-get install texlive-latex-base to run this check)")
@pytest.mark.parametrize("config", ["configs/2d_friction.toml", "configs/3d_friction.toml"])
def test_latex_compiles_with_pdflatex(config, tmp_path):
    assert main(["eom", config, "--format", "latex", "--out", str(tmp_path)]) == 0
    tex = tmp_path / "eom.tex"
    assert tex.exists() and (tmp_path / "eom.png").stat().st_size > 5000
    r = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", tex.name],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:]
    assert (tmp_path / "eom.pdf").stat().st_size > 10000
    assert "Overfull" not in r.stdout  # no equation runs off the page


def test_markdown_and_cli(tmp_path, capsys):
    assert main(["eom", "configs/2d_friction.toml", "--format", "markdown", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "eom.md").read_text()
    assert "![equations of motion](eom.png)" in md and (tmp_path / "eom.png").exists()
    assert "$$\n\\begin{aligned}" in md and "| $\\mu N$ | `muN` | 100 | N |" in md
    # the same equations as the LaTeX document
    d, m = build_model("2d", {}, {"gravity": True, "damper": "jenkins"})
    rows_md = align_rows(md.replace("{aligned}", "{align*}"))
    rows_tex = align_rows(format_latex(eom_report(m, d)))
    assert rows_md == rows_tex
    assert "eom.md" in capsys.readouterr().out
