"""robofmu.codegen.params: declare a Block's parameters once; get Signals, defaults and symbols from it."""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .block import Signal


@dataclass
class _Entry:
    name: str
    default: np.ndarray
    unit: str
    description: str
    shape: tuple[int, int] | None


class ParamLayout:
    """An ordered set of named parameters.  `symbols()` returns one dense symbolic vector and views.

    Matrices are stored column-major (CasADi's order), so `views[name]` of a (rows, cols) entry is a
    rows x cols symbol reshaped from the flat slice.
    """

    def __init__(self):
        self._entries: list[_Entry] = []

    def add(self, name: str, default, unit: str, description: str, shape: tuple[int, int] | None = None):
        if any(e.name == name for e in self._entries):
            raise ValueError(f"parameter {name} declared twice")
        arr = np.asarray(default, dtype=float)
        if shape is not None:
            arr = np.asarray(arr, dtype=float).reshape(shape)
            flat = arr.ravel(order="F")
        else:
            flat = arr.ravel()
        self._entries.append(_Entry(name, flat, unit, description, shape))
        return self

    def extend(self, other: "ParamLayout"):
        for e in other._entries:
            self.add(e.name, e.default if e.shape is None else e.default.reshape(e.shape, order="F"), e.unit, e.description, e.shape)
        return self

    @property
    def size(self) -> int:
        return int(sum(e.default.size for e in self._entries))

    def names(self) -> list[str]:
        return [e.name for e in self._entries]

    def signals(self) -> list[Signal]:
        return [
            Signal(e.name, int(e.default.size), e.unit, e.description, tuple(float(v) for v in e.default), e.shape)
            for e in self._entries
        ]

    def defaults(self) -> np.ndarray:
        return np.concatenate([e.default for e in self._entries]) if self._entries else np.zeros(0)

    def symbols(self, sym=ca.MX, name: str = "p"):
        """(p, views): p the flat symbol, views[name] the matching slice (matrix-shaped where declared)."""
        p = sym.sym(name, self.size)
        views, k = {}, 0
        for e in self._entries:
            n = e.default.size
            v = p[k : k + n]
            if e.shape is not None:
                v = ca.reshape(v, e.shape[0], e.shape[1])
            views[e.name] = v
            k += n
        return p, views

    def unpack(self, p) -> dict[str, np.ndarray]:
        """Numeric vector -> {name: value (matrix-shaped where declared)}."""
        p = np.asarray(p, dtype=float).ravel()
        if p.size != self.size:
            raise ValueError(f"parameter vector has {p.size} values, layout needs {self.size}")
        out, k = {}, 0
        for e in self._entries:
            n = e.default.size
            v = p[k : k + n]
            out[e.name] = v.reshape(e.shape, order="F") if e.shape is not None else v.copy()
            k += n
        return out
