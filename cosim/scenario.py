"""robofmu.cosim.scenario: TOML scenario files -> FMUs -> co-simulation -> results.csv + summary.json.

A scenario runs one or more controllers, each against its own plant instance (docs/cosim.md has
the full key reference):

    [scenario]   description, start_time, stop_time, step, ordering, output_interval, bound,
                 connections, record, plots, reference
    [build]      a build configuration, same keys as codegen/config.py (arm, model, trajectory, ...)
    [plant]      fmu (optional prebuilt .fmu), start (start values / parameters)
    [controllers.<label>]  kind, fmu, start, plant_start

Instances are named `plant_<label>` and `<label>`; connections and record entries are written
with the roles `plant.` / `controller.`.  Everything is checked before anything is simulated; a
bad scenario raises ScenarioError naming the file, the key and the value.
"""
from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from ..codegen.controllers import KINDS
from ..codegen.errors import ModelError, RobofmuError
from .fmucache import fmu_for
from .master import ORDERINGS, CosimError, CosimResult, InstanceSpec, Master

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

TOP_KEYS = {"scenario", "build", "plant", "controllers"}
SCENARIO_KEYS = {"description", "start_time", "stop_time", "step", "ordering", "output_interval", "bound",
                 "connections", "record", "plots", "reference"}
PLANT_KEYS = {"fmu", "start"}
CONTROLLER_KEYS = {"kind", "fmu", "start", "plant_start"}
DEFAULT_CONNECTIONS = [["plant.q", "controller.q"], ["plant.qd", "controller.qd"], ["controller.tau", "plant.tau"]]
PLANT_RECORD = ["q", "qd", "tau", "tau_f", "tau_bias"]
ARM_PARAMS = ("m", "l", "lc", "I", "g")


class ScenarioError(RobofmuError, ValueError):
    """A scenario file is invalid; names the file, the key and the value."""

    def __init__(self, file: str, key: str, value, reason: str):
        self.file, self.key, self.value, self.reason = file, key, value, reason
        super().__init__(f"{file}: {key} = {value!r}: {reason}")


@dataclass
class ControllerRun:
    label: str
    kind: str
    fmu: str | None
    start: dict
    plant_start: dict


@dataclass
class Scenario:
    path: str
    description: str
    start_time: float
    stop_time: float
    step: float
    ordering: str
    output_interval: float
    bound: float
    connections: list
    record: list
    plots: list
    reference: bool
    build: dict
    plant_fmu: str | None
    plant_start: dict
    controllers: list[ControllerRun]


@dataclass
class RunResult:
    scenario: Scenario
    out_dir: str
    runs: dict[str, CosimResult]  # label -> raw master result
    signals: dict[str, dict]  # label -> named (K, n) arrays (see signals_for_figures)
    summary: dict
    complete: bool
    fmus: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# parsing and validation


def _num(file, key, v, positive=False, allow_zero=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(file, key, v, "must be a finite number")
    if positive and (v < 0 or (v == 0 and not allow_zero)):
        raise ScenarioError(file, key, v, "must be > 0" if not allow_zero else "must be >= 0")
    return float(v)


def _table(file, key, v):
    if not isinstance(v, dict):
        raise ScenarioError(file, key, v, "must be a table")
    return v


def _start_table(file, key, v):
    _table(file, key, v)
    for k, x in v.items():
        vals = x if isinstance(x, list) else [x]
        if not vals or any(isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) for e in vals):
            raise ScenarioError(file, f"{key}.{k}", x, "a start value must be a finite number or a list of them")
    return dict(v)


def _fmu_path(file, key, v):
    if not isinstance(v, str):
        raise ScenarioError(file, key, v, "must be a path to a .fmu file")
    p = v if os.path.isabs(v) else os.path.join(os.path.dirname(os.path.abspath(file)), v)
    if not os.path.exists(p):
        raise ScenarioError(file, key, v, f"FMU file not found ({p})")
    return p


def _refs(file, key, v, pairs: bool):
    if not isinstance(v, list):
        raise ScenarioError(file, key, v, "must be a list")
    for item in v:
        items = item if pairs else [item]
        if pairs and not (isinstance(item, list) and len(item) == 2):
            raise ScenarioError(file, key, item, "each connection is a pair [\"plant.var\", \"controller.var\"]")
        for r in items:
            if not (isinstance(r, str) and r.split(".", 1)[0] in ("plant", "controller") and "." in r and r.split(".", 1)[1]):
                raise ScenarioError(file, key, r, "must be 'plant.<variable>' or 'controller.<variable>'")
    return [list(i) if pairs else i for i in v]


def load_toml(file: str, what: str, sections: set, error=None) -> dict:
    """A TOML file as a dict; a missing file, bad TOML or an unknown section raises `error`
    (ScenarioError by default) naming the file."""
    error = error or ScenarioError
    try:
        with open(file, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError:
        raise error(file, "file", file, f"{what} file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise error(file, "file", file, f"not valid TOML: {e}") from None
    for k in d:
        if k not in sections:
            raise error(file, k, d[k], f"unknown section; known: {sorted(sections)}")
    return d


def parse_scenario(path: str) -> Scenario:
    """Read and check a scenario file (everything that can be checked without the FMUs)."""
    file = str(path)
    d = load_toml(file, "scenario", TOP_KEYS)
    sc = _table(file, "scenario", d.get("scenario", {}))
    for k in sc:
        if k not in SCENARIO_KEYS:
            raise ScenarioError(file, f"scenario.{k}", sc[k], f"unknown key; known: {sorted(SCENARIO_KEYS)}")
    t0 = _num(file, "scenario.start_time", sc.get("start_time", 0.0))
    if "stop_time" not in sc:
        raise ScenarioError(file, "scenario.stop_time", None, "required")
    t1 = _num(file, "scenario.stop_time", sc["stop_time"], positive=True)
    if t1 <= t0:
        raise ScenarioError(file, "scenario.stop_time", sc["stop_time"], f"must be > start_time = {t0}")
    if "step" not in sc:
        raise ScenarioError(file, "scenario.step", None, "required (the communication step in s)")
    h = _num(file, "scenario.step", sc["step"], positive=True)
    K = round((t1 - t0) / h)
    if abs(K * h - (t1 - t0)) > 1e-9 * max(1.0, t1):
        raise ScenarioError(file, "scenario.step", sc["step"], f"must divide stop_time - start_time = {t1 - t0:g} s")
    ordering = sc.get("ordering", "gauss-seidel")
    if ordering not in ORDERINGS:
        raise ScenarioError(file, "scenario.ordering", ordering, f"must be one of {list(ORDERINGS)}")
    dflt_out = h * max(1, round(1e-3 / h)) if abs(round(1e-3 / h) * h - 1e-3) < 1e-12 else h
    dout = _num(file, "scenario.output_interval", sc.get("output_interval", dflt_out), positive=True)
    m = round(dout / h)
    if m < 1 or abs(m * h - dout) > 1e-9 * dout:
        raise ScenarioError(file, "scenario.output_interval", dout, f"must be a whole multiple of step = {h:g}")
    bound = _num(file, "scenario.bound", sc.get("bound", 1e6), positive=True)
    conns = _refs(file, "scenario.connections", sc.get("connections", DEFAULT_CONNECTIONS), pairs=True)
    record = _refs(file, "scenario.record", sc.get("record", []), pairs=False)
    plots = sc.get("plots", ["paper"])
    if not (isinstance(plots, list) and all(isinstance(p, str) for p in plots)):
        raise ScenarioError(file, "scenario.plots", plots, "must be a list of figure-set names (e.g. [\"paper\"])")
    ref = sc.get("reference", False)
    if not isinstance(ref, bool):
        raise ScenarioError(file, "scenario.reference", ref, "must be true or false")
    desc = sc.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError(file, "scenario.description", desc, "must be a string")

    build = _table(file, "build", d.get("build", {}))
    pl = _table(file, "plant", d.get("plant", {}))
    for k in pl:
        if k not in PLANT_KEYS:
            raise ScenarioError(file, f"plant.{k}", pl[k], f"unknown key; known: {sorted(PLANT_KEYS)}")
    plant_fmu = _fmu_path(file, "plant.fmu", pl["fmu"]) if "fmu" in pl else None
    plant_start = _start_table(file, "plant.start", pl.get("start", {}))
    ctrls = _table(file, "controllers", d.get("controllers", {}))
    if not ctrls:
        raise ScenarioError(file, "controllers", ctrls, "at least one [controllers.<label>] table is needed")
    runs = []
    for label, c in ctrls.items():
        key = f"controllers.{label}"
        _table(file, key, c)
        if not label.replace("_", "a").isalnum() or not label[0].isalpha():
            raise ScenarioError(file, key, label, "a label must be an identifier (letters, digits, _)")
        for k in c:
            if k not in CONTROLLER_KEYS:
                raise ScenarioError(file, f"{key}.{k}", c[k], f"unknown key; known: {sorted(CONTROLLER_KEYS)}")
        kind = c.get("kind", label.replace("_", "-"))
        if kind not in KINDS:
            raise ScenarioError(file, f"{key}.kind", kind, f"unknown controller kind; known: {list(KINDS)}")
        fmu = _fmu_path(file, f"{key}.fmu", c["fmu"]) if "fmu" in c else None
        runs.append(ControllerRun(label, kind, fmu, _start_table(file, f"{key}.start", c.get("start", {})),
                                  _start_table(file, f"{key}.plant_start", c.get("plant_start", {}))))
    # the build table: every key checked by codegen/config.py
    if plant_fmu is None or any(r.fmu is None for r in runs):
        from ..codegen.config import config_from_dict

        try:
            config_from_dict(build, where="build")
        except ModelError as e:
            raise ScenarioError(file, e.field.replace("build: ", "build."), e.value, e.reason) from None
    return Scenario(file, desc, t0, t1, h, ordering, dout, bound, conns, record, plots, ref, build, plant_fmu,
                    plant_start, runs)


def _check_against_fmus(sc: Scenario, run: ControllerRun, mds: dict) -> None:
    """Connections, start values and record entries against the FMUs' model descriptions."""
    file = sc.path

    def elems(md, var):
        names = [v.name for v in md.modelVariables]
        if var in names:
            return [v for v in md.modelVariables if v.name == var]
        return [v for v in md.modelVariables if v.name.startswith(var + "[") and v.name.endswith("]")]

    connected = set()
    for pair in sc.connections:
        found = []
        for side, r in zip(("source", "destination"), pair):
            role, var = r.split(".", 1)
            es = elems(mds[role], var)
            if not es:
                have = sorted({v.name.split("[")[0] for v in mds[role].modelVariables})
                raise ScenarioError(file, "scenario.connections", pair, f"the {role} FMU has no variable {var!r} (has: {', '.join(have)})")
            want = "output" if side == "source" else "input"
            bad = [e.name for e in es if e.causality != want]
            if bad:
                raise ScenarioError(file, "scenario.connections", pair,
                                    f"{role}.{bad[0]} has causality {es[0].causality}; a connection {side} must be an {want}")
            found.append(es)
        if len(found[0]) != len(found[1]):
            raise ScenarioError(file, "scenario.connections", pair, f"sizes differ ({len(found[0])} vs {len(found[1])})")
        connected |= {(pair[1].split(".", 1)[0], e.name) for e in found[1]}
    starts = {"plant": ({**sc.plant_start, **run.plant_start}, f"controllers.{run.label}.plant_start / plant.start"),
              "controller": (run.start, f"controllers.{run.label}.start")}
    for role, (st, key) in starts.items():
        given = set()
        for k, val in st.items():
            es = elems(mds[role], k)
            if not es:
                raise ScenarioError(file, f"{key}.{k}", val, f"the {role} FMU has no variable {k!r}")
            if any(e.causality not in ("parameter", "input") for e in es):
                raise ScenarioError(file, f"{key}.{k}", val, f"{k} has causality {es[0].causality}; only parameters and inputs take start values")
            n = len(val) if isinstance(val, list) else 1
            if n not in (1, len(es)):
                raise ScenarioError(file, f"{key}.{k}", val, f"needs {len(es)} values (or one for all)")
            given |= {e.name for e in es}
        for v in mds[role].modelVariables:
            if v.causality == "input" and (role, v.name) not in connected and v.name not in given:
                raise ScenarioError(file, "scenario.connections", sc.connections,
                                    f"input {role}.{v.name} is neither connected nor given a start value ({key})")
    for r in sc.record:
        role, var = r.split(".", 1)
        if not elems(mds[role], var):
            raise ScenarioError(file, "scenario.record", r, f"the {role} FMU has no variable {var!r}")


# ---------------------------------------------------------------------------------------------
# running


def _inst(role: str, label: str) -> str:
    return f"plant_{label}" if role == "plant" else label


def _to_inst(ref: str, label: str) -> str:
    role, var = ref.split(".", 1)
    return f"{_inst(role, label)}.{var}"


def _signals(res: CosimResult, label: str, kind: str, plant_md, plant_start: dict) -> dict:
    """The reference's signal dict (codegen/reference.closed_loop_signals) from recorded variables."""
    from ..codegen.reference import approximation_error

    P, C = f"plant_{label}", label
    sig = {"time": res.time}
    for key in ("q", "qd", "tau_f", "tau_bias"):
        if res.has(P, key):
            sig[key] = res.get(P, key)
    for key in ("xd", "xd_dot", "z1", "z2", "tau", "alpha", "alpha_dot", "S1", "nn", "W_norm", "omega_hat"):
        if res.has(C, key):
            sig[key] = res.get(C, key)
    if "nn" in sig and "tau_f" in sig and "tau_bias" in sig:
        sig["omega"] = sig["nn"] - sig["tau_f"] - sig["tau_bias"]
        try:
            pa = _plant_arm_params(plant_md, plant_start)
            n = sig["q"].shape[1]
            from ..codegen.dynamics import build_arm_functions

            shim = SimpleNamespace(plant=SimpleNamespace(arm_functions=build_arm_functions(n)), n=n, p_plant=pa,
                                   controller=SimpleNamespace(options={"kind": kind}))
            if sig["time"].size:
                sig["eps"] = approximation_error(shim, sig)
        except Exception:  # pragma: no cover - eps is a diagnostic only
            pass
    return sig


def _plant_arm_params(md, start: dict) -> np.ndarray:
    """[m, l, lc, I, g] of the plant instance: FMU start values with the scenario's overrides."""
    out = []
    for name in ARM_PARAMS:
        es = [v for v in md.modelVariables if v.name == name or (v.name.startswith(name + "[") and v.name.endswith("]"))]
        vals = [float(v.start) for v in es]
        if name in start:
            s = start[name]
            s = s if isinstance(s, list) else [s] * len(vals)
            vals = [float(x) for x in s]
        for e in es:  # element-wise overrides like "m[1]"
            if e.name in start and e.name != name:
                vals[es.index(e)] = float(start[e.name])
        out += vals
    return np.asarray(out)


def _metrics(sig: dict):
    from ..codegen.reference import summary_metrics

    if sig["time"].size < 2 or "z1" not in sig or "tau" not in sig:
        return None
    try:
        return summary_metrics(sig)
    except (ValueError, KeyError):
        return None


def _reference_metrics(sc: Scenario, run: ControllerRun):
    """CVODES reference (codegen/reference.py) for one controller, with the scenario's start values."""
    from ..codegen.config import config_from_dict
    from ..codegen.reference import closed_loop, closed_loop_signals, simulate_cvodes, summary_metrics

    cfg = config_from_dict(sc.build, where="build")
    pb, cb = cfg.plant_block(), cfg.controller_block(run.kind)
    ps = {**sc.plant_start, **run.plant_start}
    cl = closed_loop(pb, cb, pb.params_with(**ps) if ps else None, cb.params_with(**run.start) if run.start else None)
    tr = simulate_cvodes(cl, sc.stop_time, sc.output_interval)
    return summary_metrics(closed_loop_signals(cl, tr))


def build_fmus(sc: Scenario, cache_dir: str | None = None, log=None) -> dict:
    """{"plant": path, label: path, ...}: prebuilt paths from the file, else built (cached) from [build]."""
    out = {"plant": sc.plant_fmu or fmu_for(sc.build, "plant", cache_dir, log)}
    for r in sc.controllers:
        out[r.label] = r.fmu or fmu_for(sc.build, r.kind, cache_dir, log)
    return out


def run_scenario(path: str, out_dir: str, fmu_cache_dir: str | None = None, progress: bool = True,
                 overrides: dict | None = None, quiet: bool = False) -> RunResult:
    """Check the scenario, build/cached FMUs, co-simulate every controller, write results.

    overrides: {"step": .., "stop_time": .., "ordering": .., "output_interval": .., "bound": ..}
    replaces scenario keys (tests, convergence studies).
    Writes out_dir/results.csv (time + `instance.variable` columns) and out_dir/summary.json.
    """
    sc = parse_scenario(path)
    apply_overrides(sc, overrides)
    log = None if quiet else (lambda s: print(s, file=sys.stderr))
    fmus = build_fmus(sc, fmu_cache_dir, log)
    result = simulate_scenario(sc, fmus, progress=progress, quiet=quiet)
    write_outputs(out_dir, result.runs, result.summary)
    result.out_dir = os.path.abspath(out_dir)
    if not quiet:
        print(summary_table(result.summary))
    return result


def apply_overrides(sc: Scenario, overrides: dict | None) -> None:
    """Replace scenario keys in place (tests, convergence studies, sweeps)."""
    for k, v in (overrides or {}).items():
        if k not in ("step", "stop_time", "ordering", "output_interval", "bound"):
            raise ScenarioError(str(sc.path), f"overrides.{k}", v, "cannot be overridden")
        setattr(sc, k, v)
    if overrides and "step" in overrides and "output_interval" not in overrides:
        h = sc.step
        sc.output_interval = h * max(1, round(1e-3 / h)) if abs(round(1e-3 / h) * h - 1e-3) < 1e-12 else h


def simulate_scenario(sc: Scenario, fmus: dict, progress: bool = True, quiet: bool = False) -> RunResult:
    """Co-simulate every controller run of a parsed scenario on the given FMU files; write nothing."""
    from fmpy import read_model_description

    mds = {k: read_model_description(p) for k, p in fmus.items()}
    masters = {}
    for r in sc.controllers:
        _check_against_fmus(sc, r, {"plant": mds["plant"], "controller": mds[r.label]})
    for r in sc.controllers:
        P = _inst("plant", r.label)
        rec = [f"{P}.{v}" for v in PLANT_RECORD]
        rec += [f"{r.label}.{o.variable.name.split('[')[0]}" for o in mds[r.label].outputs]
        rec += [_to_inst(x, r.label) for x in sc.record]
        rec = list(dict.fromkeys(rec))
        try:
            masters[r.label] = Master(
                [InstanceSpec(P, fmus["plant"], {**sc.plant_start, **r.plant_start}),
                 InstanceSpec(r.label, fmus[r.label], dict(r.start))],
                [(_to_inst(a, r.label), _to_inst(b, r.label)) for a, b in sc.connections],
                sc.step, sc.stop_time, sc.start_time, sc.ordering, rec,
                int(round(sc.output_interval / sc.step)), sc.bound, where=f"{sc.path}: controllers.{r.label}")
        except CosimError as e:
            raise ScenarioError(sc.path, f"controllers.{r.label}", r.label, str(e)) from None
    runs, sigs = {}, {}
    for r in sc.controllers:
        res = masters[r.label].run(progress=progress, desc=r.label)
        runs[r.label] = res
        sigs[r.label] = _signals(res, r.label, r.kind, mds["plant"], {**sc.plant_start, **r.plant_start})
        if not quiet:
            print(f"{r.label}: {res.message}", file=sys.stderr)
    complete = all(res.complete for res in runs.values())
    summary = {
        "scenario": os.path.abspath(sc.path), "description": sc.description, "complete": complete,
        "message": "; ".join(f"{k}: {v.message}" for k, v in runs.items() if not v.complete) or "all runs completed",
        "step": sc.step, "ordering": sc.ordering, "start_time": sc.start_time, "stop_time": sc.stop_time,
        "output_interval": sc.output_interval, "fmus": fmus, "controllers": {},
    }
    for r in sc.controllers:
        res = runs[r.label]
        entry = {"kind": r.kind, "complete": res.complete, "message": res.message, "steps": res.steps,
                 "wall_seconds": res.wall_seconds, "t_last": float(res.time[-1]) if res.time.size else None,
                 "metrics": _metrics(sigs[r.label])}
        if sc.reference:
            try:
                entry["reference_metrics"] = _reference_metrics(sc, r)
            except Exception as e:  # pragma: no cover
                entry["reference_metrics"] = {"error": str(e)}
        summary["controllers"][r.label] = entry
    return RunResult(sc, "", runs, sigs, summary, complete, fmus)


def write_outputs(out_dir: str, runs: dict[str, CosimResult], summary: dict) -> None:
    """results.csv (time, then every run's columns; rows past an early stop are empty) + summary.json."""
    from ..codegen.reference import _atomic_write

    os.makedirs(out_dir, exist_ok=True)
    longest = max(runs.values(), key=lambda r: r.time.size)
    K = longest.time.size
    cols, blocks = ["time"], [longest.time[:, None]]
    for res in runs.values():
        blk = np.full((K, len(res.columns)), np.nan)
        blk[: res.time.size] = res.data
        cols += res.columns
        blocks.append(blk)
    table = np.hstack(blocks) if K else np.zeros((0, len(cols)))

    def w_csv(fh):
        fh.write(",".join(cols) + "\n")
        np.savetxt(fh, table, fmt="%.17g", delimiter=",")

    _atomic_write(os.path.join(out_dir, "results.csv"), w_csv)
    _atomic_write(os.path.join(out_dir, "summary.json"), lambda fh: json.dump(summary, fh, indent=2, default=float))


def summary_table(summary: dict) -> str:
    def fmt(v):
        return "-" if v is None else ", ".join(f"{x:.3g}" if x is not None else "-" for x in v)

    lines = [f"{'controller':<14} {'complete':<8} {'max|z1| [30,40]':<22} {'RMS z1 [20,40]':<22} {'peak|tau| [0,0.1]':<20} {'wall s':>7}"]
    for label, e in summary["controllers"].items():
        m = e.get("metrics") or {}
        lines.append(f"{label:<14} {str(e['complete']):<8} {fmt(m.get('max_abs_z1_30_40')):<22} {fmt(m.get('rms_z1_20_40')):<22} "
                     f"{fmt(m.get('peak_abs_tau_0_0.1')):<20} {e['wall_seconds']:7.2f}")
        if "reference_metrics" in e and "max_abs_z1_30_40" in (e["reference_metrics"] or {}):
            rm = e["reference_metrics"]
            lines.append(f"{'  reference':<14} {'':<8} {fmt(rm.get('max_abs_z1_30_40')):<22} {fmt(rm.get('rms_z1_20_40')):<22} "
                         f"{fmt(rm.get('peak_abs_tau_0_0.1')):<20}")
    if not summary["complete"]:
        lines.append(f"INCOMPLETE: {summary['message']}")
    return "\n".join(lines)


FIGURE_KEYS = ("time", "q", "qd", "xd", "xd_dot", "z1", "tau", "omega", "omega_hat", "W_norm", "eps")


def signals_for_figures(result: RunResult) -> dict[str, dict]:
    """{label: {time (K,), q, qd, xd, xd_dot, z1, tau, omega, omega_hat, W_norm, eps (K, n)}}.

    Keys a controller does not have are left out (comparison: no omega_hat).  eps is the network's
    approximation error against the plant's true model (codegen/reference.approximation_error).
    """
    return {label: {k: sig[k] for k in FIGURE_KEYS if k in sig} for label, sig in result.signals.items()}
