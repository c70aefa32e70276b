"""robofmu.cosim.master: a fixed-step FMI 2.0 Co-Simulation master on fmpy.

Connections are data: (``"src_instance.var"``, ``"dst_instance.var"``) pairs, resolved by name to
value references once, before the loop (a vector name such as ``q`` expands to ``q[1]``, ``q[2]``
in value-reference order, matrices column-major).  Communication times are t_k = t0 + k*h, never
accumulated.  Two orderings (docs/cosim.md):

gauss-seidel  at t_k, instances get their inputs in feedthrough order (an instance whose outputs
              depend directly on its inputs, like a controller's tau on q, gets its inputs before
              its outputs are read), so every exchanged value is the output at t_k for the inputs
              at t_k; then every instance steps [t_k, t_k + h] with its inputs held.
jacobi        at t_k, every output is read first, then every input is set, then all step: a
              direct-feedthrough output is seen with the inputs of t_{k-1} (one step of delay).
gauss-seidel-pc  predictor-corrector on top of gauss-seidel: save every FMU state
              (fmi2GetFMUstate), step with the inputs u_k, exchange at t_{k+1} to get u_{k+1},
              restore (fmi2SetFMUstate), step again with (u_k + u_{k+1}) / 2 held; second order in
              h for twice the cost (needs canGetAndSetFMUstate).

The loop uses fmpy's raw fmi2 calls on preallocated ctypes arrays.  An FMU status of fmi2Discard
or worse (fmpy raises FMICallException), or an exchanged/recorded value that is non-finite or
beyond `bound`, stops the run: the result keeps what was recorded so far, `complete = False` and
a message naming the instance, the time and the status.
"""
from __future__ import annotations

import ctypes
import math
import os
import shutil
import sys
import time as _time
import weakref
from dataclasses import dataclass, field

import numpy as np

from ..codegen.errors import RobofmuError
from . import cstep

ORDERINGS = ("gauss-seidel", "jacobi", "gauss-seidel-pc")
STATUS = {0: "fmi2OK", 1: "fmi2Warning", 2: "fmi2Discard", 3: "fmi2Error", 4: "fmi2Fatal", 5: "fmi2Pending"}


class CosimError(RobofmuError):
    """A co-simulation could not be set up (bad connection, variable, step, ...)."""


@dataclass
class InstanceSpec:
    """One FMU instance: a name, the .fmu (or extracted directory) and start values by variable name.

    start: {"K2": [30, 30], "q0[1]": 0.1, ...}; vector names expand like in connections.
    """

    name: str
    fmu: str
    start: dict = field(default_factory=dict)


@dataclass
class CosimResult:
    time: np.ndarray  # (K,)
    data: np.ndarray  # (K, len(columns))
    columns: list[str]  # "instance.variable"
    complete: bool
    message: str
    steps: int  # communication steps done
    wall_seconds: float
    h: float
    ordering: str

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
# loading


def _unzip_dir(fmu_path: str, cache: dict) -> str:
    from fmpy import extract

    if os.path.isdir(fmu_path):
        return fmu_path
    if fmu_path not in cache:
        cache[fmu_path] = extract(fmu_path)
    return cache[fmu_path]


class _Inst:
    def __init__(self, spec: InstanceSpec, unzipdir: str):
        from fmpy import read_model_description

        self.name = spec.name
        self.spec = spec
        self.unzipdir = unzipdir
        self.md = read_model_description(unzipdir)
        if self.md.coSimulation is None:
            raise CosimError(f"instance {spec.name}: {spec.fmu} is not a Co-Simulation FMU")
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.order = [v.name for v in self.md.modelVariables]
        # output name -> set of input names it depends on directly (ModelStructure)
        self.deps: dict[str, set] = {}
        for o in self.md.outputs:
            self.deps[o.variable.name] = {d.name for d in (o.dependencies or [])}
        self.feedthrough = any(self.deps.values())
        self.slave = None

    def expand(self, var: str, where: str) -> list:
        """Variable name -> the model variables it denotes (itself, or var[...] elements)."""
        if var in self.vars:
            return [self.vars[var]]
        out = [self.vars[n] for n in self.order if n.startswith(var + "[") and n.endswith("]")
               and "[" not in n[len(var) + 1 : -1]]
        if not out:
            stem = sorted({n.split("[")[0] for n in self.order})
            raise CosimError(f"{where}: {self.name} has no variable {var!r} (has: {', '.join(stem)})")
        return out


def _arr(n: int):
    return (ctypes.c_double * max(n, 1))()


def _vrarr(vrs):
    a = (ctypes.c_uint * max(len(vrs), 1))()
    for i, v in enumerate(vrs):
        a[i] = v
    return a


@dataclass
class _Link:
    """One group of values moved from one source instance to one destination instance."""

    src: _Inst
    dst: _Inst
    src_vr: object
    dst_vr: object
    buf: object
    n: int
    view: np.ndarray = None
    names: list = None


class Master:
    """A fixed-step master for a set of instances and connections (see module docstring)."""

    def __init__(self, instances: list[InstanceSpec], connections: list[tuple[str, str]], h: float,
                 t_stop: float, t0: float = 0.0, ordering: str = "gauss-seidel", record: list[str] | None = None,
                 record_every: int = 1, bound: float = 1e8, check_inputs: bool = True, where: str = "cosim",
                 compiled: bool = True):
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise CosimError(f"{where}: step = {h!r}: the communication step must be a finite number > 0")
        if not (math.isfinite(t_stop) and t_stop > t0):
            raise CosimError(f"{where}: stop_time = {t_stop!r}: must be finite and > start time {t0}")
        if ordering not in ORDERINGS:
            raise CosimError(f"{where}: ordering = {ordering!r}: must be one of {list(ORDERINGS)}")
        if int(record_every) != record_every or record_every < 1:
            raise CosimError(f"{where}: record_every = {record_every!r}: must be a positive integer")
        self.h, self.t0, self.t_stop, self.ordering = float(h), float(t0), float(t_stop), ordering
        self.K = int(round((t_stop - t0) / h))
        if abs(self.K * h - (t_stop - t0)) > 1e-9 * max(1.0, abs(t_stop)):
            raise CosimError(f"{where}: step = {h!r}: must divide the simulated time {t_stop - t0:g} s")
        self.record_every = int(record_every)
        self.bound = float(bound)
        self.where = where
        self.compiled = bool(compiled)  # C inner loop for gauss-seidel/jacobi; False: the Python reference loop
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
            d = _unzip_dir(s.fmu, unz)
            if fresh:
                self._cleanups.append(weakref.finalize(self, shutil.rmtree, d, True))
            self.inst[s.name] = _Inst(s, d)
        self._resolve_connections(connections, check_inputs)
        self._resolve_start()
        self._resolve_record(record)

    # -- resolution ----------------------------------------------------------------------------

    def _split(self, ref: str, what: str) -> tuple[_Inst, str]:
        if not isinstance(ref, str) or "." not in ref:
            raise CosimError(f"{self.where}: {what} = {ref!r}: must be 'instance.variable'")
        iname, var = ref.split(".", 1)
        if iname not in self.inst:
            raise CosimError(f"{self.where}: {what} = {ref!r}: no instance {iname!r} (instances: {list(self.inst)})")
        return self.inst[iname], var

    def _resolve_connections(self, connections, check_inputs):
        pairs = []  # (src inst, src var, dst inst, dst var) element-wise
        seen_dst = {}
        for c in connections:
            if not (isinstance(c, (list, tuple)) and len(c) == 2):
                raise CosimError(f"{self.where}: connection = {c!r}: must be a pair [source, destination]")
            si, sv = self._split(c[0], "connection source")
            di, dv = self._split(c[1], "connection destination")
            se, de = si.expand(sv, f"{self.where}: connection {c[0]!r}"), di.expand(dv, f"{self.where}: connection {c[1]!r}")
            if len(se) != len(de):
                raise CosimError(f"{self.where}: connection {c!r}: {c[0]} has {len(se)} elements, {c[1]} has {len(de)}")
            for a, b in zip(se, de):
                if a.causality != "output":
                    raise CosimError(f"{self.where}: connection source {si.name}.{a.name}: causality is {a.causality}, must be output")
                if b.causality != "input":
                    raise CosimError(f"{self.where}: connection destination {di.name}.{b.name}: causality is {b.causality}, must be input")
                key = (di.name, b.name)
                if key in seen_dst:
                    raise CosimError(f"{self.where}: {di.name}.{b.name} is connected twice ({seen_dst[key]} and {si.name}.{a.name})")
                seen_dst[key] = f"{si.name}.{a.name}"
                pairs.append((si, a, di, b))
        self.connected = set(seen_dst)
        if check_inputs:
            for inst in self.inst.values():
                given = set()
                for k in inst.spec.start:
                    given |= {v.name for v in inst.expand(k, f"{self.where}: {inst.name}.start.{k}")}
                for v in inst.md.modelVariables:
                    if v.causality == "input" and (inst.name, v.name) not in self.connected and v.name not in given:
                        raise CosimError(f"{self.where}: input {inst.name}.{v.name} is neither connected nor given a start value")
        # group by (src, dst), keep element order
        groups: dict = {}
        for si, a, di, b in pairs:
            groups.setdefault((si.name, di.name), []).append((a, b))
        self.links: list[_Link] = []
        for (sn, dn), lst in groups.items():
            n = len(lst)
            link = _Link(self.inst[sn], self.inst[dn], _vrarr([a.valueReference for a, _ in lst]),
                         _vrarr([b.valueReference for _, b in lst]), _arr(n), n,
                         names=[(a.name, b.name) for a, b in lst])
            link.view = np.frombuffer(link.buf, dtype=np.float64, count=n)
            self.links.append(link)
        # Gauss-Seidel order: destinations whose sources have feedthrough come after those sources
        self.gs_links = self._feedthrough_order()

    def _feedthrough_order(self) -> list[_Link]:
        """Order links so that a link from a feedthrough instance S runs after every link into S."""
        remaining = list(self.links)
        done_dst: set = set()
        out = []
        while remaining:
            progress = False
            for link in list(remaining):
                src = link.src
                needs = [l2 for l2 in remaining if l2.dst is src and l2 is not link] if src.feedthrough else []
                if self._feeds_through(link) and needs:
                    continue
                out.append(link)
                remaining.remove(link)
                done_dst.add(link.dst.name)
                progress = True
            if not progress:
                names = [f"{l.src.name}->{l.dst.name}" for l in remaining]
                raise CosimError(f"{self.where}: algebraic loop through direct feedthrough in connections {names}")
        return out

    def _feeds_through(self, link: _Link) -> bool:
        return any(link.src.deps.get(a) for a, _ in link.names)

    def _resolve_start(self):
        for inst in self.inst.values():
            vrs, vals = [], []
            for k, val in inst.spec.start.items():
                elems = inst.expand(k, f"{self.where}: {inst.name}.start.{k}")
                arr = np.atleast_1d(np.asarray(val, dtype=float)).ravel() if not isinstance(val, str) else None
                if arr is None or (arr.size not in (1, len(elems))):
                    raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: needs {len(elems)} number(s)")
                if arr.size == 1:
                    arr = np.full(len(elems), arr[0])
                if not np.all(np.isfinite(arr)):
                    raise CosimError(f"{self.where}: {inst.name}.start.{k} = {val!r}: must be finite")
                for v, x in zip(elems, arr):
                    if v.causality not in ("parameter", "input"):
                        raise CosimError(f"{self.where}: {inst.name}.start.{k}: {v.name} has causality {v.causality}; only parameters and inputs take start values")
                    vrs.append(v.valueReference)
                    vals.append(float(x))
            inst.start_vrs, inst.start_vals = vrs, vals

    def _resolve_record(self, record):
        if record is None:
            record = [f"{i.name}.{v.name}" for i in self.inst.values() for v in i.md.modelVariables
                      if v.causality in ("output", "input")]
        cols, per = [], {}
        for ref in record:
            inst, var = self._split(ref, "record")
            for v in inst.expand(var, f"{self.where}: record {ref!r}"):
                if v.type != "Real":
                    raise CosimError(f"{self.where}: record {ref!r}: {v.name} is {v.type}; only Real variables are recorded")
                cols.append(f"{inst.name}.{v.name}")
                per.setdefault(inst.name, []).append(v.valueReference)
        self.columns = cols
        self.rec = []  # (inst, vr array, buffer, view, column slice)
        k = 0
        for iname, vrs in per.items():
            buf = _arr(len(vrs))
            self.rec.append((self.inst[iname], _vrarr(vrs), buf, np.frombuffer(buf, np.float64, len(vrs)), slice(k, k + len(vrs))))
            k += len(vrs)
        # columns grouped per instance in the order above
        self.columns = [c for iname in per for c in cols if c.split(".", 1)[0] == iname]

    # -- running -------------------------------------------------------------------------------

    def _call(self, inst: _Inst, fname: str, t: float, fn, *args):
        from fmpy.fmi1 import FMICallException

        try:
            return fn(*args)
        except FMICallException as e:
            raise _Stop(f"{inst.name} ({os.path.basename(inst.spec.fmu)}): {fname} returned "
                        f"{STATUS.get(e.status, e.status)} at t = {t:.10g} s") from None

    def _instantiate(self):
        from fmpy.fmi2 import FMU2Slave

        for inst in self.inst.values():
            s = FMU2Slave(guid=inst.md.guid, unzipDirectory=inst.unzipdir,
                          modelIdentifier=inst.md.coSimulation.modelIdentifier, instanceName=inst.name)
            s.instantiate(loggingOn=False)
            inst.slave = s
            c = s.component
            self._call(inst, "fmi2SetupExperiment", self.t0, s.fmi2SetupExperiment, c, 0, 0.0, self.t0, 1, self.t_stop)
            if inst.start_vrs:
                n = len(inst.start_vrs)
                vals = _arr(n)
                for i, x in enumerate(inst.start_vals):
                    vals[i] = x
                self._call(inst, "fmi2SetReal (start values)", self.t0, s.fmi2SetReal, c, _vrarr(inst.start_vrs), n, vals)
            self._call(inst, "fmi2EnterInitializationMode", self.t0, s.fmi2EnterInitializationMode, c)
        # initial exchange in initialization mode: feedthrough order, twice (a chain of two settles)
        for _ in range(2):
            self._exchange_gs(self.t0)
        for inst in self.inst.values():
            self._call(inst, "fmi2ExitInitializationMode", self.t0, inst.slave.fmi2ExitInitializationMode, inst.slave.component)

    def _exchange_gs(self, t):
        for L in self.gs_links:
            s, d = L.src.slave, L.dst.slave
            self._call(L.src, "fmi2GetReal", t, s.fmi2GetReal, s.component, L.src_vr, L.n, L.buf)
            self._call(L.dst, "fmi2SetReal", t, d.fmi2SetReal, d.component, L.dst_vr, L.n, L.buf)

    def _terminate(self):
        for inst in self.inst.values():
            s = inst.slave
            if s is None:
                continue
            try:
                s.fmi2Terminate(s.component)
            except Exception:
                pass
            try:
                s.freeInstance()
            except Exception:
                pass
            inst.slave = None

    def run(self, progress: bool = False, desc: str = "") -> CosimResult:
        from fmpy.fmi1 import FMICallException

        K, h, t0, m = self.K, self.h, self.t0, self.record_every
        nrec = K // m + 1 + (1 if K % m else 0)
        data = np.full((nrec, len(self.columns)), np.nan)
        times = np.full(nrec, np.nan)
        bound = self.bound
        pc = self.ordering == "gauss-seidel-pc"
        gs = self.ordering in ("gauss-seidel", "gauss-seidel-pc")
        links = self.gs_links if gs else self.links
        rec = self.rec
        insts = list(self.inst.values())
        steppers = [(i, i.slave) for i in insts]
        link_calls = []
        states = []
        row = 0
        k = 0
        message, complete = "", True
        bar = _Progress(K, desc or self.where, progress and K >= 20000)
        tic = _time.perf_counter()
        try:
            self._instantiate()
            steppers = [(i, i.slave.fmi2DoStep, i.slave.component) for i in insts]
            link_calls = [(L, L.src.slave.fmi2GetReal, L.src.slave.component, L.dst.slave.fmi2SetReal,
                           L.dst.slave.component, L.src_vr, L.dst_vr, L.n, L.buf, L.view) for L in links]
            rec_calls = [(i.slave.fmi2GetReal, i.slave.component, vr, len(view), buf, view, sl, i) for i, vr, buf, view, sl in rec]
            bar_every = max(1, K // 200)
            u_k = [np.zeros(L.n) for L in links]
            states = [(i, ctypes.c_void_p()) for i in insts] if pc else []
            if pc and not all(i.md.coSimulation.canGetAndSetFMUstate for i in insts):
                raise _Stop("ordering gauss-seidel-pc needs canGetAndSetFMUstate in every FMU")
            stepper = cstep.load() if self.compiled else None
            if stepper is not None:
                k, row, failure = self._run_compiled(stepper, links, insts, states, data, times, bar, bar_every)
                if failure:
                    raise _Stop(failure)
            while stepper is None:
                t = t0 + k * h
                last = k == K
                try:
                    if gs:
                        for L, get, cs, set_, cd, svr, dvr, n, buf, view in link_calls:
                            get(cs, svr, n, buf)
                            set_(cd, dvr, n, buf)
                            if not (np.max(np.abs(view)) <= bound):
                                raise _Stop(self._blowup(L, view, t))
                        if k % m == 0 or last:
                            self._record(rec_calls, data, times, row, t)
                            row += 1
                    else:
                        for L, get, cs, set_, cd, svr, dvr, n, buf, view in link_calls:
                            get(cs, svr, n, buf)
                            if not (np.max(np.abs(view)) <= bound):
                                raise _Stop(self._blowup(L, view, t))
                        if k % m == 0 or last:
                            self._record(rec_calls, data, times, row, t)
                            row += 1
                        for L, get, cs, set_, cd, svr, dvr, n, buf, view in link_calls:
                            set_(cd, dvr, n, buf)
                    if last:
                        break
                    if pc:
                        for j, L in enumerate(links):
                            u_k[j][:] = L.view
                        for inst, st in states:
                            self._call(inst, "fmi2GetFMUstate", t, inst.slave.fmi2GetFMUstate, inst.slave.component, ctypes.byref(st))
                        self._step_all(steppers, t, h, FMICallException)
                        for L, get, cs, set_, cd, svr, dvr, n, buf, view in link_calls:
                            get(cs, svr, n, buf)
                            set_(cd, dvr, n, buf)
                        for inst, st in states:
                            self._call(inst, "fmi2SetFMUstate", t, inst.slave.fmi2SetFMUstate, inst.slave.component, st)
                        for j, (L, get, cs, set_, cd, svr, dvr, n, buf, view) in enumerate(link_calls):
                            view[:] = 0.5 * (u_k[j] + view)
                            set_(cd, dvr, n, buf)
                    self._step_all(steppers, t, h, FMICallException)
                except FMICallException as e:  # a get/set in the loop
                    raise _Stop(f"{self.where}: an fmi2GetReal/fmi2SetReal returned {STATUS.get(e.status, e.status)} at t = {t:.10g} s") from None
                k += 1
                if k % bar_every == 0:
                    bar.update(k)
        except _Stop as e:
            complete, message = False, e.message
        finally:
            bar.close()
            for inst, st in (states if pc else []):
                if st.value and inst.slave is not None:
                    try:
                        inst.slave.fmi2FreeFMUstate(inst.slave.component, ctypes.byref(st))
                    except Exception:
                        pass
            self._terminate()
            for c in self._cleanups:
                c()
        wall = _time.perf_counter() - tic
        if complete:
            message = f"completed {K} steps of h = {h:g} s ({self.ordering}) in {wall:.2f} s"
        return CosimResult(times[:row].copy(), data[:row].copy(), list(self.columns), complete, message, k, wall, h,
                           self.ordering)

    @staticmethod
    def _step_all(steppers, t, h, exc):
        for inst, step, c in steppers:
            try:
                step(c, t, h, 1)
            except exc as e:
                raise _Stop(f"{inst.name} ({os.path.basename(inst.spec.fmu)}): fmi2DoStep returned "
                            f"{STATUS.get(e.status, e.status)} at t = {t:.10g} s (step to {t + h:.10g} s)") from None

    def _record(self, rec_calls, data, times, row, t):
        for get, c, vr, n, buf, view, sl, inst in rec_calls:
            get(c, vr, n, buf)
            data[row, sl] = view
            if not (np.max(np.abs(view)) <= self.bound):
                times[row] = t
                raise _Stop(self._rec_blowup(inst, view, sl, t))
        times[row] = t

    def _rec_blowup(self, inst, view, sl, t) -> str:
        bad = int(np.argmax(~np.isfinite(view) | (np.abs(view) > self.bound)))
        col = self.columns[sl.start + bad]
        return (f"{inst.name}: recorded value {col} = {view[bad]:g} is non-finite or beyond the bound "
                f"{self.bound:g} at t = {t:.10g} s (state blew up)")

    def _run_compiled(self, run_c, links, insts, states, data, times, bar, chunk):
        """The inner loop in C (cosim/c/stepper.c): the same fmi2 calls in the same order as the
        Python loop, on fmpy's resolved function pointers; failures become the same messages.
        `states` holds the FMU-state handles of gauss-seidel-pc (freed by the caller).
        Returns (k, row, failure message or None) as the Python loop leaves them."""
        K, h, t0 = self.K, self.h, self.t0
        clinks = (cstep.Link * max(1, len(links)))()
        saves = [_arr(L.n) for L in links]  # u_k of the predictor-corrector
        for j, L in enumerate(links):
            s_, d_ = L.src.slave, L.dst.slave
            clinks[j] = cstep.Link(cstep.fn_pointer(s_, "fmi2GetReal"), s_.component, cstep.fn_pointer(d_, "fmi2SetReal"),
                                   d_.component, cstep.address(L.src_vr), cstep.address(L.dst_vr), L.n, cstep.address(L.buf),
                                   cstep.address(saves[j]))
        handles = dict((id(i), st) for i, st in states)
        csteps = (cstep.Stepper * len(insts))()
        for i, inst in enumerate(insts):
            st = handles.get(id(inst))
            csteps[i] = cstep.Stepper(cstep.fn_pointer(inst.slave, "fmi2DoStep"), inst.slave.component,
                                      cstep.fn_pointer(inst.slave, "fmi2GetFMUstate") if st is not None else None,
                                      cstep.fn_pointer(inst.slave, "fmi2SetFMUstate") if st is not None else None,
                                      ctypes.addressof(st) if st is not None else None)
        crecs = (cstep.Rec * max(1, len(self.rec)))()
        for r, (inst, vr, buf, view, sl) in enumerate(self.rec):
            crecs[r] = cstep.Rec(cstep.fn_pointer(inst.slave, "fmi2GetReal"), inst.slave.component, cstep.address(vr),
                                 len(view), sl.start, cstep.address(buf))
        out = cstep.Outcome()
        k, row = 0, 0
        while k <= K:
            k_end = min(K, k + chunk - 1)
            run_c(cstep.ORDERING_CODES[self.ordering], t0, h, k, k_end, K, self.record_every, clinks, len(links), csteps, len(insts),
                  crecs, len(self.rec), data.ctypes.data, times.ctypes.data, data.shape[1], row, self.bound, out)
            k, row = out.k, out.row
            if out.kind != cstep.OK:
                return k, row, self._compiled_failure(out, links, insts, t0 + k * h)
            bar.update(min(k, K))
        return K, row, None

    def _compiled_failure(self, out, links, insts, t) -> str:
        status = STATUS.get(out.status, out.status)
        if out.kind in (cstep.GET, cstep.SET, cstep.REC_GET):
            return f"{self.where}: an fmi2GetReal/fmi2SetReal returned {status} at t = {t:.10g} s"
        if out.kind == cstep.LINK_BOUND:
            return self._blowup(links[out.index], links[out.index].view, t)
        if out.kind == cstep.REC_BOUND:
            inst, vr, buf, view, sl = self.rec[out.index]
            return self._rec_blowup(inst, view, sl, t)
        inst = insts[out.index]
        if out.kind in (cstep.GETSTATE, cstep.SETSTATE):
            fname = "fmi2GetFMUstate" if out.kind == cstep.GETSTATE else "fmi2SetFMUstate"
            return f"{inst.name} ({os.path.basename(inst.spec.fmu)}): {fname} returned {status} at t = {t:.10g} s"
        return (f"{inst.name} ({os.path.basename(inst.spec.fmu)}): fmi2DoStep returned "
                f"{status} at t = {t:.10g} s (step to {t + self.h:.10g} s)")

    def _blowup(self, L: _Link, view, t) -> str:
        bad = int(np.argmax(~np.isfinite(view) | (np.abs(view) > self.bound)))
        return (f"{L.src.name}: output {L.src.name}.{L.names[bad][0]} = {view[bad]:g} is non-finite or beyond the bound "
                f"{self.bound:g} at t = {t:.10g} s (state blew up)")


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
