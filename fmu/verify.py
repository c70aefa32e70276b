"""robofmu.fmu.verify: check a built FMU against the Block's CasADi Functions.

The FMU is loaded through fmpy (FMU2Slave) and driven like a co-simulation master would; the
reference is the Block's own Functions evaluated in Python by CasADi.

Cases:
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

Error measure: err = |fmu - ref| / max(|ref|, floor) per element, required <= rtol (1e-12).
Both sides run the same IEEE-754 double operations in the same order (no -ffast-math, no FMA
contraction in ISO C mode on x86-64), so the expected error is exactly 0 and the report records
whether every comparison was bit-identical.  The floor (default 1e-6, in the signal's SI unit)
only keeps the measure finite for values that are (nearly) zero: a rounding difference would be
relative to the operands' magnitude (O(1) for joint angles, torques, gains), not to a cancelled
result, so below 1e-6 the comparison becomes absolute at 1e-18.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from ..codegen.block import Block
from ..codegen.cgen import dense_function
from ..codegen.errors import RobofmuError
from .spec import make_spec


class VerifyError(RobofmuError):
    """The FMU cannot be verified at all (cannot be loaded, variables do not match the Block)."""


# --------------------------------------------------------------------------------------------
# fmpy helpers (also used by the tests)
# --------------------------------------------------------------------------------------------

class LogCapture:
    """fmi2 callbacks whose logger appends (status, category, message) to `messages`."""

    def __init__(self, echo: bool = False):
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
        from fmpy import calloc, free

        self.messages: list[tuple[int, str, str]] = []
        self.echo = echo

        def logger(env, name, status, category, message):
            msg = message.decode("utf-8", "replace") if message else ""
            cat = category.decode() if category else ""
            self.messages.append((int(status), cat, msg))
            if self.echo:
                print(f"[{status}] {cat}: {msg}")

        self._logger = fmi2CallbackLoggerTYPE(logger)
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = self._logger
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:  # formats the variadic message in C (our messages are pre-formatted with '%' doubled)
            from fmpy.logging import addLoggerProxy
            from ctypes import byref

            addLoggerProxy(byref(self.callbacks))
        except Exception:  # pragma: no cover - fmpy without the native proxy
            pass

    def text(self) -> str:
        return "\n".join(m for _, _, m in self.messages)

    def clear(self) -> None:
        self.messages.clear()


def load_slave(unzipdir: str, instance_name: str = "instance"):
    """An fmpy FMU2Slave for an extracted FMU (not instantiated)."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(unzipdir)
    return md, FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                         instanceName=instance_name)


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
        out.append(f"FMU {r.model_identifier} (block {r.block_name}): {'PASS' if r.ok else 'FAIL'}   {r.fmu_path}")
        out.append(f"  {r.n_random} random cases (seed {r.seed}) + {r.duration:g} s trajectory at h = {r.h:g}; "
                   f"{r.steps} steps; rtol {r.rtol:g}, floor {r.floor:g}; {r.seconds:.2f} s")
        out.append(f"  {'quantity':<10} {'compared':>9} {'max rel err':>12} {'bit-identical':>14}  worst")
        for name, q in r.quantities.items():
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

    def __init__(self, block: Block):
        self.init = dense_function(block.init, "ref_init")
        self.output = dense_function(block.output, "ref_output")
        self.step = dense_function(block.step, "ref_step")

    def x0(self, p, u):
        return _np(self.init(p, u))

    def y(self, t, x, u, p):
        return _np(self.output(t, x, u, p))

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


class _Run:
    """One FMU instance driven step by step, compared against the reference on the fly."""

    def __init__(self, report: VerifyReport, slave, spec, ref: _Ref, names: dict, floor: float, label: str):
        self.r, self.s, self.spec, self.ref, self.names, self.floor, self.label = (
            report, slave, spec, ref, names, floor, label)
        self.vr = {a: spec.vrs(a) for a in ("x", "u", "p", "y")}

    def cmp(self, qname: str, fmu, ref, names, where):
        self.r.quantities[qname].update(fmu, ref, names, f"{self.label} {where}", self.floor)

    def get(self, a):
        return np.array(self.s.getReal(self.vr[a]), dtype=float) if self.vr[a] else np.zeros(0)

    def run(self, p, u_init, inputs, t0: float, h: float, nsteps: int) -> None:
        """Initialize with (p, u_init), then before step k set u = inputs(k, t_k)."""
        s = self.s
        s.instantiate(callbacks=self.capture.callbacks)
        try:
            s.setupExperiment(startTime=t0)
            u = np.asarray(u_init, dtype=float)
            if self.vr["p"]:
                s.setReal(self.vr["p"], list(p))
            if self.vr["u"]:
                s.setReal(self.vr["u"], list(u))
            s.enterInitializationMode()
            s.exitInitializationMode()
            x = self.ref.x0(p, u)
            t = t0
            self.cmp("init", self.get("x"), x, self.names["x"], f"t={t:g}")
            self.cmp("output", self.get("y"), self.ref.y(t, x, u, p), self.names["y"], f"t={t:g}")
            for k in range(nsteps):
                u = inputs(k, t)
                if self.vr["u"]:
                    s.setReal(self.vr["u"], list(u))
                    self.cmp("output", self.get("y"), self.ref.y(t, x, u, p), self.names["y"],
                             f"step {k} t={t:g} (new inputs)")
                s.doStep(currentCommunicationPoint=t, communicationStepSize=h)
                x = self.ref.xn(t, h, x, u, p)
                t = t + h
                self.r.steps += 1
                self.cmp("state", self.get("x"), x, self.names["x"], f"step {k + 1} t={t:g}")
                self.cmp("output", self.get("y"), self.ref.y(t, x, u, p), self.names["y"], f"step {k + 1} t={t:g}")
            s.terminate()
        finally:
            s.freeInstance()


def verify_fmu(block: Block, fmu_path: str, n_random: int = 5, seed: int = 0, duration: float = 2.0,
               h: float = 1e-3, random_steps: int = 5, rtol: float = 1e-12, floor: float = 1e-6,
               perturb: float = 0.03, input_scale: float = 0.5, init_scale: float = 0.05) -> VerifyReport:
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
        mid = md.coSimulation.modelIdentifier
        report = VerifyReport(fmu_path=fmu_path, model_identifier=mid, block_name=block.name, n_random=n_random,
                              seed=seed, duration=duration, h=h, rtol=rtol, floor=floor,
                              quantities={k: Quantity() for k in ("init", "output", "state")})
        spec = make_spec(block, mid)
        xml_vars = {v.name: v for v in md.modelVariables}
        for v in spec.variables:
            xv = xml_vars.get(v.name)
            if xv is None or xv.valueReference != v.value_reference or xv.causality != v.causality:
                report.failures.append(
                    f"FMU variables do not match block {block.name}: {v.name} (vr {v.value_reference}, "
                    f"{v.causality}) is " + ("missing" if xv is None else
                                             f"vr {xv.valueReference}, {xv.causality}") + " in the FMU")
                break
        if len(xml_vars) != len(spec.variables) and not report.failures:
            report.failures.append(f"FMU has {len(xml_vars)} variables, block {block.name} gives "
                                   f"{len(spec.variables)}")
        if report.failures:
            report.seconds = time.perf_counter() - t_start
            return report
        names = {a: [spec.var(a, i).name for i in range(n)]
                 for a, n in (("x", spec.nx), ("u", spec.nu), ("p", spec.np), ("y", spec.ny))}
        ref = _Ref(block)
        from fmpy.fmi2 import FMU2Slave

        capture = LogCapture()
        rng = np.random.default_rng(seed)
        u0 = block.u0()
        uscale = input_scale * np.maximum(1.0, np.abs(u0))
        cases = []
        for c in range(n_random):
            p = random_parameters(block, rng, perturb, init_scale)
            us = [u0 + rng.uniform(-1, 1, size=u0.size) * uscale for _ in range(random_steps + 1)]
            cases.append((f"random case {c}", p, us[0], (lambda k, t, us=us: us[k + 1]), random_steps))
        nsteps = int(round(duration / h))
        cases.append(("trajectory", block.p0(), smooth_inputs(block, 0.0), (lambda k, t: smooth_inputs(block, t)),
                      nsteps))
        for label, p, u_init, inputs, n in cases:
            # fmpy's freeInstance also unloads the library: one FMU2Slave per instance
            slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=mid, instanceName="verify")
            run = _Run(report, slave, spec, ref, names, floor, label)
            run.capture = capture
            try:
                run.run(p, u_init, inputs, 0.0, h, n)
            except Exception as e:  # an FMI call failed: record it with the FMU's log
                log = capture.text()
                report.failures.append(f"{label}: {type(e).__name__}: {e}" + (f"; FMU log: {log}" if log else ""))
            capture.clear()
        report.seconds = time.perf_counter() - t_start
        return report
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


__all__ = ["VerifyReport", "Quantity", "verify_fmu", "format_report", "LogCapture", "load_slave", "VerifyError",
           "random_parameters", "smooth_inputs", "init_parameter_mask"]
