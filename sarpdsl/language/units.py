"""Units of the spec language: the closed list of unit names, as (base, exponent) products.

``unit_of(name)`` -> `Unit`; ``unit_mul(a, b, ±1)`` multiplies or divides; ``unit_name`` and
``show_unit`` print them back.
"""

from __future__ import annotations

from sarpdsl.language.parser import UNITS

__all__ = ["Unit", "unit_of", "unit_name", "unit_mul", "show_unit", "is_known_unit"]


Unit = tuple[tuple[str, int], ...]  # sorted (base, exponent) pairs; () is dimensionless

_UNIT_DEFS: dict[str, dict[str, int]] = {
    "m/s^2": {"m": 1, "s": -2},
    "m/s": {"m": 1, "s": -1},
    "rad/s": {"rad": 1, "s": -1},
    "deg/s": {"deg": 1, "s": -1},
    "kPa": {"kPa": 1},
    "Pa": {"Pa": 1},
    "Nm": {"N": 1, "m": 1},
    "N": {"N": 1},
    "deg": {"deg": 1},
    "rad": {"rad": 1},
    "ms": {"ms": 1},
    "s": {"s": 1},
    "cm": {"cm": 1},
    "mm": {"mm": 1},
    "m": {"m": 1},
    "%": {"%": 1},
}
assert set(_UNIT_DEFS) == set(UNITS)


def unit_of(name: str | None) -> Unit:
    if name is None:
        return ()
    return tuple(sorted(_UNIT_DEFS[name].items()))


_UNIT_NAMES = {unit_of(n): n for n in UNITS}


def is_known_unit(u: Unit) -> bool:
    """Whether ``u`` is one of the closed list's units (a product like m*s is not)."""
    return u in _UNIT_NAMES


def unit_name(u: Unit) -> str | None:
    """The closed-list name of a unit (None for dimensionless)."""
    if not u:
        return None
    return _UNIT_NAMES.get(u, "*".join(f"{b}^{e}" if e != 1 else b for b, e in u))


def unit_mul(a: Unit, b: Unit, sign: int) -> Unit:
    d: dict[str, int] = dict(a)
    for base, e in b:
        d[base] = d.get(base, 0) + sign * e
    return tuple(sorted((k, v) for k, v in d.items() if v != 0))


def show_unit(u: Unit) -> str:
    n = unit_name(u)
    return "no unit" if n is None else f"`{n}`"
