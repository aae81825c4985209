# ruff: noqa: E501  (the expected messages are long single lines)
"""Bad specs: each case pins the exact error text (position, source line, caret, hint).

The message format is ``path:line:col: error: message``, the source line, a caret under the
offending span, and ``hint: ...``. Changing a message is a deliberate act: update it here.
"""

from __future__ import annotations

import pytest

from sarpdsl.errors import SpecError, SpecSemanticError, SpecSyntaxError
from sarpdsl.language.spec import decode_spec_bytes, parse_spec

NAV = "state obs[14]\naction act[2]\nsignal scan[ray=1..10] := obs[1..10] m\nsignal v := act[1] m/s\n"
PRO = (
    "state obs[t=10, ch=8]\naction ankle[t=30] deg\nfeature pred[t=30, ch=8]\npredictor input = [obs, ankle]\n"
    "signal pressure[sensor=1..4] := pred[ch=5..8]\n"
)

TOY = "state x[4]\naction a[2]\n"

# (id, spec text, error class, line, column, exact message)
CASES = [
    (
        "missing_colon",
        NAV + "constraint c v <= 1\n",
        SpecSyntaxError,
        5,
        14,
        (
            "bad.sarp:5:14: error: unexpected name `v`; expected `:`\n"
            "    constraint c v <= 1\n"
            "                 ^\n"
            "hint: write `constraint NAME: formula` (the colon is required)"
        ),
    ),
    (
        "unit_not_in_list",
        NAV + "constraint c: v <= 0.9 km/h\n",
        SpecSyntaxError,
        5,
        24,
        (
            "bad.sarp:5:24: error: unexpected name `km`; expected a comparison (`<`, `<=`, `>`, `>=`, `==`), a line break, a unit such as `m/s` or `kPa`, the end of the file, `*`, `+`, `-`, `/`, `and`, `margin`, `tolerance` or `weight`\n"
            "    constraint c: v <= 0.9 km/h\n"
            "                           ^^\n"
            "hint: `km` is not a unit (units: m/s^2, m/s, rad/s, deg/s, kPa, Pa, Nm, N, deg, rad, ms, s, cm, mm, m, %); to add another comparison, join it with `and`"
        ),
    ),
    (
        "missing_and",
        NAV + "constraint c: v <= 0.9 v >= 0\n",
        SpecSyntaxError,
        5,
        24,
        (
            "bad.sarp:5:24: error: unexpected name `v`; expected a comparison (`<`, `<=`, `>`, `>=`, `==`), a line break, a unit such as `m/s` or `kPa`, the end of the file, `*`, `+`, `-`, `/`, `and`, `margin`, `tolerance` or `weight`\n"
            "    constraint c: v <= 0.9 v >= 0\n"
            "                           ^\n"
            "hint: `v` is not a unit (units: m/s^2, m/s, rad/s, deg/s, kPa, Pa, Nm, N, deg, rad, ms, s, cm, mm, m, %); to add another comparison, join it with `and`"
        ),
    ),
    (
        "no_comparison",
        NAV + "constraint c: v\n",
        SpecSyntaxError,
        5,
        16,
        (
            "bad.sarp:5:16: error: unexpected end of line; expected a comparison (`<`, `<=`, `>`, `>=`, `==`)\n"
            "    constraint c: v\n"
            "                   ^\n"
            "hint: a constraint compares two expressions, e.g. `v <= 0.9 m/s`"
        ),
    ),
    (
        "python_slice",
        NAV + "signal s := obs[1:3]\n",
        SpecSyntaxError,
        5,
        18,
        (
            "bad.sarp:5:18: error: unexpected `:`; expected `,`, `..` or `]`\n"
            "    signal s := obs[1:3]\n"
            "                     ^\n"
            "hint: ranges are written `lo..hi` (1-based, inclusive), e.g. `scan[1..10]`"
        ),
    ),
    (
        "box_syntax",
        NAV + "certify d: over obs in 0..1 ensure c\n",
        SpecSyntaxError,
        5,
        24,
        (
            "bad.sarp:5:24: error: unexpected number `0`; expected `[`\n"
            "    certify d: over obs in 0..1 ensure c\n"
            "                           ^\n"
            "hint: write the box as `[lo, hi]`, e.g. `over scan in [0.12, 3.5] m`"
        ),
    ),
    (
        "double_ampersand",
        NAV + "constraint c: v <= 1 && v >= 0\n",
        SpecSyntaxError,
        5,
        22,
        (
            "bad.sarp:5:22: error: unexpected character `&`; expected a comparison (`<`, `<=`, `>`, `>=`, `==`), a line break, a unit such as `m/s` or `kPa`, the end of the file, `*`, `+`, `-`, `/`, `and`, `margin`, `tolerance` or `weight`\n"
            "    constraint c: v <= 1 && v >= 0\n"
            "                         ^\n"
            "hint: write `and` to join comparisons"
        ),
    ),
    (
        "single_equals",
        NAV + "constraint c: v = 1\n",
        SpecSyntaxError,
        5,
        17,
        (
            "bad.sarp:5:17: error: unexpected `=`; expected a comparison (`<`, `<=`, `>`, `>=`, `==`), `*`, `+`, `-`, `/`, `@` or `[`\n"
            "    constraint c: v = 1\n"
            "                    ^\n"
            "hint: compare with `==` (and a tolerance), `<=` or `>=`; `=` only assigns"
        ),
    ),
    (
        "unclosed_paren",
        NAV + "constraint c: (v + 1 <= 2\n",
        SpecSyntaxError,
        5,
        22,
        (
            "bad.sarp:5:22: error: unexpected `<=`; expected `)`\n"
            "    constraint c: (v + 1 <= 2\n"
            "                         ^^\n"
            "hint: a `(` is still open here; close it with `)`"
        ),
    ),
    (
        "forall_colon",
        PRO + "constraint c: forall t in 1..29 ankle@t <= 1\n",
        SpecSyntaxError,
        6,
        33,
        (
            "bad.sarp:6:33: error: unexpected name `ankle`; expected `+`, `-` or `:`\n"
            "    constraint c: forall t in 1..29 ankle@t <= 1\n"
            "                                    ^^^^^\n"
            "hint: write `forall t in a..b:` (a range and a colon)"
        ),
    ),
    (
        "unknown_signal",
        NAV + "constraint clear: min(scn) >= 0.3 m\n",
        SpecSemanticError,
        5,
        23,
        (
            "bad.sarp:5:23: error: unknown signal `scn`\n"
            "    constraint clear: min(scn) >= 0.3 m\n"
            "                          ^^^\n"
            "hint: did you mean `scan`?"
        ),
    ),
    (
        "index_zero",
        NAV + "constraint c: scan[0] <= 1 m\n",
        SpecSemanticError,
        5,
        20,
        (
            "bad.sarp:5:20: error: index 0 is out of range: axis `ray` of `scan` has indices 1..10\n"
            "    constraint c: scan[0] <= 1 m\n"
            "                       ^\n"
            "hint: indices are 1-based and ranges inclusive"
        ),
    ),
    (
        "range_out_of_bounds",
        NAV + "constraint c: scan[1..11] <= 1 m\n",
        SpecSemanticError,
        5,
        20,
        (
            "bad.sarp:5:20: error: range 1..11 is out of bounds: axis `ray` of `scan` has indices 1..10\n"
            "    constraint c: scan[1..11] <= 1 m\n"
            "                       ^^^^^\n"
            "hint: indices are 1-based and ranges inclusive; write e.g. `scan[1..10]`"
        ),
    ),
    (
        "empty_range",
        NAV + "constraint c: scan[5..4] <= 1 m\n",
        SpecSemanticError,
        5,
        20,
        (
            "bad.sarp:5:20: error: empty range 5..4\n"
            "    constraint c: scan[5..4] <= 1 m\n"
            "                       ^^^^\n"
            "hint: ranges are inclusive `lo..hi` with lo <= hi"
        ),
    ),
    (
        "unit_mismatch",
        NAV + "constraint c: v <= 1 m\n",
        SpecSemanticError,
        5,
        15,
        (
            "bad.sarp:5:15: error: unit mismatch in a comparison: `v` has `m/s` but `1 m` has `m`\n"
            "    constraint c: v <= 1 m\n"
            "                  ^^^^^^^^\n"
            "hint: sarp does not convert units; write both sides in the same unit"
        ),
    ),
    (
        "non_finite",
        NAV + "constraint c: v <= 1e999\n",
        SpecSemanticError,
        5,
        20,
        (
            "bad.sarp:5:20: error: number is not finite\n"
            "    constraint c: v <= 1e999\n"
            "                       ^^^^^\n"
            "hint: numbers must be finite; 1e999 overflows to infinity"
        ),
    ),
    (
        "absurd_range",
        NAV + "constraint c: scan[1..10000000000] <= 1 m\n",
        SpecSemanticError,
        5,
        20,
        (
            "bad.sarp:5:20: error: range 1..10000000000 is out of bounds: axis `ray` of `scan` has indices 1..10\n"
            "    constraint c: scan[1..10000000000] <= 1 m\n"
            "                       ^^^^^^^^^^^^^^\n"
            "hint: indices are 1-based and ranges inclusive; write e.g. `scan[1..10]`"
        ),
    ),
    (
        "product_of_signals",
        NAV + "constraint c: v * v <= 1\n",
        SpecSemanticError,
        5,
        15,
        (
            "bad.sarp:5:15: error: cannot multiply two signals\n"
            "    constraint c: v * v <= 1\n"
            "                  ^^^^^\n"
            "hint: only multiplication by constants is allowed (the constraint must stay piecewise linear)"
        ),
    ),
    (
        "equality_without_tolerance",
        NAV + "constraint c: v == 0.5 m/s\n",
        SpecSemanticError,
        5,
        15,
        (
            "bad.sarp:5:15: error: `==` needs a tolerance\n"
            "    constraint c: v == 0.5 m/s\n"
            "                  ^^^^^^^^^^^^\n"
            "hint: write e.g. `v == 0.5 m/s tolerance 0.01`; repair cannot hit a value exactly"
        ),
    ),
    (
        "unused_forall",
        NAV + "constraint c: forall t in 1..3: v <= 1\n",
        SpecSemanticError,
        5,
        15,
        (
            "bad.sarp:5:15: error: forall variable `t` is never used\n"
            "    constraint c: forall t in 1..3: v <= 1\n"
            "                  ^^^^^^^^^^^^^^^^^^^^^^^^\n"
            "hint: index a signal with it, e.g. `x@t`, or drop the forall"
        ),
    ),
    (
        "var_index_out_of_range",
        PRO + "constraint c: forall t in 1..30: ankle@(t+1) - ankle@t <= 5 deg\n",
        SpecSemanticError,
        6,
        41,
        (
            "bad.sarp:6:41: error: index 31 when t = 30 is out of range: axis `t` of `ankle` has indices 1..30\n"
            "    constraint c: forall t in 1..30: ankle@(t+1) - ankle@t <= 5 deg\n"
            "                                            ^^^\n"
            "hint: indices are 1-based and ranges inclusive"
        ),
    ),
    (
        "axis_mismatch",
        PRO + "constraint c: pressure <= pred[ch=1..3]\n",
        SpecSemanticError,
        6,
        15,
        (
            "bad.sarp:6:15: error: axis mismatch: `pressure` has axes [t=1..30, sensor=1..4] but `pred[ch=1..3]` has axes [t=1..30, ch=1..3]\n"
            "    constraint c: pressure <= pred[ch=1..3]\n"
            "                  ^^^^^^^^^^^^^^^^^^^^^^^^^\n"
            "hint: both sides must have the same free axes (or one side none); select matching ranges"
        ),
    ),
    (
        "delta_without_time",
        NAV + "constraint c: Δv <= 1\n",
        SpecSemanticError,
        5,
        15,
        (
            "bad.sarp:5:15: error: `v` has no time axis, so Δ is undefined\n"
            "    constraint c: Δv <= 1\n"
            "                  ^^\n"
            "hint: Δx@t = x@(t+1) - x@t needs an axis named `t`"
        ),
    ),
    (
        "unknown_axis",
        PRO + "signal f := pred[chan=5]\n",
        SpecSemanticError,
        6,
        18,
        (
            "bad.sarp:6:18: error: `pred` has no axis `chan`; its axes are [t=1..30, ch=1..8]\n"
            "    signal f := pred[chan=5]\n"
            "                     ^^^^^^\n"
            "hint: did you mean `ch`?"
        ),
    ),
    (
        "duplicate_name",
        NAV + "signal v := act[2] rad/s\n",
        SpecSemanticError,
        5,
        1,
        (
            "bad.sarp:5:1: error: `v` is already declared (as a signal at bad.sarp:4:1)\n"
            "    signal v := act[2] rad/s\n"
            "    ^^^^^^^^^^^^^^^^^^^^^^^^\n"
            "hint: names are unique across tensors, signals and constants; rename this one, e.g. `v_2`"
        ),
    ),
    (
        "unit_as_name",
        NAV + "signal m := act[2]\n",
        SpecSemanticError,
        5,
        1,
        (
            "bad.sarp:5:1: error: `m` is a unit and cannot name a signal\n"
            "    signal m := act[2]\n"
            "    ^^^^^^^^^^^^^^^^^^\n"
            "hint: rename it, e.g. `m_`"
        ),
    ),
    (
        "feature_without_predictor_input",
        "state x[3]\naction a[1]\nfeature z[2]\nconstraint c: z <= 1\n",
        SpecSemanticError,
        3,
        1,
        (
            "bad.sarp:3:1: error: feature `z` is declared, but not how the predictive model's input is built\n"
            "    feature z[2]\n"
            "    ^^^^^^^^^^^^\n"
            "hint: add e.g. `predictor input = [x, a]`"
        ),
    ),
    (
        "uncovered_state",
        NAV + "constraint c: v <= 1\ncertify d:\n    over scan in [0.12, 3.5] m\n    ensure c\n",
        SpecSemanticError,
        6,
        1,
        (
            "bad.sarp:6:1: error: certify `d` leaves 4 state entries unbounded: obs[i=11], obs[i=12], obs[i=13], obs[i=14]\n"
            "    certify d:\n"
            "    ^\n"
            "hint: add `over ... in [lo, hi]` for them, or bound the whole state with `over obs in [lo, hi]`"
        ),
    ),
    (
        "unknown_ensure",
        NAV + "constraint speed: v <= 1\ncertify d:\n    over obs in [0, 1]\n    ensure sped\n",
        SpecSemanticError,
        8,
        12,
        (
            "bad.sarp:8:12: error: unknown constraint `sped`\n"
            "        ensure sped\n"
            "               ^^^^\n"
            "hint: did you mean `speed`?"
        ),
    ),
    (
        "unknown_repair_option",
        NAV + "constraint c: v <= 1\nrepair { mu = 3 }\n",
        SpecSemanticError,
        6,
        10,
        (
            "bad.sarp:6:10: error: unknown repair option `mu`\n"
            "    repair { mu = 3 }\n"
            "             ^^^^^^\n"
            "hint: did you mean `mu0`?"
        ),
    ),
    (
        "epochs_not_integer",
        NAV + "constraint c: v <= 1\nrepair { epochs = 2.5 }\n",
        SpecSemanticError,
        6,
        10,
        (
            "bad.sarp:6:10: error: `epochs` must be a whole number, got 2.5\n"
            "    repair { epochs = 2.5 }\n"
            "             ^^^^^^^^^^^^\n"
            "hint: write a whole number, e.g. `epochs = 10` (the default)"
        ),
    ),
    (
        "strict_margin_zero",
        NAV + "constraint c: v < 1 margin 0\n",
        SpecSemanticError,
        5,
        28,
        (
            "bad.sarp:5:28: error: a strict `<` needs a margin > 0\n"
            "    constraint c: v < 1 margin 0\n"
            "                               ^\n"
            "hint: `<` is enforced with a margin: give one > 0, e.g. `margin 0.01`, or write `<=`"
        ),
    ),
    (
        "too_many_instances",
        "state x[3]\naction a[t=10000000]\nconstraint c: a <= 1\nconstraint d: |Δa| <= 1\n",
        SpecSemanticError,
        3,
        15,
        (
            "bad.sarp:3:15: error: the spec expands to more than 1000000 scalar constraints (this comparison: 10000000)\n"
            "    constraint c: a <= 1\n"
            "                  ^^^^^^\n"
            "hint: constrain fewer steps or channels"
        ),
    ),
    (
        "signal_shape_mismatch",
        PRO + "signal limbs[1..3] := obs[ch=1..4]\n",
        SpecSemanticError,
        6,
        14,
        (
            "bad.sarp:6:14: error: `1..3` has 3 entries, but axis `ch=1..4` of `obs[ch=1..4]` has 4\n"
            "    signal limbs[1..3] := obs[ch=1..4]\n"
            "                 ^^^^\n"
            "hint: write `1..4`"
        ),
    ),
    (
        "signal_head_count",
        PRO + "signal both[a=1..10, b=1..4] := obs[ch=1..4]\n",
        SpecSemanticError,
        6,
        13,
        (
            "bad.sarp:6:13: error: signal `both` names 2 axes, but `obs[ch=1..4]` has 1 non-time axes (ch=1..4)\n"
            "    signal both[a=1..10, b=1..4] := obs[ch=1..4]\n"
            "                ^^^^^^^\n"
            "hint: give one head entry per non-time axis, e.g. `both[ch=1..4]`"
        ),
    ),
    (
        "divide_by_signal",
        NAV + "constraint c: 1 / v <= 2\n",
        SpecSemanticError,
        5,
        15,
        (
            "bad.sarp:5:15: error: cannot divide by a signal\n"
            "    constraint c: 1 / v <= 2\n"
            "                  ^^^^^\n"
            "hint: only division by constants is allowed"
        ),
    ),
    (
        "predictor_reads_feature",
        "state obs[4]\naction act[2]\nfeature z[2]\npredictor input = [obs, z]\nconstraint c: z <= 1\n",
        SpecSemanticError,
        4,
        25,
        (
            "bad.sarp:4:25: error: the predictive model's input cannot contain its own output `z`\n"
            "    predictor input = [obs, z]\n"
            "                            ^\n"
            "hint: the predictor input is built from the state and the action"
        ),
    ),
    (
        "certify_gap",
        NAV + "constraint c: v <= 1 m/s\ncertify d:\n    over scan in [0, 1] m\n    ensure c\n",
        SpecSemanticError,
        6,
        1,
        (
            "bad.sarp:6:1: error: certify `d` leaves 4 state entries unbounded: obs[i=11], obs[i=12], obs[i=13], obs[i=14]\n"
            "    certify d:\n"
            "    ^\n"
            "hint: add `over ... in [lo, hi]` for them, or bound the whole state with `over obs in [lo, hi]`"
        ),
    ),
    (
        "forall_too_deep",
        NAV + "constraint c: " + "".join(f"forall k{i} in 1..1: " for i in range(70)) + "v <= 1 m/s\n",
        SpecSyntaxError,
        5,
        1285,
        (
            "bad.sarp:5:1285: error: `forall` quantifiers nested more than 64 deep\n"
            "    ... in 1..1: forall k62 in 1..1: forall k63 in 1..1: forall k64 in 1..1: forall k65 in 1..1: forall k66...\n"
            "                                                         ^\n"
            "hint: quantify over fewer variables; a signal's free axes need none"
        ),
    ),
    # found by the red-team pass: these had a position, line and caret but no hint
    (
        "misspelt_keyword",
        TOY + "constrant a_max: a <= 1\n",
        SpecSyntaxError,
        3,
        11,
        (
            "bad.sarp:3:11: error: unexpected name `a_max`; expected `=`\n"
            "    constrant a_max: a <= 1\n"
            "              ^^^^^\n"
            "hint: `constrant` is not a keyword; did you mean `constraint`?"
        ),
    ),
    (
        "misspelt_forall_read_as_a_name",
        TOY + "constraint c: frall t in 1..2: a[t] <= 1\n",
        SpecSyntaxError,
        3,
        21,
        (
            "bad.sarp:3:21: error: unexpected name `t`; expected a comparison (`<`, `<=`, `>`, `>=`, `==`), `*`, `+`, "
            "`-`, `/`, `@` or `[`\n"
            "    constraint c: frall t in 1..2: a[t] <= 1\n"
            "                        ^\n"
            "hint: `frall` is not a keyword; did you mean `forall`?"
        ),
    ),
    (
        "keyword_with_extra_letters",
        TOY + "constraints c: a <= 1\n",
        SpecSyntaxError,
        3,
        13,
        (
            "bad.sarp:3:13: error: unexpected name `c`; expected `:`\n"
            "    constraints c: a <= 1\n"
            "                ^\n"
            "hint: `constraints` is not a keyword; did you mean `constraint`?"
        ),
    ),
    (
        "misspelt_keyword_alone",
        TOY + "stat y[3]\n",
        SpecSyntaxError,
        3,
        1,
        (
            "bad.sarp:3:1: error: unexpected name `stat`; expected a line break, the end of the file, `action`, `certify`, `const`, `constraint`, `feature`, `monitor`, `predictor`, `repair`, `signal`, `state` or ...\n"
            "    stat y[3]\n"
            "    ^^^^\n"
            "hint: `stat` is not a keyword; did you mean `state`?"
        ),
    ),
    (
        "misspelt_clause_keyword",
        TOY + "constraint c: a <= 1\ncertify d:\n    ovr x in [-1, 1]\n    ensure c\n",
        SpecSyntaxError,
        5,
        5,
        (
            "bad.sarp:5:5: error: unexpected name `ovr`; expected `around` or `over`\n"
            "        ovr x in [-1, 1]\n"
            "        ^^^\n"
            "hint: `ovr` is not a keyword; did you mean `over`?"
        ),
    ),
    (
        "misspelt_option_keyword",
        TOY + "constraint c: a <= 1 weigth 2\n",
        SpecSyntaxError,
        3,
        22,
        (
            "bad.sarp:3:22: error: unexpected name `weigth`; expected a comparison (`<`, `<=`, `>`, `>=`, `==`), a line break, a unit such as `m/s` or `kPa`, the end of the file, `*`, `+`, `-`, `/`, `and`, `margin`, `tolerance` or `weight`\n"
            "    constraint c: a <= 1 weigth 2\n"
            "                         ^^^^^^\n"
            "hint: `weigth` is not a keyword; did you mean `weight`?"
        ),
    ),
    (
        "statement_without_keyword",
        TOY + "a_max: a <= 1\n",
        SpecSyntaxError,
        3,
        1,
        (
            "bad.sarp:3:1: error: unexpected name `a_max`; expected a line break, the end of the file, `action`, `certify`, `const`, `constraint`, `feature`, `monitor`, `predictor`, `repair`, `signal`, `state` or ...\n"
            "    a_max: a <= 1\n"
            "    ^^^^^\n"
            "hint: every statement starts with a keyword, e.g. `constraint NAME: formula` or `signal NAME := ref`"
        ),
    ),
    (
        "range_below_one",
        PRO + "constraint p: pressure[0..4] < 50\n",
        SpecSemanticError,
        6,
        24,
        (
            "bad.sarp:6:24: error: range 0..4 is out of bounds: axis `sensor` of `pressure` has indices 1..4\n"
            "    constraint p: pressure[0..4] < 50\n"
            "                           ^^^^\n"
            "hint: indices are 1-based and ranges inclusive; write e.g. `pressure[1..4]`"
        ),
    ),
    (
        "number_too_large",
        TOY + "constraint a_max: a <= 1e16\n",
        SpecSemanticError,
        3,
        24,
        (
            "bad.sarp:3:24: error: number 1e+16 is absurdly large (limit 1e+15)\n"
            "    constraint a_max: a <= 1e16\n"
            "                           ^^^^\n"
            "hint: numbers are at most 1e15 in magnitude; check for a typo in the digits or the exponent"
        ),
    ),
    (
        "many_digit_number",
        TOY + "constraint a_max: a <= " + "9" * 38 + "\n",
        SpecSemanticError,
        3,
        24,
        (
            "bad.sarp:3:24: error: number 1e+38 is absurdly large (limit 1e+15)\n"
            "    constraint a_max: a <= 99999999999999999999999999999999999999\n"
            "                           ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^\n"
            "hint: numbers are at most 1e15 in magnitude; check for a typo in the digits or the exponent"
        ),
    ),
    (
        "axis_too_large",
        "state x[100000000]\naction a[2]\n",
        SpecSemanticError,
        1,
        9,
        (
            "bad.sarp:1:9: error: axis `i` has size 100000000, more than the limit 10000000\n"
            "    state x[100000000]\n"
            "            ^^^^^^^^^\n"
            "hint: declare the size the network has; a tensor has at most 10000000 entries"
        ),
    ),
    (
        "box_reversed",
        TOY + "constraint a_max: a <= 1\ncertify box:\n    over x in [1, -1]\n    ensure a_max\n",
        SpecSemanticError,
        5,
        5,
        (
            "bad.sarp:5:5: error: empty box [1.0, -1.0]: the lower bound exceeds the upper\n"
            "        over x in [1, -1]\n"
            "        ^^^^^^^^^^^^^^^^^\n"
            "hint: write the lower bound first: `[-1, 1]`"
        ),
    ),
    (
        "duplicate_constraint",
        TOY + "constraint c: a <= 1\nconstraint c: a <= 2\n",
        SpecSemanticError,
        4,
        1,
        (
            "bad.sarp:4:1: error: constraint `c` is already declared at bad.sarp:3:1\n"
            "    constraint c: a <= 2\n"
            "    ^^^^^^^^^^^^^^^^^^^^\n"
            "hint: names must be unique; give it another name, e.g. `constraint c_2:`"
        ),
    ),
    (
        "unnamed_constraint_clash",
        TOY + "constraint c2: a <= 1\nconstraint: a <= 2\n",
        SpecSemanticError,
        4,
        1,
        (
            "bad.sarp:4:1: error: constraint `c2` is already declared at bad.sarp:3:1\n"
            "    constraint: a <= 2\n"
            "    ^^^^^^^^^^^^^^^^^^\n"
            "hint: an unnamed constraint is called `c2` after its position; name it, e.g. `constraint c2_2:`"
        ),
    ),
    (
        "axis_size_zero",
        "state x[0]\naction a[2]\n",
        SpecSemanticError,
        1,
        9,
        (
            "bad.sarp:1:9: error: axis `i` has size 0; sizes must be at least 1\n"
            "    state x[0]\n"
            "            ^\n"
            "hint: declare how many entries the axis has, e.g. `x[4]`"
        ),
    ),
    (
        "axis_size_negative",
        "state x[-3]\naction a[2]\n",
        SpecSyntaxError,
        1,
        9,
        (
            "bad.sarp:1:9: error: unexpected `-`; expected a name or a number\n"
            "    state x[-3]\n"
            "            ^\n"
            "hint: axis sizes are whole numbers >= 1, e.g. `state x[4]` or `state obs[t=10, ch=8]`"
        ),
    ),
    (
        "weight_negative",
        TOY + "constraint c: a <= 1 weight -1\n",
        SpecSyntaxError,
        3,
        29,
        (
            "bad.sarp:3:29: error: unexpected `-`; expected a number\n"
            "    constraint c: a <= 1 weight -1\n"
            "                                ^\n"
            "hint: a weight is a number > 0 (default 1), e.g. `weight 2`; to measure a constraint without repairing it, make it a `monitor`"
        ),
    ),
    (
        "weight_zero",
        TOY + "constraint c: a <= 1 weight 0\n",
        SpecSemanticError,
        3,
        1,
        (
            "bad.sarp:3:1: error: weight must be > 0, got 0.0\n"
            "    constraint c: a <= 1 weight 0\n"
            "    ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^\n"
            "hint: a weight is a number > 0 (default 1), e.g. `weight 2`; to measure a constraint without repairing it, make it a `monitor`"
        ),
    ),
    (
        "eps_negative",
        TOY + "constraint c: a <= 1\ncertify loc:\n    around samples eps -0.1\n    ensure c\n",
        SpecSemanticError,
        5,
        24,
        (
            "bad.sarp:5:24: error: eps must be >= 0, got -0.1\n"
            "        around samples eps -0.1\n"
            "                           ^^^^\n"
            "hint: eps is the half-width of the box around each sample, e.g. `eps 0.1`"
        ),
    ),
    (
        "margin_negative",
        TOY + "constraint c: a < 1 margin -5\n",
        SpecSyntaxError,
        3,
        28,
        (
            "bad.sarp:3:28: error: unexpected `-`; expected a number\n"
            "    constraint c: a < 1 margin -5\n"
            "                               ^\n"
            "hint: a margin is a number >= 0 (> 0 for `<` and `>`), e.g. `v < 1 margin 0.1`"
        ),
    ),
    (
        "repair_option_out_of_range",
        TOY + "constraint c: a <= 1\nrepair { lr = -3\n  epochs = 20 }\n",
        SpecSemanticError,
        4,
        10,
        (
            "bad.sarp:4:10: error: repair option `lr` must be > 0, got -3.0\n"
            "    repair { lr = -3\n"
            "             ^^^^^^^\n"
            "hint: write a value > 0, e.g. `lr = 0.001` (the default)"
        ),
    ),

]


@pytest.mark.parametrize(("case", "text", "cls", "line", "column", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_spec_message(case: str, text: str, cls: type[SpecError], line: int, column: int, message: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_spec(text, "bad.sarp")
    err = info.value
    assert type(err) is cls
    assert str(err) == message
    assert (err.path, err.line, err.column) == ("bad.sarp", line, column)
    hint_lines = [ln for ln in message.splitlines() if ln.startswith("hint: ")]
    assert err.hint == (hint_lines[0][len("hint: ") :] if hint_lines else None)


def test_enough_cases_of_both_kinds() -> None:
    kinds = [c[2] for c in CASES]
    assert kinds.count(SpecSyntaxError) >= 8 and kinds.count(SpecSemanticError) >= 15


def test_invalid_utf8_names_offset_and_line() -> None:
    data = b"state x[2]\naction a[1]\nconstraint c: a <= 1 # caf\xe9\n"
    with pytest.raises(SpecSyntaxError) as info:
        decode_spec_bytes(data, "enc.sarp")
    assert str(info.value) == (
        "enc.sarp:3:27: error: invalid UTF-8 byte 0xe9 at byte offset 49\nhint: save the spec as UTF-8 text"
    )
    assert (info.value.line, info.value.column) == (3, 27)


def test_nul_byte() -> None:
    with pytest.raises(SpecSyntaxError) as info:
        parse_spec("state x[2]\naction a[1]\x00\n", "nul.sarp")
    assert str(info.value).startswith("nul.sarp:2:12: error: NUL byte in spec\n")
    assert info.value.hint == "a spec is plain text; is this a binary file?"


@pytest.mark.parametrize("opener", ["(", "[", "|", "-", "abs("])
def test_deep_nesting_is_a_clean_error(opener: str) -> None:
    closer = {"(": ")", "[": "]", "|": "|", "-": "", "abs(": ")"}[opener]
    text = "state x[2]\naction a[1]\nconstraint c: " + opener * 100_000 + "a" + closer * 100_000 + " <= 1\n"
    with pytest.raises(SpecError) as info:
        parse_spec(text, "deep.sarp")
    assert "deep.sarp" in str(info.value)
    assert "nested" in str(info.value)
