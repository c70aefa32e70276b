"""robofmu.codegen.units: unit strings in Modelica syntax -> SI base-unit exponents (FMI BaseUnit).

A unit string is what Modelica writes in `unit="..."` (Modelica Language Specification, section
"Unit expressions"): factors joined by '.', an optional integer exponent after each factor, at most
one '/' and parentheses for a compound denominator, e.g. "kg.m2", "N.m.s/rad", "m/s2", "1/s",
"rad/s", "N.m/(rad.s)", "Ohm", "V", "deg".  Each factor is a symbol, optionally with an SI prefix
("ms", "mm", "kN"); the bare symbol wins over a prefix reading ("m" is metre, "min" is minute).

`parse_unit(s)` returns a `BaseUnit` (exponents of kg, m, s, A, K, mol, cd, rad and a factor/offset),
the attributes of FMI's <BaseUnit>.  An unparseable string raises UnitError naming it.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from .errors import RobofmuError

DIMS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


class UnitError(RobofmuError, ValueError):
    """A unit string that robofmu cannot read as a Modelica/FMI unit."""


@dataclass(frozen=True)
class BaseUnit:
    """value_SI = factor * value + offset, in units of prod(base_i ^ exp_i)."""

    exponents: tuple[int, ...] = (0,) * len(DIMS)
    factor: float = 1.0
    offset: float = 0.0

    def __mul__(self, other: "BaseUnit") -> "BaseUnit":
        return BaseUnit(tuple(a + b for a, b in zip(self.exponents, other.exponents)), self.factor * other.factor)

    def __pow__(self, k: int) -> "BaseUnit":
        return BaseUnit(tuple(a * k for a in self.exponents), self.factor ** k)

    def inverse(self) -> "BaseUnit":
        return self ** -1

    def attributes(self) -> dict[str, str]:
        """The non-default attributes of FMI's <BaseUnit> element."""
        out = {d: str(e) for d, e in zip(DIMS, self.exponents) if e}
        if self.factor != 1.0:
            out["factor"] = repr(self.factor)
        if self.offset != 0.0:
            out["offset"] = repr(self.offset)
        return out

    def same_dimension(self, other: "BaseUnit") -> bool:
        return self.exponents == other.exponents


def _u(factor=1.0, offset=0.0, **exp) -> BaseUnit:
    return BaseUnit(tuple(int(exp.get(d, 0)) for d in DIMS), float(factor), float(offset))


# Symbols (without prefix).  Angles carry the rad dimension, as FMI's BaseUnit does.
SYMBOLS: dict[str, BaseUnit] = {
    "1": _u(),
    "m": _u(m=1), "g": _u(1e-3, kg=1), "s": _u(s=1), "A": _u(A=1), "K": _u(K=1), "mol": _u(mol=1),
    "cd": _u(cd=1), "rad": _u(rad=1),
    "deg": _u(math.pi / 180.0, rad=1), "rev": _u(2.0 * math.pi, rad=1), "sr": _u(),
    "min": _u(60.0, s=1), "h": _u(3600.0, s=1), "d": _u(86400.0, s=1),
    "Hz": _u(s=-1), "N": _u(kg=1, m=1, s=-2), "Pa": _u(kg=1, m=-1, s=-2), "bar": _u(1e5, kg=1, m=-1, s=-2),
    "J": _u(kg=1, m=2, s=-2), "W": _u(kg=1, m=2, s=-3), "C": _u(s=1, A=1), "V": _u(kg=1, m=2, s=-3, A=-1),
    "F": _u(kg=-1, m=-2, s=4, A=2), "Ohm": _u(kg=1, m=2, s=-3, A=-2), "S": _u(kg=-1, m=-2, s=3, A=2),
    "Wb": _u(kg=1, m=2, s=-2, A=-1), "T": _u(kg=1, s=-2, A=-1), "H": _u(kg=1, m=2, s=-2, A=-2),
    "l": _u(1e-3, m=3), "L": _u(1e-3, m=3), "degC": _u(1.0, 273.15, K=1),
    "rpm": _u(2.0 * math.pi / 60.0, rad=1, s=-1),
}
PREFIXES = {"Y": 1e24, "Z": 1e21, "E": 1e18, "P": 1e15, "T": 1e12, "G": 1e9, "M": 1e6, "k": 1e3, "h": 1e2,
            "da": 1e1, "d": 1e-1, "c": 1e-2, "m": 1e-3, "u": 1e-6, "n": 1e-9, "p": 1e-12, "f": 1e-15,
            "a": 1e-18}
_NO_PREFIX = {"1", "kg", "deg", "rev", "min", "h", "d", "degC", "rpm", "bar"}

_FACTOR_RE = re.compile(r"^([A-Za-z]+|1)([+-]?\d+)?$")


def _operand(sym: str, whole: str) -> BaseUnit:
    if sym in SYMBOLS:
        return SYMBOLS[sym]
    for p in sorted(PREFIXES, key=len, reverse=True):
        rest = sym[len(p):]
        if sym.startswith(p) and rest in SYMBOLS and rest not in _NO_PREFIX:
            b = SYMBOLS[rest]
            return BaseUnit(b.exponents, b.factor * PREFIXES[p])
    raise UnitError(f"unit {whole!r}: {sym!r} is not a known unit symbol (e.g. m, kg, s, A, K, rad, N, V, Ohm, "
                    f"with an optional SI prefix such as m, k, u)")


def _product(text: str, whole: str) -> BaseUnit:
    text = text.strip()
    if text.startswith("(") and text.endswith(")"):
        return _expression(text[1:-1], whole)
    out = _u()
    if not text:
        raise UnitError(f"unit {whole!r}: empty factor")
    for part in text.split("."):
        m = _FACTOR_RE.match(part)
        if not m:
            raise UnitError(f"unit {whole!r}: factor {part!r} is not a symbol with an optional integer exponent")
        b = _operand(m.group(1), whole)
        if b.offset and (m.group(2) or len(text.split(".")) > 1):
            raise UnitError(f"unit {whole!r}: {m.group(1)} has an offset and cannot be combined")
        out = out * (b ** int(m.group(2) or 1)) if not b.offset else b
    return out


def _expression(text: str, whole: str) -> BaseUnit:
    depth, slash = 0, -1
    for i, ch in enumerate(text):
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise UnitError(f"unit {whole!r}: unbalanced parentheses")
        elif ch == "/" and depth == 0:
            if slash >= 0:
                raise UnitError(f"unit {whole!r}: at most one '/' outside parentheses")
            slash = i
    if depth != 0:
        raise UnitError(f"unit {whole!r}: unbalanced parentheses")
    if slash < 0:
        return _product(text, whole)
    num, den = text[:slash], text[slash + 1:]
    return _product(num, whole) * _product(den, whole).inverse()


def parse_unit(unit: str) -> BaseUnit:
    """The SI base units of a Modelica unit string ("" and "1" are dimensionless)."""
    if not isinstance(unit, str):
        raise UnitError(f"unit {unit!r}: must be a string")
    if unit == "":
        return _u()
    if unit != unit.strip() or " " in unit:
        raise UnitError(f"unit {unit!r}: no spaces allowed (Modelica writes products with '.', e.g. 'N.m')")
    return _expression(unit, unit)


def is_valid_unit(unit: str) -> bool:
    try:
        parse_unit(unit)
        return True
    except UnitError:
        return False


@dataclass(frozen=True)
class DisplayUnit:
    name: str
    factor: float
    offset: float = 0.0


# display units FMI importers show by default (value_display = factor * value + offset)
DISPLAY_UNITS: dict[str, list[DisplayUnit]] = {
    "rad": [DisplayUnit("deg", 180.0 / math.pi)],
    "rad/s": [DisplayUnit("deg/s", 180.0 / math.pi), DisplayUnit("rpm", 60.0 / (2.0 * math.pi))],
    "rad/s2": [DisplayUnit("deg/s2", 180.0 / math.pi)],
}

__all__ = ["BaseUnit", "UnitError", "parse_unit", "is_valid_unit", "DIMS", "DisplayUnit", "DISPLAY_UNITS"]
