"""robofmu.cosim.importers: run an exported SSP (cosim/ssp.py) in other FMI importers.

Three tools, each in its own subprocess with a time limit (a bad FMU can segfault them):

libcosim   (PyPI `libcosimpy`)  `CosimExecution.from_ssp_file(dir)` with no step argument, so
           the step comes from the .ssd's OSP FixedStepAlgorithm annotation; a time-series
           observer is attached to every recorded variable before the first step.
ecos       (PyPI `ecospy`, needs Debian `libtbb12`)  `EcosSimulation(ssp_path=dir, step_size=h)`;
           the worker is pinned to one CPU before anything is loaded (TBB busy-spins a second
           core otherwise); loaded from the unpacked directory (a zipped .ssp leaves a temporary
           directory behind per load).  ecos applies no .ssd parameter set unless `init` names one
           (and then only that one), so the .ssd's inline start values are set with `set_real`
           before `init`.
fmpy-ssp   `fmpy.ssp.simulate_ssp(ssp, stop_time=, step_size=, parameter_set=)`; the .ssd's
           inline start values are passed as the parameter set (simulate_ssp does not apply the
           .ssd's ParameterBindings itself).

Every function returns an `ImporterResult` on the communication grid t_k = t0 + k h, k = 0..K
(robofmu's own grid with output_interval = step), with one column per recorded `instance.var`
element.  A crash, a time-out, a non-zero exit or a tool error raises `ImporterError`, whose
`output` holds what the tool printed.

What each tool records at t_k (measured; docs/other_tools.md has the comparison):

* libcosim  values read after the step to t_k and before the exchange at t_k: an input holds the
  value used over [t_{k-1}, t_k], an output is the FMU's output with those inputs.  This is
  exactly robofmu's `jacobi` recording.
* ecos      values read after the exchange at t_k: an input holds the value for [t_k, t_{k+1}],
  and a direct-feedthrough output (the controller's tau) is recomputed with the new inputs.
* fmpy-ssp  the row labelled t_k holds the values after the step to t_{k+1} (outputs read after
  the step, inputs as the master's connector values after the exchange).  This module relabels
  rows to the time their values belong to, so row k is t_k; t_0 is not recorded (NaN).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time as _time
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field

import numpy as np

from ..codegen.errors import RobofmuError

TOOLS = ("libcosim", "ecos", "fmpy-ssp")
TOOL_PACKAGES = {"libcosim": "libcosimpy", "ecos": "ecospy", "fmpy-ssp": "fmpy.ssp"}
NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
DEFAULT_VARS = ("q", "tau")


class ImporterError(RobofmuError):
    """An importer failed: crashed, timed out, exited non-zero or reported an error."""

    def __init__(self, tool: str, message: str, output: str = ""):
        self.tool = tool
        self.message = message
        self.output = output
        tail = output[-3000:]
        super().__init__(f"{tool}: {message}" + (f"\n--- tool output (last {len(tail)} chars) ---\n{tail}" if tail else ""))


@dataclass
class ImporterResult:
    tool: str
    time: np.ndarray  # (K+1,) t_k = t0 + k h
    data: np.ndarray  # (K+1, len(columns)); NaN where the tool records nothing
    columns: list[str]  # "instance.var[i]"
    h: float
    wall_seconds: float
    output: str = ""  # what the tool printed
    notes: list[str] = field(default_factory=list)

    def get(self, instance: str, var: str) -> np.ndarray:
        """(K+1, n) array of `instance.var` (a vector name collects var[1..n])."""
        full = f"{instance}.{var}"
        idx = [j for j, c in enumerate(self.columns) if c == full or (c.startswith(full + "[") and c.endswith("]"))]
        if not idx:
            raise KeyError(f"{self.tool}: {full} was not recorded (recorded: {self.columns})")
        return self.data[:, idx]


def tool_available(tool: str) -> tuple[bool, str]:
    """(importable, reason) for a tool, checked in a subprocess (importing ecospy loads native code)."""
    mod = TOOL_PACKAGES[tool]
    p = subprocess.run([sys.executable, "-c", f"import {mod}"], capture_output=True, text=True, timeout=60)
    if p.returncode == 0:
        return True, ""
    err = (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]
    return False, f"{mod} cannot be imported: {err}"


# ---------------------------------------------------------------------------------------------
# the .ssd


@dataclass
class SsdInfo:
    root: str  # unpacked directory holding SystemStructure.ssd
    components: dict  # name -> {"source": str, "connectors": {name: kind}, "params": {name: value}}
    start_time: float
    stop_time: float
    step: float | None
    osp_wrapped: bool  # <osp:Algorithm><osp:FixedStepAlgorithm/></osp:Algorithm> (what libcosim parses)


def read_ssd(root: str) -> SsdInfo:
    doc = ET.parse(os.path.join(root, "SystemStructure.ssd")).getroot()
    comps = {}
    for c in doc.iterfind(".//ssd:Component", NS):
        conns = {k.get("name"): k.get("kind") for k in c.iterfind("ssd:Connectors/ssd:Connector", NS)}
        params = {}
        for p in c.iterfind(".//ssv:Parameter", NS):
            real = p.find("ssv:Real", NS)
            if real is not None:
                params[p.get("name")] = float(real.get("value"))
        comps[c.get("name")] = {"source": c.get("source"), "connectors": conns, "params": params}
    ex = doc.find("ssd:DefaultExperiment", NS)
    t0 = float(ex.get("startTime", "0")) if ex is not None else 0.0
    t1 = float(ex.get("stopTime")) if ex is not None and ex.get("stopTime") else math.nan
    algo = doc.find(".//osp:FixedStepAlgorithm", NS)
    wrapped = doc.find(".//osp:Algorithm/osp:FixedStepAlgorithm", NS) is not None
    step = float(algo.get("baseStepSize")) if algo is not None else None
    return SsdInfo(root, comps, t0, t1, step, wrapped)


def _unpack(ssp: str, tmp: str) -> str:
    """An unpacked SSP directory: `ssp` itself if it is one, else extracted under `tmp`."""
    if os.path.isdir(ssp):
        if not os.path.isfile(os.path.join(ssp, "SystemStructure.ssd")):
            raise ImporterError("ssp", f"{ssp}: no SystemStructure.ssd in this directory")
        return os.path.abspath(ssp)
    if not zipfile.is_zipfile(ssp):
        raise ImporterError("ssp", f"{ssp}: neither an SSP archive nor an unpacked SSP directory")
    d = os.path.join(tmp, "ssp")
    with zipfile.ZipFile(ssp) as z:
        z.extractall(d)
    return d


def _zip_dir(root: str, out: str) -> str:
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for base, _, files in os.walk(root, followlinks=True):
            for f in files:
                p = os.path.join(base, f)
                z.write(p, os.path.relpath(p, root))
    return out


def _columns(info: SsdInfo, variables) -> list[tuple[str, str]]:
    """[(instance, element name)]: default q and tau elements of every component's connectors."""
    if variables is None:
        out = []
        for comp, c in info.components.items():
            for name in c["connectors"]:
                if name.split("[")[0] in DEFAULT_VARS:
                    out.append((comp, name))
        return out
    out = []
    for ref in variables:
        comp, var = ref.split(".", 1)
        if comp not in info.components:
            raise ImporterError("ssp", f"variable {ref!r}: no component {comp!r} (components: {sorted(info.components)})")
        out.append((comp, var))
    return out


# ---------------------------------------------------------------------------------------------
# running


def run_importer(tool: str, ssp: str, stop_time: float | None = None, variables=None, timeout: float = 300.0,
                 step: float | None = None) -> ImporterResult:
    """Run `ssp` (an .ssp archive or its unpacked directory) in `tool` from the .ssd's start time to
    `stop_time` (default: the .ssd's stop time) at the .ssd's step (`step` overrides it for ecos and
    fmpy-ssp only; libcosim always takes the annotation).  `variables`: ["instance.var[i]", ...],
    default the q and tau connectors of every component."""
    if tool not in TOOLS:
        raise ValueError(f"tool {tool!r}: one of {TOOLS}")
    with tempfile.TemporaryDirectory(prefix=f"robofmu-{tool}-") as tmp:
        root = _unpack(ssp, tmp)
        info = read_ssd(root)
        h = step if step is not None else info.step
        if h is None or not h > 0:
            raise ImporterError(tool, f"{ssp}: no osp:FixedStepAlgorithm baseStepSize in the .ssd and no step given")
        if tool == "libcosim" and step is not None and info.step is not None and abs(step - info.step) > 1e-15:
            raise ImporterError(tool, f"step {step!r} differs from the .ssd's baseStepSize {info.step!r}; export the SSP with that step")
        t0 = info.start_time
        t1 = info.stop_time if stop_time is None else float(stop_time)
        K = int(round((t1 - t0) / h))
        if K < 1 or abs(t0 + K * h - t1) > 1e-9 * max(1.0, abs(t1)):
            raise ImporterError(tool, f"step {h!r} must divide stop - start = {t1 - t0!r}")
        cols = _columns(info, variables)
        notes = []
        spec = {"tool": tool, "h": h, "t0": t0, "K": K, "vars": cols, "out": os.path.join(tmp, "result.npz")}
        if tool == "libcosim":
            if not info.osp_wrapped:
                raise ImporterError(tool, f"{ssp}: libcosim needs the step as osp:Algorithm/osp:FixedStepAlgorithm "
                                          "in the .ssd (robofmu export-ssp writes it so)")
            spec["root"] = root
        elif tool == "ecos":
            spec["root"] = root
            # ecos applies an .ssd parameter set only when init() names it, and then only that one:
            # the worker sets every inline start value before init instead
            spec["params"] = {f"{c}::{k}": v for c, d in info.components.items() for k, v in d["params"].items()}
        else:
            spec["ssp"] = os.path.abspath(ssp) if not os.path.isdir(ssp) else _zip_dir(root, os.path.join(tmp, "packed.ssp"))
            spec["params"] = {f"{c}.{k}": v for c, d in info.components.items() for k, v in d["params"].items()}
        log = os.path.join(tmp, "output.log")
        # the tools unpack FMUs under the temporary directory (ecos and fmpy leave them behind on a
        # crash): point it into ours, which goes away with everything in it
        wtmp = os.path.join(tmp, "tmp")
        os.makedirs(wtmp)
        env = {**os.environ, "TMPDIR": wtmp, "TMP": wtmp, "TEMP": wtmp}
        tic = _time.perf_counter()
        with open(log, "w") as fh:
            p = subprocess.Popen([sys.executable, "-m", "robofmu.cosim.importers", "--worker", json.dumps(spec)],
                                 stdout=fh, stderr=subprocess.STDOUT, cwd=tmp, start_new_session=True, env=env)
            try:
                rc = p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                rc = None
        wall = _time.perf_counter() - tic
        output = open(log, errors="replace").read()
        if rc is None:
            raise ImporterError(tool, f"timed out after {timeout:g} s ({K} steps of h = {h:g} s)", output)
        if rc < 0:
            raise ImporterError(tool, f"crashed: killed by {signal.Signals(-rc).name}", output)
        if rc != 0:
            raise ImporterError(tool, f"failed (exit {rc})", output)
        z = np.load(spec["out"])
        time, data = z["time"], z["data"]
        if len(time) != K + 1 or not np.all(np.abs(time - (t0 + np.arange(K + 1) * h)) <= 1e-9 * max(1.0, abs(t1))):
            raise ImporterError(tool, f"recorded {len(time)} points, expected the {K + 1} points t0 + k*{h:g}", output)
        return ImporterResult(tool, t0 + np.arange(K + 1) * h, data, [f"{c}.{v}" for c, v in cols], h, wall, output, notes)


def run_libcosim(ssp, stop_time=None, variables=None, timeout=300.0):
    return run_importer("libcosim", ssp, stop_time, variables, timeout)


def run_ecos(ssp, stop_time=None, variables=None, timeout=300.0, step=None):
    return run_importer("ecos", ssp, stop_time, variables, timeout, step)


def run_fmpy_ssp(ssp, stop_time=None, variables=None, timeout=300.0, step=None):
    return run_importer("fmpy-ssp", ssp, stop_time, variables, timeout, step)


# ---------------------------------------------------------------------------------------------
# workers (run in the subprocess)


def _fail(msg: str):
    print(f"robofmu importer worker: {msg}", file=sys.stderr, flush=True)
    sys.exit(3)


def _worker_libcosim(spec):
    import ctypes

    from libcosimpy._internal import libcosimc
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    def last_error():
        f = libcosimc().cosim_last_error_message
        f.restype = ctypes.c_char_p
        return (f() or b"").decode(errors="replace")

    log_output_level(CosimLogLevel.WARNING)
    K = spec["K"]
    try:
        ex = CosimExecution.from_ssp_file(spec["root"])
    except AssertionError:
        _fail(f"cosim_ssp_execution_create failed: {last_error()}")
    obs = CosimObserver.create_time_series(K + 16)
    ex.add_observer(obs)
    index = {si.name.decode(): si.index for si in ex.slave_infos()}
    refs = []
    for comp, var in spec["vars"]:
        si = index[comp]
        vrs = {v.name.decode(): v.reference for v in ex.slave_variables(si)}
        if var not in vrs:
            _fail(f"{comp} has no variable {var}")
        refs.append((si, vrs[var]))
        obs.start_time_series(si, vrs[var], CosimVariableType.REAL)
    if not ex.step(K):
        st = ex.status()
        _fail(f"cosim_execution_step failed at t = {st.current_time * 1e-9:.10g} s: {last_error()}")
    data = np.empty((K + 1, len(refs)))
    time = None
    for j, (si, vr) in enumerate(refs):
        # libcosimpy trims the sample arrays by counting zero step numbers (step 0 is one of them), so
        # read steps 0..K-1 and step K separately
        t_a, s_a, v_a = obs.time_series_real_samples(si, vr, 0, K + 1)
        t_b, s_b, v_b = obs.time_series_real_samples(si, vr, K, 1)
        steps = list(s_a) + list(s_b)
        if steps != list(range(K + 1)):
            _fail(f"time series of {spec['vars'][j]}: steps {steps[:3]}..{steps[-3:]} (expected 0..{K})")
        data[:, j] = list(v_a) + list(v_b)
        time = spec["t0"] + np.array(list(t_a) + list(t_b), dtype=np.int64) * 1e-9
    np.savez(spec["out"], time=time, data=data)


def _worker_ecos(spec):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before TBB starts: it would spin a second core
    from ecospy import EcosLib, EcosSimulation

    EcosLib.set_log_level("warn")
    K, h = spec["K"], spec["h"]
    try:
        sim = EcosSimulation(ssp_path=spec["root"], step_size=h)
    except Exception as e:
        _fail(f"ecos_simulation_create_from_ssp failed: {e}")
    ids = [f"{c}::{v}" for c, v in spec["vars"]]
    for name, value in spec["params"].items():
        try:
            sim.set_real(name, value)
        except Exception as e:
            _fail(f"set_real({name}, {value!r}) before init failed: {e}")
    if not sim.init(spec["t0"]):
        _fail(f"ecos_simulation_init failed: {EcosLib.get_last_error()}")
    data = np.empty((K + 1, len(ids)))
    time = np.empty(K + 1)
    get = sim.get_real
    for k in range(K + 1):
        if k:
            sim.step()
        time[k] = sim.get_time()
        data[k] = [get(i) for i in ids]
    sim.terminate()
    sim.free()
    np.savez(spec["out"], time=time, data=data)


def _worker_fmpy(spec):
    from types import SimpleNamespace

    from fmpy.ssp.simulation import simulate_ssp

    K, h, t0 = spec["K"], spec["h"], spec["t0"]
    ps = None
    if spec["params"]:
        ps = SimpleNamespace(parameters=[SimpleNamespace(name=n, value=v) for n, v in spec["params"].items()])
    # simulate_ssp accumulates time (time += step_size) and loops while time < stop_time: stop half a
    # step early so it takes exactly K steps
    rows = simulate_ssp(spec["ssp"], start_time=t0, stop_time=t0 + (K - 0.5) * h, step_size=h, parameter_set=ps)
    if len(rows) != K:
        _fail(f"simulate_ssp returned {len(rows)} rows, expected {K}")
    names = rows.dtype.names
    data = np.full((K + 1, len(spec["vars"])), np.nan)
    for j, (c, v) in enumerate(spec["vars"]):
        key = f"{c}.{v}"
        if key not in names:
            _fail(f"simulate_ssp recorded no {key} (it records connectors only)")
        data[1:, j] = rows[key]  # the row labelled t_k holds the values at t_{k+1}
    time = t0 + np.arange(K + 1) * h
    time[1:] = rows["time"] + h
    np.savez(spec["out"], time=time, data=data)


def _worker_main(spec_json: str):
    spec = json.loads(spec_json)
    {"libcosim": _worker_libcosim, "ecos": _worker_ecos, "fmpy-ssp": _worker_fmpy}[spec["tool"]](spec)


# ---------------------------------------------------------------------------------------------
# comparison helpers


def rel_diff(a: np.ndarray, b: np.ndarray, mask=None) -> float:
    """max_k |a_k - b_k| / max_k |b_k| per column (the scale over all rows, the difference over the
    rows in `mask` where both are finite); the max over columns."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim == 1:
        a, b = a[:, None], b[:, None]
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    if not ok.any():
        return math.nan
    d = np.abs(a[ok] - b[ok]).max(axis=0)
    s = np.maximum(np.nanmax(np.abs(b), axis=0), 1e-300)
    return float((d / s).max())


def jacobi_equivalent(tool: str, instance: str, var: str) -> tuple[str, str]:
    """(column of robofmu's `jacobi` result, how) for what `tool` records as `instance.var` at t_k.
    robofmu's result must be recorded every step and include the controllers' inputs
    (record = ["controller.q"]).  Instances named `plant_<label>` are plants, the others
    controllers; var is q[i] or tau[i].  how:

    "exact"    the same quantity from the same algorithm: must agree to rounding;
    "startup"  the same quantity, but fmpy.ssp starts differently (no exchange in initialization
               mode, 0.0 on every input over the first step): differs by O(h) after the start-up;
    "instant"  read at another instant: ecos reads the controller's tau after its inputs were set
               to q_k, tau(x_c,k, q_k), where robofmu's jacobi records tau(x_c,k, q_{k-1}).

    robofmu jacobi at t_k records after the reads, before the sets: plant.q = q_k, plant.tau = the
    torque held over [t_{k-1}, t_k], ctrl.q = q_{k-1}, ctrl.tau = tau(x_c,k, q_{k-1}), the torque the
    plant gets over [t_k, t_{k+1}].
    """
    plant = instance.startswith("plant_")
    label = instance[len("plant_"):] if plant else instance
    base = var.split("[")[0]
    P, C = f"plant_{label}", label
    same = "exact" if tool == "ecos" else "startup"
    if tool == "libcosim":  # reads after the step, before the exchange: robofmu's jacobi recording
        return f"{instance}.{var}", "exact"
    if base == "q":  # q_k, on both sides of the exchange at t_k
        return f"{P}.{var}", same
    if plant:  # the plant's tau input after the exchange at t_k: the torque for [t_k, t_{k+1}]
        return f"{C}.{var}", same
    # the controller's tau: fmpy-ssp records the value read after the step (the exchanged one)
    return f"{C}.{var}", "instant" if tool == "ecos" else "startup"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def scenario_variant(src: str, dst: str, **scenario) -> str:
    """Write a copy of scenario file `src` to `dst` with `[scenario]` keys replaced (stop_time, step,
    ordering, output_interval, record, ...); FMU paths are made absolute.  Returns dst."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    with open(src, "rb") as f:
        doc = tomllib.load(f)
    base = os.path.dirname(os.path.abspath(src))
    doc.setdefault("scenario", {}).update(scenario)
    for tab in [doc.get("plant", {})] + list(doc.get("controllers", {}).values()):
        if "fmu" in tab:
            tab["fmu"] = os.path.join(base, tab["fmu"])
    lines = []

    def table(name, t):
        lines.append(f"[{name}]")
        subs = []
        for k, v in t.items():
            if isinstance(v, dict) and name in ("controllers",):
                subs.append((k, v))
            else:
                lines.append(f"{json.dumps(k)} = {_toml_value(v)}")
        for k, v in subs:
            table(f"{name}.{json.dumps(k)}", v)

    for name, t in doc.items():
        table(name, t)
    os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
    with open(dst, "w") as f:
        f.write("\n".join(lines) + "\n")
    return dst


def robofmu_columns(run_result) -> dict[str, np.ndarray]:
    """{"instance.var[i]": (K+1,) array} of every run of a scenario.RunResult."""
    out = {}
    for R in run_result.runs.values():
        for j, c in enumerate(R.columns):
            out[c] = R.data[:, j]
    return out


def compare(res: ImporterResult, ref: dict[str, np.ndarray], equivalent=None, t_from: float | None = None) -> dict:
    """Relative differences (rel_diff) of every recorded q and tau column of `res` against the
    robofmu column `equivalent(tool, instance, var)` names (default jacobi_equivalent).
    Returns {"rows": [(column, ref column, how, rel)], "q_exact", "tau_exact", "q_other",
    "tau_other", "q_physical", "tau_physical"}: the maxima over the "exact" pairs, over the others,
    and over the pairs that hold q_k or the torque the plant gets over [t_k, t_{k+1}] (the ones to
    compare with another ordering); NaN where there are none.  `t_from`:
    differences only over t >= t_from (the scale is still the whole run's)."""
    equivalent = equivalent or jacobi_equivalent
    rows = []
    for j, c in enumerate(res.columns):
        inst, var = c.split(".", 1)
        rc, how = equivalent(res.tool, inst, var)
        if rc not in ref:
            raise KeyError(f"robofmu result has no {rc} (record it: scenario record = [\"controller.q\"])")
        b = ref[rc]
        if len(b) != len(res.time):
            raise ValueError(f"{rc}: robofmu has {len(b)} points, {res.tool} {len(res.time)}: record every step")
        mask = None if t_from is None else res.time >= t_from - 1e-9 * res.h
        rows.append((c, rc, how, rel_diff(res.data[:, j], b, mask)))
    out = {"rows": rows}

    def physical(rc, how):
        i, v = rc.split(".", 1)
        return how != "instant" and (i.startswith("plant_") == v.startswith("q["))

    for group in ("q", "tau"):
        sel = {"exact": lambda rc, how: how == "exact", "other": lambda rc, how: how != "exact", "physical": physical}
        for key, f in sel.items():
            vals = [r for c, rc, how, r in rows if f(rc, how) and c.split(".", 1)[1].split("[")[0] == group]
            out[f"{group}_{key}"] = max(vals) if vals else math.nan
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        _worker_main(sys.argv[2])
    else:
        print("usage: python -m robofmu.cosim.importers --worker SPEC_JSON (internal)", file=sys.stderr)
        sys.exit(2)
