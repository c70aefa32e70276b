"""robofmu.fmu.spec: the one description of an FMU's variables, generated from a Block.

`make_spec(block, ...)` assigns value references once, in order (parameters, inputs, outputs,
states), and computes the output dependencies from CasADi sparsity.  The modelDescription.xml
(`model_description_xml`) and the C tables of the generated glue (robofmu.fmu.glue) are both
written from this spec, so they cannot disagree.

Variables:
    parameters  causality="parameter" variability="fixed"      initial="exact"  start = Signal.start
    inputs      causality="input"     variability="continuous"                  start = Signal.start
    outputs     causality="output"    variability="continuous" initial="calculated"
    states      causality="local"     variability="continuous" initial="calculated", named "x.<name>"
                (a prefix, because plant states and outputs share names such as q)

ModelStructure:
    Outputs: every output, with `dependencies` = the inputs it depends on directly (structural
        Jacobian sparsity of `output` w.r.t. u).  In a Co-Simulation FMU without <Derivatives> the
        knowns of Outputs are the inputs only (states are not "continuous-time states" in the
        ModelStructure sense), so state dependencies are kept in the spec
        (`output_state_deps`) but not written.  Empty lists mean "no direct feedthrough".
    InitialUnknowns: every output (initial="calculated"), depending on the inputs and exact
        parameters through y0 = output(t0, init(p, u), u, p).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import casadi as ca

from ..codegen.block import Block, Signal
from ..codegen.cgen import dense_function
from ..codegen.errors import ModelError

LOG_CATEGORIES: list[tuple[str, str]] = [
    ("logEvents", "State machine transitions: instantiate, initialization, terminate, reset, FMU state restore"),
    ("logCalls", "Every call of an FMI function with the current state"),
    ("logStatusWarning", "Messages with status fmi2Warning (e.g. non-finite outputs)"),
    ("logStatusDiscard", "Messages with status fmi2Discard (e.g. a step producing a non-finite state)"),
    ("logStatusError", "Messages with status fmi2Error (always logged)"),
    ("logStatusFatal", "Messages with status fmi2Fatal (always logged)"),
    ("logAll", "All of the above"),
]

STATE_PREFIX = "x."
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_CID_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

ARRAYS = ("x", "u", "p", "y")


@dataclass(frozen=True)
class FmuVariable:
    name: str
    value_reference: int
    causality: str  # parameter | input | output | local
    variability: str  # fixed | continuous
    initial: str | None  # exact | calculated | None (inputs)
    start: float | None
    unit: str
    description: str
    array: str  # which Block vector: x, u, p, y
    index: int  # index in that vector

    @property
    def ordinal(self) -> int:
        """1-based position in ModelVariables (used by ModelStructure)."""
        return self.value_reference + 1


@dataclass
class FmuSpec:
    model_name: str
    model_identifier: str
    description: str
    variables: list[FmuVariable]
    nx: int
    nu: int
    np: int
    ny: int
    output_input_deps: list[list[int]]  # per output index: input indices (direct feedthrough)
    output_state_deps: list[list[int]]  # per output index: state indices (informational)
    initial_input_deps: list[list[int]]  # per output index: input indices at initialization
    initial_param_deps: list[list[int]]  # per output index: parameter indices at initialization
    step_size: float = 1e-3
    start_time: float = 0.0
    stop_time: float = 40.0
    options: dict = field(default_factory=dict)

    def vr(self, array: str, index: int) -> int:
        return self._index[(array, index)].value_reference

    def var(self, array: str, index: int) -> FmuVariable:
        return self._index[(array, index)]

    def by_name(self, name: str) -> FmuVariable:
        return self._names[name]

    def __post_init__(self):
        self._index = {(v.array, v.index): v for v in self.variables}
        self._names = {v.name: v for v in self.variables}

    def vrs(self, array: str) -> list[int]:
        """Value references of a whole Block vector, in vector order."""
        n = {"x": self.nx, "u": self.nu, "p": self.np, "y": self.ny}[array]
        return [self.vr(array, i) for i in range(n)]

    def units(self) -> list[str]:
        return sorted({v.unit for v in self.variables if v.unit})

    def model_description_xml(self, guid: str, source_files: list[str]) -> str:
        return _model_description(self, guid, source_files)


def _check_signal(block: Block, group: str, s: Signal) -> None:
    if not _NAME_RE.match(s.name):
        raise ModelError(f"{block.name}.{group}.{s.name}", s.name,
                         "signal names must be identifiers (letters, digits, '_', optional '.'-separated parts) "
                         "to give legal FMI structured names")
    if s.start is not None:
        for v in s.start:
            if not math.isfinite(float(v)):
                raise ModelError(f"{block.name}.{group}.{s.name}.start", s.start, "start values must be finite")


def _element_vars(signals: list[Signal], array: str, causality: str, variability: str, initial: str | None,
                  with_start: bool, prefix: str, vr0: int) -> list[FmuVariable]:
    out, k = [], 0
    for s in signals:
        starts = s.start_array() if with_start else None
        for j, name in enumerate(s.element_names()):
            out.append(FmuVariable(
                name=prefix + name, value_reference=vr0 + len(out), causality=causality, variability=variability,
                initial=initial, start=float(starts[j]) if with_start else None, unit=s.unit,
                description=s.description, array=array, index=k))
            k += 1
    return out


def _rows(sp: ca.Sparsity, nrows: int) -> list[list[int]]:
    rows, cols = sp.get_triplet()
    deps: list[list[int]] = [[] for _ in range(nrows)]
    for r, c in zip(rows, cols):
        deps[r].append(int(c))
    return [sorted(set(d)) for d in deps]


def dependencies(block: Block) -> tuple[list[list[int]], list[list[int]], list[list[int]], list[list[int]]]:
    """(output<-u, output<-x, y0<-u, y0<-p) structural dependencies, per output index."""
    fo = dense_function(block.output, "rf_dep_output")
    fi = dense_function(block.init, "rf_dep_init")
    ny = block.ny
    dep_u = _rows(fo.jac_sparsity(0, 2), ny)
    dep_x = _rows(fo.jac_sparsity(0, 1), ny)
    t = ca.MX.sym("t")
    p = ca.MX.sym("p", block.np)
    u = ca.MX.sym("u", block.nu)
    y0 = fo(t, fi(p, u), u, p)
    g = ca.Function("rf_dep_y0", [p, u, t], [y0])
    init_p = _rows(g.jac_sparsity(0, 0), ny)
    init_u = _rows(g.jac_sparsity(0, 1), ny)
    return dep_u, dep_x, init_u, init_p


def make_spec(block: Block, model_identifier: str | None = None, step_size: float = 1e-3,
              start_time: float = 0.0, stop_time: float = 40.0) -> FmuSpec:
    """The FMU spec of `block` (raises ModelError for names or values FMI cannot carry)."""
    block.check()
    mid = model_identifier or re.sub(r"[^A-Za-z0-9_]", "_", block.name)
    if not _CID_RE.match(mid):
        raise ModelError("model_identifier", mid, "must be a C identifier (it names the binary and C symbols)")
    if not (step_size > 0 and math.isfinite(step_size)):
        raise ModelError("step_size", step_size, "must be positive and finite")
    for group in ("parameters", "inputs", "outputs", "states"):
        for s in getattr(block, group):
            _check_signal(block, group, s)
    vars_: list[FmuVariable] = []
    vars_ += _element_vars(block.parameters, "p", "parameter", "fixed", "exact", True, "", len(vars_))
    vars_ += _element_vars(block.inputs, "u", "input", "continuous", None, True, "", len(vars_))
    vars_ += _element_vars(block.outputs, "y", "output", "continuous", "calculated", False, "", len(vars_))
    vars_ += _element_vars(block.states, "x", "local", "continuous", "calculated", False, STATE_PREFIX, len(vars_))
    seen: dict[str, FmuVariable] = {}
    for v in vars_:
        if v.name in seen:
            o = seen[v.name]
            raise ModelError(f"{block.name}.{v.name}", v.name,
                             f"FMI variable name used twice ({o.causality} and {v.causality}); rename one Signal")
        seen[v.name] = v
    dep_u, dep_x, init_u, init_p = dependencies(block)
    return FmuSpec(
        model_name=block.name, model_identifier=mid, description=block.description, variables=vars_,
        nx=block.nx, nu=block.nu, np=block.np, ny=block.ny,
        output_input_deps=dep_u, output_state_deps=dep_x, initial_input_deps=init_u, initial_param_deps=init_p,
        step_size=float(step_size), start_time=float(start_time), stop_time=float(stop_time),
        options=dict(block.options))


def fmt_real(v: float) -> str:
    """Shortest round-trip decimal of a double (Python repr), as used in the XML and the C tables."""
    return repr(float(v))


def _attr(name: str, value) -> str:
    return f" {name}={quoteattr(str(value))}"


def _model_description(spec: FmuSpec, guid: str, source_files: list[str]) -> str:
    L: list[str] = ['<?xml version="1.0" encoding="UTF-8"?>']
    L.append("<fmiModelDescription" + _attr("fmiVersion", "2.0") + _attr("modelName", spec.model_name)
             + _attr("guid", guid) + _attr("description", spec.description) + _attr("generationTool", "robofmu")
             + _attr("variableNamingConvention", "structured") + _attr("numberOfEventIndicators", 0) + ">")
    L.append("  <CoSimulation" + _attr("modelIdentifier", spec.model_identifier)
             + ' needsExecutionTool="false" canHandleVariableCommunicationStepSize="true"'
             + ' canInterpolateInputs="false" maxOutputDerivativeOrder="0" canRunAsynchronuously="false"'
             + ' canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="false"'
             + ' canGetAndSetFMUstate="true" canSerializeFMUstate="true" providesDirectionalDerivative="false">')
    L.append("    <SourceFiles>")
    for f in source_files:
        L.append("      <File" + _attr("name", f) + "/>")
    L.append("    </SourceFiles>")
    L.append("  </CoSimulation>")
    units = spec.units()
    if units:
        L.append("  <UnitDefinitions>")
        for u in units:
            L.append("    <Unit" + _attr("name", u) + "/>")
        L.append("  </UnitDefinitions>")
    L.append("  <LogCategories>")
    for name, desc in LOG_CATEGORIES:
        L.append("    <Category" + _attr("name", name) + _attr("description", desc) + "/>")
    L.append("  </LogCategories>")
    L.append("  <DefaultExperiment" + _attr("startTime", fmt_real(spec.start_time))
             + _attr("stopTime", fmt_real(spec.stop_time)) + _attr("stepSize", fmt_real(spec.step_size)) + "/>")
    L.append("  <ModelVariables>")
    for v in spec.variables:
        head = ("    <ScalarVariable" + _attr("name", v.name) + _attr("valueReference", v.value_reference)
                + (_attr("description", v.description) if v.description else "")
                + _attr("causality", v.causality) + _attr("variability", v.variability)
                + (_attr("initial", v.initial) if v.initial else "") + ">")
        real = "<Real" + (_attr("start", fmt_real(v.start)) if v.start is not None else "") \
            + (_attr("unit", v.unit) if v.unit else "") + "/>"
        L.append(f"{head}{real}</ScalarVariable>  <!-- {v.ordinal} -->")
    L.append("  </ModelVariables>")
    L.append("  <ModelStructure>")
    outputs = [spec.var("y", i) for i in range(spec.ny)]
    if outputs:
        L.append("    <Outputs>")
        for i, v in enumerate(outputs):
            deps = [spec.var("u", j).ordinal for j in spec.output_input_deps[i]]
            L.append(_unknown(v.ordinal, deps))
        L.append("    </Outputs>")
        L.append("    <InitialUnknowns>")
        for i, v in enumerate(outputs):
            deps = sorted([spec.var("u", j).ordinal for j in spec.initial_input_deps[i]]
                          + [spec.var("p", j).ordinal for j in spec.initial_param_deps[i]])
            L.append(_unknown(v.ordinal, deps))
        L.append("    </InitialUnknowns>")
    L.append("  </ModelStructure>")
    L.append("</fmiModelDescription>")
    return "\n".join(L) + "\n"


def _unknown(index: int, deps: list[int]) -> str:
    return ("      <Unknown" + _attr("index", index) + _attr("dependencies", " ".join(map(str, deps)))
            + _attr("dependenciesKind", " ".join(["dependent"] * len(deps))) + "/>")


__all__ = ["FmuSpec", "FmuVariable", "LOG_CATEGORIES", "STATE_PREFIX", "make_spec", "dependencies", "fmt_real"]
