"""robofmu.cosim.master: a fixed-step co-simulation master for any graph of FMI 2.0 / 3.0 FMUs, on fmpy.

Co-Simulation FMUs step themselves; a Model Exchange FMU (an FMU with only that interface, or an instance
with interface="me") is integrated by the master over each communication step (cosim/me.py).

Connections are data: (``"src_instance.var"``, ``"dst_instance.var"``) pairs, resolved by name to value
references once, before the loop (a vector name such as ``q`` expands to ``q[1]``, ``q[2]`` in
value-reference order, matrices column-major; an FMI 3 array variable is connected whole).  Real,
Integer and Boolean variables can be connected (a Real into an Integer is refused) and recorded.
Communication times are t_k = t0 + k*h, never accumulated.  An output without ModelStructure
dependencies depends on every input (FMI 2.0 section 2.2.8, FMI 3.0 section 2.4.8); a loop of
connections and direct dependencies is refused.  Orderings (docs/cosim.md):

gauss-seidel  at t_k, instances get their inputs in feedthrough order (an instance whose outputs
              depend directly on its inputs, like a controller's tau on q, gets its inputs before
              its outputs are read), so every exchanged value is the output at t_k for the inputs
              at t_k; then every instance steps [t_k, t_k + h] with its inputs held.
jacobi        at t_k, every output is read first, then every input is set, then all step: a
              direct-feedthrough output is seen with the inputs of t_{k-1} (one step of delay).
gauss-seidel-pc  predictor-corrector on top of gauss-seidel: save every FMU state, step with the
              inputs u_k, exchange at t_{k+1} to get u_{k+1}, restore, step again with
              (u_k + u_{k+1}) / 2 held (Real links; Integer and Boolean keep u_k); second order in h
              for twice the cost (needs canGetAndSetFMUstate).

With input_derivatives=True, every Real link whose source provides output derivatives
(maxOutputDerivativeOrder >= 1) and whose destination canInterpolateInputs also carries the first
derivative after each exchange (fmi2GetRealOutputDerivatives -> fmi2SetRealInputDerivatives, in the same
feedthrough order): the destination then integrates its step with the input ramp u + u' (t - t_k)
(first-order hold) instead of u held (FMI 2.0 only).

An input that is neither connected nor given a start value keeps the FMU's own declared start.  The
loop uses fmpy's raw fmi2/fmi3 calls on preallocated ctypes arrays; it runs in C (cosim/c/stepper.c)
on the function pointers fmpy resolved, with exactly the calls of the Python loop (Model Exchange
steps are called back).  An FMU status of Discard or worse, or an exchanged/recorded Real that is non-finite or
beyond `bound`, stops the run: the result keeps what was recorded so far, `complete = False` and a
message naming the instance, the time and the status.
"""
from __future__ import annotations

import ctypes
import math
import os
import re
import shutil
import sys
import time as _time
import weakref
from dataclasses import dataclass, field

import numpy as np

from ..codegen.errors import RobofmuError
from . import cstep

ORDERINGS = ("gauss-seidel", "jacobi", "gauss-seidel-pc")
STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
# buffer kinds: float64; int32 (FMI2 Integer/Enumeration, FMI3 Int32); int32 (FMI2 Boolean); bool (FMI3 Boolean)
REAL, INT, BOOL2, BOOL3 = "real", "int", "bool2", "bool3"
_CTYPE = {REAL: ctypes.c_double, INT: ctypes.c_int32, BOOL2: ctypes.c_int32, BOOL3: ctypes.c_bool}
_NPTYPE = {REAL: np.float64, INT: np.int32, BOOL2: np.int32, BOOL3: np.bool_}
_FMI2_NAME = {REAL: "Real", INT: "Integer", BOOL2: "Boolean"}
_FMI3_NAME = {REAL: "Float64", INT: "Int32", BOOL3: "Boolean"}
MAX_STEPS = 10**9  # refuse runs that could never finish
# the compiled loop's calls into C last about this long (signals are handled between them); 0: a fixed number of
# steps per call (K / 200), so that instruction counts do not depend on timing (the callgrind benchmarks set it)
CHUNK_SECONDS = float(os.environ.get("ROBOFMU_CHUNK_SECONDS", "0.05"))
MAX_RECORD_BYTES = 8 * 2**30


class CosimError(RobofmuError):
    """A co-simulation could not be set up (bad connection, variable, step, ...)."""


@dataclass
class InstanceSpec:
    """One FMU instance: a name, the .fmu (or extracted directory) and start values by variable name.

    start: {"K2": [30, 30], "q0[1]": 0.1, "n": 3, "on": True}; vector names expand like in connections.
    interface: "me" runs an FMU that has both interfaces as Model Exchange (the master integrates it).
    """

    name: str
    fmu: str
    start: dict = field(default_factory=dict)
    interface: str | None = None  # "cs" | "me"; None: Co-Simulation if the FMU has it, else Model Exchange


@dataclass
class CosimResult:
    time: np.ndarray  # (K,)
    data: np.ndarray  # (K, len(columns)), Integer and Boolean columns as floats
    columns: list[str]  # "instance.variable"
    complete: bool
    message: str
    steps: int  # communication steps done
    wall_seconds: float
    h: float
    ordering: str
    units: dict = field(default_factory=dict)  # column -> unit string ("" if none)
    interrupted: bool = False
    final: dict = field(default_factory=dict)  # "instance.variable" -> its value(s) when the run ended
    setup_failed: str | None = None  # the instance whose instantiation/initialization failed (nothing ran)

    def get(self, instance: str, var: str) -> np.ndarray:
        """(K, n) array of `instance.var` (a vector name collects var[1..n]; a scalar gives (K, 1))."""
        full = f"{instance}.{var}"
        idx = [j for j, c in enumerate(self.columns) if c == full or (c.startswith(full + "[") and c.endswith("]"))]
        if not idx:
            raise KeyError(f"{full} was not recorded (recorded: {self.columns})")
        return self.data[:, idx]

    def has(self, instance: str, var: str) -> bool:
        full = f"{instance}.{var}"
        return any(c == full or c.startswith(full + "[") for c in self.columns)


class _Stop(Exception):
    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


# ---------------------------------------------------------------------------------------------
# instances


def _unzip_dir(fmu_path: str, cache: dict) -> str:
    from fmpy import extract

    if os.path.isdir(fmu_path):
        return fmu_path
    if fmu_path not in cache:
        cache[fmu_path] = extract(fmu_path)
    return cache[fmu_path]


_MD_CACHE: dict = {}  # sha256 of modelDescription.xml -> fmpy ModelDescription (read-only here)


def _model_description(unzipdir: str, read):
    """fmpy's ModelDescription of an unzipped FMU, read once per process for each modelDescription.xml content:
    a 7-joint controller's takes ~70 ms to parse, and an analysis makes a master per operating point.  Nothing
    in the master changes the object."""
    import hashlib

    try:
        with open(os.path.join(unzipdir, "modelDescription.xml"), "rb") as fh:
            key = hashlib.sha256(fh.read()).hexdigest()
    except OSError:
        return read(unzipdir)
    md = _MD_CACHE.get(key)
    if md is None:
        md = read(unzipdir)
        if len(_MD_CACHE) >= 64:
            _MD_CACHE.pop(next(iter(_MD_CACHE)))
        _MD_CACHE[key] = md
    return md


@dataclass
class _Elem:
    """One connectable/recordable unit: an FMI 2 scalar, or an FMI 3 scalar or whole array."""

    name: str
    vr: int
    count: int
    kind: str  # REAL / INT / BOOL3
    causality: str
    variable: object
    names: list  # column names of its values


def _supported(fmi: int, type_: str) -> bool:
    return type_ in (("Real", "Integer", "Enumeration", "Boolean") if fmi == 2 else
                     ("Float64", "Int32", "Enumeration", "Boolean"))


def _kind(fmi: int, type_: str, where: str) -> str:
    if fmi == 2:
        if type_ == "Real":
            return REAL
        if type_ in ("Integer", "Enumeration"):
            return INT
        if type_ == "Boolean":
            return BOOL2
    else:
        if type_ == "Float64":
            return REAL
        if type_ in ("Int32", "Enumeration"):
            return INT
        if type_ == "Boolean":
            return BOOL3
    raise CosimError(f"{where} is a {type_} variable: the master connects, sets and records only "
                     + ("Real, Integer, Enumeration and Boolean" if fmi == 2 else "Float64, Int32, Enumeration and Boolean")
                     + f" variables (FMI {fmi})")


class _Inst:
    def __init__(self, spec: InstanceSpec, unzipdir: str):
        from fmpy import read_model_description

        self.name = spec.name
        self.spec = spec
        self.unzipdir = unzipdir
        try:
            self.md = _model_description(unzipdir, read_model_description)
        except Exception as e:
            raise CosimError(f"instance {spec.name}: {spec.fmu}: modelDescription.xml cannot be read: {e}") from None
        cs, me = self.md.coSimulation, self.md.modelExchange
        want = spec.interface
        if want not in (None, "cs", "me"):
            raise CosimError(f"instance {spec.name}: interface = {want!r}: must be \"cs\" (Co-Simulation) or \"me\" "
                             "(Model Exchange)")
        if want is None:
            want = "cs" if cs is not None else "me" if me is not None else None
        if want is None or (want == "cs" and cs is None) or (want == "me" and me is None):
            has = [n for n, i in (("Co-Simulation", cs), ("Model Exchange", me)) if i is not None]
            raise CosimError(f"instance {spec.name}: {spec.fmu} has no "
                             f"{'Model Exchange' if want == 'me' else 'Co-Simulation'} interface "
                             f"(it has {' and '.join(has) if has else 'neither Co-Simulation nor Model Exchange'})")
        self.me = want == "me"
        self.interface = me if self.me else cs
        self.fmi = 3 if str(self.md.fmiVersion).startswith("3") else 2
        self.integrator = None  # ME: the master's integration of it (cosim/me.py)
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.order = [v.name for v in self.md.modelVariables]
        # output name -> names of the inputs it depends on directly (ModelStructure).  An <Unknown> without
        # a `dependencies` attribute (fmpy: None; an empty attribute is []) depends on every known: every
        # input, and the states (FMI 2.0 section 2.2.8, FMI 3.0 section 2.4.8 "If not present, it must be
        # assumed that the unknown depends on all knowns").  PythonFMU never writes the attribute.  An
        # output that ModelStructure does not list at all is taken the same way.  States do not matter
        # for the exchange order (the master sets none), so only the inputs are kept.
        inputs = {v.name for v in self.md.modelVariables if v.causality == "input"}
        self.deps: dict[str, set] = {}
        self.assumed: set = set()  # outputs whose dependencies are not declared: every input
        listed = {}
        for o in self.md.outputs:
            listed[o.variable.name] = o.dependencies
        for v in self.md.modelVariables:
            if v.causality != "output":
                continue
            d = listed.get(v.name)
            if d is None:
                self.deps[v.name] = set(inputs)
                self.assumed.add(v.name)
            else:
                self.deps[v.name] = {x.name for x in d} & inputs
        self.slave = None
        self.label = f"{self.name} ({os.path.basename(spec.fmu)})"

    @property
    def can_save_state(self) -> bool:
        return bool(self.interface.canGetAndSetFMUstate)

    def _count(self, v) -> int:
        dims = getattr(v, "dimensions", None) or []
        n = 1
        for d in dims:
            if d.start is not None:
                n *= int(d.start)
            else:  # size given by a structural parameter
                ref = next((w for w in self.md.modelVariables if w.valueReference == d.valueReference), None)
                n *= int(ref.start) if ref is not None and ref.start is not None else 1
        return n

    def elem(self, v, where: str) -> _Elem:
        n = self._count(v)
        names = [v.name] if n == 1 else [f"{v.name}[{i + 1}]" for i in range(n)]
        return _Elem(v.name, v.valueReference, n, _kind(self.fmi, v.type, f"{where}: {self.name}.{v.name}"),
                     v.causality, v, names)

    def expand(self, var: str, where: str) -> list[_Elem]:
        """Variable name -> the elements it denotes (itself, or var[...] elements)."""
        if var in self.vars:
            return [self.elem(self.vars[var], where)]
        out = [self.vars[n] for n in self.order if n.startswith(var + "[") and n.endswith("]")
               and "[" not in n[len(var) + 1: -1]]
        if not out:
            stem = sorted({re.sub(r"\[[0-9,]+\]", "", n) for n in self.order})  # q[1] -> q, der(x.W[3]) -> der(x.W)
            raise CosimError(f"{where}: {self.name} has no variable {var!r} (has: {', '.join(stem)})")
        return [self.elem(v, where) for v in out]

    # -- raw calls (fmpy's bound ctypes functions) ---------------------------------------------

    def instantiate(self, t0: float, t_stop: float, call, tolerance: float | None = None):
        mid = self.interface.modelIdentifier
        kind = "ModelExchange" if self.me else "CoSimulation"
        if self.fmi == 2:
            from fmpy.fmi2 import FMU2Model, FMU2Slave

            s = (FMU2Model if self.me else FMU2Slave)(guid=self.md.guid, unzipDirectory=self.unzipdir,
                                                     modelIdentifier=mid, instanceName=self.name)
            try:
                s.instantiate(loggingOn=False)
            except Exception as e:
                raise _Stop(f"{self.label}: fmi2Instantiate ({kind}) failed: {e}") from None
            self.slave = s
            tol = self.tolerance(tolerance)
            call(self, "fmi2SetupExperiment", t0, s.fmi2SetupExperiment, s.component, 1 if tol else 0, tol or 0.0,
                 t0, 1, t_stop)
        else:
            from fmpy.fmi3 import FMU3Model, FMU3Slave

            s = (FMU3Model if self.me else FMU3Slave)(guid=self.md.guid, unzipDirectory=self.unzipdir,
                                                     modelIdentifier=mid, instanceName=self.name)
            try:
                s.instantiate(loggingOn=False)
            except Exception as e:
                raise _Stop(f"{self.label}: fmi3Instantiate{kind} failed: {e}") from None
            self.slave = s

    def tolerance(self, tolerance: float | None) -> float | None:
        """The relative tolerance an ME instance is integrated to (None for CS: the FMU's own business):
        the scenario's, else the FMU's DefaultExperiment tolerance, else 1e-6."""
        if not self.me:
            return None
        if tolerance is not None:
            return float(tolerance)
        de = getattr(self.md, "defaultExperiment", None)
        t = getattr(de, "tolerance", None) if de is not None else None
        try:
            t = float(t) if t is not None else None
        except ValueError:
            t = None
        return t if t is not None and 0 < t < 1 else 1e-6

    def enter_init(self, t0, t_stop, call, tolerance: float | None = None):
        s = self.slave
        if self.fmi == 2:
            call(self, "fmi2EnterInitializationMode", t0, s.fmi2EnterInitializationMode, s.component)
        else:
            tol = self.tolerance(tolerance)
            call(self, "fmi3EnterInitializationMode", t0, s.fmi3EnterInitializationMode, s.component, bool(tol),
                 tol or 0.0, t0, True, t_stop)

    def exit_init(self, t0, call, tolerance: float | None = None, compiled: bool = True):
        s = self.slave
        f = s.fmi2ExitInitializationMode if self.fmi == 2 else s.fmi3ExitInitializationMode
        call(self, f"fmi{self.fmi}ExitInitializationMode", t0, f, s.component)
        if self.me:  # in Event Mode now; the first step begins with the initial discrete-state iteration
            from . import me

            model = (me.Fmi2Model if self.fmi == 2 else me.Fmi3Model)(s, self.md, self.label)
            self.integrator = me.Integrator(model, self.tolerance(tolerance), compiled)

    def state_fname(self, what: str) -> str:
        """fmi2GetFMUstate, fmi3SetFMUState, ..."""
        return f"fmi2{what}FMUstate" if self.fmi == 2 else f"fmi3{what}FMUState"

    def fname(self, what: str, kind: str) -> str:
        return f"fmi2{what}{_FMI2_NAME[kind]}" if self.fmi == 2 else f"fmi3{what}{_FMI3_NAME[kind]}"

    def getter(self, kind: str):
        return getattr(self.slave, self.fname("Get", kind))

    def setter(self, kind: str):
        return getattr(self.slave, self.fname("Set", kind))

    def stepper(self):
        s = self.slave
        if self.me:
            from .me import Stop

            step = self.integrator.step

            def do_me(t, h):
                try:
                    step(t, h)
                except Stop as e:
                    raise _Stop(e.message) from None
                except OSError as e:  # an access violation in the FMU's own code
                    raise _Stop(f"{self.label}: the FMU crashed while the master integrated it from t = {t:.10g} s: "
                                f"{e}") from None
            return do_me
        if self.fmi == 2:
            step, c = s.fmi2DoStep, s.component
            return lambda t, h: step(c, t, h, 1)
        step, c = s.fmi3DoStep, s.component
        ev, term, early, last = ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double()
        refs = (ctypes.byref(ev), ctypes.byref(term), ctypes.byref(early), ctypes.byref(last))

        def do(t, h):
            step(c, t, h, True, *refs)
            if term.value:
                raise _Stop(f"{self.label}: fmi3DoStep asked to terminate the simulation at t = {t + h:.10g} s")
        return do

    def terminate(self):
        s = self.slave
        if s is None:
            return
        try:
            (s.fmi2Terminate if self.fmi == 2 else s.fmi3Terminate)(s.component)
        except Exception:
            pass
        try:
            s.freeInstance()
        except Exception:
            pass
        self.slave = None


def _arr(kind: str, n: int):
    return (_CTYPE[kind] * max(n, 1))()


def _vrarr(vrs):
    a = (ctypes.c_uint * max(len(vrs), 1))()
    for i, v in enumerate(vrs):
        a[i] = v
    return a


class _Side:
    """One side of a link or a record group: an instance, value references and a typed buffer."""

    def __init__(self, inst: _Inst, elems: list[_Elem]):
        self.inst = inst
        self.kind = elems[0].kind
        self.vrs = [e.vr for e in elems]
        self.vr = _vrarr(self.vrs)
        self.nvr = len(elems)
        self.n = sum(e.count for e in elems)
        self.buf = _arr(self.kind, self.n)
        self.view = np.frombuffer(self.buf, dtype=_NPTYPE[self.kind], count=self.n)
        self.names = [nm for e in elems for nm in e.names]
        self.get = self.set = None

    def bind(self, getter: bool):
        """Raw call closures: FMI 2 (c, vr, nvr, buf), FMI 3 (c, vr, nvr, buf, nValues)."""
        inst = self.inst
        c = inst.slave.component
        f = inst.getter(self.kind) if getter else inst.setter(self.kind)
        what = "Get" if getter else "Set"
        name = inst.fname(what, self.kind)
        vr, nvr, buf, n = self.vr, self.nvr, self.buf, self.n
        if inst.fmi == 2:
            call = lambda: f(c, vr, nvr, buf)  # noqa: E731
        else:
            call = lambda: f(c, vr, nvr, buf, n)  # noqa: E731
        if getter:
            self.get, self.get_name = call, name
        else:
            self.set, self.set_name = call, name


@dataclass
class _Link:
    """One group of values moved from one source instance to one destination instance (one type)."""

    src: _Side
    dst: _Side
    names: list  # (src element name, dst element name)
    feeds: bool  # some destination element is an input that an output of dst depends on directly
    deriv: bool = False  # carries first derivatives too (input_derivatives)
    src_vars: list = field(default_factory=list)  # the variables read (FMI 2 scalars, FMI 3 whole variables)
    dst_vars: list = field(default_factory=list)  # the variables set

    @property
    def real(self) -> bool:
        return self.src.kind == REAL

    def transfer(self):
        if self.dst.buf is not self.src.buf:
            self.dst.view[:] = self.src.view


class Master:
    """A fixed-step master for a set of instances and connections (see module docstring)."""

    def __init__(self, instances: list[InstanceSpec], connections: list[tuple[str, str]], h: float,
                 t_stop: float, t0: float = 0.0, ordering: str = "gauss-seidel", record: list[str] | None = None,
                 record_every: int = 1, bound: float = 1e8, check_inputs: bool = False, where: str = "cosim",
                 compiled: bool = True, final: list[str] | None = None, input_derivatives: bool = False,
                 tolerance: float | None = None):
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise CosimError(f"{where}: step = {h!r}: the communication step must be a finite number > 0")
        if not (math.isfinite(t_stop) and math.isfinite(t0) and t_stop > t0):
            raise CosimError(f"{where}: stop_time = {t_stop!r}: must be finite and > start time {t0}")
        if ordering not in ORDERINGS:
            raise CosimError(f"{where}: ordering = {ordering!r}: must be one of {list(ORDERINGS)}")
        if isinstance(record_every, bool) or int(record_every) != record_every or record_every < 1:
            raise CosimError(f"{where}: record_every = {record_every!r}: must be a positive integer")
        steps = (t_stop - t0) / h
        if not steps < MAX_STEPS:
            raise CosimError(f"{where}: step = {h!r}: {steps:.3g} steps over [{t0:g}, {t_stop:g}] s exceeds the limit "
                             f"of {MAX_STEPS:.0e} steps")
        if tolerance is not None and not (isinstance(tolerance, (int, float)) and not isinstance(tolerance, bool)
                                          and 0 < tolerance < 1):
            raise CosimError(f"{where}: tolerance = {tolerance!r}: the relative tolerance of the Model Exchange "
                             "instances' integration must be a number in (0, 1)")
        self.tolerance = None if tolerance is None else float(tolerance)
        self.h, self.t0, self.t_stop, self.ordering = float(h), float(t0), float(t_stop), ordering
        self.K = int(round(steps))
        if abs(self.K * h - (t_stop - t0)) > 1e-9 * max(1.0, abs(t_stop)):
            raise CosimError(f"{where}: step = {h!r}: must divide the simulated time {t_stop - t0:g} s")
        self.record_every = int(record_every)
        self.bound = float(bound)
        self.where = where
        self.compiled = bool(compiled)
        unz: dict = {}
        names = [s.name for s in instances]
        if len(set(names)) != len(names):
            raise CosimError(f"{where}: instance names must be unique, got {names}")
        self.inst: dict[str, _Inst] = {}
        self._cleanups = []  # directories extracted here go when the run ends (or the Master is collected)
        for s in instances:
            if not os.path.exists(s.fmu):
                raise CosimError(f"{where}: instance {s.name}: FMU file {s.fmu!r} not found")
            fresh = s.fmu not in unz and not os.path.isdir(s.fmu)
            try:
                d = _unzip_dir(s.fmu, unz)
            except Exception as e:
                raise CosimError(f"{where}: instance {s.name}: {s.fmu} is not a readable FMU archive: {e}") from None
            if fresh:
                self._cleanups.append(weakref.finalize(self, shutil.rmtree, d, True))
            self.inst[s.name] = _Inst(s, d)
        if ordering == "gauss-seidel-pc":
            bad = [i.name for i in self.inst.values() if not i.can_save_state]
            if bad:
                raise CosimError(f"{where}: ordering gauss-seidel-pc saves and restores the state of every FMU, and "
                                 f"{', '.join(bad)} cannot (canGetAndSetFMUstate is not true); use gauss-seidel or jacobi")
        self._resolve_connections(connections, check_inputs)
        self.input_derivatives = bool(input_derivatives)
        if self.input_derivatives and ordering == "gauss-seidel-pc":
            raise CosimError(f"{where}: input_derivatives with ordering gauss-seidel-pc: the predictor-corrector already "
                             "averages the inputs; use gauss-seidel or jacobi with input derivatives")
        if self.input_derivatives:
            for L in self.links:
                si, di = L.src.inst, L.dst.inst
                L.deriv = (L.real and si.fmi == 2 and di.fmi == 2 and not si.me and not di.me
                           and int(si.md.coSimulation.maxOutputDerivativeOrder or 0) >= 1
                           and bool(di.md.coSimulation.canInterpolateInputs))
                if L.deriv:
                    L.order = (ctypes.c_int * max(L.src.n, 1))(*([1] * L.src.n))
                    L.dbuf = _arr(REAL, L.src.n)
        self._resolve_start()
        self._resolve_record(record)
        self._final = []  # (name, side) read once when the run ends (e.g. the learned weights x.W)
        for ref in final or []:
            inst, var = self._split(ref, "final")
            elems = inst.expand(var, f"{where}: final {ref!r}")
            by_kind: dict = {}
            for e in elems:
                by_kind.setdefault(e.kind, []).append(e)
            self._final += [(ref, _Side(inst, es)) for es in by_kind.values()]
        nrec = self.K // self.record_every + 2
        if nrec * (len(self.columns) + 1) * 8 > MAX_RECORD_BYTES:
            raise CosimError(f"{where}: recording {len(self.columns)} columns at {nrec:.3g} times needs "
                             f"{nrec * (len(self.columns) + 1) * 8 / 2**30:.3g} GiB, over the limit of "
                             f"{MAX_RECORD_BYTES / 2**30:.0f} GiB; increase output_interval or record fewer variables")

    # -- resolution ----------------------------------------------------------------------------

    def _split(self, ref: str, what: str) -> tuple[_Inst, str]:
        if not isinstance(ref, str) or "." not in ref:
            raise CosimError(f"{self.where}: {what} = {ref!r}: must be 'instance.variable'")
        iname, var = ref.split(".", 1)
        if iname not in self.inst:
            raise CosimError(f"{self.where}: {what} = {ref!r}: no instance {iname!r} (instances: {list(self.inst)})")
        return self.inst[iname], var

    def _resolve_connections(self, connections, check_inputs):
        pairs = []  # (src inst, src elem, dst inst, dst elem)
        seen_dst = {}
        for c in connections:
            if not (isinstance(c, (list, tuple)) and len(c) == 2):
                raise CosimError(f"{self.where}: connection = {c!r}: must be a pair [source, destination]")
            si, sv = self._split(c[0], "connection source")
            di, dv = self._split(c[1], "connection destination")
            se = si.expand(sv, f"{self.where}: connection {c[0]!r}")
            de = di.expand(dv, f"{self.where}: connection {c[1]!r}")
            if sum(e.count for e in se) != sum(e.count for e in de):
                raise CosimError(f"{self.where}: connection {list(c)!r}: {c[0]} has {sum(e.count for e in se)} "
                                 f"elements, {c[1]} has {sum(e.count for e in de)}")
            for e in se:
                if e.causality != "output":
                    raise CosimError(f"{self.where}: connection source {si.name}.{e.name}: causality is {e.causality}, "
                                     "must be output")
            for e in de:
                if e.causality != "input":
                    raise CosimError(f"{self.where}: connection destination {di.name}.{e.name}: causality is "
                                     f"{e.causality}, must be input")
            if {e.kind == REAL for e in se} != {e.kind == REAL for e in de}:
                raise CosimError(f"{self.where}: connection {list(c)!r}: type mismatch: {si.name}.{se[0].name} is "
                                 f"{se[0].variable.type}, {di.name}.{de[0].name} is {de[0].variable.type}")
            if len(se) != len(de) and not (len(se) == 1 or len(de) == 1):
                raise CosimError(f"{self.where}: connection {list(c)!r}: cannot match {len(se)} to {len(de)} elements")
            if len(se) == len(de):
                for a, b in zip(se, de):
                    if a.count != b.count:
                        raise CosimError(f"{self.where}: connection {list(c)!r}: {a.name} has {a.count} values, "
                                         f"{b.name} {b.count}")
                    pairs.append((si, [a], di, [b]))
            else:
                pairs.append((si, se, di, de))
            for e in de:
                key = (di.name, e.name)
                if key in seen_dst:
                    raise CosimError(f"{self.where}: {di.name}.{e.name} is connected twice ({seen_dst[key]} and {c[0]})")
                seen_dst[key] = c[0]
        self.connected = set(seen_dst)
        if check_inputs:
            for inst in self.inst.values():
                given = set()
                for k in inst.spec.start:
                    given |= {e.name for e in inst.expand(k, f"{self.where}: {inst.name}.start.{k}")}
                for v in inst.md.modelVariables:
                    if v.causality == "input" and (inst.name, v.name) not in self.connected and v.name not in given:
                        raise CosimError(f"{self.where}: input {inst.name}.{v.name} is neither connected nor given a start value")
        self._check_loops(pairs)
        groups: dict = {}
        for si, se, di, de in pairs:
            key = (si.name, di.name, se[0].kind, de[0].kind)
            g = groups.setdefault(key, ([], []))
            g[0].extend(se)
            g[1].extend(de)
        self.links: list[_Link] = [self._link(self.inst[sn], se, self.inst[dn], de)
                                   for (sn, dn, _, _), (se, de) in groups.items()]
        order = self._feedthrough_order(self.links, by_instance=True)
        if order is None:  # no order of the groups, but no loop of variables: one link per connection
            self.links = [self._link(si, se, di, de) for si, se, di, de in pairs]
            order = self._feedthrough_order(self.links, by_instance=False)
        self.gs_links = order

    def _link(self, si: _Inst, se: list, di: _Inst, de: list) -> _Link:
        src, dst = _Side(si, se), _Side(di, de)
        if src.kind == dst.kind:
            dst.buf, dst.view = src.buf, src.view  # one buffer: get then set, no copy
        feeds = any(e.name in d for e in de for d in di.deps.values())
        return _Link(src, dst, list(zip(src.names, dst.names)), feeds, src_vars=[e.name for e in se],
                     dst_vars=[e.name for e in de])

    @staticmethod
    def _feedthrough_order(links: list, by_instance: bool) -> list | None:
        """Links in Gauss-Seidel order, or None if there is none.  by_instance: a link out of instance S
        comes after every link into S that any output of S depends on directly (the order that reads an
        output only when all of its instance's feeding inputs are set); else only after the links into S
        that the outputs this link carries depend on.  Any such order gives the same values: an output
        is read when every input it depends on holds its value of t_k."""
        def before(l2: _Link, link: _Link) -> bool:
            s = link.src.inst
            if l2.dst.inst is not s:
                return False
            if by_instance:
                return l2.feeds
            return any(d in s.deps.get(o, ()) for o in link.src_vars for d in l2.dst_vars)

        remaining = list(links)
        out = []
        while remaining:
            progress = False
            for link in list(remaining):
                if any(before(l2, link) for l2 in remaining if l2 is not link):
                    continue
                out.append(link)
                remaining.remove(link)
                progress = True
            if not progress:
                return None
        return out

    def _check_loops(self, pairs):
        """Refuse a cycle of connections and direct feedthrough (an output that depends on an input that a
        chain of connections and feedthrough drives from that output): an algebraic loop, which a
        fixed-step master cannot solve.  Names the loop's variables."""
        edges: dict = {}  # ("o"|"i", instance, variable) -> successors
        for si, se, di, de in pairs:
            for a in se:
                edges.setdefault(("o", si.name, a.name), []).extend(("i", di.name, b.name) for b in de)
        for inst in self.inst.values():
            for o, ds in inst.deps.items():
                for d in ds:
                    edges.setdefault(("i", inst.name, d), []).append(("o", inst.name, o))
        state: dict = {}  # 1 on the path, 2 done
        for start in list(edges):
            if state.get(start):
                continue
            path, its = [start], [iter(edges.get(start, ()))]
            state[start] = 1
            while path:
                nxt = next(its[-1], None)
                if nxt is None:
                    state[path.pop()] = 2
                    its.pop()
                elif state.get(nxt) == 1:
                    raise CosimError(self._loop_message(path[path.index(nxt):]))
                elif not state.get(nxt):
                    state[nxt] = 1
                    path.append(nxt)
                    its.append(iter(edges.get(nxt, ())))

    def _loop_message(self, cycle: list) -> str:
        outs = [n for n in cycle if n[0] == "o"]
        k = cycle.index(outs[0])
        cycle = cycle[k:] + cycle[:k]  # starts at an output
        conns, feeds, assumed = [], [], []
        for j, (kind, inst, var) in enumerate(cycle):
            nxt = cycle[(j + 1) % len(cycle)]
            if kind == "o":
                conns.append(f"{inst}.{var} -> {nxt[1]}.{nxt[2]}")
            else:
                feeds.append(f"{inst}.{nxt[2]} depends on {inst}.{var}")
                if nxt[2] in self.inst[inst].assumed:
                    assumed.append(f"{inst}.{nxt[2]}")
        why = ""
        if assumed:
            why = (f"; {', '.join(assumed)} declare{'s' if len(assumed) == 1 else ''} no dependencies in ModelStructure, "
                   "which means every input (FMI 2.0 section 2.2.8, FMI 3.0 section 2.4.8)")
        return (f"{self.where}: algebraic loop through direct feedthrough in connections [{', '.join(conns)}] "
                f"({', '.join(feeds)}{why}); a fixed-step master cannot solve it: break it with an FMU whose "
                "output does not depend directly on its input")

    def _resolve_start(self):
        for inst in self.inst.values():
            groups: dict = {}
            for k, val in inst.spec.start.items():
                elems = inst.expand(k, f"{self.where}: {inst.name}.start.{k}")
                n = sum(e.count for e in elems)
                raw = val if isinstance(val, (list, tuple)) else [val]
                if any(isinstance(x, str) for x in raw):
                    raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: String start values are not supported")
                arr = np.atleast_1d(np.asarray(raw, dtype=float)).ravel()
                if arr.size not in (1, n):
                    raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: needs {n} number(s)")
                if arr.size == 1:
                    arr = np.full(n, arr[0])
                    raw = list(raw) * n
                if not np.all(np.isfinite(arr)):
                    raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: must be finite")
                k0 = 0
                for e in elems:
                    if e.causality not in ("parameter", "input"):
                        raise CosimError(f"{self.where}: {inst.name}.start.{k}: {e.name} has causality {e.causality}; "
                                         "only parameters and inputs take start values")
                    vals = arr[k0:k0 + e.count]
                    flags = [isinstance(x, (bool, np.bool_)) for x in raw[k0:k0 + e.count]]
                    if e.kind == INT and any(flags):
                        raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: {e.name} is "
                                         f"{e.variable.type}: give a whole number, not true/false")
                    if e.kind in (BOOL2, BOOL3) and not all(flags):
                        raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: {e.name} is Boolean: "
                                         "give true or false, not a number")
                    if e.kind != REAL and np.any(vals != np.round(vals)):
                        raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: {e.name} is "
                                         f"{e.variable.type}, needs whole numbers")
                    g = groups.setdefault(e.kind, ([], []))
                    g[0].append(e)
                    g[1].extend(vals.tolist())
                    k0 += e.count
            inst.start_groups = []
            for kind, (elems, vals) in groups.items():
                side = _Side(inst, elems)
                side.view[:] = np.asarray(vals, dtype=_NPTYPE[kind])
                inst.start_groups.append(side)

    def _resolve_record(self, record):
        if record is None:  # every output (a connected input repeats its source; an unconnected one is constant)
            # of a type the master records (a String, Binary or Clock output is left out; named in `record`
            # it is an error)
            record = [f"{i.name}.{v.name}" for i in self.inst.values() for v in i.md.modelVariables
                      if v.causality == "output" and _supported(i.fmi, v.type)]
        per: dict = {}
        seen = set()
        for ref in record:
            inst, var = self._split(ref, "record")
            for e in inst.expand(var, f"{self.where}: record {ref!r}"):
                if (inst.name, e.name) in seen:
                    continue
                seen.add((inst.name, e.name))
                per.setdefault((inst.name, e.kind), []).append(e)
        self.rec = []  # (side, column slice)
        self.columns, self.units = [], {}
        k = 0
        for (iname, kind), elems in per.items():
            side = _Side(self.inst[iname], elems)
            self.rec.append((side, slice(k, k + side.n)))
            k += side.n
            for e in elems:
                unit = getattr(getattr(e.variable, "declaredType", None), "unit", None) or getattr(e.variable, "unit", None) or ""
                for nm in e.names:
                    col = f"{iname}.{nm}"
                    self.columns.append(col)
                    self.units[col] = unit

    # -- running -------------------------------------------------------------------------------

    def _call(self, inst: _Inst, fname: str, t: float, fn, *args):
        from fmpy.fmi1 import FMICallException

        try:
            return fn(*args)
        except FMICallException as e:
            raise _Stop(f"{inst.label}: {fname} returned {STATUS.get(e.status, e.status)} at t = {t:.10g} s") from None
        except OSError as e:  # an access violation inside the FMU's own code (where ctypes can catch it)
            raise _Stop(f"{inst.label}: {fname} crashed at t = {t:.10g} s: {e}") from None

    def _instantiate(self):
        self._setup = None
        for inst in self.inst.values():
            self._setup = inst.name
            inst.instantiate(self.t0, self.t_stop, self._call, self.tolerance)
            for side in inst.start_groups:
                side.bind(getter=False)
                self._call(inst, side.set_name + " (start values)", self.t0, side.set)
            inst.enter_init(self.t0, self.t_stop, self._call, self.tolerance)
        for L in self.links:
            L.src.bind(getter=True)
            L.dst.bind(getter=False)
        for side, _ in self.rec:
            side.bind(getter=True)
        # initial exchange in initialization mode: feedthrough order, once per instance so that a chain
        # of dependencies settles (the controller's initial observer state depends on the plant's qd(0))
        for _ in range(max(2, len(self.inst))):
            for L in self.gs_links:
                self._xfer(L, self.t0, check=False)
        for inst in self.inst.values():
            self._setup = inst.name
            inst.exit_init(self.t0, self._call, self.tolerance, self.compiled)
        self._setup = None

    def _xfer_derivatives(self, links, t: float):
        """After the value exchange: the first derivatives of the links that carry them."""
        for L in links:
            if L.deriv:
                s, d = L.src.inst.slave, L.dst.inst.slave
                self._call(L.src.inst, "fmi2GetRealOutputDerivatives", t, s.fmi2GetRealOutputDerivatives, s.component,
                           L.src.vr, L.src.nvr, L.order, L.dbuf)
                self._call(L.dst.inst, "fmi2SetRealInputDerivatives", t, d.fmi2SetRealInputDerivatives, d.component,
                           L.dst.vr, L.dst.nvr, L.order, L.dbuf)

    def _xfer(self, L: _Link, t: float, check: bool = True):
        self._call(L.src.inst, L.src.get_name, t, L.src.get)
        if check and L.real and not (np.max(np.abs(L.src.view)) <= self.bound):
            raise _Stop(self._blowup(L, t))
        L.transfer()
        self._call(L.dst.inst, L.dst.set_name, t, L.dst.set)

    def _terminate(self):
        for inst in self.inst.values():
            inst.terminate()

    def can_compile(self) -> bool:
        """The C loop runs every graph; a Model Exchange instance's step (cosim/me.py, Python) is called back
        from it.  With gauss-seidel-pc, a graph with an ME instance runs in the Python loop (its state is the
        FMU's and the integrator's)."""
        return self.compiled and not (self.ordering == "gauss-seidel-pc" and any(i.me for i in self.inst.values()))

    def run(self, progress: bool = False, desc: str = "", sink=None) -> CosimResult:
        """Run the whole horizon.  sink: optional object with `.data`, `.times` arrays to record into
        (shared memory for isolated runs) and `.rows` (a 1-element array updated as rows land)."""
        K, h, t0, m = self.K, self.h, self.t0, self.record_every
        nrec = K // m + 1 + (1 if K % m else 0)
        if sink is None:
            data = np.full((nrec, len(self.columns)), np.nan)
            times = np.full(nrec, np.nan)
            rows = np.zeros(1, dtype=np.int64)
        else:
            data, times, rows = sink.data, sink.times, sink.rows
        pc = self.ordering == "gauss-seidel-pc"
        gs = self.ordering in ("gauss-seidel", "gauss-seidel-pc")
        links = self.gs_links if gs else self.links
        insts = list(self.inst.values())
        states = []
        row = 0
        k = self._k = 0
        message, complete, interrupted = "", True, False
        self._setup = None
        setup_failed = None
        bar = _Progress(K, desc or self.where, progress and K >= 20000)
        tic = _time.perf_counter()
        try:
            self._instantiate()
            states = [(i, ctypes.c_void_p()) for i in insts] if pc else []
            bar_every = max(1, K // 200)
            stepper = cstep.load() if self.can_compile() else None
            if stepper is not None:
                k, row, failure = self._run_compiled(stepper, links, insts, states, data, times, rows, bar, bar_every)
                if failure:
                    raise _Stop(failure)
            else:
                k, row = self._run_python(links, insts, states, data, times, rows, bar, bar_every, gs, pc)
        except _Stop as e:
            complete, message = False, e.message
            k, row = getattr(self, "_k", k), int(rows[0])
            setup_failed = self._setup
        except KeyboardInterrupt:
            complete, interrupted, message = False, True, "interrupted (Ctrl-C)"
            out = getattr(self, "_out", None)  # a signal handled just after a C chunk returned: its steps count
            if out is not None and out.k >= getattr(self, "_k", 0):
                self._k, rows[0] = out.k, max(int(rows[0]), out.row)
            k, row = self._k, int(rows[0])
        finally:
            bar.close()
            final = self._read_final()
            for inst, st in states:
                if st.value and inst.slave is not None:
                    try:
                        (inst.slave.fmi2FreeFMUstate if inst.fmi == 2 else inst.slave.fmi3FreeFMUState)(
                            inst.slave.component, ctypes.byref(st))
                    except Exception:
                        pass
            self._terminate()
            for c in self._cleanups:
                c()
        wall = _time.perf_counter() - tic
        if complete:
            message = f"completed {K} steps of h = {h:g} s ({self.ordering}) in {wall:.2f} s"
        elif interrupted:
            message = f"interrupted (Ctrl-C) at t = {t0 + k * h:.10g} s after {k} of {K} steps"
        return CosimResult(times[:row].copy(), data[:row].copy(), list(self.columns), complete, message, k, wall, h,
                           self.ordering, dict(self.units), interrupted, final, setup_failed)

    def _read_final(self) -> dict:
        out = {}
        for ref, side in self._final:
            if side.inst.slave is None:
                continue
            try:
                side.bind(getter=True)
                side.get()
                out.setdefault(ref, []).extend(float(v) for v in side.view)
            except Exception:  # the instance failed: no final values for it
                pass
        return {k: np.asarray(v) for k, v in out.items()}

    def _run_python(self, links, insts, states, data, times, rows, bar, bar_every, gs, pc):
        K, h, t0, m = self.K, self.h, self.t0, self.record_every
        steppers = [(i, i.stepper()) for i in insts]
        real_links = [(j, L) for j, L in enumerate(links) if L.real]
        u_k = {j: np.zeros(L.src.n) for j, L in real_links}
        k, row = 0, 0
        while True:
            self._k = k
            t = t0 + k * h
            last = k == K
            if gs:
                for L in links:
                    self._xfer(L, t)
                if self.input_derivatives and not last:
                    self._xfer_derivatives(links, t)
                if k % m == 0 or last:
                    self._record(data, times, row, t)
                    row += 1
                    rows[0] = row
            else:
                for L in links:
                    self._call(L.src.inst, L.src.get_name, t, L.src.get)
                    if L.real and not (np.max(np.abs(L.src.view)) <= self.bound):
                        raise _Stop(self._blowup(L, t))
                if k % m == 0 or last:
                    self._record(data, times, row, t)
                    row += 1
                    rows[0] = row
                for L in links:
                    L.transfer()
                    self._call(L.dst.inst, L.dst.set_name, t, L.dst.set)
                if self.input_derivatives and not last:
                    self._xfer_derivatives(links, t)
            if last:
                return k, row
            if pc:
                for j, L in real_links:
                    u_k[j][:] = L.src.view
                for inst, st in states:
                    self._call(inst, inst.state_fname("Get"), t, getattr(inst.slave, inst.state_fname("Get")),
                               inst.slave.component, ctypes.byref(st))
                    if inst.me:
                        inst.saved = inst.integrator.snapshot()
                self._step_all(steppers, t, h)
                for L in links:
                    if L.real:
                        self._xfer(L, t + h, check=False)
                for inst, st in states:
                    self._call(inst, inst.state_fname("Set"), t, getattr(inst.slave, inst.state_fname("Set")),
                               inst.slave.component, st)
                    if inst.me:
                        inst.integrator.restore(inst.saved)
                for j, L in real_links:
                    L.src.view[:] = 0.5 * (u_k[j] + L.src.view)
                    L.transfer()
                    self._call(L.dst.inst, L.dst.set_name, t, L.dst.set)
            self._step_all(steppers, t, h)
            k += 1
            if k % bar_every == 0:
                bar.update(k)

    def _step_all(self, steppers, t, h):
        from fmpy.fmi1 import FMICallException

        for inst, step in steppers:
            try:
                step(t, h)
            except FMICallException as e:
                raise _Stop(f"{inst.label}: fmi{inst.fmi}DoStep returned {STATUS.get(e.status, e.status)} at "
                            f"t = {t:.10g} s (step to {t + h:.10g} s)") from None
            except OSError as e:
                raise _Stop(f"{inst.label}: fmi{inst.fmi}DoStep crashed at t = {t:.10g} s: {e}") from None

    def _record(self, data, times, row, t):
        for side, sl in self.rec:
            self._call(side.inst, side.get_name, t, side.get)
            data[row, sl] = side.view
            if side.kind == REAL and not (np.max(np.abs(side.view)) <= self.bound):
                times[row] = t
                raise _Stop(self._rec_blowup(side, sl, t))
        times[row] = t

    def _rec_blowup(self, side: _Side, sl, t) -> str:
        v = side.view
        bad = int(np.argmax(~np.isfinite(v) | (np.abs(v) > self.bound)))
        col = self.columns[sl.start + bad]
        return (f"{side.inst.name}: recorded value {col} = {v[bad]:g} is non-finite or beyond the bound "
                f"{self.bound:g} at t = {t:.10g} s (state blew up)")

    def _run_compiled(self, run_c, links, insts, states, data, times, rows, bar, chunk):
        """The inner loop in C (cosim/c/stepper.c): the same fmi2 / fmi3 calls in the same order as the
        Python loop, on fmpy's resolved function pointers; failures become the same messages.
        `states` holds the FMU-state handles of gauss-seidel-pc (freed by the caller).
        Returns (k, row, failure message or None) as the Python loop leaves them."""
        K, h, t0 = self.K, self.h, self.t0
        ckind = {REAL: cstep.DOUBLE, INT: cstep.INT32, BOOL2: cstep.INT32, BOOL3: cstep.BOOL}
        clinks = (cstep.Link * max(1, len(links)))()
        saves = [_arr(REAL, L.src.n) for L in links]  # u_k of the predictor-corrector
        for j, L in enumerate(links):
            s_, d_ = L.src.inst.slave, L.dst.inst.slave
            get, set_ = L.src.inst.fname("Get", L.src.kind), L.dst.inst.fname("Set", L.dst.kind)
            clinks[j] = cstep.Link(cstep.fn_pointer(s_, get), s_.component, cstep.fn_pointer(d_, set_),
                                   d_.component, cstep.address(L.src.vr), cstep.address(L.dst.vr), L.src.nvr,
                                   L.dst.nvr, L.src.n, cstep.address(L.src.buf), cstep.address(L.dst.buf),
                                   cstep.address(saves[j]), ckind[L.src.kind], ckind[L.dst.kind], L.src.inst.fmi,
                                   L.dst.inst.fmi,
                                   cstep.fn_pointer(s_, "fmi2GetRealOutputDerivatives") if L.deriv else None,
                                   cstep.fn_pointer(d_, "fmi2SetRealInputDerivatives") if L.deriv else None,
                                   cstep.address(L.order) if L.deriv else None,
                                   cstep.address(L.dbuf) if L.deriv else None)
        handles = dict((id(i), st) for i, st in states)
        csteps = (cstep.Stepper * len(insts))()
        self._callbacks, self._callback_error = [], None
        for i, inst in enumerate(insts):
            st = handles.get(id(inst))
            sl, v = inst.slave, inst.fmi
            if inst.me:  # the master's integration, called back from C (no FMU state: not with gauss-seidel-pc)
                cb = cstep.CALLBACK(self._me_callback(inst.stepper()))
                self._callbacks.append(cb)
                csteps[i] = cstep.Stepper(ctypes.cast(cb, ctypes.c_void_p).value, None, None, None, None, 0)
                continue
            csteps[i] = cstep.Stepper(cstep.fn_pointer(sl, f"fmi{v}DoStep"), sl.component,
                                      cstep.fn_pointer(sl, inst.state_fname("Get")) if st is not None else None,
                                      cstep.fn_pointer(sl, inst.state_fname("Set")) if st is not None else None,
                                      ctypes.addressof(st) if st is not None else None, v)
        crecs = (cstep.Rec * max(1, len(self.rec)))()
        for r, (side, sl) in enumerate(self.rec):
            s_ = side.inst.slave
            get = side.inst.fname("Get", side.kind)
            crecs[r] = cstep.Rec(cstep.fn_pointer(s_, get), s_.component, cstep.address(side.vr), side.nvr, side.n,
                                 sl.start, cstep.address(side.buf), ckind[side.kind], side.inst.fmi)
        out = self._out = cstep.Outcome()
        k, row = 0, 0
        # Calls into C last about CHUNK_SECONDS: a signal is handled between two of them (Python runs its handlers
        # only when the call returns), so a run stops within that time whatever its step count; the progress bar
        # ticks at least every `chunk` steps
        n = min(chunk, 1000) if CHUNK_SECONDS > 0 else chunk
        while k <= K:
            k_end = min(K, k + n - 1)
            tic = _time.perf_counter()
            run_c(cstep.ORDERING_CODES[self.ordering], t0, h, k, k_end, K, self.record_every, clinks, len(links), csteps,
                  len(insts), crecs, len(self.rec), data.ctypes.data, times.ctypes.data, data.shape[1], row, self.bound,
                  1 if self.input_derivatives else 0, out)
            spent = _time.perf_counter() - tic
            done = max(1, out.k - k)
            k, row = out.k, out.row
            rows[0] = row
            self._k = k
            if CHUNK_SECONDS > 0:
                n = int(min(chunk, max(100, done * CHUNK_SECONDS / max(spent, 1e-6))))
            if out.kind != cstep.OK:
                err, self._callback_error = self._callback_error, None
                if isinstance(err, BaseException):  # Ctrl-C (or a bug) inside an ME step called back from C
                    raise err
                return k, row, err or self._compiled_failure(out, links, insts, t0 + k * h)
            bar.update(min(k, K))
        return K, row, None

    def _me_callback(self, step):
        """An ME instance's step for the C loop: status 0, or 3 with the reason kept for _run_compiled."""
        def cb(_comp, t, h):
            try:
                step(t, h)
                return 0
            except _Stop as e:
                self._callback_error = e.message
            except BaseException as e:  # noqa: BLE001 - re-raised after the C loop returns
                self._callback_error = e
            return 3
        return cb

    def _compiled_failure(self, out, links, insts, t) -> str:
        status = STATUS.get(out.status, out.status)
        if out.kind in (cstep.GETDER, cstep.SETDER):
            L = links[out.index]
            inst = L.src.inst if out.kind == cstep.GETDER else L.dst.inst
            fname = "fmi2GetRealOutputDerivatives" if out.kind == cstep.GETDER else "fmi2SetRealInputDerivatives"
            return f"{inst.label}: {fname} returned {status} at t = {t:.10g} s"
        if out.kind in (cstep.GET, cstep.SET):
            L = links[out.index]
            side = L.src if out.kind == cstep.GET else L.dst
            return (f"{side.inst.label}: {side.inst.fname('Get' if out.kind == cstep.GET else 'Set', side.kind)} "
                    f"returned {status} at t = {t:.10g} s")
        if out.kind == cstep.REC_GET:
            side, _ = self.rec[out.index]
            return f"{side.inst.label}: {side.inst.fname('Get', side.kind)} returned {status} at t = {t:.10g} s"
        if out.kind == cstep.LINK_BOUND:
            return self._blowup(links[out.index], t)
        if out.kind == cstep.REC_BOUND:
            side, sl = self.rec[out.index]
            return self._rec_blowup(side, sl, t)
        inst = insts[out.index]
        if out.kind in (cstep.GETSTATE, cstep.SETSTATE):
            fname = inst.state_fname("Get" if out.kind == cstep.GETSTATE else "Set")
            return f"{inst.label}: {fname} returned {status} at t = {t:.10g} s"
        if out.kind == cstep.TERMINATE:
            return f"{inst.label}: fmi3DoStep asked to terminate the simulation at t = {t + self.h:.10g} s"
        return f"{inst.label}: fmi{inst.fmi}DoStep returned {status} at t = {t:.10g} s (step to {t + self.h:.10g} s)"

    def _blowup(self, L: _Link, t) -> str:
        v = L.src.view
        bad = int(np.argmax(~np.isfinite(v) | (np.abs(v) > self.bound)))
        return (f"{L.src.inst.name}: output {L.src.inst.name}.{L.names[bad][0]} = {v[bad]:g} is non-finite or beyond "
                f"the bound {self.bound:g} at t = {t:.10g} s (state blew up)")


class _Progress:
    """tqdm if installed, else a carriage-return line on stderr; silent when disabled."""

    def __init__(self, total: int, desc: str, enabled: bool):
        self.enabled, self.total, self.last = enabled, total, 0
        self.bar = None
        if not enabled:
            return
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="step", unit_scale=True, leave=False, file=sys.stderr)
        except ImportError:
            self.desc = desc
            self.t0 = _time.perf_counter()

    def update(self, k: int):
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(k - self.last)
        else:
            el = _time.perf_counter() - self.t0
            sys.stderr.write(f"\r{self.desc}: {100.0 * k / self.total:5.1f} % ({k}/{self.total} steps, {el:.1f} s)")
            sys.stderr.flush()
        self.last = k

    def close(self):
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.close()
        else:
            sys.stderr.write("\n")
