"""Text -> typed AST. The only module that imports lark.

``parse(text, path)`` runs Lark's LALR(1) parser (contextual lexer, positions on) over
``grammar/sarp.lark`` and turns the tree into `sarpdsl.language.ast` nodes. Every failure is a
`SpecSyntaxError` naming the position and what was expected, in words.
"""

from __future__ import annotations

import functools
import re
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import lark
from lark import Lark, Token, Tree
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken

from sarpdsl.errors import SpecError, SpecSyntaxError
from sarpdsl.ir.span import Span
from sarpdsl.language import ast as A
from sarpdsl.language.diagnostics import did_you_mean, source_line, spec_error

__all__ = ["parse", "grammar_path", "grammar_text", "MAX_NESTING", "UNITS", "KEYWORDS", "WEIGHT_HINT"]

MAX_NESTING = 64  # brackets/parentheses/bars deeper than this are rejected before parsing
_MAX_NUMBER_CHARS = 100

UNITS = ("m/s^2", "m/s", "rad/s", "deg/s", "kPa", "Pa", "Nm", "N", "deg", "rad", "ms", "s", "cm", "mm", "m", "%")
KEYWORDS = (
    "const", "state", "action", "feature", "signal", "predictor", "input", "strict_margin", "constraint",
    "monitor", "weight", "forall", "in", "and", "margin", "tolerance", "certify", "over", "around", "samples",
    "eps", "ensure", "repair", "abs", "min", "max", "sum", "delta",
)  # fmt: skip
WEIGHT_HINT = (
    "a weight is a number > 0 (default 1), e.g. `weight 2`; to measure a constraint without repairing it, make it a `monitor`"
)


def grammar_path() -> Path | Any:
    """Where the grammar is read from: the copy packaged in the wheel if present, else the repo's."""
    packaged = resources.files("sarpdsl") / "_grammar" / "sarp.lark"
    if packaged.is_file():
        return packaged
    return Path(__file__).resolve().parents[2] / "grammar" / "sarp.lark"


def grammar_text() -> str:
    return grammar_path().read_text(encoding="utf-8")  # type: ignore[no-any-return]


@functools.lru_cache(maxsize=1)
def _lark() -> Lark:
    return Lark(grammar_text(), parser="lalr", lexer="contextual", propagate_positions=True, maybe_placeholders=False)


# ---- words for error messages ------------------------------------------------------------

_WORDS = {
    "NUMBER": "a number",
    "NAME": "a name",
    "UNIT": "a unit such as `m/s` or `kPa`",
    "COMP": "a comparison (`<`, `<=`, `>`, `>=`, `==`)",
    "_NL": "a line break",
    "$END": "the end of the file",
    "PLUS": "`+`",
    "MINUS": "`-`",
    "STAR": "`*`",
    "SLASH": "`/`",
    "LSQB": "`[`",
    "RSQB": "`]`",
    "LPAR": "`(`",
    "RPAR": "`)`",
    "LBRACE": "`{`",
    "RBRACE": "`}`",
    "COMMA": "`,`",
    "COLON": "`:`",
    "EQUAL": "`=`",
    "VBAR": "`|`",
    "AT": "`@`",
}


def _token_words(name: str, lk: Lark) -> str:
    if name in _WORDS:
        return _WORDS[name]
    try:
        term = lk.get_terminal(name)
    except KeyError:
        return name
    pat = term.pattern
    if isinstance(pat, lark.lexer.PatternStr):
        return f"`{pat.value}`"
    return name.lower()


def _expected_words(expected: set[str] | frozenset[str] | list[str], lk: Lark) -> str:
    words = sorted({_token_words(e, lk) for e in expected}, key=lambda w: (w.startswith("`"), w))
    if not words:
        return ""
    if len(words) > 12:
        words = [*words[:12], "..."]
    if len(words) == 1:
        return words[0]
    return ", ".join(words[:-1]) + " or " + words[-1]


def _describe_token(tok: Token) -> str:
    if tok.type == "$END":
        return "end of file"
    if tok.type == "_NL":
        return "end of line"
    text = str(tok)
    if len(text) > 30:
        text = text[:27] + "..."
    if tok.type == "NUMBER":
        return f"number `{text}`"
    if tok.type == "UNIT":
        return f"unit `{text}`"
    if tok.type == "NAME":
        return f"name `{text}`"
    return f"`{text}`"


# Labelled malformed examples (lark's match_examples): the parser state at the error picks the hint.
# Each example is tried alone and after one and two statements, because the parser state that
# lark compares includes the stack depth (the statement loop's stack settles after two statements).
_EXAMPLES: dict[str, tuple[str, ...]] = {
    "write `constraint NAME: formula` (the colon is required)": (
        "constraint c v <= 1",
        "monitor m v <= 1",
    ),
    "write `certify NAME:` followed by `over ...` or `around samples ...` and `ensure ...`": (
        "certify d over x in [0, 1] ensure c",
    ),
    "signals are declared with `:=`, e.g. `signal v := act[1] m/s`": ("signal v = a[1]",),
    "constants are declared with `=`, e.g. `const q = 5`": ("const q := 5",),
    "a constraint compares two expressions, e.g. `v <= 0.9 m/s`": (
        "constraint c: v\n",
        "constraint c: v",
        "constraint c: v and w <= 1",
        "constraint c: v weight 2",
        "monitor c: v\n",
    ),
    "ranges are written `lo..hi` (1-based, inclusive), e.g. `scan[1..10]`": (
        "constraint c: v[1:2] <= 1",
        "signal s := x[1:2]",
        "signal s[1:2] := x",
    ),
    "write the box as `[lo, hi]`, e.g. `over scan in [0.12, 3.5] m`": (
        "certify d: over x in 0..1 ensure c",
        "certify d: over x in (0, 1) ensure c",
        "certify d: over x in [0..1] ensure c",
    ),
    "a certify domain ends with `ensure NAME, ...` (constraint names or formulas)": (
        "certify d: over x in [0, 1]\n",
        "certify d: over x in [0, 1]",
        "certify d: around samples eps 0.1\n",
        "certify d: around samples eps 0.1",
    ),
    "declare axes in brackets, e.g. `state obs[t=10, ch=8]`": ("state x(4)", "action a 4"),
    "list the predictor's inputs in brackets, e.g. `predictor input = [obs, act]`": ("predictor input = obs, act",),
    "write `forall t in a..b:` (a range and a colon)": (
        "constraint c: forall t in 1..3 x@t <= 1",
        "constraint c: forall t in 3: x@t <= 1",
        "constraint c: forall t 1..3: x@t <= 1",
    ),
    "compare with `==` (and a tolerance), `<=` or `>=`; `=` only assigns": ("constraint c: v = 1",),
    "`and` joins comparisons; put a second constraint on its own line": ("constraint c: v <= 1 and\n",),
    "every statement starts with a keyword, e.g. `constraint NAME: formula` or `signal NAME := ref`": (
        "v <= 1",
        "c: v <= 1",
    ),
    "axis sizes are whole numbers >= 1, e.g. `state x[4]` or `state obs[t=10, ch=8]`": (
        "state y[-3]",
        "state y[t=-3]",
        "state y[t=3, ch=-2]",
    ),
    WEIGHT_HINT: ("constraint c: v <= 1 weight -1",),
    "a margin is a number >= 0 (> 0 for `<` and `>`), e.g. `v < 1 margin 0.1`": ("constraint c: v < 1 margin -1",),
    "a tolerance is a number >= 0, e.g. `v == 1 tolerance 0.01`": ("constraint c: v == 1 tolerance -1",),
    "write eps values as `around samples eps 0.05` or `eps force 2.0, limbs 0.05`": (
        "certify d: around samples 0.1 ensure c",
        "certify d: around samples eps ensure c",
    ),
}


_EXAMPLE_PREFIXES = ("", "state x[2]\n", "state x[2]\naction a[1]\n")


def _example_hint(exc: UnexpectedInput, lk: Lark) -> str | None:
    if getattr(exc, "state", None) is None:
        return None
    examples = [(hint, [p + e for p in _EXAMPLE_PREFIXES for e in exs]) for hint, exs in _EXAMPLES.items()]
    try:
        return exc.match_examples(lk.parse, examples, use_accepts=True)
    except Exception:  # a hint is optional; never let its search hide the real error
        return None


_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _keyword_hint(source: str, line: int, tok: Token | None, expected: set[str], lk: Lark) -> str | None:
    """``did you mean `constraint`?`` for a misspelt keyword on the error's line.

    A word that is not a keyword, where the grammar wants keywords but no name, gets the
    closest keyword accepted there. The contextual lexer splits some typos into a keyword and a
    name (``constrant`` lexes as ``const`` ``rant``, so the error lands on a later token): if a
    word of the error's line starts with a keyword, the parse is replayed up to that line to
    see what was accepted where each such keyword was read; the leftmost near-miss wins. The
    unexpected token itself is checked last.
    """
    if line < 1:
        return None
    keywords = {
        t.name: t.pattern.value
        for t in lk.terminals
        if isinstance(t.pattern, lark.lexer.PatternStr) and t.pattern.value.isidentifier()
    }

    def near(word: str, accepted: set[str], name_ok: bool = False) -> str | None:
        if word in keywords.values() or ("NAME" in accepted and not name_ok):
            return None
        hint = did_you_mean(word, [keywords[t] for t in accepted if t in keywords])
        return f"`{word}` is not a keyword; {hint}" if hint else None

    # Replaying costs a parse: only when a word on the line starts with a keyword it is close to, or when
    # the unexpected name follows a name close to a keyword (`frall t in ...`: a keyword read as a name).
    kw = set(keywords.values())
    words = _WORD.findall(source_line(source, line) or "")
    before = None
    if tok is not None and tok.type == "NAME" and tok.line == line and tok.start_pos is not None:
        prev = _WORD.findall(source[: tok.start_pos].rsplit("\n", 1)[-1])
        before = prev[-1] if prev and prev[-1] not in kw and did_you_mean(prev[-1], kw) else None
    if before is not None or any(w not in kw and any(w.startswith(k) for k in kw) and did_you_mean(w, kw) for w in words):
        try:
            ip = lk.parse_interactive(source)
            for t in ip.iter_parse():
                if (t.line or 0) > line:
                    break
                if before is not None and t.type == "NAME" and str(t) == before and t.line == line and \
                        tok is not None and t.end_pos is not None and tok.start_pos is not None and \
                        not source[t.end_pos : tok.start_pos].strip():  # the name right before the unexpected one
                    hint = near(before, ip.accepts(), name_ok=True)
                    if hint:
                        return hint
                pos = t.start_pos
                if t.line != line or t.type not in keywords or pos is None or (pos > 0 and _WORD.match(source[pos - 1])):
                    continue
                m = _WORD.match(source, pos)
                if m and m.group(0) != str(t):  # a keyword glued to more letters
                    hint = near(m.group(0), ip.accepts())
                    if hint:
                        return hint
        except Exception:  # a hint is optional; never let its search hide the real error
            pass
    if tok is not None and tok.type == "NAME" and tok.line == line:
        return near(str(tok), expected)
    return None


def _hint_for(tok: Token | None, expected: set[str]) -> str | None:
    if expected == {"RPAR"}:
        return "a `(` is still open here; close it with `)`"
    if expected == {"RSQB"}:
        return "a `[` is still open here; close it with `]`"
    if tok is not None and tok.type == "NAME" and "UNIT" in expected:
        extra = "; to add another comparison, join it with `and`" if "AND" in expected else ""
        return f"`{tok}` is not a unit (units: {', '.join(UNITS)}){extra}"
    return None


def _syntax_error(exc: UnexpectedInput, source: str, path: str, lk: Lark) -> SpecSyntaxError:
    line = getattr(exc, "line", None) or 0
    col = getattr(exc, "column", None) or 0
    tok: Token | None = None
    expected: set[str] = set()
    ip = getattr(exc, "interactive_parser", None)
    precise: set[str] | None = None
    if ip is not None and len(getattr(ip.parser_state, "state_stack", ())) < 2000:
        try:  # the LALR table's `expected` over-approximates after default reductions; `accepts` is exact
            precise = set(ip.accepts())
        except Exception:
            precise = None
    if isinstance(exc, UnexpectedToken):
        tok = exc.token
        expected = precise if precise is not None else set(exc.expected)
        if tok.type == "$END":
            line, col = _end_position(source)
        message = f"unexpected {_describe_token(tok)}; expected {_expected_words(expected, lk)}"
        end = (tok.end_column - 1) if tok.end_line == tok.line and tok.end_column else col
        if tok.type in ("_NL", "$END"):
            end = col
    elif isinstance(exc, UnexpectedCharacters):
        pos = exc.pos_in_stream if exc.pos_in_stream is not None else -1
        ch = source[pos] if 0 <= pos < len(source) else "?"
        shown = repr(ch)[1:-1] if not ch.isprintable() else ch
        expected = precise if precise is not None else set(exc.allowed or ())
        exp = _expected_words(expected, lk)
        message = f"unexpected character `{shown}`" + (f"; expected {exp}" if exp else "")
        end = col
    elif isinstance(exc, UnexpectedEOF):
        line, col = _end_position(source)
        expected = precise if precise is not None else set(exc.expected)
        message = f"unexpected end of file; expected {_expected_words(expected, lk)}"
        end = col
    else:  # pragma: no cover - lark has no other UnexpectedInput subclasses
        message = "syntax error"
        end = col
    span = Span(path, line, col, line, end) if line else None
    hint = (
        _keyword_hint(source, line, tok, expected, lk)
        or _hint_for(tok, expected)
        or _char_hint(exc, source)
        or _example_hint(exc, lk)
    )
    err = spec_error(SpecSyntaxError, message, span, source, path=path, hint=hint)
    assert isinstance(err, SpecSyntaxError)
    return err


def _char_hint(exc: UnexpectedInput, source: str) -> str | None:
    if not isinstance(exc, UnexpectedCharacters):
        return None
    pos = exc.pos_in_stream if exc.pos_in_stream is not None else -1
    rest = source[pos : pos + 2] if pos >= 0 else ""
    if rest.startswith(("&&", "&")):
        return "write `and` to join comparisons"
    if rest.startswith(("||", "!")):
        return "a spec states what must hold: only `and` is allowed (no `or`, no negation)"
    if rest.startswith(('"', "'")):
        return "strings are not part of the language; names are written without quotes"
    if rest.startswith(";"):
        return "statements end at the end of the line; no `;` needed"
    if rest[:1] == ".":
        return "write numbers with digits on both sides of the point (`1.0`), and ranges as `lo..hi`"
    if rest[:1] and not rest[:1].isascii():
        return "only ASCII, plus `Δ`, `≤` and `≥`, is allowed outside comments"
    return None


def _end_position(source: str) -> tuple[int, int]:
    body = source.rstrip("\n\r\t ")
    line = body.count("\n") + 1
    last = body[body.rfind("\n") + 1 :]
    return line, len(last) + 1


_FORALL = re.compile(r"(?<![A-Za-z0-9_])forall(?![A-Za-z0-9_])")
_FORALL_LINE = re.compile(r"^.*forall.*$", re.M)


def _check_nesting(source: str, path: str) -> None:
    """Reject deep nesting before lark or any recursive pass sees it.

    Counts bracket depth, runs of unary minus, ``|`` bars per line (each pair of bars nests
    one level) and ``forall`` quantifiers per line, so that no later stage recurses more than
    about ``MAX_NESTING`` deep.
    """
    depth = 0
    minus_run = 0
    bars = 0
    line, col_start = 1, 0

    def fail(i: int, what: str, hint: str = "split the expression into named signals or constants") -> SpecSyntaxError:
        col = i - col_start + 1
        err = spec_error(
            SpecSyntaxError, f"{what} nested more than {MAX_NESTING} deep", Span(path, line, col, line, col), source, hint=hint
        )
        assert isinstance(err, SpecSyntaxError)
        return err

    if source.count("forall") > MAX_NESTING:  # a formula sits on one line: count quantifiers per line
        for m in _FORALL_LINE.finditer(source):
            if len(_FORALL.findall(m.group(0))) > MAX_NESTING:
                start = m.start()
                line = source.count("\n", 0, start) + 1
                col_start = start
                nth = [f.start() for f in _FORALL.finditer(m.group(0))][MAX_NESTING]
                raise fail(start + nth, "`forall` quantifiers", "quantify over fewer variables; a signal's free axes need none")
    for i, ch in enumerate(source):
        if ch in "([{":
            depth += 1
            if depth > MAX_NESTING:
                raise fail(i, "brackets")
        elif ch in ")]}":
            depth = max(0, depth - 1)
        elif ch == "\n":
            line += 1
            col_start = i + 1
            bars = 0
        elif ch == "|":
            bars += 1
            if bars > 2 * MAX_NESTING:
                raise fail(i, "`|...|` bars")
        if ch == "-":
            minus_run += 1
            if minus_run > MAX_NESTING:
                raise fail(i, "unary minus signs")
        elif ch not in " \t(":
            minus_run = 0


# ---- tree -> AST -------------------------------------------------------------------------


class _Fail(Exception):
    """Raised while building the AST; carries a ready SpecError."""

    def __init__(self, err: SpecError) -> None:
        self.err = err


class _ToAst:
    """Lark tree -> AST, bottom up: the method named after each rule gets ``(meta, children)``.

    A plain recursive walk rather than `lark.Transformer` with ``v_args(meta=True)``, which
    builds a fresh wrapper object for every node (about a quarter of the parse time).
    """

    def __init__(self, path: str, source: str) -> None:
        self.path = path
        self.source = source

    def transform(self, tree: Tree[Token]) -> A.Spec:
        spec = self._build(tree)
        assert isinstance(spec, A.Spec)
        return spec

    def _build(self, tree: Tree[Token]) -> Any:
        children = [self._build(c) if isinstance(c, Tree) else c for c in tree.children]
        name = str(tree.data)
        if name not in _RULES:  # pragma: no cover - a grammar rule without a builder is a bug
            raise TypeError(f"no AST builder for grammar rule {name!r}")
        return getattr(self, name)(tree.meta, children)

    # -- helpers
    def _span(self, meta: Any) -> Span:
        if getattr(meta, "empty", True):
            return A.NO_SPAN
        return Span(self.path, meta.line, meta.column, meta.end_line, max(meta.column, meta.end_column - 1))

    def _tspan(self, tok: Token) -> Span:
        end = (tok.end_column or (tok.column or 0) + 1) - 1
        return Span(self.path, tok.line or 0, tok.column or 0, tok.end_line or tok.line or 0, max(tok.column or 0, end))

    def _fail(self, message: str, span: Span, hint: str | None = None) -> _Fail:
        return _Fail(spec_error(SpecSyntaxError, message, span, self.source, hint=hint))

    def _number(self, tok: Token) -> float:
        text = str(tok)
        if len(text) > _MAX_NUMBER_CHARS:
            raise self._fail(f"number with {len(text)} characters is too long", self._tspan(tok))
        return float(text)  # may be inf for 1e999; the checker reports non-finite numbers with a position

    def _int(self, tok: Token, what: str) -> int:
        text = str(tok)
        if not text.isdigit():
            raise self._fail(f"{what} must be a whole number, got `{text}`", self._tspan(tok))
        if len(text) > 18:
            raise self._fail(
                f"{what} `{text[:20]}...` is absurdly large", self._tspan(tok), hint="indices and sizes are at most 10^7"
            )
        return int(text)

    # -- top level
    def start(self, meta: Any, children: list[Any]) -> A.Spec:
        return A.Spec(tuple(children), path=self.path, source=self.source)

    # -- index expressions
    def iint(self, meta: Any, c: list[Any]) -> A.IInt:
        return A.IInt(self._int(c[0], "an index"), span=self._tspan(c[0]))

    def iname(self, meta: Any, c: list[Any]) -> A.IName:
        return A.IName(str(c[0]), span=self._tspan(c[0]))

    def iexpr(self, meta: Any, c: list[Any]) -> A.IExpr:
        out: A.IExpr = c[0]
        for i in range(1, len(c), 2):
            op: Literal["+", "-"] = "+" if c[i].type == "PLUS" else "-"
            right: A.IExpr = c[i + 1]
            out = A.IBin(op, out, right, span=out_span(out).to(out_span(right)))
        return out

    def selector(self, meta: Any, c: list[Any]) -> A.Selector:
        axis = None
        if isinstance(c[0], Token):
            axis = str(c[0])
            c = c[1:]
        return A.Selector(axis, c[0], c[1] if len(c) > 1 else None, span=self._span(meta))

    def ref(self, meta: Any, c: list[Any]) -> A.Ref:
        name = str(c[0])
        sels = tuple(x for x in c[1:] if isinstance(x, A.Selector))
        times = [x for x in c[1:] if isinstance(x, A.IExpr)]
        return A.Ref(name, sels, times[0] if times else None, span=self._span(meta))

    # -- expressions
    def unit(self, meta: Any, c: list[Any]) -> str:
        return str(c[0])

    def quantity(self, meta: Any, c: list[Any]) -> A.Num:
        return A.Num(self._number(c[0]), c[1] if len(c) > 1 else None, span=self._span(meta))

    def signed(self, meta: Any, c: list[Any]) -> float:
        v = self._number(c[-1])
        return -v if len(c) > 1 else v

    def sum(self, meta: Any, c: list[Any]) -> A.Expr:
        return self._fold(c, {"PLUS": "+", "MINUS": "-"})

    def product(self, meta: Any, c: list[Any]) -> A.Expr:
        return self._fold(c, {"STAR": "*", "SLASH": "/"})

    def _fold(self, c: list[Any], ops: dict[str, str]) -> A.Expr:
        out: A.Expr = c[0]
        for i in range(1, len(c), 2):
            right: A.Expr = c[i + 1]
            out = A.BinOp(ops[c[i].type], out, right, span=out_span(out).to(out_span(right)))  # type: ignore[arg-type]
        return out

    def neg(self, meta: Any, c: list[Any]) -> A.Neg:
        return A.Neg(c[1], span=self._span(meta))

    def abs(self, meta: Any, c: list[Any]) -> A.AbsE:
        return A.AbsE(c[0], span=self._span(meta))

    def reduce_op(self, meta: Any, c: list[Any]) -> str:
        return str(c[0])

    def reduce(self, meta: Any, c: list[Any]) -> A.ReduceE:
        return A.ReduceE(c[0], c[1], span=self._span(meta))

    def delta(self, meta: Any, c: list[Any]) -> A.DeltaE:
        return A.DeltaE(c[0], span=self._span(meta))

    # -- formulas
    def cmp_option(self, meta: Any, c: list[Any]) -> tuple[str, A.Num]:
        return str(c[0]), c[1]

    def comparison(self, meta: Any, c: list[Any]) -> A.Comparison:
        operands: list[A.Expr] = []
        ops: list[str] = []
        margin: A.Num | None = None
        tol: A.Num | None = None
        for x in c:
            if isinstance(x, Token):
                ops.append({"≤": "<=", "≥": ">="}.get(str(x), str(x)))
            elif isinstance(x, tuple):
                kind, num = x
                if kind == "margin":
                    if margin is not None:
                        raise self._fail("`margin` is given twice", num.span)
                    margin = num
                else:
                    if tol is not None:
                        raise self._fail("`tolerance` is given twice", num.span)
                    tol = num
            else:
                operands.append(x)
        return A.Comparison(tuple(operands), tuple(ops), margin, tol, span=self._span(meta))

    def conj(self, meta: Any, c: list[Any]) -> A.Formula:
        return A.Conj(tuple(c), span=self._span(meta))

    def forall(self, meta: Any, c: list[Any]) -> A.Forall:
        return A.Forall(str(c[0]), c[1], c[2], c[3], span=self._span(meta))

    # -- statements
    def const_decl(self, meta: Any, c: list[Any]) -> A.ConstDecl:
        return A.ConstDecl(str(c[0]), c[1], span=self._span(meta))

    def role(self, meta: Any, c: list[Any]) -> str:
        return str(c[0])

    def axis_decl(self, meta: Any, c: list[Any]) -> A.AxisDecl:
        name = str(c[0]) if len(c) > 1 else None
        return A.AxisDecl(name, self._int(c[-1], "an axis size"), span=self._span(meta))

    def tensor_decl(self, meta: Any, c: list[Any]) -> A.TensorDeclS:
        role, name = c[0], str(c[1])
        axes = tuple(x for x in c[2:] if isinstance(x, A.AxisDecl))
        units = [x for x in c[2:] if isinstance(x, str)]
        return A.TensorDeclS(role, name, axes, units[0] if units else None, span=self._span(meta))

    def head_axis(self, meta: Any, c: list[Any]) -> A.HeadAxis:
        name = str(c[0]) if isinstance(c[0], Token) else None
        rest = c[1:] if name is not None else c
        return A.HeadAxis(name, rest[0], rest[1], span=self._span(meta))

    def signal_decl(self, meta: Any, c: list[Any]) -> A.SignalDecl:
        name = str(c[0])
        head = tuple(x for x in c[1:] if isinstance(x, A.HeadAxis))
        src = next(x for x in c[1:] if isinstance(x, A.Ref))
        units = [x for x in c[1:] if isinstance(x, str)]
        return A.SignalDecl(name, head, src, units[0] if units else None, span=self._span(meta))

    def predictor_decl(self, meta: Any, c: list[Any]) -> A.PredictorDecl:
        return A.PredictorDecl(tuple(c), span=self._span(meta))

    def strict_margin_decl(self, meta: Any, c: list[Any]) -> A.StrictMarginDecl:
        return A.StrictMarginDecl(self._number(c[0]), span=self._span(meta))

    def weight(self, meta: Any, c: list[Any]) -> float:
        return self._number(c[0])

    def constraint_decl(self, meta: Any, c: list[Any]) -> A.ConstraintDecl:
        return self._cdecl("constraint", meta, c)

    def monitor_decl(self, meta: Any, c: list[Any]) -> A.ConstraintDecl:
        return self._cdecl("monitor", meta, c)

    def _cdecl(self, kind: str, meta: Any, c: list[Any]) -> A.ConstraintDecl:
        name = str(c[0]) if isinstance(c[0], Token) else None
        rest = c[1:] if name is not None else c
        weight = rest[1] if len(rest) > 1 else None
        return A.ConstraintDecl(kind, name, rest[0], weight, span=self._span(meta))  # type: ignore[arg-type]

    def over_clause(self, meta: Any, c: list[Any]) -> A.OverClause:
        return A.OverClause(c[0], c[1], c[2], c[3] if len(c) > 3 else None, span=self._span(meta))

    def eps_item(self, meta: Any, c: list[Any]) -> A.EpsItem:
        target = c[0] if isinstance(c[0], A.Ref) else None
        rest = c[1:] if target is not None else c
        return A.EpsItem(target, rest[0], rest[1] if len(rest) > 1 else None, span=self._span(meta))

    def around_clause(self, meta: Any, c: list[Any]) -> A.AroundClause:
        return A.AroundClause(tuple(c), span=self._span(meta))

    def ensure_name(self, meta: Any, c: list[Any]) -> tuple[str, Span]:
        return str(c[0]), self._tspan(c[0])

    def ensure_formula(self, meta: Any, c: list[Any]) -> tuple[A.Formula, Span]:
        return c[0], self._span(meta)

    def certify_decl(self, meta: Any, c: list[Any]) -> A.CertifyDecl:
        name = str(c[0])
        clauses = tuple(x for x in c[1:] if isinstance(x, A.OverClause | A.AroundClause))
        ens = [x for x in c[1:] if isinstance(x, tuple)]
        return A.CertifyDecl(
            name, clauses, tuple(e[0] for e in ens), ensure_spans=tuple(e[1] for e in ens), span=self._span(meta)
        )

    def repair_option(self, meta: Any, c: list[Any]) -> A.RepairOption:
        unit = str(c[-1]) if c[-1].type == "UNIT" else None
        toks = c[:-1] if unit is not None else c
        v = self._number(toks[-1])
        negative = any(t.type == "MINUS" for t in toks)
        names = [str(t) for t in toks if t.type == "NAME"]
        return A.RepairOption(names[0], -v if negative else v, names[1] if len(names) > 1 else None, unit,
                              span=self._span(meta))

    def repair_block(self, meta: Any, c: list[Any]) -> A.RepairBlock:
        return A.RepairBlock(tuple(c), span=self._span(meta))


_RULES = frozenset(
    n for n, v in vars(_ToAst).items() if callable(v) and not n.startswith("_") and n not in ("transform", "out_span")
)


def out_span(node: Any) -> Span:
    return getattr(node, "span", A.NO_SPAN)  # type: ignore[no-any-return]


def parse(text: str, path: str = "<string>") -> A.Spec:
    """Parse spec text into an AST. Raises `SpecSyntaxError` (never a lark exception)."""
    _check_nesting(text, path)
    lk = _lark()
    try:
        tree = lk.parse(text)
    except UnexpectedInput as exc:
        raise _syntax_error(exc, text, path, lk) from None
    except RecursionError:
        raise spec_error(SpecSyntaxError, "the spec is nested too deeply to parse", None, text, path=path) from None
    try:
        return _ToAst(path, text).transform(tree)
    except _Fail as exc:
        raise exc.err from None
    except RecursionError:
        raise spec_error(SpecSyntaxError, "the spec is nested too deeply to parse", None, text, path=path) from None
