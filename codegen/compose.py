"""robofmu.codegen.compose: a graph of Blocks wired output -> input, flattened into one ODE.

The monolithic counterpart of a co-simulation: the same instances and connections as a scenario,
but every instance's continuous-time equations (Block.deriv) integrated together, with the
connected inputs following the sources' outputs exactly.  It is the yardstick a co-simulation is
compared against (a high-accuracy integrator on the very same equations).

    comp = compose({"plant": plant_block, "ctrl": ctrl_block}, [("plant.q", "ctrl.q"), ("ctrl.tau", "plant.tau")])
    comp.rhs(t, X, P) -> Xdot        X = the instances' states stacked, P = their parameters stacked
    comp.signals(t, X, P) -> Y       every output and every input of every instance (comp.columns)
    comp.x0(P)                        the consistent initial state (init with the initial inputs)

Connections use the names of the Blocks' signals (a vector name connects every element, an element
name such as "q[2]" one element).  Outputs are evaluated in feedthrough order (an instance whose
outputs depend directly on an input comes after that input's source); a cycle through direct
feedthrough is an algebraic loop and raises ModelError.  Unconnected inputs keep their start values
(or the values given in `inputs`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .block import Block
from .cgen import dense_function
from .errors import ModelError


def map_eval(f: ca.Function, *args) -> list[np.ndarray]:
    """f evaluated at K samples: each arg is a (K, n_i) array (one row per sample) or a 1-D array shared
    by all samples; returns one (K, nnz_out_j) array per output.  The arrays go to CasADi as buffers
    (no copy): converting a 40 001 x 520 numpy array to a DM element by element took 7 s, longer than
    evaluating the function on it."""
    # C-order (K, n) is CasADi's column-major (n, K); the arrays must outlive evaluate()
    args = [np.ascontiguousarray(a, dtype=float) for a in args]
    K = {a.shape[0] for a in args if a.ndim == 2}
    if len(K) != 1:
        raise ValueError(f"map_eval({f.name()}): the per-sample arguments must have one row count, got {sorted(K)}")
    K = K.pop()
    shared = [a.ndim != 2 for a in args]
    dense = all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and \
        all(f.sparsity_out(j).is_dense() for j in range(f.n_out()))
    if not dense:  # the buffer interface takes nonzeros; a sparse signature goes through DMs
        out = f.map(K)(*[a if s else a.T for a, s in zip(args, shared)])
        out = out if isinstance(out, (list, tuple)) else [out]
        return [np.asarray(o, dtype=float).T for o in out]
    m = f.map(K, shared, [False] * f.n_out(), {})
    buf, evaluate = m.buffer()
    for i, a in enumerate(args):
        if a.size != m.nnz_in(i):
            raise ValueError(f"map_eval({f.name()}): argument {f.name_in(i)} has {a.size} values, expected "
                             f"{m.nnz_in(i)} ({f.nnz_in(i)} per sample{'' if shared[i] else f' x {K}'})")
        buf.set_arg(i, memoryview(a))
    outs = [np.empty((K, f.nnz_out(j))) for j in range(f.n_out())]
    for j, o in enumerate(outs):
        buf.set_res(j, memoryview(o))
    evaluate()
    return outs


def _elements(block: Block, group: str) -> list[str]:
    out = []
    for s in getattr(block, group):
        out += s.element_names()
    return out


@dataclass
class Composite:
    blocks: dict[str, Block]
    order: list[str]  # evaluation order of the outputs
    rhs: ca.Function  # (t, X, P) -> Xdot
    signals_fn: ca.Function  # (t, X, P) -> Y
    columns: list[str]  # "instance.variable" per row of Y
    x_slices: dict[str, slice]
    p_slices: dict[str, slice]
    sources: dict = field(default_factory=dict)  # (dst instance, input index) -> (src instance, output index)
    fixed_inputs: dict = field(default_factory=dict)  # instance -> input vector for unconnected inputs

    @property
    def nx(self) -> int:
        return int(self.rhs.size1_in(1))

    def p0(self) -> np.ndarray:
        return np.concatenate([self.blocks[n].p0() for n in self.blocks]) if self.blocks else np.zeros(0)

    def params_with(self, overrides: dict[str, dict] | None = None) -> np.ndarray:
        """P with some instances' parameters replaced by name: {"plant": {"m": [2.1, 0.85]}}."""
        P = self.p0()
        for inst, vals in (overrides or {}).items():
            if inst not in self.blocks:
                raise ModelError("instance", inst, f"not in the composite (instances: {list(self.blocks)})")
            P[self.p_slices[inst]] = self.blocks[inst].params_with(**vals)
        return P

    def x0(self, P=None, t0: float = 0.0) -> np.ndarray:
        """Initial state: init(p, u) per instance with u from the other instances' initial outputs at t0,
        repeated once per instance so that any acyclic chain of dependencies settles (as a master's
        exchanges in initialization mode do)."""
        P = self.p0() if P is None else np.asarray(P, dtype=float)
        u = {n: self._u_start(n) for n in self.blocks}
        x = {}
        for _ in range(len(self.blocks) + 1):
            x = {n: np.asarray(self.blocks[n].init(P[self.p_slices[n]], u[n])).ravel() for n in self.blocks}
            y = {n: np.asarray(self.blocks[n].output(t0, x[n], u[n], P[self.p_slices[n]])).ravel() for n in self.blocks}
            for (dst, i), (src, j) in self.sources.items():
                u[dst][i] = y[src][j]
        return np.concatenate([x[n] for n in self.blocks]) if self.blocks else np.zeros(0)

    def _u_start(self, name: str) -> np.ndarray:
        return np.array(self.fixed_inputs[name], dtype=float)

    def signals(self, t, X, P=None) -> dict[str, np.ndarray]:
        """{column: value(s)} at one time or along a trajectory (t: (K,), X: (K, nx))."""
        P = self.p0() if P is None else np.asarray(P, dtype=float)
        t = np.atleast_1d(np.asarray(t, dtype=float))
        X = np.atleast_2d(np.asarray(X, dtype=float))
        Y, = map_eval(self.signals_fn, t[:, None], X, P)  # (K, ncols)
        return {c: Y[:, k] for k, c in enumerate(self.columns)}


def compose(blocks: dict[str, Block], connections: list, inputs: dict[str, dict] | None = None,
            where: str = "compose") -> Composite:
    """Flatten `blocks` wired by `connections` [(src "inst.out", dst "inst.in"), ...] into one ODE."""
    inputs = inputs or {}
    names = list(blocks)
    outs = {n: _elements(b, "outputs") for n, b in blocks.items()}
    ins = {n: _elements(b, "inputs") for n, b in blocks.items()}
    sources: dict = {}

    def resolve(ref, group, table):
        if not isinstance(ref, str) or "." not in ref:
            raise ModelError(f"{where}: connection", ref, "must be 'instance.variable'")
        inst, var = ref.split(".", 1)
        if inst not in blocks:
            raise ModelError(f"{where}: connection", ref, f"no instance {inst!r} (instances: {names})")
        els = table[inst]
        if var in els:
            return inst, [els.index(var)]
        idx = [k for k, e in enumerate(els) if e.startswith(var + "[")]
        if not idx:
            raise ModelError(f"{where}: connection", ref, f"{inst} has no {group} {var!r}")
        return inst, idx

    for c in connections:
        src, dst = c
        si, sidx = resolve(src, "output", outs)
        di, didx = resolve(dst, "input", ins)
        if len(sidx) != len(didx):
            raise ModelError(f"{where}: connection", list(c), f"sizes differ ({len(sidx)} vs {len(didx)})")
        for a, b in zip(sidx, didx):
            if (di, b) in sources:
                raise ModelError(f"{where}: connection", list(c), f"{di}.{ins[di][b]} is connected twice")
            sources[(di, b)] = (si, a)
    fixed = {}
    for n, b in blocks.items():
        u = b.u0().copy()
        for key, val in inputs.get(n, {}).items():
            sl = b.uslices()
            if key not in sl:
                raise ModelError(f"{where}: {n}.{key}", val, f"not an input of {n} (inputs: {list(sl)})")
            u[sl[key]] = np.broadcast_to(np.asarray(val, dtype=float), (sl[key].stop - sl[key].start,))
        fixed[n] = u

    # feedthrough order: instance i after every source feeding an input that i's outputs depend on
    feeds = {}
    for n, b in blocks.items():
        fo = dense_function(b.output, f"dep_{n}")
        rows, cols = fo.jac_sparsity(0, 2).get_triplet()
        used = sorted(set(int(c_) for c_ in cols))
        feeds[n] = {sources[(n, k)][0] for k in used if (n, k) in sources}
    order, done = [], set()
    while len(order) < len(names):
        ready = [n for n in names if n not in done and feeds[n] <= done]
        if not ready:
            loop = [n for n in names if n not in done]
            raise ModelError(f"{where}: connections", loop, "algebraic loop through direct feedthrough of these instances")
        for n in ready:
            order.append(n)
            done.add(n)

    T = ca.MX.sym("t")
    nxs = {n: blocks[n].nx for n in names}
    nps = {n: blocks[n].np for n in names}
    X = ca.MX.sym("X", sum(nxs.values()))
    P = ca.MX.sym("P", sum(nps.values()))
    xs, ps, x_sl, p_sl = {}, {}, {}, {}
    kx = kp = 0
    for n in names:
        x_sl[n], p_sl[n] = slice(kx, kx + nxs[n]), slice(kp, kp + nps[n])
        xs[n], ps[n] = X[kx:kx + nxs[n]], P[kp:kp + nps[n]]
        kx += nxs[n]
        kp += nps[n]
    y: dict = {}

    def u_of(n, final: bool):
        parts = []
        for k in range(blocks[n].nu):
            if (n, k) in sources:
                s, j = sources[(n, k)]
                parts.append(y[s][j] if s in y else ca.MX(0.0))  # not yet needed: no feedthrough
            else:
                parts.append(ca.MX(float(fixed[n][k])))
        return ca.vertcat(*parts) if parts else ca.MX(0, 1)

    for n in order:
        y[n] = blocks[n].output(T, xs[n], u_of(n, False), ps[n])
    us = {n: u_of(n, True) for n in names}
    xdot = ca.vertcat(*[blocks[n].deriv(T, xs[n], us[n], ps[n]) for n in names if nxs[n]]) if any(nxs.values()) \
        else ca.MX(0, 1)
    rhs = ca.Function("composite_rhs", [T, X, P], [xdot], ["t", "X", "P"], ["Xdot"])
    cols, rows = [], []
    for n in names:
        cols += [f"{n}.{e}" for e in outs[n]] + [f"{n}.{e}" for e in ins[n]]
        rows += [y[n], us[n]]
    sig = ca.Function("composite_signals", [T, X, P], [ca.vertcat(*rows)], ["t", "X", "P"], ["Y"])
    return Composite(dict(blocks), order, rhs, sig, cols, x_sl, p_sl, sources, fixed)


__all__ = ["Composite", "compose"]
