"""A small evaluator of the LaTeX math that ``wm-casadi eom --format latex`` writes.

Independent of ``wm_casadi.notation`` (it shares no code with the printer): a
tokenizer and a recursive-descent parser of the usual reading of written
mathematics — implicit multiplication, ``\\frac``, ``\\sqrt``, powers, the
elementary functions with or without parentheses (``\\sin\\theta``,
``\\sin^{2}(x)``) — evaluated in floating point against a table of symbol
spellings. The test suite uses it to check that the document's equations are
the model's equations (tests/test_eom.py).
"""
from __future__ import annotations

import math
import re

FUNCS = {r"\sin": math.sin, r"\cos": math.cos, r"\tan": math.tan, r"\exp": math.exp, r"\ln": math.log,
         r"\arcsin": math.asin, r"\arccos": math.acos, r"\arctan": math.atan, r"\sinh": math.sinh,
         r"\cosh": math.cosh, r"\tanh": math.tanh}
SKIP = (r"\,", r"\;", r"\!", r"\quad", r"\qquad", "&")
_NUM = re.compile(r"\d+(\.\d*)?")


class LatexError(ValueError):
    pass


class Evaluator:
    """Evaluate LaTeX expressions given the values of their symbols.

    Parameters
    ----------
    symbols : dict
        LaTeX spelling (e.g. ``r"\\dot{\\theta}"``, ``"d_{k1,x}"``) -> value.
    """

    def __init__(self, symbols: dict):
        self.symbols = dict(symbols)

    def define(self, spelling: str, value: float) -> None:
        self.symbols[spelling.strip()] = float(value)

    # -------------------------------------------------------------- tokens
    def tokens(self, s: str) -> list:
        spell = sorted(self.symbols, key=len, reverse=True)
        out, i = [], 0
        while i < len(s):
            if s[i].isspace():
                i += 1
                continue
            for sk in SKIP:
                if s.startswith(sk, i) and not (sk[1:].isalpha() and s[i + len(sk): i + len(sk) + 1].isalpha()):
                    i += len(sk)
                    break
            else:
                for sp in spell:  # the longest spelling that matches wins (k_d before k)
                    if s.startswith(sp, i):
                        out.append(("sym", sp))
                        i += len(sp)
                        break
                else:
                    m = _NUM.match(s, i)
                    if m:
                        out.append(("num", float(m.group(0))))
                        i = m.end()
                        continue
                    if s.startswith(r"\left", i) or s.startswith(r"\right", i):
                        w = 5 if s.startswith(r"\left", i) else 6
                        out.append(("op", s[i + w]))  # \left( reads as (, \right| as |
                        i += w + 1
                        continue
                    if s[i] == "\\":
                        m = re.match(r"\\[A-Za-z]+", s[i:])
                        if not m:
                            raise LatexError(f"unexpected {s[i:i + 10]!r}")
                        out.append(("cmd", m.group(0)))
                        i += len(m.group(0))
                        continue
                    if s[i] in "+-()[]{}^|=":
                        out.append(("op", s[i]))
                        i += 1
                        continue
                    raise LatexError(f"unknown symbol at {s[i:i + 20]!r}")
        return out

    # -------------------------------------------------------------- parser
    def evaluate(self, s: str) -> float:
        self.t = self.tokens(s)
        self.k = 0
        v = self.expr()
        if self.k != len(self.t):
            raise LatexError(f"trailing input {self.t[self.k:self.k + 5]} in {s!r}")
        return v

    def peek(self):
        return self.t[self.k] if self.k < len(self.t) else (None, None)

    def take(self, kind=None, value=None):
        tok = self.peek()
        if (kind and tok[0] != kind) or (value is not None and tok[1] != value):
            raise LatexError(f"expected {value or kind}, found {tok}")
        self.k += 1
        return tok

    def expr(self) -> float:
        v = self.term()
        while self.peek() in (("op", "+"), ("op", "-")):
            op = self.take()[1]
            r = self.term()
            v = v + r if op == "+" else v - r
        return v

    def term(self) -> float:
        if self.peek() == ("op", "-"):
            self.take()
            return -self.term()
        v = self.power()
        while True:
            tok = self.peek()
            if tok == ("cmd", r"\cdot"):
                self.take()
                v *= self.power()
            elif self.starts_primary(tok):
                v *= self.power()  # juxtaposition is multiplication
            else:
                return v

    def starts_primary(self, tok) -> bool:
        kind, val = tok
        return kind in ("num", "sym") or tok in (("op", "("), ("op", "|")) or (
            kind == "cmd" and (val in FUNCS or val in (r"\frac", r"\sqrt", r"\pi")))

    def group(self) -> float:
        self.take("op", "{")
        v = self.expr()
        self.take("op", "}")
        return v

    def power(self) -> float:
        v = self.primary()
        if self.peek() == ("op", "^"):
            self.take()
            v = v ** self.group()
        return v

    def primary(self) -> float:
        kind, val = self.take()
        if kind == "num":
            return val
        if kind == "sym":
            return self.symbols[val]
        if (kind, val) == ("op", "("):
            v = self.expr()
            self.take("op", ")")
            return v
        if (kind, val) == ("op", "|"):
            v = self.expr()
            self.take("op", "|")
            return abs(v)
        if val == r"\pi":
            return math.pi
        if val == r"\frac":
            num = self.group()
            return num / self.group()
        if val == r"\sqrt":
            return math.sqrt(self.group())
        if val in FUNCS:
            p = 1.0
            if self.peek() == ("op", "^"):  # \sin^{2}(x)
                self.take()
                p = self.group()
            if self.peek() == ("op", "("):
                self.take()
                a = self.expr()
                self.take("op", ")")
            else:
                a = self.primary()  # \sin\theta: the argument is one symbol
            return FUNCS[val](a) ** p
        raise LatexError(f"unexpected token {(kind, val)}")


def align_rows(tex: str) -> list:
    """``(lhs, rhs)`` of every row of every ``align*`` environment (continuation lines joined)."""
    rows = []
    for block in re.findall(r"\\begin\{align\*\}(.*?)\\end\{align\*\}", tex, flags=re.S):
        for raw in block.split(r"\\"):
            raw = raw.strip()
            if not raw:
                continue
            if raw.startswith("&"):  # "&\quad + ..." continues the row above
                lhs, rhs = rows[-1]
                rows[-1] = (lhs, rhs + " " + raw.lstrip("&"))
                continue
            lhs, rhs = raw.split("&=")
            rows.append((lhs.strip(), rhs.strip()))
    return rows
