"""Mathematical notation of CasADi SX expressions: infix text and LaTeX.

CasADi prints an SX expression in its own syntax (``sq(x)``, ``@1=...``
temporaries, one pair of parentheses per operation). For the ``eom`` output a
reader wants what they would write by hand, so this module walks the
expression graph (``x.op()``, ``x.dep(i)`` with CasADi's ``OP_*`` codes) and
prints it with

* infix operators and only the parentheses operator precedence requires
  (sums and products flattened, ``a + (-b)`` as ``a - b``, repeated factors
  as powers: ``x*sq(x)`` is ``x³``);
* constants as short decimals, and multiples of pi with small denominators
  (``0.017453...``) as ``pi/180``;
* in LaTeX, symbols as the thesis writes them: ``theta`` -> ``\\theta``,
  ``theta1_dot`` -> ``\\dot{\\theta}_1``, ``muN`` -> ``\\mu N``, ``kd`` ->
  ``k_d``, ``Omega`` -> ``\\Omega``, ``d_k1_x`` -> ``d_{k1,x}``.

Shared subexpressions are printed where they are used (no temporaries); the
callers name the quantities worth naming themselves (see
``wm_casadi.models.drum2d.Stage``).

Functions
---------
to_text(expr)
    One-line infix text (``*`` for products, ``x²`` for squares).
to_latex(expr)
    LaTeX math (no surrounding ``$``).
latex_terms(expr)
    The top-level terms of a sum as LaTeX, each with its sign, for breaking
    long equations over lines.
latex_symbol(name)
    LaTeX spelling of a CasADi symbol name.
"""
from __future__ import annotations

import math
import re
from fractions import Fraction

import casadi as ca

# precedence levels: a child is parenthesised when its level is below what the parent needs
SUM, NEG, PROD, POW, ATOM = 1, 2, 3, 4, 5

GREEK = {"alpha", "beta", "gamma", "delta", "epsilon", "zeta", "eta", "theta", "iota", "kappa",
         "lambda", "mu", "nu", "xi", "pi", "rho", "sigma", "tau", "upsilon", "phi", "chi", "psi",
         "omega", "Gamma", "Delta", "Theta", "Lambda", "Xi", "Pi", "Sigma", "Phi", "Psi", "Omega"}
#: the upright forms the thesis uses
_GREEK_VARIANT = {"phi": r"\varphi", "epsilon": r"\varepsilon"}

#: names whose thesis spelling the generic rule below would not produce
SPECIAL = {
    "muN": r"\mu N",
    "kd": "k_d",
    "kg1": "k_{g1}", "kg2": "k_{g2}", "kg3": "k_{g3}",
    "Lr": "L_r", "Lg": "L_g",
    "M_t": "M_t",
    "pi": r"\pi",
}

_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")

_UNARY = {  # op -> (text name, LaTeX name)
    ca.OP_SIN: ("sin", r"\sin"), ca.OP_COS: ("cos", r"\cos"), ca.OP_TAN: ("tan", r"\tan"),
    ca.OP_ASIN: ("asin", r"\arcsin"), ca.OP_ACOS: ("acos", r"\arccos"), ca.OP_ATAN: ("atan", r"\arctan"),
    ca.OP_SINH: ("sinh", r"\sinh"), ca.OP_COSH: ("cosh", r"\cosh"), ca.OP_TANH: ("tanh", r"\tanh"),
    ca.OP_EXP: ("exp", r"\exp"), ca.OP_LOG: ("log", r"\ln"),
    ca.OP_SIGN: ("sign", r"\operatorname{sign}"), ca.OP_FLOOR: ("floor", r"\operatorname{floor}"),
    ca.OP_CEIL: ("ceil", r"\operatorname{ceil}"), ca.OP_ERF: ("erf", r"\operatorname{erf}"),
}
_BINARY_FN = {ca.OP_ATAN2: ("atan2", r"\operatorname{atan2}"), ca.OP_FMIN: ("min", r"\min"),
              ca.OP_FMAX: ("max", r"\max"), ca.OP_HYPOT: ("hypot", r"\operatorname{hypot}")}


# ------------------------------------------------------------------ names
def latex_symbol(name: str) -> str:
    """LaTeX spelling of a symbol name.

    ``a_b_c`` is ``a`` with the subscript ``b,c``; trailing digits of the base
    become a subscript (``m1`` -> ``m_1``, ``theta1`` -> ``\\theta_1``); a
    ``_dot``/``_ddot`` suffix or a ``dot`` ending of the base (``sdot_d3``) is
    a time-derivative accent; Greek names become Greek letters.

    Parameters
    ----------
    name : str
        CasADi symbol name.

    Returns
    -------
    str
        LaTeX math (no ``$``).
    """
    if name in SPECIAL:
        return SPECIAL[name]
    accent = ""
    for suf, acc in (("_ddot", r"\ddot"), ("_dot", r"\dot")):
        if name.endswith(suf) and len(name) > len(suf):
            name, accent = name[: -len(suf)], acc
            break
    parts = name.split("_")
    base, subs = parts[0], [p for p in parts[1:] if p]
    if not accent:
        for end, acc in (("ddot", r"\ddot"), ("dot", r"\dot")):
            if base.endswith(end) and len(base) > len(end):
                base, accent = base[: -len(end)], acc
                break
    m = re.fullmatch(r"([A-Za-z]+?)(\d+)", base)
    if m and (m.group(1) in GREEK or len(m.group(1)) == 1):
        base, subs = m.group(1), [m.group(2)] + subs
    if base in GREEK:
        core = _GREEK_VARIANT.get(base, "\\" + base)
    elif len(base) == 1:
        core = base
    else:
        core = r"\mathrm{" + base + "}"
    if accent:
        core = f"{accent}{{{core}}}"
    if subs:
        sub = ",".join(latex_symbol(s) if s in GREEK else s for s in subs)
        core += f"_{sub}" if len(sub) == 1 else f"_{{{sub}}}"
    return core


# -------------------------------------------------------------- constants
def _pi_fraction(v: float) -> Fraction | None:
    """v / pi as a fraction with a small denominator, if v is such a multiple of pi (to 1 ulp)."""
    if v == 0.0 or not math.isfinite(v):
        return None
    fr = Fraction(v / math.pi).limit_denominator(360)
    if fr.numerator == 0 or abs(fr.numerator) > 720:
        return None
    if abs(fr.numerator * math.pi / fr.denominator - v) <= 4e-16 * abs(v):
        return fr
    return None


def _number_text(v: float) -> str:
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


# ---------------------------------------------------------------- printer
class _Printer:
    """Precedence-aware printer of one style ("text" or "latex")."""

    def __init__(self, style: str, names=None):
        if style not in ("text", "latex"):
            raise ValueError(f"unknown notation style {style!r}")
        self.latex = style == "latex"
        self.names = dict(names or {})

    # leaves -----------------------------------------------------------
    def symbol(self, x) -> str:
        n = x.name()
        if n in self.names:
            return self.names[n]
        return latex_symbol(n) if self.latex else n

    def constant(self, v: float):
        """(string, level) of a non-negative constant; negative ones are handled by the callers."""
        fr = _pi_fraction(v) if v != int(v) else None
        if fr is not None:
            num, den = abs(fr.numerator), fr.denominator
            if self.latex:
                top = r"\pi" if num == 1 else f"{num}\\pi"
                s = top if den == 1 else rf"\frac{{{top}}}{{{den}}}"
                return ("-" + s, NEG) if v < 0 else (s, ATOM if den > 1 or num == 1 else PROD)
            top = "pi" if num == 1 else f"{num}*pi"
            s = top if den == 1 else f"{top}/{den}"
            return ("-" + s, NEG) if v < 0 else (s, ATOM if (den == 1 and num == 1) else PROD)
        s = _number_text(v)
        if self.latex and "e" in s:
            mant, ex = s.split("e")
            s = rf"{mant} \cdot 10^{{{int(ex)}}}"
            return s, PROD
        return s, (NEG if v < 0 else ATOM)

    # helpers ------------------------------------------------------------
    def paren(self, s: str) -> str:
        if self.latex:
            # big delimiters only where the content is tall
            return rf"\left({s}\right)" if (r"\frac" in s or r"\sqrt" in s) else f"({s})"
        return f"({s})"

    def at_least(self, x, level) -> str:
        s, lv = self.expr(x)
        return s if lv >= level else self.paren(s)

    @staticmethod
    def _const(x):
        return float(ca.evalf(x)) if x.is_constant() else None

    # sums -------------------------------------------------------------
    def _terms(self, x, sign, out):
        op = x.op() if not (x.is_symbolic() or x.is_constant()) else None
        if op == ca.OP_ADD:
            self._terms(x.dep(0), sign, out)
            self._terms(x.dep(1), sign, out)
        elif op == ca.OP_SUB:
            self._terms(x.dep(0), sign, out)
            self._terms(x.dep(1), -sign, out)
        elif op == ca.OP_NEG:
            self._terms(x.dep(0), -sign, out)
        else:
            out.append((sign, x))

    def signed_terms(self, x):
        """[(sign, string)] of the top-level terms of x, each printed without its sign."""
        raw = []
        self._terms(x, 1, raw)
        out = []
        for sign, t in raw:
            s, neg = self.product(t)
            out.append((-sign if neg else sign, s))
        return out

    def sum(self, x):
        terms = self.signed_terms(x)
        return self.join_terms(terms), (SUM if len(terms) > 1 else (NEG if terms[0][0] < 0 else PROD))

    @staticmethod
    def join_terms(terms) -> str:
        s = ""
        for i, (sign, t) in enumerate(terms):
            if i == 0:
                s = ("-" if sign < 0 else "") + t
            else:
                s += (" - " if sign < 0 else " + ") + t
        return s

    # products ---------------------------------------------------------
    def _factors(self, x, out):
        """Flatten a product into [(base, exponent)], constants as (value, None); returns the sign."""
        sign = 1
        if x.is_constant():
            v = self._const(x)
            out.append((abs(v), None))
            return -1 if v < 0 else 1
        op = None if x.is_symbolic() else x.op()
        if op == ca.OP_MUL:
            return self._factors(x.dep(0), out) * self._factors(x.dep(1), out)
        if op == ca.OP_TWICE:
            out.append((2.0, None))
            return self._factors(x.dep(0), out)
        if op == ca.OP_NEG:
            return -self._factors(x.dep(0), out)
        if op == ca.OP_SQ:
            out.append((x.dep(0), 2))
        elif op == ca.OP_CONSTPOW and x.dep(1).is_constant():
            out.append((x.dep(0), self._const(x.dep(1))))
        else:
            out.append((x, 1))
        return sign

    def product(self, x):
        """(string, negative) of x printed as a product without its overall sign."""
        raw = []
        sign = self._factors(x, raw)
        const = 1.0
        merged = []  # [base, exponent]
        for b, e in raw:
            if e is None:
                const *= b
                continue
            for m in merged:
                if ca.is_equal(m[0], b, 20):
                    m[1] += e
                    break
            else:
                merged.append([b, e])
        if not merged:
            s, lv = self.constant(const)
            return s, sign < 0
        parts = []
        if const != 1.0:
            parts.append(self.constant(const)[0])
        # as written by hand: symbols first, then parenthesised sums, functions last (so a
        # function's unbracketed argument, \sin\theta, is never followed by a plain symbol)
        merged.sort(key=lambda be: self._factor_rank(be[0]))
        for b, e in merged:
            parts.append(self.power(b, e) if e != 1 else self.factor(b))
        if self.latex:
            s = parts[0]
            for p in parts[1:]:
                # a digit after a digit would read as one number
                s += (r" \cdot " if p[:1].isdigit() else r"\," if s[-1:].isalnum() or s[-1:] == "}" else " ") + p
            return s, sign < 0
        return "*".join(parts), sign < 0

    @staticmethod
    def _factor_rank(x) -> int:
        if x.is_symbolic() or x.is_constant():
            return 0
        op = x.op()
        if op in _UNARY or op in _BINARY_FN or op in (ca.OP_SQRT, ca.OP_FABS):
            return 2
        return 1

    def factor(self, x) -> str:
        """A factor of a product (sums and negations parenthesised)."""
        s, lv = self.expr(x)
        if lv < PROD:
            return self.paren(s)
        return s

    def power(self, b, e) -> str:
        en = _number_text(e)
        if not b.is_symbolic() and not b.is_constant() and b.op() in _UNARY and e == int(e) and e > 0:
            # sin²(x): the exponent goes on the function name
            name = _UNARY[b.op()][1 if self.latex else 0]
            arg = self.fn_arg(b.dep(0))
            return (f"{name}^{{{en}}}{arg}" if self.latex else f"{name}{en.translate(_SUPERSCRIPT)}{arg}")
        base = self.at_least(b, ATOM)
        if self.latex:
            return f"{base}^{{{en}}}"
        if e == int(e):
            return base + en.translate(_SUPERSCRIPT)
        return f"{base}^{self.paren(en) if e < 0 else en}"

    def fn_arg(self, x) -> str:
        s, lv = self.expr(x)
        if self.latex and x.is_symbolic():
            return s if s.startswith("\\") else " " + s  # \sin\theta, \sin x
        return self.paren(s)

    # general ------------------------------------------------------------
    def expr(self, x):
        """(string, precedence level) of x."""
        if x.is_symbolic():
            return self.symbol(x), ATOM
        if x.is_constant():
            v = self._const(x)
            if v < 0:
                s, _ = self.constant(-v)
                return "-" + s, NEG
            return self.constant(v)
        op = x.op()
        if op in (ca.OP_ADD, ca.OP_SUB, ca.OP_NEG):
            return self.sum(x)
        if op in (ca.OP_MUL, ca.OP_TWICE, ca.OP_SQ, ca.OP_CONSTPOW):
            s, neg = self.product(x)
            if neg:
                return "-" + s, NEG
            lone = not (op in (ca.OP_MUL, ca.OP_TWICE))
            return s, (POW if lone else PROD)
        if op == ca.OP_DIV:
            return self.division(x.dep(0), x.dep(1))
        if op == ca.OP_INV:
            return self.division(ca.SX(1), x.dep(0))
        if op == ca.OP_POW:
            base = self.at_least(x.dep(0), ATOM)
            ex, _ = self.expr(x.dep(1))
            return (f"{base}^{{{ex}}}" if self.latex else f"{base}^{self.paren(ex)}"), POW
        if op == ca.OP_SQRT:
            s, _ = self.expr(x.dep(0))
            return (rf"\sqrt{{{s}}}" if self.latex else f"sqrt({s})"), ATOM
        if op == ca.OP_FABS:
            s, _ = self.expr(x.dep(0))
            return (rf"\left|{s}\right|" if self.latex else f"|{s}|"), ATOM
        if op in _UNARY:
            name = _UNARY[op][1 if self.latex else 0]
            return name + self.fn_arg(x.dep(0)), (PROD if self.latex else ATOM)
        if op in _BINARY_FN:
            name = _BINARY_FN[op][1 if self.latex else 0]
            a, _ = self.expr(x.dep(0))
            b, _ = self.expr(x.dep(1))
            return f"{name}{self.paren(a + ', ' + b)}", ATOM
        raise NotImplementedError(f"no notation for CasADi operation {op} in {x}")

    def division(self, num, den):
        neg = False
        if not num.is_symbolic() and not num.is_constant() and num.op() == ca.OP_NEG:
            num, neg = num.dep(0), True
        if self.latex:
            n, _ = self.expr(num)
            d, _ = self.expr(den)
            s = rf"\frac{{{n}}}{{{d}}}"
            return ("-" + s, NEG) if neg else (s, ATOM)
        n, lv = self.expr(num)
        if lv < PROD:
            n = self.paren(n)
        elif lv == NEG:  # "-a/b" reads right; keep the sign outside
            n, neg = n[1:], not neg
        d = self.at_least(den, POW)
        s = f"{n}/{d}"
        return ("-" + s, NEG) if neg else (s, PROD)


def to_text(expr, names=None) -> str:
    """Infix text of a scalar SX expression (``*``, ``/``, ``x²``, ``sqrt(...)``).

    Parameters
    ----------
    expr : ca.SX or float
        Scalar expression.
    names : dict, optional
        Symbol name -> printed name overrides.
    """
    return _Printer("text", names).expr(ca.SX(expr))[0]


def to_latex(expr, names=None) -> str:
    """LaTeX math of a scalar SX expression (no surrounding ``$``)."""
    return _Printer("latex", names).expr(ca.SX(expr))[0]


def latex_terms(expr, names=None) -> list:
    """Top-level terms of a scalar SX sum as ``[(sign, latex)]`` (sign +1 or -1)."""
    return _Printer("latex", names).signed_terms(ca.SX(expr))


def join_terms(terms) -> str:
    """Join ``[(sign, string)]`` into ``a + b - c``."""
    return _Printer.join_terms(terms)
