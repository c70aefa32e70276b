"""robofmu.cosim.analysis: how large a communication step any FMU graph takes, per ordering.

A co-simulation with a fixed communication step h is a discrete-time system.  Around an operating
point every instance i is, for one step, a linear map

    x_i+ = A_i x_i + B_i u_i          (doStep over [t, t + h] with its inputs u_i held)
    y_i  = C_i x_i + D_i u_i          (its connected outputs at an exchange, for its current inputs)

over its connected Real inputs and outputs (unconnected inputs are constant, Integer and Boolean links
have no derivative).  The master's exchange is then replayed on these maps exactly as cosim/master.py
executes it: Jacobi reads every output with the inputs still held from the previous step, then sets
every input; Gauss-Seidel moves the links in the master's own feedthrough order (a read sees whatever
inputs its instance holds at that moment, so a missing dependency shows up as the delay it causes);
gauss-seidel-pc saves the states, steps with u_k, exchanges at t + h, restores and steps with
(u_k + u~_k+1)/2.  The state of the composed map is every instance's x and the inputs the links
hold; its Jacobian's spectral radius rho(h) decides: h is stable when rho(h) <= exp(1.5 g h) + NEUTRAL,
g the growth rate the loop itself has at that point (ln rho / h at a step 32 times smaller; 0 at an
equilibrium), and `limit_s` is the largest stable h (bracketed from the scenario's step by doubling
or halving, then bisected to 1 %).  Only instances on a cycle of the connection graph take part: the
map is block-triangular over the graph's strongly connected components, and an instance outside
every cycle (a source, a sink) changes no eigenvalue of a loop.

How each instance is linearized (`method` in the report):

  fmu-state       robofmu FMUs: the step by central finite differences in every state and input,
                  the states set by editing the serialized FMU state (robofmu.fmu.state; documented
                  in docs/fmu.md), the outputs from the same perturbations: the map of the FMU's own
                  integrator or sampled update, whatever it is
  model-exchange  a Model Exchange instance (the master integrates it to its tolerance): x' = Ac x + Bc u,
                  y = C x + D u by central differences of its derivatives and outputs, the step its exact
                  zero-order-hold discretization (matrix exponential)
  identified      any other Co-Simulation FMU with get/set FMU state: its input -> output map over
                  communication steps from impulse responses (central differences around the saved
                  FMU state), realized by the Ho-Kalman / eigensystem realization algorithm; the
                  realized states stand for the FMU's own (only the part the loop can excite and see)
  (not analysed)  an FMU without get/set FMU state (PythonFMU, ...): named in the report, its loops
                  are not analysed, nothing is guessed

The operating points are the state after initialization ("start") and, with `at`, the states a run
of the graph with the scenario's ordering and step reaches at the given times, and those the models'
providers add; the instances are restored from their saved FMU state before every evaluation.  A loop
with an FMU whose outputs have no declared derivatives (maxOutputDerivativeOrder 0: they may be held
between samples, with memory of the last one, as a digital controller's) is linearized one
communication step of the analysed h after the point, when that memory is filled.
The coordinates on which the map acts as a multiple of the identity (the decoupled weights of an
adaptive law) are split off exactly before the eigenvalue problem (reduced_eigenvalues).
"""
from __future__ import annotations

import ctypes
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from ..codegen.errors import RobofmuError
from .master import ORDERINGS, REAL

NEUTRAL = 1e-7  # a spectral radius up to bound + NEUTRAL counts as stable (finite-difference noise, undamped modes)
TOL = 0.01  # relative resolution of limit_s
H_MIN = 1e-7
H_MAX = 10.0
GROWTH_FACTOR = 32  # g is measured at h / GROWTH_FACTOR


class AnalysisError(RobofmuError):
    pass


class SetupError(AnalysisError):
    """An instance could not be instantiated or initialized (nothing was analysed)."""

    def __init__(self, instance: str | None, message: str):
        self.instance, self.message = instance, message
        super().__init__(message)


# ---------------------------------------------------------------------------------------------
# one instance's linear step map


@dataclass
class LinearStep:
    """x+ = A x + B u, y = C x + D u of one instance for one communication step (module docstring)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    method: str


def _eps(v: float) -> float:
    """Central differences: truncation ~ eps^2, rounding ~ 1e-16 / eps."""
    return 1e-6 * max(1.0, abs(v))


def _eps_forward(v: float) -> float:
    """Forward differences: truncation ~ eps, rounding ~ 1e-16 / eps, both ~ 1e-8 here."""
    return 1e-8 * max(1.0, abs(v))


FORWARD_ABOVE = 200  # states of one FMU above which its state columns are taken by forward differences


class _Port:
    """Raw get/set of a list of Real elements (value references, FMI 3 arrays counted whole) of one instance."""

    def __init__(self, inst, elems):
        from .master import _arr, _vrarr

        self.inst = inst
        self.vrs = [e.vr for e in elems]
        self.n = sum(e.count for e in elems)
        self.vr = _vrarr(self.vrs)
        self.buf = _arr(REAL, self.n)
        self.view = np.frombuffer(self.buf, dtype=np.float64, count=self.n)
        s = inst.slave
        c, vr, nvr, buf, n = s.component, self.vr, len(self.vrs), self.buf, self.n
        g, f = inst.getter(REAL), inst.setter(REAL)
        if inst.fmi == 2:
            self._get, self._set = (lambda: g(c, vr, nvr, buf)), (lambda: f(c, vr, nvr, buf))
        else:
            self._get, self._set = (lambda: g(c, vr, nvr, buf, n)), (lambda: f(c, vr, nvr, buf, n))

    def get(self) -> np.ndarray:
        if self.n:
            self._get()
        return self.view.copy()

    def set(self, values) -> None:
        if self.n:
            self.view[:] = values
            self._set()


class _Node:
    """One instance of the analysed graph: its connected Real inputs and outputs, FMU state and step."""

    def __init__(self, inst, in_elems, out_elems):
        self.inst = inst
        self.name = inst.name
        self.in_elems, self.out_elems = in_elems, out_elems
        self.in_names = [n for e in in_elems for n in e.names]
        self.out_names = [n for e in out_elems for n in e.names]
        self.me = bool(getattr(inst, "me", False))
        cs = getattr(inst, "interface", None) or inst.md.coSimulation
        self.can_state = bool(getattr(cs, "canGetAndSetFMUstate", False))
        self.can_serialize = bool(getattr(cs, "canSerializeFMUstate", False))
        self.robofmu = str(getattr(inst.md, "generationTool", "") or "").lower().startswith("robofmu")
        self.nx_declared = len(getattr(inst.md, "derivatives", None) or [])
        # outputs declared without derivatives (maxOutputDerivativeOrder 0) may be held between samples, with
        # memory of the last one (a digital controller): such an FMU is linearized one step after the point
        self.sampled = (not self.me and int(getattr(cs, "maxOutputDerivativeOrder", 0) or 0) < 1
                        and bool(self.in_elems))
        if not self.can_state:
            self.method, self.reason = None, "no FMU state (canGetAndSetFMUstate is false): it cannot be restored " \
                                              "after a perturbation"
        elif self.me:
            self.method, self.reason = "model-exchange", ""
        elif self.robofmu and self.can_serialize and _state_protocol() is not None:
            self.method, self.reason = "fmu-state", ""
        else:
            self.method, self.reason = "identified", ""
        self.inputs = self.outputs = None
        self._st = ctypes.c_void_p()

    # -- raw calls ---------------------------------------------------------------------------------

    def bind(self):
        self.inputs = _Port(self.inst, self.in_elems)
        self.outputs = _Port(self.inst, self.out_elems)
        self.step = self.inst.stepper()

    def save(self):
        s = self.inst.slave
        if self.inst.fmi == 2:
            s.fmi2GetFMUstate(s.component, ctypes.byref(self._st))
        else:
            s.fmi3GetFMUState(s.component, ctypes.byref(self._st))
        if self.me:
            self._snap = self.inst.integrator.snapshot()

    def restore(self, st=None):
        s = self.inst.slave
        st = self._st if st is None else st
        if self.inst.fmi == 2:
            s.fmi2SetFMUstate(s.component, st)
        else:
            s.fmi3SetFMUState(s.component, st)
        if self.me and st is self._st and getattr(self, "_snap", None) is not None:
            self.inst.integrator.restore(self._snap)

    def free(self):
        s = self.inst.slave
        if self._st.value and s is not None:
            try:
                (s.fmi2FreeFMUstate if self.inst.fmi == 2 else s.fmi3FreeFMUState)(s.component, ctypes.byref(self._st))
            except Exception:  # noqa: BLE001
                pass
        self._st = ctypes.c_void_p()

    def serialize(self) -> bytes:
        """The saved FMU state (save()) as bytes."""
        s = self.inst.slave
        size = ctypes.c_size_t()
        if self.inst.fmi == 2:
            s.fmi2SerializedFMUstateSize(s.component, self._st, ctypes.byref(size))
            buf = (ctypes.c_char * size.value)()
            s.fmi2SerializeFMUstate(s.component, self._st, buf, size)
        else:
            s.fmi3SerializedFMUStateSize(s.component, self._st, ctypes.byref(size))
            buf = (ctypes.c_uint8 * size.value)()
            s.fmi3SerializeFMUState(s.component, self._st, buf, size)
        return bytes(buf)

    def set_serialized(self, data: bytes) -> None:
        """Make the instance's state the one serialized in `data`."""
        s = self.inst.slave
        st = ctypes.c_void_p()
        if self.inst.fmi == 2:
            buf = (ctypes.c_char * len(data)).from_buffer_copy(data)
            s.fmi2DeSerializeFMUstate(s.component, buf, len(data), ctypes.byref(st))
        else:
            buf = (ctypes.c_uint8 * len(data)).from_buffer_copy(data)
            s.fmi3DeserializeFMUState(s.component, buf, len(data), ctypes.byref(st))
        try:
            self.restore(st)
        finally:
            (s.fmi2FreeFMUstate if self.inst.fmi == 2 else s.fmi3FreeFMUState)(s.component, ctypes.byref(st))

    # -- linearization -----------------------------------------------------------------------------

    def linearize(self, t: float, h: float) -> LinearStep:
        """The instance's map at its current state (saved and restored here; the instance ends where it was)."""
        self.save()
        try:
            if self.method == "fmu-state":
                try:
                    _state_protocol().parse_state(self.serialize())
                except RobofmuError:  # an older robofmu FMU: its state is not format 5
                    self.method = "identified"
            if self.method == "fmu-state":
                return self._by_state(t, h)
            if self.method == "model-exchange":
                return self._model_exchange(t, h)
            return self._identified(t, h)
        finally:
            self.restore()
            self.free()

    def _by_state(self, t, h) -> LinearStep:
        """Finite differences of the step through the editable serialized state (module docstring).

        An FMU with many states is first linearized column by column (forward differences); the coordinates on
        which its step acts as d I (the decoupled network weights of an adaptive law) and the few directions V
        in which they reach its other states and its outputs are then remembered, and later linearizations
        probe only the other states, V and one random direction orthogonal to V, which must show no coupling
        (else every column is taken again): a few dozen steps instead of thousands, the same matrices."""
        proto = _state_protocol()
        base = self.serialize()
        ed = _StateEditor(self, base, proto.parse_state(base))
        x0 = ed.x0
        u0 = self.inputs.get()
        nx, nu, ny = x0.size, u0.size, self.outputs.n

        def run():
            y = self.outputs.get()
            self.step(t, h)
            return y, ed.read_x()

        try:
            A = C = None
            if nx > FORWARD_ABOVE and getattr(self, "_structure", None) is not None:
                A, C = self._structured(ed, x0, run)
            if A is None:
                A, C = self._columns(ed, x0, run, nx > FORWARD_ABOVE)
                if nx > FORWARD_ABOVE:
                    self._structure = _group_structure(A, C)
            B, D = np.zeros((nx, nu)), np.zeros((ny, nu))
            for j in range(nu):
                e = _eps(u0[j])
                res = []
                for sgn in (1.0, -1.0):
                    ed.load()
                    u = u0.copy()
                    u[j] += sgn * e
                    self.inputs.set(u)
                    res.append(run())
                D[:, j] = (res[0][0] - res[1][0]) / (2 * e)
                B[:, j] = (res[0][1] - res[1][1]) / (2 * e)
            ed.load()
        finally:
            ed.free()
        return LinearStep(A, B, C, D, "fmu-state")

    def _columns(self, ed, x0, run, forward: bool) -> tuple:
        """A, C column by column (forward or central differences)."""
        nx, ny = x0.size, self.outputs.n
        A, C = np.zeros((nx, nx)), np.zeros((ny, nx))
        if forward:
            ed.load()
            y0, xn0 = run()
        for j in range(nx):
            if forward:
                e = _eps_forward(x0[j])
                ed.load(j, x0[j] + e)
                yp, xp = run()
                C[:, j], A[:, j] = (yp - y0) / e, (xp - xn0) / e
            else:
                e = _eps(x0[j])
                ed.load(j, x0[j] + e)
                yp, xp = run()
                ed.load(j, x0[j] - e)
                ym, xm = run()
                C[:, j], A[:, j] = (yp - ym) / (2 * e), (xp - xm) / (2 * e)
        return A, C

    def _structured(self, ed, x0, run) -> tuple:
        """A, C from the remembered structure (see _by_state), or (None, None) when the check probe fails."""
        groups, rest = self._structure
        nx, ny = x0.size, self.outputs.n
        A, C = np.zeros((nx, nx)), np.zeros((ny, nx))
        ed.load()
        y0, xn0 = run()
        for j in rest:
            e = _eps_forward(x0[j])
            ed.load(j, x0[j] + e)
            yp, xp = run()
            C[:, j], A[:, j] = (yp - y0) / e, (xp - xn0) / e
        rng = np.random.default_rng(len(rest))
        for g, V in groups:
            scale = 1e-6 * max(1.0, float(np.max(np.abs(x0[g]))))
            # the check direction: orthogonal to V inside the group
            w = rng.standard_normal(g.size)
            if V.shape[1]:
                w -= V @ (V.T @ w)
            w /= np.linalg.norm(w)
            probes = [V[:, k] for k in range(V.shape[1])] + [w]
            out = []
            for v in probes:
                x = x0.copy()
                x[g] += scale * v
                ed.load_x(x)
                yp, xp = run()
                out.append(((xp - xn0) / scale, (yp - y0) / scale))
            dx_w, dy_w = out[-1]
            d = float(w @ dx_w[g])
            others = np.setdiff1d(np.arange(nx), g)
            leak = max(float(np.max(np.abs(dx_w[others]))) if others.size else 0.0,
                       float(np.max(np.abs(dy_w))) if dy_w.size else 0.0)
            ref = max(1.0, float(np.max(np.abs(A[:, rest]))) if rest.size else 1.0)
            # inside the group: d w within the tolerance that made it a group (a member whose own rate differs,
            # equal only at the step the structure was learned at, shows here)
            spread = float(np.max(np.abs(dx_w[g] - d * w)))
            if not (np.isfinite(leak) and np.isfinite(spread)) or leak > 1e-6 * ref \
                    or spread > 2 * _diag_tol(d, 1e-3) * float(np.max(np.abs(w))):
                self._structure = None
                return None, None
            # A[:, g] is still zero here: its coupling out of the group, then d on its diagonal
            gs = slice(int(g[0]), int(g[-1]) + 1) if g[-1] - g[0] + 1 == g.size else g  # contiguous: a view
            if V.shape[1]:
                AX = np.column_stack([o[0] for o in out[:-1]])  # A[:, g] V
                CY = np.column_stack([o[1] for o in out[:-1]])  # C[:, g] V
                AX[g] = 0.0  # inside the group the map is d I (checked above): only its coupling out of it
                A[:, gs] = AX @ V.T
                C[:, gs] = CY @ V.T
            A[g, g] = d
        return A, C

    def _model_exchange(self, t, h) -> LinearStep:
        """A Model Exchange instance: the master integrates it to its tolerance, so its step is the exact
        solution of its linearization, x' = Ac x + Bc u (held), y = C x + D u, taken by central differences of
        its derivatives and outputs in Continuous-Time Mode after the communication point's event iteration;
        discretized with the matrix exponential of [[Ac, Bc], [0, 0]] h."""
        from scipy.linalg import expm

        integ = self.inst.integrator
        m = integ.m
        m.set_time(t)
        x0 = np.asarray(integ._iterate(t), dtype=float).copy() if m.nx else np.zeros(0)
        m.enter_continuous_time_mode()
        u0 = self.inputs.get()
        nx, nu, ny = x0.size, u0.size, self.outputs.n

        def f(x, u):
            if nx:
                m.set_states(x)
            self.inputs.set(u)
            d = np.asarray(m.derivatives(), dtype=float).copy() if nx else np.zeros(0)
            return d, self.outputs.get()

        def central(v0, at):  # columns of (derivatives, outputs) in v, with f(at(v)) for v around v0
            dd, yy = np.zeros((nx, v0.size)), np.zeros((ny, v0.size))
            for j in range(v0.size):
                e = _eps(v0[j])
                vp, vm = v0.copy(), v0.copy()
                vp[j] += e
                vm[j] -= e
                (dp, yp), (dm, ym) = f(*at(vp)), f(*at(vm))
                dd[:, j], yy[:, j] = (dp - dm) / (2 * e), (yp - ym) / (2 * e)
            return dd, yy

        Ac, C = central(x0, lambda x: (x, u0))
        Bc, D = central(u0, lambda u: (x0, u))
        aug = np.zeros((nx + nu, nx + nu))
        aug[:nx, :nx], aug[:nx, nx:] = Ac, Bc
        E = expm(aug * h)
        return LinearStep(E[:nx, :nx], E[:nx, nx:], C, D, "model-exchange")

    def _identified(self, t, h) -> LinearStep:
        """Impulse responses over K steps (central differences), realized (Ho-Kalman / ERA)."""
        u0 = self.inputs.get()
        nu, ny = u0.size, self.outputs.n
        # enough Markov parameters for the declared states (or a guess), then more while the Hankel matrix
        # is still of full rank
        guess = max(self.nx_declared, 2)
        K = 2 * (int(math.ceil(guess / max(1, min(nu, ny)))) + 2) + 1
        for _ in range(6):
            M = self._markov(t, h, u0, K)
            r = (K - 1) // 2
            lin, full = _realize(M, r, ny, nu)
            if not full or K > 2000:
                return lin
            K = 2 * K + 1
        return lin

    def _markov(self, t, h, u0, K) -> list:
        """[M_0, ..., M_K]: y_k's response to a unit input at step 0 only (M_0 = D, M_k = C A^(k-1) B)."""
        nu, ny = u0.size, self.outputs.n

        def response(u_first):
            self.restore()
            ys = []
            for k in range(K + 1):
                self.inputs.set(u_first if k == 0 else u0)
                ys.append(self.outputs.get())
                if k < K:
                    self.step(t + k * h, h)
            return np.array(ys)

        M = np.zeros((K + 1, ny, nu))
        for j in range(nu):
            e = _eps(u0[j])
            up, um = u0.copy(), u0.copy()
            up[j] += e
            um[j] -= e
            M[:, :, j] = (response(up) - response(um)) / (2 * e)
        self.restore()
        self.inputs.set(u0)
        return [M[k] for k in range(K + 1)]


class _StateEditor:
    """x of one serialized robofmu FMU state (robofmu.fmu.state's format), edited in place and loaded into the
    instance fast: one preallocated buffer, the checksum recomputed (CRC-32, as zlib computes it), one FMU state
    object reused by deserialization; x after a step read from a serialization into a second buffer."""

    def __init__(self, node, base: bytes, info):
        import zlib

        self._crc = zlib.crc32
        self.node, self.n = node, len(base)
        self.base = bytes(base)
        self.buf = bytearray(base)
        self.cbuf = (ctypes.c_char * self.n).from_buffer(self.buf)
        off, nx = info.offset("x"), info.nx
        self.x = np.frombuffer(self.buf, dtype="<f8", count=nx, offset=off)
        self.x0 = self.x.astype(float).copy()
        self.out = bytearray(self.n)
        self.cout = (ctypes.c_char * self.n).from_buffer(self.out)
        self.xout = np.frombuffer(self.out, dtype="<f8", count=nx, offset=off)
        self.st = ctypes.c_void_p()
        s = node.inst.slave
        if node.inst.fmi == 2:
            self._deser = lambda: s.fmi2DeSerializeFMUstate(s.component, self.cbuf, self.n, ctypes.byref(self.st))
            self._set = lambda: s.fmi2SetFMUstate(s.component, self.st)
            self._get = lambda: s.fmi2GetFMUstate(s.component, ctypes.byref(self.st))
            self._ser = lambda: s.fmi2SerializeFMUstate(s.component, self.st, self.cout, self.n)
            self._free = lambda: s.fmi2FreeFMUstate(s.component, ctypes.byref(self.st))
        else:
            ubuf = (ctypes.c_uint8 * self.n).from_buffer(self.buf)
            uout = (ctypes.c_uint8 * self.n).from_buffer(self.out)
            self._deser = lambda: s.fmi3DeserializeFMUState(s.component, ubuf, self.n, ctypes.byref(self.st))
            self._set = lambda: s.fmi3SetFMUState(s.component, self.st)
            self._get = lambda: s.fmi3GetFMUState(s.component, ctypes.byref(self.st))
            self._ser = lambda: s.fmi3SerializeFMUState(s.component, self.st, uout, self.n)
            self._free = lambda: s.fmi3FreeFMUState(s.component, ctypes.byref(self.st))

    def load(self, j: int | None = None, value: float = 0.0) -> None:
        """The instance in the base state, with x[j] = value."""
        self.buf[:] = self.base
        if j is not None:
            self.x[j] = value
        self._seal()

    def load_x(self, x) -> None:
        """The instance in the base state with this x."""
        self.buf[:] = self.base
        self.x[:] = x
        self._seal()

    def _seal(self) -> None:
        self.buf[24:28] = b"\0\0\0\0"
        self.buf[24:28] = (self._crc(self.buf) & 0xFFFFFFFF).to_bytes(4, "little")
        self._deser()
        self._set()

    def read_x(self) -> np.ndarray:
        """x of the instance's current state."""
        self._get()
        self._ser()
        return self.xout.astype(float)

    def free(self) -> None:
        if self.st.value:
            self._free()


def _group_structure(A: np.ndarray, C: np.ndarray) -> tuple | None:
    """([(group indices g, V: the directions of g that reach the other states and the outputs)], the other
    indices) of one FMU's step map, or None when it has no such group."""
    groups = _scalar_groups(A)
    if not groups:
        return None
    nx = A.shape[0]
    out = []
    in_group = np.zeros(nx, dtype=bool)
    for g in groups:
        in_group[g] = True
        others = np.setdiff1d(np.arange(nx), g)
        Ag = np.vstack([A[np.ix_(others, g)], C[:, g]])
        if Ag.size:
            _, sv, Vt = np.linalg.svd(Ag, full_matrices=False)
            keep = sv > 1e-9 * max(float(sv.max()) if sv.size else 0.0, 1e-300)
            V = Vt[keep].T
        else:
            V = np.zeros((g.size, 0))
        out.append((g, V))
    return out, np.nonzero(~in_group)[0]


def _realize(M: list, r: int, ny: int, nu: int, rtol: float = 1e-7) -> tuple:
    """(LinearStep, full rank) from Markov parameters M_0..M_2r by the eigensystem realization algorithm."""
    D = M[0]
    if r < 1 or ny == 0 or nu == 0:
        return LinearStep(np.zeros((0, 0)), np.zeros((0, nu)), np.zeros((ny, 0)), D, "identified"), False
    H0 = np.block([[M[i + j + 1] for j in range(r)] for i in range(r)])
    H1 = np.block([[M[i + j + 2] for j in range(r)] for i in range(r)])
    U, s, Vt = np.linalg.svd(H0)
    if s.size == 0 or s[0] == 0.0:
        return LinearStep(np.zeros((0, 0)), np.zeros((0, nu)), np.zeros((ny, 0)), D, "identified"), False
    n = int(np.sum(s > rtol * s[0]))
    full = n >= min(H0.shape) - min(ny, nu) + 1  # no rank drop: a larger Hankel matrix may see more states
    Ur, sr, Vr = U[:, :n], s[:n], Vt[:n, :].T
    si = 1.0 / np.sqrt(sr)
    A = (si[:, None] * (Ur.T @ H1 @ Vr)) * si[None, :]
    sq = np.sqrt(sr)
    B = (sq[:, None] * Vr.T)[:, :nu]
    C = (Ur * sq[None, :])[:ny, :]
    return LinearStep(A, B, C, D, "identified"), full


_PROTO = False


def _state_protocol():
    """robofmu.fmu.state (read_x, replace_x) if this robofmu has it, else None."""
    global _PROTO
    if _PROTO is False:
        try:
            from ..fmu import state as proto

            _PROTO = proto if hasattr(proto, "read_x") and hasattr(proto, "replace_x") else None
        except ImportError:
            _PROTO = None
    return _PROTO


# ---------------------------------------------------------------------------------------------
# the master's exchange replayed on the linear maps


@dataclass
class Composed:
    """The Jacobian M of one communication step of a loop, over Z = [every instance's x, the held inputs]."""

    M: np.ndarray
    labels: list  # per coordinate of Z: ("state", instance, index) or ("input", "src.out -> dst.in")
    nx: int  # coordinates of Z that are states (the rest are held inputs)


class _Lin:
    """A linear function of Z (a matrix with Z's columns)."""


def compose(nodes: list, lin: dict, links: list, ordering: str) -> Composed:
    """Z+ = M Z for one step of `ordering` (module docstring).  nodes: the loop's _Nodes; lin: {name:
    LinearStep}; links: [(src node, src output indices, dst node, dst input indices, label)] in the
    master's order for this ordering (Gauss-Seidel: its feedthrough order).

    Every quantity is a matrix over Z's columns.  An instance's state is either its own block of Z ("sel") or
    one step of it, A x + B u ("step", kept as B u with A applied where it is read), so that no product with a
    large A is formed beyond C A (its few output rows) and A itself."""
    xoff, nxs = {}, 0
    for n in nodes:
        xoff[n.name] = nxs
        nxs += lin[n.name].A.shape[0]
    held = []  # (dst node, input index, label)
    for s, si, d, di, label in links:
        for a, b in zip(si, di):
            held.append((d.name, b, f"{label[0]}{s.out_names[a]} -> {d.name}.{d.in_names[b]}"))
    hpos = {(d, b): nxs + k for k, (d, b, _) in enumerate(held)}
    nz = nxs + len(held)

    def cols(name):
        return slice(xoff[name], xoff[name] + lin[name].A.shape[0])

    def held_inputs():
        u = {}
        for n in nodes:
            m = np.zeros((lin[n.name].B.shape[1], nz))
            for b in range(m.shape[0]):
                if (n.name, b) in hpos:
                    m[b, hpos[(n.name, b)]] = 1.0
            u[n.name] = m
        return u

    def out(name, x, u):
        L = lin[name]
        y = L.D @ u
        if x[0] == "sel":
            y[:, cols(name)] += L.C
        else:  # C (A x + B u')
            y[:, cols(name)] += L.C @ L.A
            y += L.C @ x[1]
        return y

    def exchange(x, u, jacobi):
        u = {k: v.copy() for k, v in u.items()}
        if jacobi:
            ys = [(out(s.name, x[s.name], u[s.name]), si, d, di) for s, si, d, di, _ in links]
            for y, si, d, di in ys:
                u[d.name][di] = y[si]
        else:
            for s, si, d, di, _ in links:
                y = out(s.name, x[s.name], u[s.name])
                u[d.name][di] = y[si]
        return u

    def step(u):
        return {n.name: ("step", lin[n.name].B @ u[n.name]) for n in nodes}

    X = {n.name: ("sel",) for n in nodes}
    u0 = held_inputs()
    if ordering == "jacobi":
        u1 = exchange(X, u0, True)
    elif ordering == "gauss-seidel":
        u1 = exchange(X, u0, False)
    else:
        uk = exchange(X, u0, False)
        ut = exchange(step(uk), uk, False)
        u1 = {k: 0.5 * (uk[k] + ut[k]) for k in uk}
    M = np.zeros((nz, nz))
    for n in nodes:
        r = cols(n.name)
        M[r, :] = lin[n.name].B @ u1[n.name]
        M[r, r] += lin[n.name].A
    for k, (d, b, _) in enumerate(held):
        M[nxs + k, :] = u1[d][b]
    labels = [("state", n.name, i) for n in nodes for i in range(lin[n.name].A.shape[0])]
    labels += [("input", lab) for _, _, lab in held]
    # held inputs that nothing reads before it is overwritten (a proper Gauss-Seidel order) add only zero
    # eigenvalues: keep the coordinates that the step reads
    keep = np.ones(nz, dtype=bool)
    for k in range(nxs, nz):
        keep[k] = bool(np.any(M[:, k] != 0.0))
    idx = np.nonzero(keep)[0]
    return Composed(M[np.ix_(idx, idx)], [labels[i] for i in idx], nxs)


# ---------------------------------------------------------------------------------------------
# eigenvalues


def _diag_tol(d0: float, rtol: float) -> float:
    """How far a diagonal entry may be from d0 and still count as equal: rtol of d0's distance from 1 (a step
    map's diagonal is 1 - h rate + ...: rtol of the rate, however small the step), at most 1e-6 and at least
    1e-11 (finite-difference rounding), relative to max(1, |d0|)."""
    scale = max(1.0, abs(d0))
    return max(1e-11 * scale, min(1e-6 * scale, rtol * abs(1.0 - d0)))


def _scalar_groups(M: np.ndarray, min_size: int = 24, rtol: float = 1e-3) -> list:
    """Index sets g on which M acts as d I (diagonal entries equal within _diag_tol, zero off-diagonal entries
    among them): the coordinates reduced_eigenvalues splits off."""
    n = M.shape[0]
    if n < 2 * min_size:
        return []
    d = np.diag(M)
    order = np.argsort(d, kind="stable")
    groups, start = [], 0
    for k in range(1, n + 1):
        if k == n or abs(d[order[k]] - d[order[start]]) > _diag_tol(float(d[order[start]]), rtol):
            g = np.sort(order[start:k])
            if g.size >= min_size:
                g = _uncoupled(M, g)
                if g.size >= min_size:
                    groups.append(g)
            start = k
    return groups


def _uncoupled(M: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The members of a run g of equal diagonal entries that no other member couples to: the states whose
    diagonal happens to be close to d (at a small step every diagonal is close to 1) leave, the most coupled
    first (a decoupled weight is coupled only to the few states of its joint's law, each of which is coupled to
    all of that joint's weights), until no coupling is left among the rest."""
    sub = M[np.ix_(g, g)] != 0.0
    np.fill_diagonal(sub, False)
    sub |= sub.T
    deg = sub.sum(axis=0)
    keep = np.ones(g.size, dtype=bool)
    while True:
        top = int(deg[keep].max()) if keep.any() else 0
        if top == 0:
            return g[keep]
        out = keep & (deg == top)
        keep &= ~out
        deg = deg - sub[:, out].sum(axis=1)


def reduced_eigenvalues(M: np.ndarray, groups: list, rtol: float = 1e-12, vectors: bool = True) -> tuple:
    """(eigenvalues, eigenvectors of the coupled part, its basis T): eig(M) with the coordinate groups g on
    which M acts as d I split off exactly.

    For a group g, M maps the orthogonal complement of V = span(M[g, others], M[others, g]^T) within g onto
    itself times d and nothing else reaches it or leaves it, so eig(M) = eig(T^T M T) over the rest and
    the V's, together with d repeated."""
    m = M.shape[0]
    if not groups:
        if not vectors:
            return np.linalg.eigvals(M), None, None
        w, v = np.linalg.eig(M)
        return w, v, np.eye(m)
    in_group = np.zeros(m, dtype=bool)
    for g in groups:
        in_group[g] = True
    rest = np.nonzero(~in_group)[0]
    cols = [np.eye(m)[:, rest]]
    extra = []
    for g in groups:
        others = np.setdiff1d(np.arange(m), g)
        d = float(np.median(np.diag(M)[g]))
        Ag = np.hstack([M[np.ix_(g, others)], M[np.ix_(others, g)].T])
        U, sv, _ = np.linalg.svd(Ag, full_matrices=False)
        keep = sv > math.sqrt(rtol) * max(float(sv.max()) if sv.size else 0.0, 1e-300)
        Q = np.zeros((m, int(keep.sum())))
        Q[g] = U[:, keep]
        cols.append(Q)
        extra.append(np.full(g.size - int(keep.sum()), d, dtype=complex))
    T = np.hstack(cols)
    if not vectors:
        return np.concatenate([np.linalg.eigvals(T.T @ M @ T)] + extra), None, T
    w, v = np.linalg.eig(T.T @ M @ T)
    return np.concatenate([w] + extra), v, T


def spectrum(comp: Composed, modes: int = 0) -> tuple:
    """(eigenvalues, modes): the `modes` largest of the coupled part as [(|lambda|, lambda, {owner: share})],
    owner an instance (its states) or a connection (the input it holds)."""
    M = comp.M
    if M.size == 0:
        return np.zeros(0, dtype=complex), []
    if not np.all(np.isfinite(M)):
        return np.array([np.inf + 0j]), []
    groups = _scalar_groups(M)
    from .blas import one_blas_thread

    with one_blas_thread():
        if not modes:
            return reduced_eigenvalues(M, groups, vectors=False)[0], []
        w, v, T = reduced_eigenvalues(M, groups)
    k = v.shape[1]
    owners = [lab[1] for lab in comp.labels]
    names = list(dict.fromkeys(owners))
    idx = np.array([names.index(o) for o in owners])
    out = []
    for j in np.argsort(-np.abs(w[:k]))[:modes]:
        vec = np.abs(T @ v[:, j]) ** 2
        sh = np.bincount(idx, weights=vec, minlength=len(names)) / (float(vec.sum()) or 1.0)
        out.append((float(abs(w[j])), complex(w[j]), {n: float(x) for n, x in zip(names, sh) if x > 0}))
    return w, out


def rho(w: np.ndarray) -> float:
    return float(np.max(np.abs(w))) if w.size else 0.0


# ---------------------------------------------------------------------------------------------
# the graph


def _sccs(nodes: list, edges: set) -> list:
    """Strongly connected components (Tarjan) of a directed graph, as lists of node names in `nodes` order."""
    index, low, on, stack, out = {}, {}, set(), [], []
    succ = {n: [b for a, b in edges if a == n] for n in nodes}
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            out.append(sorted(comp, key=nodes.index))

    for v in nodes:
        if v not in index:
            visit(v)
    return out


@dataclass
class Point:
    name: str
    time: float
    states: dict = field(default_factory=dict)  # node name -> saved FMU state (c_void_p)


class GraphAnalysis:
    """The linearized co-simulation of a scenario graph (module docstring); close() frees the FMUs."""

    def __init__(self, sc, fmus: dict, starts: dict | None = None, name: str = "start"):
        """starts: {instance: {variable: value}} over the scenario's start values (an operating point that a
        provider names, e.g. a robot plant started on its trajectory); name: the name of its start point."""
        import copy

        from .run import make_master

        if starts:
            sc = copy.copy(sc)
            sc.instances = {n: copy.copy(i) for n, i in sc.instances.items()}
            for n, vals in starts.items():
                sc.instances[n].start = {**sc.instances[n].start, **vals}
        self.sc = sc
        self.start_name = name
        self.master = make_master(sc, fmus, record=[], compiled=False)
        m = self.master
        # the linearizations step past the scenario's stop time (identification runs many steps, a limit search
        # steps of up to H_MAX): the FMUs are told a stop time they never reach
        m.t_stop = sc.start_time + 1e9
        self.links = m.links
        self.gs_links = m.gs_links
        from .master import _Stop

        try:
            m._instantiate()
        except _Stop as e:
            m._terminate()
            raise SetupError(m._setup, e.message) from None
        real = [L for L in m.links if L.real]
        self.real_links = real
        ins, outs = {}, {}
        for L in real:
            outs.setdefault(L.src.inst.name, []).append(L)
            ins.setdefault(L.dst.inst.name, []).append(L)
        self.nodes = {}
        for name, inst in m.inst.items():
            in_e = _elems_of(inst, [nm for L in ins.get(name, []) for nm in L.dst.names])
            out_e = _elems_of(inst, [nm for L in outs.get(name, []) for nm in L.src.names])
            node = _Node(inst, in_e, out_e)
            node.bind()
            self.nodes[name] = node
        edges = {(L.src.inst.name, L.dst.inst.name) for L in real}
        self.loops = [c for c in _sccs(list(m.inst), edges) if len(c) > 1 or (c[0], c[0]) in edges]
        self.points: list = []
        self._cache: dict = {}
        self.evaluations = 0

    def close(self):
        for p in self.points:
            for name, st in p.states.items():
                node = self.nodes[name]
                s = node.inst.slave
                if st.value and s is not None:
                    try:
                        (s.fmi2FreeFMUstate if node.inst.fmi == 2 else s.fmi3FreeFMUState)(s.component, ctypes.byref(st))
                    except Exception:  # noqa: BLE001
                        pass
        self.points = []
        self.master._terminate()
        for c in self.master._cleanups:
            c()

    # -- operating points --------------------------------------------------------------------------

    def _snapshot(self, name: str, t: float) -> Point:
        p = Point(name, t)
        for loop in self.loops:
            for n in loop:
                node = self.nodes[n]
                if node.can_state:
                    st = ctypes.c_void_p()
                    s = node.inst.slave
                    (s.fmi2GetFMUstate if node.inst.fmi == 2 else s.fmi3GetFMUState)(s.component, ctypes.byref(st))
                    p.states[n] = st
        self.points.append(p)
        return p

    def take_points(self, at=()) -> list:
        """The start and the states at the times `at` (a run with the scenario's ordering and step)."""
        sc = self.sc
        self._snapshot(self.start_name, sc.start_time)
        k = 0
        for T in sorted(at):
            target = int(round((T - sc.start_time) / sc.step))
            while k < target:
                self._master_step(sc.start_time + k * sc.step, sc.step)
                k += 1
            self._snapshot(f"t = {T:g} s", sc.start_time + k * sc.step)
        return self.points

    def _master_step(self, t, h):
        """One step of the whole graph as the master takes it (cosim/master.py _run_python, no recording)."""
        m = self.master
        steppers = [(i, i.stepper()) for i in m.inst.values()]
        if self.sc.ordering == "jacobi":
            for L in m.links:
                m._call(L.src.inst, L.src.get_name, t, L.src.get)
            for L in m.links:
                L.transfer()
                m._call(L.dst.inst, L.dst.set_name, t, L.dst.set)
        else:
            for L in m.gs_links:
                m._xfer(L, t)
        if self.sc.ordering == "gauss-seidel-pc":
            real = [L for L in m.gs_links if L.real]
            uk = [L.src.view.copy() for L in real]
            states = []
            for inst in m.inst.values():
                st = ctypes.c_void_p()
                s = inst.slave
                (s.fmi2GetFMUstate if inst.fmi == 2 else s.fmi3GetFMUState)(s.component, ctypes.byref(st))
                states.append((inst, st))
            m._step_all(steppers, t, h)
            for L in real:
                m._xfer(L, t + h, check=False)
            for inst, st in states:
                s = inst.slave
                (s.fmi2SetFMUstate if inst.fmi == 2 else s.fmi3SetFMUState)(s.component, st)
                (s.fmi2FreeFMUstate if inst.fmi == 2 else s.fmi3FreeFMUState)(s.component, ctypes.byref(st))
            for L, u in zip(real, uk):
                L.src.view[:] = 0.5 * (u + L.src.view)
                L.transfer()
                m._call(L.dst.inst, L.dst.set_name, t, L.dst.set)
        m._step_all(steppers, t, h)

    # -- one evaluation ----------------------------------------------------------------------------

    def linearize(self, loop: list, point: Point, h: float) -> dict:
        """{node: LinearStep} of a loop at a point, one step of h after it (module docstring); cached."""
        key = (tuple(loop), point.name, float(h))
        if key in self._cache:
            return self._cache[key]
        nodes = [self.nodes[n] for n in loop]
        for n in nodes:
            n.restore(point.states[n.name])
        m = self.master
        t = point.time
        if any(n.sampled for n in nodes):
            # the warm-up step (a sampled FMU's memory of its last sample filled): the loop's own links in
            # Gauss-Seidel order, inputs from outside the loop held
            for L in m.gs_links:
                if L.src.inst.name in loop and L.dst.inst.name in loop:
                    m._xfer(L, t, check=False)
            for n in nodes:
                n.step(t, h)
            t += h
        lin = {n.name: n.linearize(t, h) for n in nodes}
        self.evaluations += 1
        self._cache[key] = lin
        return lin

    def composed(self, loop: list, point: Point, h: float, ordering: str) -> Composed:
        lin = self.linearize(loop, point, h)
        nodes = [self.nodes[n] for n in loop]
        order = self.links if ordering == "jacobi" else self.gs_links
        lk = []
        for L in order:
            if not L.real or L.src.inst.name not in loop or L.dst.inst.name not in loop:
                continue
            s, d = self.nodes[L.src.inst.name], self.nodes[L.dst.inst.name]
            si = [s.out_names.index(a) for a, _ in L.names]
            di = [d.in_names.index(b) for _, b in L.names]
            lk.append((s, si, d, di, (f"{s.name}.",)))
        return compose(nodes, lin, lk, ordering)

    def radius(self, loop, point, h, ordering) -> float:
        """The spectral radius at step h; inf when an FMU refuses the step (Discard, Error: an error-controlled
        integrator that cannot cover a trial step, a state out of its range): no stable step there."""
        from fmpy.fmi1 import FMICallException

        from .master import _Stop

        try:
            w, _ = spectrum(self.composed(loop, point, h, ordering))
        except (FMICallException, _Stop):
            for n in loop:  # the refused call may have left an instance in an error state: the point restores it
                try:
                    self.nodes[n].restore(point.states[n])
                except Exception:  # noqa: BLE001 - the next linearization restores again, or reports
                    pass
            return math.inf
        return rho(w)


def _elems_of(inst, names: list) -> list:
    """The instance's elements (master._Elem) holding these element names, in value-reference order, once each."""
    want = set(names)
    stems = {nm.split("[", 1)[0] for nm in names}
    out = []
    for v in inst.md.modelVariables:
        if v.name in want or (inst.fmi == 3 and v.name in stems):
            e = inst.elem(v, "analysis")
            if any(nm in want for nm in e.names):
                out.append(e)
    return out


# ---------------------------------------------------------------------------------------------
# limits


def _stable(r: float, g: float, h: float) -> bool:
    return bool(np.isfinite(r) and r <= math.exp(1.5 * g * h) + NEUTRAL)


class _Search:
    """rho(h) of one loop at one point for one ordering, its growth rate g and the largest stable step."""

    def __init__(self, ga: GraphAnalysis, loop, point, ordering):
        self.ga, self.loop, self.point, self.ordering = ga, loop, point, ordering
        self.g = None
        self.seen: dict = {}

    def radius(self, h) -> float:
        if h not in self.seen:
            self.seen[h] = self.ga.radius(self.loop, self.point, h, self.ordering)
        return self.seen[h]

    def growth(self, h0) -> float:
        """ln rho / h at h0 / GROWTH_FACTOR (halved until finite and small): the loop's own growth rate there."""
        if self.g is None:
            hg = h0 / GROWTH_FACTOR
            r = self.radius(hg)
            while not (np.isfinite(r) and r < 2.0) and hg > H_MIN:
                hg /= 4
                r = self.radius(hg)
            self.g = max(0.0, math.log(r) / hg) if np.isfinite(r) and r > 0 else math.inf
        return self.g

    def stable(self, h) -> bool:
        return _stable(self.radius(h), self.growth(self.h0), h)

    def limit(self, h0: float, tol: float = TOL, h_max: float = H_MAX, guess: float | None = None) -> float | None:
        """The largest stable step (None: stable up to h_max; 0.0: unstable down to H_MIN).  guess: a likely limit
        (another point's): its bracket [guess, guess (1 + tol)] is tried first, then widened by factors of 1.1."""
        self.h0 = h0
        if not math.isfinite(self.growth(h0)):
            return 0.0
        if guess is not None and H_MIN < guess < h_max / (1 + tol):
            f = 1 + tol
            if self.stable(guess):
                lo, hi = guess, None
                while hi is None:
                    if lo * f > h_max:
                        return None
                    if self.stable(lo * f):
                        lo, f = lo * f, f * f
                    else:
                        hi = lo * f
            else:
                lo, hi = None, guess
                while lo is None:
                    if hi / f < H_MIN:
                        return 0.0
                    if self.stable(hi / f):
                        lo = hi / f
                    else:
                        hi, f = hi / f, f * f
            return self._bisect(lo, hi, tol)
        h = min(h0, h_max)
        if self.stable(h):
            lo, hi = h, None
            while hi is None:
                if lo * 2 > h_max:
                    return None
                if self.stable(lo * 2):
                    lo *= 2
                else:
                    hi = lo * 2
        else:
            hi, lo = h, None
            while lo is None:
                if hi / 2 < H_MIN:
                    return 0.0
                if self.stable(hi / 2):
                    lo = hi / 2
                else:
                    hi /= 2
        return self._bisect(lo, hi, tol)

    def _bisect(self, lo: float, hi: float, tol: float) -> float:
        """The largest stable step in [lo, hi] (lo stable, hi not) to `tol`, bisecting in log h."""
        while (hi - lo) / lo > tol:
            mid = math.sqrt(lo * hi)
            if self.stable(mid):
                lo = mid
            else:
                hi = mid
        return float(lo)


def _mode_json(m, h, comp_labels=None, top: int = 4) -> dict:
    a, lam, share = m
    inst = {k: round(v, 4) for k, v in sorted(share.items(), key=lambda kv: -kv[1]) if "->" not in k and v >= 0.01}
    conn = {k: round(v, 4) for k, v in sorted(share.items(), key=lambda kv: -kv[1]) if "->" in k and v >= 0.01}
    rate = complex(np.log(lam) / h) if lam != 0 else complex(-math.inf)
    return {"abs": a, "re": lam.real, "im": lam.imag, "rate_per_s": [rate.real, rate.imag],
            "instances": dict(list(inst.items())[:top]), "connections": dict(list(conn.items())[:top])}


def provider_points(sc) -> list:
    """[(name, {instance: {variable: value}})]: the operating points the providers of the scenario's models
    add (cosim/providers.py Provider.operating_points; robofmu.robots: the plants started on the desired
    trajectory)."""
    from . import providers as _p

    kinds = {i.model for i in sc.instances.values() if i.kind == "builtin"}
    out = []
    for prov in _p.providers():
        if kinds & set(prov.kinds()):
            out += list(prov.operating_points(sc))
    return out


class _Points:
    """The operating points of an analysis: the scenario's start and `at` times in one GraphAnalysis, each
    provider point in its own (its start values differ)."""

    def __init__(self, sc, fmus, at=(), extra=None):
        self.gas = []
        try:
            base = GraphAnalysis(sc, fmus)
            self.gas.append(base)
            self.pairs = [(base, p) for p in base.take_points(at)]
            for name, starts in (provider_points(sc) if extra is None else extra):
                ga = GraphAnalysis(sc, fmus, starts, name)
                self.gas.append(ga)
                self.pairs += [(ga, p) for p in ga.take_points()]
        except BaseException:
            self.close()
            raise
        self.base = self.gas[0]

    def close(self):
        for ga in self.gas:
            ga.close()

    @property
    def evaluations(self) -> int:
        return sum(ga.evaluations for ga in self.gas)


def analyze(sc, fmus: dict, orderings=None, at=(), modes: int = 3, tol: float = TOL, log=None,
            points=None) -> dict:
    """The stability analysis of a scenario graph (module docstring) as a JSON-able dict:

    {"scenario", "step_s", "ordering", "points": [{"name", "time_s"}], "instances": {name: {"method", "states",
     "reason"}}, "loops": [{"instances", "analysed", "not_analysed"}], "orderings": {ordering: {"limit_s",
     "rho_at_step", "stable_at_step", "growth_per_s", "limit_loop", "limit_point", "modes": [...],
     "per_loop": [...]}}, "evaluations", "seconds"}

    points: [(name, start values)] of further operating points (default: those of the models' providers)."""
    tic = time.perf_counter()
    orderings = list(orderings or ORDERINGS)
    for T in at:
        if not (sc.start_time < T < sc.stop_time + 1e-12):
            raise AnalysisError(f"{sc.path}: --at {T:g}: must lie in (start_time, stop_time] = "
                                f"({sc.start_time:g}, {sc.stop_time:g}] s")
    pts = _Points(sc, fmus, at, points)
    ga = pts.base
    try:
        rep = {"scenario": os.path.abspath(sc.path), "step_s": sc.step, "ordering": sc.ordering,
               "points": [{"name": p.name, "time_s": p.time} for _, p in pts.pairs], "instances": {}, "loops": []}
        in_loop = {n for loop in ga.loops for n in loop}
        for name, node in ga.nodes.items():
            e = {"method": node.method if name in in_loop else None, "in_loop": name in in_loop}
            if name in in_loop and node.method is None:
                e["reason"] = node.reason
            rep["instances"][name] = e
        analysable = []
        for loop in ga.loops:
            bad = {n: ga.nodes[n].reason for n in loop if ga.nodes[n].method is None}
            rep["loops"].append({"instances": loop, "analysed": not bad, "not_analysed": bad})
            if not bad:
                analysable.append(loop)
        rep["orderings"] = {}
        for o in orderings:
            best = {"limit_s": None, "rho_at_step": None, "stable_at_step": None, "growth_per_s": None,
                    "limit_loop": None, "limit_point": None, "modes": [], "per_loop": []}
            worst_rho = -1.0
            for loop in analysable:
                prev = None
                for g_a, p in pts.pairs:
                    srch = _Search(g_a, loop, p, o)
                    lim = srch.limit(sc.step, tol, guess=prev)
                    prev = lim if lim else prev
                    r = srch.radius(sc.step)
                    g = srch.growth(sc.step)
                    best["per_loop"].append({"loop": loop, "point": p.name, "limit_s": lim, "rho_at_step": r})
                    if lim is not None and (best["limit_s"] is None or lim < best["limit_s"]):
                        best.update(limit_s=lim, limit_loop=loop, limit_point=p.name)
                    ok = _stable(r, g, sc.step)
                    best["stable_at_step"] = ok if best["stable_at_step"] is None else best["stable_at_step"] and ok
                    if r > worst_rho:
                        worst_rho = r
                        best["rho_at_step"], best["growth_per_s"] = r, g
                        _, ms = spectrum(g_a.composed(loop, p, sc.step, o), modes)
                        best["modes"] = [_mode_json(m, sc.step) for m in ms]
                        best["modes_point"], best["modes_loop"] = p.name, loop
                    if log:
                        log(f"{o}: loop {' <-> '.join(loop)} at {p.name}: limit "
                            f"{'none below %g s' % H_MAX if lim is None else '%.4g s' % lim}, rho(h) = {r:.6g}")
            rep["orderings"][o] = best
        rep["evaluations"] = pts.evaluations
        rep["seconds"] = time.perf_counter() - tic
        for name, node in ga.nodes.items():
            lin = next((v[name] for k, v in ga._cache.items() if name in v), None)
            if lin is not None:
                rep["instances"][name]["states"] = int(lin.A.shape[0])
        return rep
    finally:
        pts.close()


def format_report(rep: dict) -> str:
    """The analysis as lines for the terminal."""
    L = [f"{rep['scenario']}: step {rep['step_s']:g} s, ordering {rep['ordering']}; "
         f"{len(rep['loops'])} loop(s), {rep['evaluations']} linearizations in {rep['seconds']:.2f} s"]
    for name, e in rep["instances"].items():
        if e.get("in_loop"):
            how = e["method"] or f"not analysed: {e.get('reason', '')}"
            L.append(f"  {name}: {how}" + (f", {e['states']} states" if e.get("states") is not None else ""))
    if not any(lp["analysed"] for lp in rep["loops"]):
        L.append("  no loop could be analysed" if rep["loops"] else "  the graph has no loop: every step is stable "
                 "as far as the coupling goes")
    for o, r in rep["orderings"].items():
        if r["limit_s"] is None and r["rho_at_step"] is None:
            continue
        lim = "none up to %g s" % H_MAX if r["limit_s"] is None else f"{r['limit_s']:.4g} s"
        mark = "" if o != rep["ordering"] else "  (the scenario's ordering)"
        L.append(f"  {o}: limit {lim}; rho at the step {r['rho_at_step']:.6g} "
                 f"({'stable' if r['stable_at_step'] else 'UNSTABLE'}){mark}")
        for m in r["modes"][:1]:
            where = ", ".join(f"{k} {v:.0%}" for k, v in list(m["instances"].items())[:3])
            L.append(f"    slowest-decaying mode |lambda| = {m['abs']:.6g} ({where})")
        for e in r.get("per_loop", []):
            lim = "none up to %g s" % H_MAX if e["limit_s"] is None else f"{e['limit_s']:.4g} s"
            L.append(f"    loop {' <-> '.join(e['loop'])} at {e['point']}: limit {lim}, rho at the step "
                     f"{e['rho_at_step']:.6g}")
    return "\n".join(L)


# ---------------------------------------------------------------------------------------------
# cached, and the check before a run


def _cache_path(what: dict) -> str:
    import hashlib
    import json

    from .fmucache import default_cache_dir, file_sha256

    h = hashlib.sha256(json.dumps(what, sort_keys=True, default=float).encode())
    for mod in (__file__, os.path.join(os.path.dirname(__file__), "master.py")):
        h.update(file_sha256(mod).encode())
    return os.path.join(os.path.dirname(default_cache_dir()), "analysis", h.hexdigest()[:24] + ".json")


def _what(sc, fmus: dict, **extra) -> dict:
    from .fmucache import file_sha256

    shas: dict = {}
    inst = {}
    for n, i in sc.instances.items():
        p = fmus[n]
        if p not in shas:
            shas[p] = file_sha256(p) if os.path.isfile(p) else p
        inst[n] = {"fmu": shas[p], "start": i.start}
    return {"instances": inst, "connections": [list(c) for c in sc.connections], "step": sc.step,
            "ordering": sc.ordering, "t0": sc.start_time, "t1": sc.stop_time, **extra}


def cached(what: dict, compute=None):
    """compute() once per `what` (the JSON cache beside the FMU cache: .../analysis/<key>.json); without
    compute, the cached result or None."""
    import json

    from .results import atomic_write

    path = _cache_path(what)
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        pass
    if compute is None:
        return None
    out = compute()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        atomic_write(path, lambda fh: json.dump(out, fh, default=float))
    except OSError:  # a read-only cache: computed again next time
        pass
    return out


def analyze_cached(sc, fmus: dict, orderings=None, at=(), modes: int = 3) -> dict:
    orderings = list(orderings or ORDERINGS)
    return cached(_what(sc, fmus, kind="analyze", orderings=orderings, at=sorted(at), modes=modes,
                        points=provider_points(sc)),
                  lambda: analyze(sc, fmus, orderings, at, modes))


def quick_check(sc, fmus: dict, points=None, limits: bool = True) -> dict:
    """Is the scenario's step stable for its ordering at its operating points (the start, the providers')?
    {"stable", "rho_at_step", "limit_s", "unstable": [{"loop", "point", "limit_s", "rho_at_step", "mode"}] (one per
    unstable loop, its smallest limit; the limit is only searched for when the step is unstable),
    "not_analysed", "seconds"}; cached by the FMUs' hashes, the start values, the connections, the step and the
    ordering.  points: the further operating points (default: the providers'); limits: search the limit of an
    unstable loop (False: only whether the step is stable, e.g. per point of a sweep)."""
    def compute():
        tic = time.perf_counter()
        pts = _Points(sc, fmus, extra=points)
        try:
            ga = pts.base
            out = {"ordering": sc.ordering, "step_s": sc.step, "stable": True, "rho_at_step": None,
                   "limit_s": None, "unstable": [], "not_analysed": {}, "loops": len(ga.loops),
                   "points": [p.name for _, p in pts.pairs]}
            for loop in ga.loops:
                bad = {n: ga.nodes[n].reason for n in loop if ga.nodes[n].method is None}
                if bad:
                    out["not_analysed"].update(bad)
                    continue
                worst = None
                for g_a, p in pts.pairs:
                    srch = _Search(g_a, loop, p, sc.ordering)
                    srch.h0 = sc.step
                    r = srch.radius(sc.step)
                    if out["rho_at_step"] is None or r > out["rho_at_step"]:
                        out["rho_at_step"] = r
                    if not _stable(r, srch.growth(sc.step), sc.step):
                        lim = srch.limit(sc.step) if limits else None
                        if worst is None or (lim or 0.0) < (worst["limit_s"] or 0.0):
                            _, ms = spectrum(g_a.composed(loop, p, sc.step, sc.ordering), 1)
                            worst = {"loop": loop, "point": p.name, "limit_s": lim, "rho_at_step": r,
                                     "mode": _mode_json(ms[0], sc.step) if ms else None}
                if worst is not None:
                    out["unstable"].append(worst)
            if out["unstable"]:
                out["stable"] = False
                lims = [u["limit_s"] for u in out["unstable"] if u["limit_s"] is not None]
                out["limit_s"] = min(lims) if lims else 0.0
            out["seconds"] = time.perf_counter() - tic
            return out
        finally:
            pts.close()

    return cached(_check_what(sc, fmus, points, limits), compute)


def _check_what(sc, fmus, points=None, limits=True) -> dict:
    return _what(sc, fmus, kind="check", points=provider_points(sc) if points is None else points, limits=limits)


def cached_check(sc, fmus: dict):
    """quick_check's result if it is cached (nothing is loaded), else None."""
    return cached(_check_what(sc, fmus))


def nice_floor(h: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above h."""
    k = math.floor(math.log10(h))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**k <= h * (1 + 1e-12):
            return float(f"{m * 10.0**k:.12g}")
    return float(f"{10.0**k:.12g}")


def unstable_reason(ordering: str, u: dict) -> str:
    """Why a loop of quick_check is unstable at the step: the limit, the loop, the mode and the advice."""
    lim = u.get("limit_s")
    m = u.get("mode") or {}
    where = ", ".join(f"{k} {v:.0%}" for k, v in list((m.get("instances") or {}).items())[:3])
    advice = f"; use step <= {nice_floor(0.8 * lim):g} s" if lim else ""
    return (f"exceeds the {ordering} stability limit " + (f"{lim:.4g} s" if lim else "(unstable at every step down "
            "to 1e-7 s)") + f" of the loop {' <-> '.join(u['loop'])} at {u['point']} (spectral radius "
            f"{u['rho_at_step']:.6g} at the step; its slowest-decaying mode lives in {where})" + advice)


def check_warnings(sc, chk: dict) -> list:
    """The warning lines of quick_check, one per unstable loop (none below the limit)."""
    return [f"{sc.path}: scenario.step = {sc.step:g} s {unstable_reason(chk.get('ordering'), u)}"
            for u in chk.get("unstable") or []]
