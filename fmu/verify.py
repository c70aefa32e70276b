"""robofmu.fmu.verify: check a built FMU (FMI 2.0 or 3.0) against the Block's CasADi Functions.

The FMU is loaded through fmpy and driven like an importer would; the reference is the Block's
own Functions (and the derived ones of codegen.cgen.derivative_functions) evaluated in Python by
CasADi.

Cases (Co-Simulation unless noted):
  * `n_random` randomized cases: every parameter default is scaled by a factor in
    [1 - perturb, 1 + perturb] (signs kept, zeros stay zero), except the parameters the initial
    state depends on (q0, qd0, W0, ...: found from the sparsity of `init`), whose zero defaults
    additionally get an absolute N(0, init_scale) perturbation so that the initial state is not
    trivially zero; inputs are u0 + U(-1, 1) * input_scale * max(1, |u0|), redrawn before every
    one of `random_steps` steps.  Compared: the initial state (init), the outputs after
    initialization and after every step (with the new inputs already set, so direct
    feedthrough is exercised) and the states after every step.
  * one trajectory with default parameters over `duration` seconds with step `h`, inputs
    u0 + a_i sin(w_i t + phi_i) (smooth and deterministic).
  * the FMU's own defaults (`check_defaults`): the start values in modelDescription.xml must equal
    the Block's Signal starts ("xml_start"), and an instance on which nothing is set must give
    init(p0, u0), the outputs and `default_steps` steps with u0 held ("defaults").  A start value
    edited in the XML, or a default changed in sources/ and rebuilt, fails here.
  * Model Exchange (`check_me`): at random (t, x, u) with random parameters, fmi2GetDerivatives /
    fmi3GetContinuousStateDerivatives equal deriv(t, x, u, p) ("me_deriv") and the outputs equal
    output(t, x, u, p) ("me_output").
  * derivatives (`check_derivatives`): steps with random input derivatives (FMI 2.0) equal the
    first-order-hold step step_du ("step_du"), fmiXGetRealOutputDerivatives equals output_der
    ("output_der") and fmiXGetDirectionalDerivative for a random seed over every known equals the
    Jacobian-vector products jvp / jvp_init ("jvp").

Error measure: err = |fmu - ref| / max(|ref|, floor) per element, required <= rtol (1e-12).
Both sides run the same IEEE-754 double operations in the same order (no -ffast-math, no FMA
contraction in ISO C mode on x86-64), so the expected error is exactly 0 and the report records
whether every comparison was bit-identical.  The floor (default 1e-6, in the signal's SI unit)
only keeps the measure finite for values that are (nearly) zero.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from ..codegen.block import Block
from ..codegen.cgen import dense_function, derivative_functions
from ..codegen.errors import RobofmuError
from .spec import make_spec


class VerifyError(RobofmuError):
    """The FMU cannot be verified at all (cannot be loaded, variables do not match the Block)."""


# --------------------------------------------------------------------------------------------
# fmpy helpers (also used by the tests)
# --------------------------------------------------------------------------------------------

class LogCapture:
    """Logger callbacks that append (status, category, message) to `messages`.

    FMI 2.0: `callbacks` (fmi2CallbackFunctions with the importer's calloc/free); FMI 3.0:
    `log_message`, the Python function to pass as fmpy's logMessage.
    """

    def __init__(self, echo: bool = False):
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
        from fmpy import calloc, free

        self.messages: list[tuple[int, str, str]] = []
        self.echo = echo

        def logger(env, name, status, category, message):
            # robofmu pre-formats its messages and doubles every '%' (the logger's message is a printf
            # format), so undo that here instead of fmpy's native proxy, which keeps one logger per
            # process and would send every instance's messages to the last LogCapture created
            self._add(status, category, (message or b"").replace(b"%%", b"%"))

        self._logger = fmi2CallbackLoggerTYPE(logger)
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = self._logger
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)

    def _add(self, status, category, message):
        msg = message.decode("utf-8", "replace") if isinstance(message, bytes) else (message or "")
        cat = category.decode() if isinstance(category, bytes) else (category or "")
        self.messages.append((int(status), cat, msg))
        if self.echo:
            print(f"[{status}] {cat}: {msg}")

    def log_message(self, env, status, category, message):
        """FMI 3.0 logMessage callback."""
        self._add(status, category, message)

    def text(self) -> str:
        return "\n".join(m for _, _, m in self.messages)

    def clear(self) -> None:
        self.messages.clear()


def load_slave(unzipdir: str, instance_name: str = "instance", kind: str = "CoSimulation"):
    """(model description, fmpy instance) for an extracted FMU, not instantiated.

    FMI 2.0: FMU2Slave / FMU2Model; FMI 3.0: FMU3Slave / FMU3Model (kind = "ModelExchange").
    """
    from fmpy import read_model_description

    md = read_model_description(unzipdir)
    if md.fmiVersion.startswith("3"):
        from fmpy.fmi3 import FMU3Model, FMU3Slave

        cls = FMU3Slave if kind == "CoSimulation" else FMU3Model
    else:
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        cls = FMU2Slave if kind == "CoSimulation" else FMU2Model
    iface = md.coSimulation if kind == "CoSimulation" else md.modelExchange
    return md, cls(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=iface.modelIdentifier,
                   instanceName=instance_name)


class FmuDriver:
    """One fmpy instance of a robofmu FMU, addressed by Block vectors (x, u, p, y, d) for FMI 2.0 and 3.0.

    FMI 3.0 arrays are mapped with the spec's element order (row-major in the FMU).
    """

    def __init__(self, unzipdir: str, spec, kind: str = "CoSimulation", instance_name: str = "verify"):
        self.md, self.fmu = load_slave(unzipdir, instance_name, kind)
        self.v3 = self.md.fmiVersion.startswith("3")
        self.kind = kind
        self.spec = spec
        self.capture = LogCapture()
        self.t0, self.stop_time = 0.0, None
        if self.v3:
            self.vrs3 = {a: [v.value_reference for v in spec.variables3 if v.array == a] for a in "xupyd"}
            self.perm = {a: np.array([i for v in spec.variables3 if v.array == a for i in v.element_indices()],
                                     dtype=int) for a in "xupyd"}
        else:
            self.vrs2 = {a: spec.vrs(a) for a in "xupyd"}

    def n(self, array):
        return self.spec.size(array)

    # -- life cycle ----------------------------------------------------------------------------
    def instantiate(self, loggingOn=False):
        if self.v3:
            self.fmu.instantiate(loggingOn=loggingOn, logMessage=self.capture.log_message)
        else:
            self.fmu.instantiate(callbacks=self.capture.callbacks, loggingOn=loggingOn)

    def setup(self, t0: float = 0.0, stop_time=None):
        """FMI 2.0: fmi2SetupExperiment now; FMI 3.0 passes the times to fmi3EnterInitializationMode."""
        self.t0, self.stop_time = t0, stop_time
        if not self.v3:
            self.fmu.setupExperiment(startTime=t0, stopTime=stop_time)

    def enter_init(self):
        if self.v3:
            self.fmu.enterInitializationMode(startTime=self.t0, stopTime=self.stop_time)
        else:
            self.fmu.enterInitializationMode()

    def exit_init(self):
        self.fmu.exitInitializationMode()
        if self.kind == "ModelExchange":
            if self.v3:
                self.fmu.updateDiscreteStates()
            else:
                self.fmu.newDiscreteStates()
            self.fmu.enterContinuousTimeMode()

    def do_step(self, t, h):
        self.fmu.doStep(t, h)

    def free(self):
        try:
            self.fmu.terminate()
        except Exception:
            pass
        self.fmu.freeInstance()

    # -- values --------------------------------------------------------------------------------
    def get(self, array) -> np.ndarray:
        n = self.n(array)
        if n == 0:
            return np.zeros(0)
        if self.v3:
            vals = np.array(self.fmu.getFloat64(self.vrs3[array], n), dtype=float)
            out = np.empty(n)
            out[self.perm[array]] = vals
            return out
        return np.array(self.fmu.getReal(self.vrs2[array]), dtype=float)

    def set(self, array, values):
        values = np.asarray(values, dtype=float)
        if values.size == 0:
            return
        if self.v3:
            self.fmu.setFloat64(self.vrs3[array], list(values[self.perm[array]]))
        else:
            self.fmu.setReal(self.vrs2[array], list(values))

    def set_input_derivatives(self, du):
        """FMI 2.0 Co-Simulation only (FMI 3.0 has no input derivatives)."""
        du = np.asarray(du, dtype=float)
        if du.size:
            self.fmu.setRealInputDerivatives(self.vrs2["u"], [1] * du.size, list(du))

    def get_output_derivatives(self) -> np.ndarray:
        from ctypes import c_double, c_int32, c_uint32

        n = self.n("y")
        if n == 0:
            return np.zeros(0)
        if self.v3:
            vrs = self.vrs3["y"]
            vals = (c_double * n)()
            self.fmu.fmi3GetOutputDerivatives(self.fmu.component, (c_uint32 * len(vrs))(*vrs), len(vrs),
                                              (c_int32 * len(vrs))(*([1] * len(vrs))), vals, n)
            out = np.empty(n)
            out[self.perm["y"]] = np.array(vals[:])
            return out
        return np.array(self.fmu.getRealOutputDerivatives(self.vrs2["y"], [1] * n), dtype=float)

    def directional(self, unknown_arrays, known_seeds: dict) -> dict:
        """{array: sensitivity vector} for unknown arrays, seeds {array: vector} on the knowns."""
        knowns, seeds = [], []
        for a, s in known_seeds.items():
            s = np.asarray(s, dtype=float)
            if self.v3:
                knowns += self.vrs3[a]
                seeds += list(s[self.perm[a]])
            else:
                knowns += self.vrs2[a]
                seeds += list(s)
        unknowns = []
        for a in unknown_arrays:
            unknowns += self.vrs3[a] if self.v3 else self.vrs2[a]
        if self.v3:
            res = np.array(self.fmu.getDirectionalDerivative(unknowns, knowns, seeds,
                                                              sum(self.n(a) for a in unknown_arrays)))
        else:
            res = np.array(self.fmu.getDirectionalDerivative(unknowns, knowns, seeds))
        out, k = {}, 0
        for a in unknown_arrays:
            n = self.n(a)
            chunk = res[k:k + n]
            k += n
            if self.v3:
                v = np.empty(n)
                v[self.perm[a]] = chunk
                chunk = v
            out[a] = chunk
        return out

    # -- Model Exchange --------------------------------------------------------------------------
    def set_time(self, t):
        self.fmu.setTime(t)

    def set_states(self, x):
        from ctypes import c_double

        x = np.asarray(x, dtype=float)
        if self.v3:
            x = x[self.perm["x"]]
            self.fmu.setContinuousStates((c_double * x.size)(*x), x.size)
        else:
            self.fmu.setContinuousStates((c_double * x.size)(*x), x.size)

    def get_derivatives(self) -> np.ndarray:
        from ctypes import c_double

        n = self.n("x")
        buf = (c_double * max(n, 1))()
        if self.v3:
            self.fmu.getContinuousStateDerivatives(buf, n)
            out = np.empty(n)
            out[self.perm["x"]] = np.array(buf[:n])
            return out
        self.fmu.getDerivatives(buf, n)
        return np.array(buf[:n])


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------

@dataclass
class Quantity:
    compared: int = 0
    max_err: float = 0.0
    bit_identical: bool = True
    worst: str = ""  # where max_err was seen

    def update(self, fmu: np.ndarray, ref: np.ndarray, names: list[str], where: str, floor: float) -> float:
        fmu = np.asarray(fmu, dtype=float).ravel()
        ref = np.asarray(ref, dtype=float).ravel()
        self.compared += fmu.size
        if fmu.size == 0:
            return 0.0
        same = np.array_equal(fmu.view(np.int64), ref.view(np.int64)) if fmu.size else True
        if not same:
            self.bit_identical = False
        with np.errstate(invalid="ignore"):
            err = np.abs(fmu - ref) / np.maximum(np.abs(ref), floor)
        err = np.where(np.isnan(err), np.where(np.isnan(fmu) & np.isnan(ref), 0.0, np.inf), err)
        k = int(np.argmax(err))
        e = float(err[k])
        if e > self.max_err or (self.worst == "" and e >= self.max_err):
            self.max_err = e
            self.worst = f"{names[k]} at {where}: fmu {float(fmu[k])!r} ref {float(ref[k])!r}"
        return e


QUANTITIES = ("init", "output", "state", "xml_start", "defaults", "me_deriv", "me_output", "step_du", "output_der",
              "jvp")


@dataclass
class VerifyReport:
    fmu_path: str
    model_identifier: str
    block_name: str
    n_random: int
    seed: int
    duration: float
    h: float
    rtol: float
    floor: float
    quantities: dict[str, Quantity] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    fmi_version: str = "2.0"

    @property
    def max_err(self) -> float:
        return max((q.max_err for q in self.quantities.values()), default=0.0)

    @property
    def bit_identical(self) -> bool:
        return all(q.bit_identical for q in self.quantities.values())

    @property
    def ok(self) -> bool:
        return not self.failures and all(q.max_err <= self.rtol for q in self.quantities.values()) \
            and sum(q.compared for q in self.quantities.values()) > 0


def format_report(report: VerifyReport | list[VerifyReport]) -> str:
    """A table per FMU."""
    reports = report if isinstance(report, (list, tuple)) else [report]
    out = []
    for r in reports:
        out.append(f"FMU {r.model_identifier} (block {r.block_name}, FMI {r.fmi_version}): "
                   f"{'PASS' if r.ok else 'FAIL'}   {r.fmu_path}")
        out.append(f"  {r.n_random} random cases (seed {r.seed}) + {r.duration:g} s trajectory at h = {r.h:g}; "
                   f"{r.steps} steps; rtol {r.rtol:g}, floor {r.floor:g}; {r.seconds:.2f} s")
        out.append(f"  {'quantity':<10} {'compared':>9} {'max rel err':>12} {'bit-identical':>14}  worst")
        for name, q in r.quantities.items():
            if q.compared == 0:
                continue
            out.append(f"  {name:<10} {q.compared:>9d} {q.max_err:>12.3e} {('yes' if q.bit_identical else 'no'):>14}"
                       f"  {q.worst if q.max_err > 0 else ''}")
        for f in r.failures:
            out.append(f"  FAILURE: {f}")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------
# verification
# --------------------------------------------------------------------------------------------

def _np(v) -> np.ndarray:
    return np.array(v, dtype=float).ravel()


class _Ref:
    """The Block's Functions, densified like the generated C, evaluated numerically."""

    def __init__(self, block: Block, extras: bool = True):
        self.init = dense_function(block.init, "ref_init")
        self.output = dense_function(block.output, "ref_output")
        self.deriv = dense_function(block.deriv, "ref_deriv")
        self.step = dense_function(block.step, "ref_step")
        self.extra = derivative_functions(block, "ref")[0] if extras else None

    def x0(self, p, u):
        return _np(self.init(p, u))

    def y(self, t, x, u, p):
        return _np(self.output(t, x, u, p))

    def xd(self, t, x, u, p):
        return _np(self.deriv(t, x, u, p))

    def xn(self, t, h, x, u, p):
        return _np(self.step(t, h, x, u, p))


def init_parameter_mask(block: Block) -> np.ndarray:
    """True for parameters the initial state depends on."""
    f = dense_function(block.init, "mask_init")
    rows, cols = f.jac_sparsity(0, 0).get_triplet()
    m = np.zeros(block.np, dtype=bool)
    m[list(cols)] = True
    return m


def random_parameters(block: Block, rng: np.random.Generator, perturb: float = 0.03,
                      init_scale: float = 0.05) -> np.ndarray:
    p0 = block.p0()
    p = p0 * (1.0 + rng.uniform(-perturb, perturb, size=p0.size))
    zero_init = init_parameter_mask(block) & (p0 == 0.0)
    p[zero_init] = rng.normal(0.0, init_scale, size=int(zero_init.sum()))
    return p


def smooth_inputs(block: Block, t: float) -> np.ndarray:
    u0 = block.u0()
    i = np.arange(u0.size)
    a = 0.2 * np.maximum(1.0, np.abs(u0))
    return u0 + a * np.sin((1.0 + 0.37 * i) * t + 0.5 * i)


class _Check:
    """Comparisons into the report, with per-array element names."""

    def __init__(self, report: VerifyReport, names: dict, floor: float):
        self.r, self.names, self.floor = report, names, floor

    def cmp(self, qname: str, array: str, fmu, ref, where: str):
        self.r.quantities[qname].update(fmu, ref, self.names[array], where, self.floor)


def _run_cs(chk: _Check, drv: FmuDriver, ref: _Ref, label: str, p, u_init, inputs, t0: float, h: float,
            nsteps: int, set_params: bool = True, qnames=("init", "output", "state"), set_inputs: bool = True):
    """Initialize with (p, u_init), then before step k set u = inputs(k, t_k) (if set_inputs)."""
    qi, qo, qs = qnames
    drv.instantiate()
    try:
        drv.setup(t0)
        u = np.asarray(u_init, dtype=float)
        if set_params:
            drv.set("p", p)
        if set_inputs:
            drv.set("u", u)
        drv.enter_init()
        drv.fmu.exitInitializationMode()
        x = ref.x0(p, u)
        t = t0
        chk.cmp(qi, "x", drv.get("x"), x, f"{label} t={t:g}")
        chk.cmp(qo, "y", drv.get("y"), ref.y(t, x, u, p), f"{label} t={t:g}")
        for k in range(nsteps):
            if set_inputs:
                u = inputs(k, t)
                drv.set("u", u)
                chk.cmp(qo, "y", drv.get("y"), ref.y(t, x, u, p), f"{label} step {k} t={t:g} (new inputs)")
            drv.do_step(t, h)
            x = ref.xn(t, h, x, u, p)
            t = t + h
            chk.r.steps += 1
            chk.cmp(qs, "x", drv.get("x"), x, f"{label} step {k + 1} t={t:g}")
            chk.cmp(qo, "y", drv.get("y"), ref.y(t, x, u, p), f"{label} step {k + 1} t={t:g}")
    finally:
        drv.free()


def _xml_starts(md, spec, v3: bool) -> dict:
    """{(array, index): start} read from modelDescription.xml for parameters and inputs."""
    out = {}
    byname = {v.name: v for v in md.modelVariables}
    if v3:
        for sv in spec.variables3:
            if sv.array not in ("p", "u"):
                continue
            mv = byname.get(sv.name)
            if mv is None or mv.start is None:
                continue
            vals = [float(s) for s in str(mv.start).split()]
            for k, idx in enumerate(sv.element_indices()):
                if k < len(vals):
                    out[(sv.array, idx)] = vals[k]
    else:
        for sv in spec.variables:
            if sv.array not in ("p", "u"):
                continue
            mv = byname.get(sv.name)
            if mv is not None and mv.start is not None:
                out[(sv.array, sv.index)] = float(mv.start)
    return out


def verify_fmu(block: Block, fmu_path: str, n_random: int = 5, seed: int = 0, duration: float = 2.0,
               h: float = 1e-3, random_steps: int = 5, rtol: float = 1e-12, floor: float = 1e-6,
               perturb: float = 0.03, input_scale: float = 0.5, init_scale: float = 0.05,
               check_defaults: bool = True, check_me: bool = True, check_derivatives: bool = True,
               default_steps: int = 20, me_points: int = 10) -> VerifyReport:
    """Compare the FMU at `fmu_path` with `block`'s Functions (see the module docstring)."""
    from fmpy import extract, read_model_description

    t_start = time.perf_counter()
    fmu_path = os.path.abspath(fmu_path)
    tmp = tempfile.mkdtemp(prefix="robofmu_verify_")
    try:
        unzip = extract(fmu_path, unzipdir=tmp)
        md = read_model_description(unzip)
        if md.coSimulation is None:
            raise VerifyError(f"{fmu_path} is not a Co-Simulation FMU")
        v3 = md.fmiVersion.startswith("3")
        mid = md.coSimulation.modelIdentifier
        report = VerifyReport(fmu_path=fmu_path, model_identifier=mid, block_name=block.name, n_random=n_random,
                              seed=seed, duration=duration, h=h, rtol=rtol, floor=floor,
                              quantities={k: Quantity() for k in QUANTITIES}, fmi_version=md.fmiVersion)
        spec = make_spec(block, mid)
        xml_vars = {v.name: v for v in md.modelVariables}
        expect = spec.variables3 if v3 else spec.variables
        for v in expect:
            xv = xml_vars.get(v.name)
            if xv is None or xv.valueReference != v.value_reference or xv.causality != v.causality:
                report.failures.append(
                    f"FMU variables do not match block {block.name}: {v.name} (vr {v.value_reference}, "
                    f"{v.causality}) is " + ("missing" if xv is None else
                                             f"vr {xv.valueReference}, {xv.causality}") + " in the FMU")
                break
        if len(xml_vars) != len(expect) and not report.failures:
            report.failures.append(f"FMU has {len(xml_vars)} variables, block {block.name} gives {len(expect)}")
        if report.failures:
            report.seconds = time.perf_counter() - t_start
            return report
        names = {a: [spec.var(a, i).name for i in range(spec.size(a))] for a in "xupyd"}
        chk = _Check(report, names, floor)
        ref = _Ref(block, extras=check_derivatives)
        rng = np.random.default_rng(seed)
        u0, p0 = block.u0(), block.p0()
        uscale = input_scale * np.maximum(1.0, np.abs(u0))
        cases = []
        for c in range(n_random):
            p = random_parameters(block, rng, perturb, init_scale)
            us = [u0 + rng.uniform(-1, 1, size=u0.size) * uscale for _ in range(random_steps + 1)]
            cases.append((f"random case {c}", p, us[0], (lambda k, t, us=us: us[k + 1]), random_steps))
        nsteps = int(round(duration / h))
        cases.append(("trajectory", p0, smooth_inputs(block, 0.0), (lambda k, t: smooth_inputs(block, t)), nsteps))

        def attempt(label, body, kind="CoSimulation"):
            # fmpy's freeInstance also unloads the library: one fmpy object per instance
            drv = FmuDriver(unzip, spec, kind=kind)
            try:
                body(drv)
            except Exception as e:  # an FMI call failed: record it with the FMU's log
                log = drv.capture.text()
                report.failures.append(f"{label}: {type(e).__name__}: {e}" + (f"; FMU log: {log}" if log else ""))

        for label, p, u_init, inputs, n in cases:
            attempt(label, lambda drv, label=label, p=p, u_init=u_init, inputs=inputs, n=n:
                    _run_cs(chk, drv, ref, label, p, u_init, inputs, 0.0, h, n))

        if check_defaults:
            xml = _xml_starts(md, spec, v3)
            for array, vec in (("p", p0), ("u", u0)):
                got = np.array([xml.get((array, i), np.nan) for i in range(vec.size)])
                chk.cmp("xml_start", array, got, vec, "modelDescription.xml start")
            attempt("defaults", lambda drv: _run_cs(
                chk, drv, ref, "defaults (nothing set)", p0, u0, None, 0.0, h, default_steps, set_params=False,
                set_inputs=False, qnames=("defaults", "defaults", "defaults")))

        if check_me and md.modelExchange is not None:
            p_me = random_parameters(block, rng, perturb, init_scale)

            def me(drv):
                drv.instantiate()
                try:
                    drv.setup(0.0)
                    drv.set("p", p_me)
                    drv.set("u", u0)
                    drv.enter_init()
                    x = ref.x0(p_me, u0)
                    chk.cmp("me_deriv", "d", drv.get_derivatives(), ref.xd(0.0, x, u0, p_me), "ME initializationMode")
                    drv.exit_init()
                    for k in range(me_points):
                        t = float(rng.uniform(0.0, 2.0))
                        xk = x + 0.1 * np.maximum(1.0, np.abs(x)) * rng.standard_normal(x.size)
                        u = u0 + rng.uniform(-1, 1, size=u0.size) * uscale
                        drv.set_time(t)
                        drv.set_states(xk)
                        drv.set("u", u)
                        where = f"ME point {k} t={t:.6g}"
                        chk.cmp("me_deriv", "d", drv.get_derivatives(), ref.xd(t, xk, u, p_me), where)
                        chk.cmp("me_output", "y", drv.get("y"), ref.y(t, xk, u, p_me), where)
                        chk.cmp("me_deriv", "d", drv.get("d"), ref.xd(t, xk, u, p_me), where + " (der variables)")
                finally:
                    drv.free()
            attempt("Model Exchange", me, kind="ModelExchange")

        if check_derivatives:
            p_d = random_parameters(block, rng, perturb, init_scale)

            def derivs(drv):
                drv.instantiate()
                try:
                    drv.setup(0.0)
                    drv.set("p", p_d)
                    drv.set("u", u0)
                    drv.enter_init()
                    sp = rng.standard_normal(p_d.size)
                    su = rng.standard_normal(u0.size)
                    got = drv.directional(["x", "y", "d"], {"p": sp, "u": su})
                    r = [_np(v) for v in ref.extra["jvp_init"](0.0, p_d, u0, sp, su)]
                    for a, rv in zip("xyd", r):
                        chk.cmp("jvp", a, got[a], rv, "initializationMode (knowns p, u)")
                    drv.fmu.exitInitializationMode()
                    x, t = ref.x0(p_d, u0), 0.0
                    for k in range(random_steps):
                        u = u0 + rng.uniform(-1, 1, size=u0.size) * uscale
                        du = rng.uniform(-1, 1, size=u0.size) * uscale if not drv.v3 else np.zeros(u0.size)
                        drv.set("u", u)
                        if not drv.v3:
                            drv.set_input_derivatives(du)
                        drv.do_step(t, h)
                        x = _np(ref.extra["step_du"](t, h, x, u, du, p_d)) if np.any(du != 0) else ref.xn(t, h, x, u, p_d)
                        t = t + h
                        report.steps += 1
                        chk.cmp("step_du", "x", drv.get("x"), x, f"input-derivative step {k + 1} t={t:g}")
                        chk.cmp("output_der", "y", drv.get_output_derivatives(),
                                _np(ref.extra["output_der"](t, x, u, du, p_d)), f"after step {k + 1} t={t:g}")
                        sx = rng.standard_normal(x.size)
                        su = rng.standard_normal(u.size)
                        got = drv.directional(["y", "d"], {"x": sx, "u": su})
                        dy, dxd = (_np(v) for v in ref.extra["jvp"](t, x, u, p_d, sx, su))
                        chk.cmp("jvp", "y", got["y"], dy, f"step mode t={t:g} (knowns x, u)")
                        chk.cmp("jvp", "d", got["d"], dxd, f"step mode t={t:g} (knowns x, u)")
                finally:
                    drv.free()
            attempt("derivatives", derivs)
        report.seconds = time.perf_counter() - t_start
        return report
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


__all__ = ["VerifyReport", "Quantity", "verify_fmu", "format_report", "LogCapture", "load_slave", "VerifyError",
           "random_parameters", "smooth_inputs", "init_parameter_mask", "FmuDriver"]
