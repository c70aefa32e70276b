"""robofmu.fmu.spec: the one description of an FMU's variables, generated from a Block.

`make_spec(block, ...)` assigns value references once and computes every dependency from CasADi
sparsity.  Both model descriptions (`model_description_xml(..., fmi_version=2 | 3)`) and the C
tables of the generated glue (robofmu.fmu.glue) are written from this spec, so they cannot
disagree.

FMI 2.0 (one ScalarVariable per element; value references 0.. in this order):
    parameters  causality="parameter" variability="fixed" | "tunable" (Signal.variability)
                initial="exact", start = Signal.start
    inputs      causality="input"     variability="continuous"   start = Signal.start
    outputs     causality="output"    variability="continuous"   initial="calculated"
    states      causality="local"     variability="continuous"   initial="calculated", named "x.<name>"
                (a prefix, because plant states and outputs share names such as q)
    derivatives causality="local"     variability="continuous"   initial="calculated", "der(x.<name>)",
                derivative = the state's index (Model Exchange's continuous states are the Block's x)

FMI 3.0 (one variable per Signal): `time` (independent, vr 0), then the same groups; a Signal of
size n > 1 is a 1-D array (<Dimension start="n"/>), a matrix Signal a 2-D array (rows, cols),
serialized row-major as FMI 3.0 requires (the C table maps it onto CasADi's column-major vector).

ModelStructure (both versions, knowns = inputs and continuous states):
    Outputs / Output: every output with its structural dependencies on u and x (sparsity of output).
    Derivatives / ContinuousStateDerivative: every der(x) with its dependencies on u and x (deriv).
    InitialUnknowns / InitialUnknown: outputs, states and derivatives at initialization, depending
        on inputs and parameters through x0 = init(p, u).

Units: every unit string becomes a <Unit> with <BaseUnit> SI exponents (codegen.units.parse_unit)
and the <DisplayUnit>s codegen.units.DISPLAY_UNITS lists for it; a variable whose Signal names a
display_unit gets displayUnit=.  min/max/nominal come from the Signal (FMI 3.0 arrays carry one
value per variable: the loosest bound over the elements, a nominal only if all elements agree).
"""
from __future__ import annotations

import datetime
import math
import os
import re
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import casadi as ca
import numpy as np

from ..codegen.block import Block, Signal
from ..codegen.cgen import dense_function
from ..codegen.errors import ModelError
from ..codegen.units import DISPLAY_UNITS, UnitError, parse_unit

LOG_CATEGORIES: list[tuple[str, str]] = [
    ("logEvents", "State machine transitions: instantiate, initialization, terminate, reset, FMU state restore"),
    ("logCalls", "Every call of an FMI function with the current state (only when named explicitly in "
                 "fmiXSetDebugLogging, or through logAll)"),
    ("logStatusWarning", "Messages with status Warning (e.g. non-finite outputs)"),
    ("logStatusDiscard", "Messages with status Discard (e.g. a step producing a non-finite state)"),
    ("logStatusError", "Messages with status Error (always logged)"),
    ("logStatusFatal", "Messages with status Fatal (always logged)"),
    ("logAll", "All of the above"),
]

STATE_PREFIX = "x."
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_CID_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

ARRAYS = ("x", "u", "p", "y", "d")  # d: state derivatives der(x)
DEFAULT_META = {"author": "robofmu", "version": "1.0", "license": "BSD-3-Clause", "copyright": ""}


@dataclass(frozen=True)
class FmuVariable:
    """One FMI 2.0 ScalarVariable (one element of a Block vector)."""

    name: str
    value_reference: int
    causality: str  # parameter | input | output | local
    variability: str  # fixed | tunable | continuous
    initial: str | None  # exact | calculated | None (inputs)
    start: float | None
    unit: str
    description: str
    array: str  # which Block vector: x, u, p, y, d (der x)
    index: int  # index in that vector
    min: float | None = None
    max: float | None = None
    nominal: float | None = None
    display_unit: str | None = None
    derivative: int | None = None  # der(x) variables: ordinal (1-based index) of the state

    @property
    def ordinal(self) -> int:
        """1-based position in ModelVariables (used by ModelStructure)."""
        return self.value_reference + 1


@dataclass(frozen=True)
class Fmi3Variable:
    """One FMI 3.0 Float64 variable: a whole Signal (scalar, 1-D or 2-D array) or `time`."""

    name: str
    value_reference: int
    causality: str  # independent | parameter | input | output | local
    variability: str
    initial: str | None
    array: str  # t (time), p, u, y, x, d
    offset: int  # first element in the Block vector
    rows: int
    cols: int
    dims: tuple[int, ...]  # () scalar, (n,) vector, (rows, cols) matrix
    start: tuple[float, ...] | None  # row-major (FMI 3.0 serialization)
    unit: str
    description: str
    min: float | None = None
    max: float | None = None
    nominal: float | None = None
    display_unit: str | None = None
    derivative: int | None = None  # der variables: value reference of the state variable

    @property
    def size(self) -> int:
        return self.rows * self.cols

    def element_indices(self) -> list[int]:
        """Block-vector index of each element, in FMI 3.0 (row-major) order."""
        return [self.offset + (k % self.cols) * self.rows + k // self.cols for k in range(self.size)]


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
    output_state_deps: list[list[int]]  # per output index: state indices
    initial_input_deps: list[list[int]]  # per output index: input indices at initialization
    initial_param_deps: list[list[int]]  # per output index: parameter indices at initialization
    step_size: float = 1e-3
    start_time: float = 0.0
    stop_time: float = 40.0
    tolerance: float = 1e-6
    options: dict = field(default_factory=dict)
    deriv_state_deps: list[list[int]] = field(default_factory=list)  # per state: state indices of der(x_i)
    deriv_input_deps: list[list[int]] = field(default_factory=list)
    x0_input_deps: list[list[int]] = field(default_factory=list)  # per state: x0 = init(p, u)
    x0_param_deps: list[list[int]] = field(default_factory=list)
    xd0_input_deps: list[list[int]] = field(default_factory=list)  # per state: deriv at t0 through init
    xd0_param_deps: list[list[int]] = field(default_factory=list)
    variables3: list[Fmi3Variable] = field(default_factory=list)
    meta: dict = field(default_factory=lambda: dict(DEFAULT_META))
    units: dict = field(default_factory=dict)  # unit string -> BaseUnit

    def __post_init__(self):
        self._index = {(v.array, v.index): v for v in self.variables}
        self._names = {v.name: v for v in self.variables}
        self._names3 = {v.name: v for v in self.variables3}

    @property
    def max_output_derivative_order(self) -> int:
        """1, or 0 for a model that declares itself sampled (options["sampled"]: a digital controller whose
        outputs are held between samples; the derivative of its continuous-time equations would mislead a
        master that extrapolates with it)."""
        return 0 if (self.options or {}).get("sampled") else 1

    def tolerance_parameter(self) -> tuple | None:
        """(index in p, min, max) of the tunable scalar parameter that is the error-controlled integrator's
        relative tolerance (options["rtol_parameter"], codegen/model.py), which the FMU sets to the tolerance an
        importer gives in fmi2SetupExperiment / fmi3EnterInitializationMode (docs/fmu.md); None if there is none."""
        name = (self.options or {}).get("rtol_parameter")
        v = self._names.get(name) if name else None
        if v is None or v.array != "p" or v.variability != "tunable":
            return None
        lo = v.min if v.min is not None and v.min > 0 else 0.0
        hi = v.max if v.max is not None and v.max < 1 else 1.0
        return v.index, float(lo), float(hi)

    def vr(self, array: str, index: int) -> int:
        return self._index[(array, index)].value_reference

    def var(self, array: str, index: int) -> FmuVariable:
        return self._index[(array, index)]

    def by_name(self, name: str) -> FmuVariable:
        return self._names[name]

    def by_name3(self, name: str) -> Fmi3Variable:
        return self._names3[name]

    def size(self, array: str) -> int:
        return {"x": self.nx, "u": self.nu, "p": self.np, "y": self.ny, "d": self.nx}[array]

    def vrs(self, array: str) -> list[int]:
        """FMI 2.0 value references of a whole Block vector, in vector order."""
        return [self.vr(array, i) for i in range(self.size(array))]

    def unit_names(self) -> list[str]:
        return sorted({v.unit for v in self.variables if v.unit})

    def model_description_xml(self, guid: str, source_files: list[str], fmi_version: int = 2,
                              generation_date: str | None = None) -> str:
        """modelDescription.xml; `generation_date` defaults to `generation_date_and_time()`."""
        date = generation_date if generation_date is not None else generation_date_and_time()
        if fmi_version == 2:
            return _model_description2(self, guid, source_files, date)
        if fmi_version == 3:
            return _model_description3(self, guid, date)
        raise ModelError("fmi_version", fmi_version, "must be 2 or 3")


def generation_date_and_time() -> str:
    """UTC date of the build as xs:dateTime: $SOURCE_DATE_EPOCH if set (reproducible builds), else now."""
    env = os.environ.get("SOURCE_DATE_EPOCH")
    if env is not None and env.strip():
        try:
            stamp = datetime.datetime.fromtimestamp(int(env), tz=datetime.timezone.utc)
        except (ValueError, OverflowError, OSError):
            raise ModelError("SOURCE_DATE_EPOCH", env, "must be an integer number of seconds since 1970") from None
    else:
        stamp = datetime.datetime.now(datetime.timezone.utc)
    return stamp.strftime("%Y-%m-%dT%H:%M:%SZ")


# ------------------------------------------------------------------------------------------------
# building the spec
# ------------------------------------------------------------------------------------------------

def _check_signal(block: Block, group: str, s: Signal) -> None:
    if not _NAME_RE.match(s.name):
        raise ModelError(f"{block.name}.{group}.{s.name}", s.name,
                         "signal names must be identifiers (letters, digits, '_', optional '.'-separated parts) "
                         "to give legal FMI structured names")
    if s.start is not None:
        for v in s.start:
            if not math.isfinite(float(v)):
                raise ModelError(f"{block.name}.{group}.{s.name}.start", s.start, "start values must be finite")
    try:
        parse_unit(s.unit)
    except UnitError as e:
        raise ModelError(f"{block.name}.{group}.{s.name}.unit", s.unit, str(e)) from None
    if s.display_unit is not None and s.display_unit not in [d.name for d in DISPLAY_UNITS.get(s.unit, [])]:
        raise ModelError(f"{block.name}.{group}.{s.name}.display_unit", s.display_unit,
                         f"not a display unit of {s.unit!r} (known: {[d.name for d in DISPLAY_UNITS.get(s.unit, [])]})")
    if s.nominal is not None and not all(math.isfinite(v) and v > 0 for v in s.nominal):
        raise ModelError(f"{block.name}.{group}.{s.name}.nominal", s.nominal, "nominal values must be finite and > 0")


def derivative_unit(unit: str) -> str:
    """The unit of d/dt of a quantity in `unit` ("rad" -> "rad/s", "m/s" -> "m/s2", "rad.s" -> "rad", "" -> "1/s")."""
    num, den = (unit.split("/", 1) + [None])[:2] if unit not in ("", "1") else ("1", None)
    factors = num.split(".") if not (num.startswith("(") and num.endswith(")")) else None
    cancelled = False
    if factors:
        for i, f in enumerate(factors):
            m = re.fullmatch(r"s(\d*)", f)
            if m:
                e = int(m.group(1) or 1) - 1
                factors = factors[:i] + ([f"s{e}" if e > 1 else "s"] if e >= 1 else []) + factors[i + 1:]
                cancelled = True
                break
    if cancelled:
        num = ".".join(factors) if factors else "1"
        out = num if den is None else f"{num}/{den}"
    elif den is None:
        out = "1/s" if num == "1" else f"{num}/s"
    else:
        m = re.fullmatch(r"s(\d*)", den)
        if m:
            out = f"{num}/s{int(m.group(1) or 1) + 1}"
        elif den.startswith("(") and den.endswith(")"):
            inner = den[1:-1].split(".")
            for i, f in enumerate(inner):
                m = re.fullmatch(r"s(\d*)", f)
                if m:
                    inner[i] = f"s{int(m.group(1) or 1) + 1}"
                    break
            else:
                inner.append("s")
            out = f"{num}/({'.'.join(inner)})"
        else:
            out = f"{num}/({den}.s)"
    want = parse_unit(unit) * parse_unit("1/s")
    got = parse_unit(out)
    if not got.same_dimension(want) or abs(got.factor - want.factor) > 1e-12 * abs(want.factor):
        raise ModelError("unit", unit, f"cannot form the unit of its time derivative (got {out!r})")
    return out


def _finite_or_none(v):
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _element_vars(signals: list[Signal], array: str, causality: str, initial: str | None, with_start: bool,
                  prefix: str, vr0: int, variability=None) -> list[FmuVariable]:
    out, k = [], 0
    for s in signals:
        starts = s.start_array() if with_start else None
        var = variability(s) if callable(variability) else "continuous"
        for j, name in enumerate(s.element_names()):
            out.append(FmuVariable(
                name=prefix + name, value_reference=vr0 + len(out), causality=causality, variability=var,
                initial=initial, start=float(starts[j]) if with_start else None, unit=s.unit,
                description=s.description, array=array, index=k,
                min=_finite_or_none(s.min[j]) if s.min is not None else None,
                max=_finite_or_none(s.max[j]) if s.max is not None else None,
                nominal=float(s.nominal[j]) if s.nominal is not None else None,
                display_unit=s.display_unit))
            k += 1
    return out


def _param_variability(s: Signal) -> str:
    return "tunable" if s.variability == "tunable" else "fixed"


def _rows(sp: ca.Sparsity, nrows: int) -> list[list[int]]:
    rows, cols = sp.get_triplet()
    deps: list[list[int]] = [[] for _ in range(nrows)]
    for r, c in zip(rows, cols):
        deps[r].append(int(c))
    return [sorted(set(d)) for d in deps]


def dependencies(block: Block) -> tuple[list[list[int]], list[list[int]], list[list[int]], list[list[int]]]:
    """(output<-u, output<-x, y0<-u, y0<-p) structural dependencies, per output index."""
    s = structure(block)
    return s["y_u"], s["y_x"], s["y0_u"], s["y0_p"]


def structure(block: Block) -> dict[str, list[list[int]]]:
    """Every structural dependency the ModelStructure needs, from CasADi Jacobian sparsity."""
    fo = dense_function(block.output, "rf_dep_output")
    fd = dense_function(block.deriv, "rf_dep_deriv")
    fi = dense_function(block.init, "rf_dep_init")
    ny, nx = block.ny, block.nx
    t = ca.MX.sym("t")
    p = ca.MX.sym("p", block.np)
    u = ca.MX.sym("u", block.nu)
    x0 = fi(p, u)
    g = ca.Function("rf_dep_0", [p, u, t], [fo(t, x0, u, p), x0, fd(t, x0, u, p)])
    return {
        "y_u": _rows(fo.jac_sparsity(0, 2), ny), "y_x": _rows(fo.jac_sparsity(0, 1), ny),
        "xd_u": _rows(fd.jac_sparsity(0, 2), nx), "xd_x": _rows(fd.jac_sparsity(0, 1), nx),
        "y0_p": _rows(g.jac_sparsity(0, 0), ny), "y0_u": _rows(g.jac_sparsity(0, 1), ny),
        "x0_p": _rows(g.jac_sparsity(1, 0), nx), "x0_u": _rows(g.jac_sparsity(1, 1), nx),
        "xd0_p": _rows(g.jac_sparsity(2, 0), nx), "xd0_u": _rows(g.jac_sparsity(2, 1), nx),
    }


def _meta(block: Block) -> dict:
    meta = dict(DEFAULT_META)
    m = getattr(block.model, "meta", None) if block.model is not None else None
    if m is not None:
        for k in DEFAULT_META:
            v = getattr(m, k, None)
            if v is not None:
                meta[k] = str(v)
    return meta


def _fmi3_variables(block: Block) -> list[Fmi3Variable]:
    out = [Fmi3Variable("time", 0, "independent", "continuous", None, "t", 0, 1, 1, (), None, "s",
                        "Simulation time")]
    state_vr: dict[str, int] = {}
    groups = [(block.parameters, "p", "parameter", "exact", ""), (block.inputs, "u", "input", None, ""),
              (block.outputs, "y", "output", "calculated", ""), (block.states, "x", "local", "calculated",
                                                                   STATE_PREFIX),
              (block.states, "d", "local", "calculated", "der")]
    for signals, array, caus, initial, prefix in groups:
        k = 0
        for s in signals:
            rows, cols = s.shape if s.shape is not None else (s.size, 1)
            dims = (rows, cols) if s.shape is not None else ((s.size,) if s.size > 1 else ())
            start = None
            if array in ("p", "u"):
                st = s.start_array()
                start = tuple(float(st[(j % cols) * rows + j // cols]) for j in range(s.size))
            mins = [v for v in (s.min or ()) if v is not None]
            maxs = [v for v in (s.max or ()) if v is not None]
            vmin = min(mins) if s.min is not None and mins and math.isfinite(min(mins)) else None
            vmax = max(maxs) if s.max is not None and maxs and math.isfinite(max(maxs)) else None
            nominal = float(s.nominal[0]) if s.nominal is not None and len(set(s.nominal)) == 1 else None
            unit, display, deriv_of = s.unit, s.display_unit, None
            name = prefix + s.name
            if array == "d":
                name, unit, display = f"der({STATE_PREFIX}{s.name})", derivative_unit(s.unit), None
                vmin = vmax = nominal = None
                deriv_of = state_vr[s.name]
            variability = _param_variability(s) if array == "p" else "continuous"
            v = Fmi3Variable(name, len(out), caus, variability, initial, array, k, rows, cols, dims, start, unit,
                             s.description if array != "d" else f"time derivative of {STATE_PREFIX}{s.name}",
                             vmin if array != "d" else None, vmax, nominal, display, deriv_of)
            if array == "x":
                state_vr[s.name] = v.value_reference
            out.append(v)
            k += s.size
    return out


def make_spec(block: Block, model_identifier: str | None = None, step_size: float = 1e-3,
              start_time: float = 0.0, stop_time: float = 40.0, tolerance: float | None = None) -> FmuSpec:
    """The FMU spec of `block` (raises ModelError for names or values FMI cannot carry).

    tolerance: the DefaultExperiment's; None: the start value of the parameter that is the model's
    integrator tolerance (FmuSpec.tolerance_parameter: an importer that passes the DefaultExperiment's
    tolerance then runs the model as declared), else 1e-6."""
    block.check()
    if tolerance is None:
        name = (block.options or {}).get("rtol_parameter")
        sig = next((s for s in block.parameters if s.name == name), None) if name else None
        start = np.asarray(sig.start, dtype=float).ravel() if sig is not None else np.zeros(0)
        tolerance = float(start[0]) if start.size == 1 and 0 < start[0] < 1 else 1e-6
    mid = model_identifier or re.sub(r"[^A-Za-z0-9_]", "_", block.name)
    if not _CID_RE.match(mid):
        raise ModelError("model_identifier", mid, "must be a C identifier (it names the binary and C symbols)")
    for name, value in (("step_size", step_size), ("tolerance", tolerance)):
        if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
            raise ModelError(name, value, "must be positive and finite")
    for name, value in (("start_time", start_time), ("stop_time", stop_time)):
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ModelError(name, value, "must be finite")
    if not stop_time > start_time:
        raise ModelError("stop_time", stop_time, f"must be after start_time = {start_time!r}")
    for group in ("parameters", "inputs", "outputs", "states"):
        for s in getattr(block, group):
            _check_signal(block, group, s)
    vars_: list[FmuVariable] = []
    vars_ += _element_vars(block.parameters, "p", "parameter", "exact", True, "", len(vars_), _param_variability)
    vars_ += _element_vars(block.inputs, "u", "input", None, True, "", len(vars_))
    vars_ += _element_vars(block.outputs, "y", "output", "calculated", False, "", len(vars_))
    nstate0 = len(vars_)
    vars_ += _element_vars(block.states, "x", "local", "calculated", False, STATE_PREFIX, len(vars_))
    ders = []
    for v in vars_[nstate0:]:
        ders.append(FmuVariable(
            name=f"der({v.name})", value_reference=len(vars_) + len(ders), causality="local",
            variability="continuous", initial="calculated", start=None, unit=derivative_unit(v.unit),
            description=f"time derivative of {v.name}", array="d", index=v.index, derivative=v.ordinal))
    vars_ += ders
    seen: dict[str, FmuVariable] = {}
    for v in vars_:
        if v.name in seen:
            o = seen[v.name]
            raise ModelError(f"{block.name}.{v.name}", v.name,
                             f"FMI variable name used twice ({o.causality} and {v.causality}); rename one Signal")
        seen[v.name] = v
    st = structure(block)
    vars3 = _fmi3_variables(block)
    units = {}
    for v in list(vars_) + list(vars3):
        if v.unit:
            units[v.unit] = parse_unit(v.unit)
    return FmuSpec(
        model_name=block.name, model_identifier=mid, description=block.description, variables=vars_,
        nx=block.nx, nu=block.nu, np=block.np, ny=block.ny,
        output_input_deps=st["y_u"], output_state_deps=st["y_x"], initial_input_deps=st["y0_u"],
        initial_param_deps=st["y0_p"], step_size=float(step_size), start_time=float(start_time),
        stop_time=float(stop_time), tolerance=float(tolerance), options=dict(block.options),
        deriv_state_deps=st["xd_x"], deriv_input_deps=st["xd_u"], x0_input_deps=st["x0_u"],
        x0_param_deps=st["x0_p"], xd0_input_deps=st["xd0_u"], xd0_param_deps=st["xd0_p"],
        variables3=vars3, meta=_meta(block), units=dict(sorted(units.items())))


# ------------------------------------------------------------------------------------------------
# XML
# ------------------------------------------------------------------------------------------------

def fmt_real(v: float) -> str:
    """Shortest round-trip decimal of a double (Python repr), as used in the XML and the C tables."""
    return repr(float(v))


def _attr(name: str, value) -> str:
    return f" {name}={quoteattr(str(value))}"


def _opt(name: str, value) -> str:
    if value is None or value == "":
        return ""
    return _attr(name, fmt_real(value) if isinstance(value, float) else value)


def _header(spec: FmuSpec, fmi_version: str, token_attr: str, token: str, date: str) -> str:
    m = spec.meta
    return ("<fmiModelDescription" + _attr("fmiVersion", fmi_version) + _attr("modelName", spec.model_name)
            + _attr(token_attr, token) + _attr("description", spec.description) + _opt("author", m["author"])
            + _opt("version", m["version"]) + _opt("copyright", m["copyright"]) + _opt("license", m["license"])
            + _attr("generationTool", "robofmu") + _attr("generationDateAndTime", date)
            + _attr("variableNamingConvention", "structured")
            + (_attr("numberOfEventIndicators", 0) if fmi_version == "2.0" else "") + ">")


def _unit_definitions(spec: FmuSpec, variables) -> list[str]:
    used = sorted({v.unit for v in variables if v.unit})
    if not used:
        return []
    L = ["  <UnitDefinitions>"]
    for name in used:
        base = spec.units[name]
        L.append("    <Unit" + _attr("name", name) + ">")
        L.append("      <BaseUnit" + "".join(_attr(k, v) for k, v in base.attributes().items()) + "/>")
        for d in DISPLAY_UNITS.get(name, []):
            L.append("      <DisplayUnit" + _attr("name", d.name) + _attr("factor", fmt_real(d.factor))
                     + (_attr("offset", fmt_real(d.offset)) if d.offset else "") + "/>")
        L.append("    </Unit>")
    L.append("  </UnitDefinitions>")
    return L


def _common_tail(spec: FmuSpec) -> list[str]:
    L = ["  <LogCategories>"]
    for name, desc in LOG_CATEGORIES:
        L.append("    <Category" + _attr("name", name) + _attr("description", desc) + "/>")
    L.append("  </LogCategories>")
    L.append("  <DefaultExperiment" + _attr("startTime", fmt_real(spec.start_time))
             + _attr("stopTime", fmt_real(spec.stop_time)) + _attr("tolerance", fmt_real(spec.tolerance))
             + _attr("stepSize", fmt_real(spec.step_size)) + "/>")
    return L


def _model_description2(spec: FmuSpec, guid: str, source_files: list[str], date: str) -> str:
    L: list[str] = ['<?xml version="1.0" encoding="UTF-8"?>', _header(spec, "2.0", "guid", guid, date)]
    caps = (' canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="false"'
            ' canGetAndSetFMUstate="true" canSerializeFMUstate="true" providesDirectionalDerivative="true"')
    files = ["    <SourceFiles>"] + ["      <File" + _attr("name", f) + "/>" for f in source_files] + \
        ["    </SourceFiles>"]
    L.append("  <ModelExchange" + _attr("modelIdentifier", spec.model_identifier)
             + ' needsExecutionTool="false" completedIntegratorStepNotNeeded="true"' + caps + ">")
    L += files
    L.append("  </ModelExchange>")
    L.append("  <CoSimulation" + _attr("modelIdentifier", spec.model_identifier)
             + ' needsExecutionTool="false" canHandleVariableCommunicationStepSize="true"'
             + ' canInterpolateInputs="true"' + _attr("maxOutputDerivativeOrder", spec.max_output_derivative_order)
             + ' canRunAsynchronuously="false"' + caps + ">")
    L += files
    L.append("  </CoSimulation>")
    L += _unit_definitions(spec, spec.variables)
    L += _common_tail(spec)
    L.append("  <ModelVariables>")
    for v in spec.variables:
        head = ("    <ScalarVariable" + _attr("name", v.name) + _attr("valueReference", v.value_reference)
                + (_attr("description", v.description) if v.description else "")
                + _attr("causality", v.causality) + _attr("variability", v.variability)
                + (_attr("initial", v.initial) if v.initial else "") + ">")
        real = ("<Real" + _opt("unit", v.unit) + _opt("displayUnit", v.display_unit)
                + _opt("min", v.min) + _opt("max", v.max) + _opt("nominal", v.nominal)
                + (_attr("start", fmt_real(v.start)) if v.start is not None else "")
                + (_attr("derivative", v.derivative) if v.derivative is not None else "") + "/>")
        L.append(f"{head}{real}</ScalarVariable>  <!-- {v.ordinal} -->")
    L.append("  </ModelVariables>")
    L.append("  <ModelStructure>")
    xo = [spec.var("x", i).ordinal for i in range(spec.nx)]
    uo = [spec.var("u", i).ordinal for i in range(spec.nu)]
    po = [spec.var("p", i).ordinal for i in range(spec.np)]
    if spec.ny:
        L.append("    <Outputs>")
        for i in range(spec.ny):
            deps = sorted([uo[j] for j in spec.output_input_deps[i]] + [xo[j] for j in spec.output_state_deps[i]])
            L.append(_unknown(spec.var("y", i).ordinal, deps))
        L.append("    </Outputs>")
    if spec.nx:
        L.append("    <Derivatives>")
        for i in range(spec.nx):
            deps = sorted([uo[j] for j in spec.deriv_input_deps[i]] + [xo[j] for j in spec.deriv_state_deps[i]])
            L.append(_unknown(spec.var("d", i).ordinal, deps))
        L.append("    </Derivatives>")
    initial = []
    for i in range(spec.ny):
        initial.append((spec.var("y", i).ordinal, [uo[j] for j in spec.initial_input_deps[i]]
                        + [po[j] for j in spec.initial_param_deps[i]]))
    for i in range(spec.nx):
        initial.append((spec.var("x", i).ordinal, [uo[j] for j in spec.x0_input_deps[i]]
                        + [po[j] for j in spec.x0_param_deps[i]]))
    for i in range(spec.nx):
        initial.append((spec.var("d", i).ordinal, [uo[j] for j in spec.xd0_input_deps[i]]
                        + [po[j] for j in spec.xd0_param_deps[i]]))
    if initial:
        L.append("    <InitialUnknowns>")
        for index, deps in sorted(initial):
            L.append(_unknown(index, sorted(deps)))
        L.append("    </InitialUnknowns>")
    L.append("  </ModelStructure>")
    L.append("</fmiModelDescription>")
    return "\n".join(L) + "\n"


def _unknown(index: int, deps: list[int]) -> str:
    return ("      <Unknown" + _attr("index", index) + _attr("dependencies", " ".join(map(str, deps)))
            + _attr("dependenciesKind", " ".join(["dependent"] * len(deps))) + "/>")


def _fmt_list(values) -> str:
    return " ".join(fmt_real(v) for v in values)


def _model_description3(spec: FmuSpec, token: str, date: str) -> str:
    L: list[str] = ['<?xml version="1.0" encoding="UTF-8"?>', _header(spec, "3.0", "instantiationToken", token, date)]
    caps = (' canGetAndSetFMUState="true" canSerializeFMUState="true" providesDirectionalDerivatives="true"')
    L.append("  <ModelExchange" + _attr("modelIdentifier", spec.model_identifier) + caps
             + ' needsCompletedIntegratorStep="false"/>')
    L.append("  <CoSimulation" + _attr("modelIdentifier", spec.model_identifier) + caps
             + ' canHandleVariableCommunicationStepSize="true"'
             + _attr("maxOutputDerivativeOrder", spec.max_output_derivative_order) + ' hasEventMode="false"/>')
    L += _unit_definitions(spec, spec.variables3)
    L += _common_tail(spec)
    L.append("  <ModelVariables>")
    for v in spec.variables3:
        head = ("    <Float64" + _attr("name", v.name) + _attr("valueReference", v.value_reference)
                + (_attr("description", v.description) if v.description else "")
                + _attr("causality", v.causality) + _attr("variability", v.variability)
                + (_attr("initial", v.initial) if v.initial else "")
                + _opt("unit", v.unit) + _opt("displayUnit", v.display_unit) + _opt("min", v.min)
                + _opt("max", v.max) + _opt("nominal", v.nominal)
                + (_attr("start", _fmt_list(v.start)) if v.start is not None else "")
                + (_attr("derivative", v.derivative) if v.derivative is not None else ""))
        if v.dims:
            L.append(head + ">")
            for d in v.dims:
                L.append("      <Dimension" + _attr("start", d) + "/>")
            L.append("    </Float64>")
        else:
            L.append(head + "/>")
    L.append("  </ModelVariables>")
    L.append("  <ModelStructure>")
    owner = {}  # (array, element index) -> vr of the FMI 3 variable holding it
    for v in spec.variables3:
        if v.array != "t":
            for k in range(v.size):
                owner[(v.array, v.offset + k)] = v.value_reference

    def vrs(array, idx):
        return sorted({owner[(array, j)] for j in idx})

    def group(array, deps_pairs):
        out = []
        for v in spec.variables3:
            if v.array != array:
                continue
            d = set()
            for k in range(v.offset, v.offset + v.size):
                for arr, lists in deps_pairs:
                    d.update(vrs(arr, lists[k]))
            out.append((v.value_reference, sorted(d)))
        return out

    for vr, deps in group("y", [("u", spec.output_input_deps), ("x", spec.output_state_deps)]):
        L.append(_unknown3("Output", vr, deps))
    for vr, deps in group("d", [("u", spec.deriv_input_deps), ("x", spec.deriv_state_deps)]):
        L.append(_unknown3("ContinuousStateDerivative", vr, deps))
    initial = group("y", [("u", spec.initial_input_deps), ("p", spec.initial_param_deps)]) \
        + group("x", [("u", spec.x0_input_deps), ("p", spec.x0_param_deps)]) \
        + group("d", [("u", spec.xd0_input_deps), ("p", spec.xd0_param_deps)])
    for vr, deps in sorted(initial):
        L.append(_unknown3("InitialUnknown", vr, deps))
    L.append("  </ModelStructure>")
    L.append("</fmiModelDescription>")
    return "\n".join(L) + "\n"


def _unknown3(tag: str, vr: int, deps: list[int]) -> str:
    return ("    <" + tag + _attr("valueReference", vr) + _attr("dependencies", " ".join(map(str, deps)))
            + _attr("dependenciesKind", " ".join(["dependent"] * len(deps))) + "/>")


__all__ = ["FmuSpec", "FmuVariable", "Fmi3Variable", "LOG_CATEGORIES", "STATE_PREFIX", "make_spec", "dependencies",
           "structure", "fmt_real", "derivative_unit", "generation_date_and_time", "DEFAULT_META"]
