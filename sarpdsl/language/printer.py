"""AST -> canonical `.sarp` text, such that ``parse(print_spec(ast)) == ast``.

The canonical form: one statement per line (certify clauses and repair options indented
on their own lines), ASCII operators (``<=`` for ``≤``, ``Δ`` for ``delta``), ``|e|`` for
``abs(e)``, the fewest parentheses that keep the tree, numbers as Python's shortest
round-tripping ``repr`` (integers without ``.0``). Comments are not kept.
"""

from __future__ import annotations

import math

from sarpdsl.language import ast as A

__all__ = ["print_spec", "print_stmt", "print_expr", "print_formula", "fmt_number"]

_PREC_SUM, _PREC_PROD, _PREC_UNARY, _PREC_ATOM = 1, 2, 3, 4


def fmt_number(v: float) -> str:
    """Shortest text that parses back to exactly ``v`` (``v`` finite; sign printed by callers)."""
    if not math.isfinite(v):
        raise ValueError(f"cannot print non-finite number {v!r}")
    if float(v).is_integer() and abs(v) < 1e16:
        return str(int(v))
    return repr(float(v))


def _signed(v: float) -> str:
    return ("-" if math.copysign(1.0, v) < 0 else "") + fmt_number(abs(v))


def _iexpr(e: A.IExpr, prec: int = 0) -> str:
    if isinstance(e, A.IInt):
        return str(e.value)
    if isinstance(e, A.IName):
        return e.name
    assert isinstance(e, A.IBin)
    text = f"{_iexpr(e.left, 1)}{e.op}{_iexpr(e.right, 2)}"  # compact, as in `ankle@(t+1)`
    return f"({text})" if prec >= 2 else text


def _tindex(e: A.IExpr) -> str:
    return _iexpr(e) if isinstance(e, A.IInt | A.IName) else f"({_iexpr(e)})"


def _selector(s: A.Selector) -> str:
    body = _iexpr(s.lo) + ("" if s.hi is None else ".." + _iexpr(s.hi))
    return f"{s.axis}={body}" if s.axis is not None else body


def _ref(r: A.Ref) -> str:
    out = r.name
    if r.selectors:
        out += "[" + ", ".join(_selector(s) for s in r.selectors) + "]"
    if r.time is not None:
        out += "@" + _tindex(r.time)
    return out


def print_expr(e: A.Expr, prec: int = 0) -> str:
    """An expression, parenthesized as needed inside a context of precedence ``prec``."""
    if isinstance(e, A.Num):
        text = fmt_number(e.value) + (f" {e.unit}" if e.unit else "")
        return text
    if isinstance(e, A.Ref):
        return _ref(e)
    if isinstance(e, A.AbsE):
        return f"|{print_expr(e.arg)}|"
    if isinstance(e, A.ReduceE):
        return f"{e.op}({print_expr(e.arg)})"
    if isinstance(e, A.DeltaE):
        return "Δ" + _ref(e.arg)
    if isinstance(e, A.Neg):
        text = "-" + print_expr(e.arg, _PREC_UNARY)
        return f"({text})" if prec > _PREC_UNARY else text
    assert isinstance(e, A.BinOp)
    mine = _PREC_SUM if e.op in "+-" else _PREC_PROD
    text = f"{print_expr(e.left, mine)} {e.op} {print_expr(e.right, mine + 1)}"
    return f"({text})" if prec > mine else text


def _num_q(n: A.Num) -> str:
    return fmt_number(n.value) + (f" {n.unit}" if n.unit else "")


def print_formula(f: A.Formula) -> str:
    if isinstance(f, A.Forall):
        return f"forall {f.var} in {_iexpr(f.lo)}..{_iexpr(f.hi)}: {print_formula(f.body)}"
    if isinstance(f, A.Conj):
        return " and ".join(print_formula(p) for p in f.parts)
    assert isinstance(f, A.Comparison)
    parts = [print_expr(f.operands[0])]
    for op, e in zip(f.ops, f.operands[1:]):
        parts += [op, print_expr(e)]
    if f.margin is not None:
        parts += ["margin", _num_q(f.margin)]
    if f.tolerance is not None:
        parts += ["tolerance", _num_q(f.tolerance)]
    return " ".join(parts)


def print_stmt(s: A.Stmt) -> str:
    if isinstance(s, A.ConstDecl):
        return f"const {s.name} = {print_expr(s.value)}"
    if isinstance(s, A.TensorDeclS):
        axes = ", ".join((f"{a.name}={a.size}" if a.name is not None else str(a.size)) for a in s.axes)
        return f"{s.role} {s.name}" + (f"[{axes}]" if s.axes else "") + (f" {s.unit}" if s.unit else "")
    if isinstance(s, A.SignalDecl):
        head = ", ".join((f"{h.name}=" if h.name else "") + f"{_iexpr(h.lo)}..{_iexpr(h.hi)}" for h in s.head)
        return f"signal {s.name}" + (f"[{head}]" if s.head else "") + f" := {_ref(s.source)}" + (f" {s.unit}" if s.unit else "")
    if isinstance(s, A.PredictorDecl):
        return "predictor input = [" + ", ".join(_ref(r) for r in s.items) + "]"
    if isinstance(s, A.StrictMarginDecl):
        return f"strict_margin = {fmt_number(s.value)}"
    if isinstance(s, A.ConstraintDecl):
        head = s.kind + (f" {s.name}" if s.name else "") + ": "
        tail = f" weight {fmt_number(s.weight)}" if s.weight is not None else ""
        return head + print_formula(s.formula) + tail
    if isinstance(s, A.CertifyDecl):
        lines = [f"certify {s.name}:"]
        for c in s.clauses:
            if isinstance(c, A.OverClause):
                unit = f" {c.unit}" if c.unit else ""
                lines.append(f"    over {_ref(c.target)} in [{_signed(c.lo)}, {_signed(c.hi)}]{unit}")
            else:
                items = []
                for it in c.items:
                    t = (_ref(it.target) + " ") if it.target is not None else ""
                    items.append(t + _signed(it.value) + (f" {it.unit}" if it.unit else ""))
                lines.append("    around samples eps " + ", ".join(items))
        ens = ", ".join(e if isinstance(e, str) else print_formula(e) for e in s.ensure)
        lines.append(f"    ensure {ens}")
        return "\n".join(lines)
    if isinstance(s, A.RepairBlock):
        if not s.options:
            return "repair {}"
        body = "\n".join(
            f"    {o.name}" + (f" {o.target}" if o.target else "") + f" = {_signed(o.value)}" + (f" {o.unit}" if o.unit else "")
            for o in s.options
        )
        return "repair {\n" + body + "\n}"
    raise TypeError(f"cannot print {type(s).__name__}")  # pragma: no cover - internal


def print_spec(spec: A.Spec) -> str:
    """The canonical text of a whole spec (ends with a newline)."""
    return "".join(print_stmt(s) + "\n" for s in spec.statements)
