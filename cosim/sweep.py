"""robofmu.cosim.sweep: many co-simulations of one scenario graph, in parallel on Dask (local or a cluster).

A sweep file names a base scenario and what to vary (docs/sweep.md has every key):

    [sweep]
    base = "../paper.toml"            # the scenario (an FMU graph), relative to the sweep file
    keep = ["proposed"]               # optional sub-graph: these instances and what they connect to
    stop_time = 20.0                  # optional experiment overrides (stop_time, step, ordering, ...)
    metrics = ["plant_proposed.q"]    # optional: final values of these variables, per run
    [grid]                            # full factorial over these
    "proposed.Ks" = [1.0, 5.0, 10.0]
    [list]                            # zipped (equal lengths)
    "plant_proposed.q0" = [[0.1, 0.2], [0.3, 0.4]]
    [random]                          # Monte Carlo: `samples` draws with `seed`
    samples = 20
    seed = 1
    "plant_proposed.mass_scale" = { uniform = [0.7, 1.3] }

Keys: `<instance>.<parameter>` an FMU start value (a scalar fills a vector); `<instance>.mass_scale`
on a planar built-in plant scales its m and I (a URDF plant has a real mass_scale parameter);
`build.<section>.<key>` the scenario's shared [build] and `<instance>.build.<section>.<key>` one
instance's build override (other FMUs).  Points = grid x list x random; each point is one run of the
(sub-)graph, one row of DIR/sweep.csv, with the paper metrics of every controller loop in it.

Everything is checked before anything runs: the file, then every key and value against the FMUs'
variables (FMUs built once, on the client, or taken from the cache); a bad key raises SweepError
naming the sweep file.  Runs go to Dask; FMU bytes reach remote workers as tasks the scheduler can
recompute (never `scatter`, whose data dies with the workers).  Each finished run is one appended
line of DIR/sweep-runs.jsonl (constant cost per run); DIR/sweep.csv is written from it at the end
(also after Ctrl-C or a lost scheduler).  A rerun skips runs recorded ok or diverged.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import hashlib
import io
import itertools
import json
import logging
import math
import os
import re
import signal
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ..codegen.errors import RobofmuError
from .scenario import (ScenarioError, check_experiment, default_output_interval, load_toml, load_with_base,
                       parse_scenario, scenario_from_dict)

TOP_KEYS = {"sweep", "grid", "list", "random"}
EXPERIMENT_KEYS = ("start_time", "stop_time", "step", "ordering", "output_interval", "bound")
SWEEP_KEYS = {"base", "keep", "metrics", *EXPERIMENT_KEYS}
# table column -> key of robots.reference.summary_metrics (windows from the run's own horizon)
METRICS = {"ss_err": "max_abs_z1_ss", "rms_z1": "rms_z1", "peak_tau": "peak_abs_tau", "effort": "effort_tau2",
           "settling_time": "settling_time_1e-4"}
DONE = ("ok", "diverged")  # a rerun skips these; "error" and "pending" runs are run again
LOG_NAME, TABLE_NAME, LOCK_NAME = "sweep-runs.jsonl", "sweep.csv", ".sweep.lock"
MAX_POINTS = 1_000_000
MAX_ATTEMPTS = 3  # submissions of one run whose worker died (each with Dask's own allowed-failures)
LOST_AFTER_S = 5.0  # the scheduler connection down this long: the sweep stops, the table is kept
FINAL = "final:"  # column prefix of the final values asked for in [sweep] metrics
LOOP_RECORD = {"controller": ("z1", "tau"), "plant": ("q", "qd", "tau_f", "tau_bias")}  # what loop_signals needs


class SweepError(ScenarioError):
    """A sweep file (or a sweep option) is invalid; names the file, the key and the value."""


# ---------------------------------------------------------------------------------------------
# the sweep file


@dataclass
class Key:
    """One varied key: `name` as written, its section, and what it sets."""

    name: str
    section: str  # grid | list | random
    kind: str  # start (an FMU start value or mass_scale, told apart against the FMU) | build | instance_build
    inst: str | None = None
    var: str | None = None
    path: tuple = ()  # build keys: the path inside the build table

    @property
    def where(self) -> str:
        return f"{self.section}.{self.name}"


@dataclass
class SweepSpec:
    file: str
    base: str
    scenario: object  # the base Scenario (whole graph, as parsed)
    raw: dict | None  # the base scenario's merged TOML table (None for an SSP base)
    kept: list  # instances of the sub-graph, in scenario order
    overrides: dict  # experiment settings from [sweep]
    finals: list  # [sweep] metrics: "inst.var"
    keys: list  # [Key], in table order: grid, list, random
    points: list  # [{key name: value}]

    @property
    def grid_keys(self) -> list:
        return [k.name for k in self.keys if k.section == "grid"]


def _canon(v) -> str:
    """Canonical JSON of a value: 20 and 20.0 are the same value, true stays a boolean."""
    def norm(x):
        if isinstance(x, bool) or x is None or isinstance(x, str):
            return x
        if isinstance(x, (int, float, np.integer, np.floating)):
            return float(x)
        if isinstance(x, (list, tuple, np.ndarray)):
            return [norm(e) for e in x]
        if isinstance(x, dict):
            return {str(k): norm(e) for k, e in x.items()}
        return str(x)

    return json.dumps(norm(v), sort_keys=True, separators=(",", ":"))


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def subgraph(instances, connections, keep) -> list:
    """The instances a sweep keeps: the named ones, plus every instance connected to a kept instance
    that is not a source; a source (no connected input) is kept when it touches a kept instance but
    does not pull in the others it feeds.  Named instances always pull in their neighbours."""
    names = list(instances)
    fed = {b.split(".", 1)[0] for _, b in connections}
    sources = {n for n in names if n not in fed}
    nbrs = {n: set() for n in names}
    for a, b in connections:
        x, y = a.split(".", 1)[0], b.split(".", 1)[0]
        nbrs[x].add(y)
        nbrs[y].add(x)
    kept, todo = set(keep), list(keep)
    while todo:
        n = todo.pop()
        if n in sources and n not in keep:
            continue  # a source reached through the graph does not pull in its other consumers
        for m in nbrs[n]:
            if m not in kept:
                kept.add(m)
                todo.append(m)
    return [n for n in names if n in kept]


def _classify(file, section, name, sc, kept) -> Key:
    parts = name.split(".")
    if parts[0] == "build":
        if len(parts) < 3 or not all(parts):
            raise SweepError(file, f"{section}.{name}", name, "a shared build key is build.<section>.<key> "
                             "(robots/config.py sections: arm, model, trajectory, disturbance, plant, controller, network)")
        return Key(name, section, "build", path=tuple(parts[1:]))
    inst, _, var = name.partition(".")
    if not var:
        raise SweepError(file, f"{section}.{name}", name, "a varied key is <instance>.<parameter>, <instance>.mass_scale, "
                         "build.<section>.<key> or <instance>.build.<section>.<key>")
    if inst not in sc.instances:
        hint = " (sweep keys name scenario instances since scenarios are graphs)" if inst in ("plant", "controller") else ""
        raise SweepError(file, f"{section}.{name}", name, f"no instance {inst!r} in {os.path.basename(sc.path)}{hint} "
                         f"(instances: {', '.join(sc.instances)})")
    if inst not in kept:
        raise SweepError(file, f"{section}.{name}", name, f"instance {inst!r} is not in the sub-graph kept by "
                         f"sweep.keep (kept: {', '.join(kept)})")
    if var.startswith("build."):
        sub = var.split(".")[1:]
        if sc.instances[inst].kind != "builtin":
            raise SweepError(file, f"{section}.{name}", name, f"only built-in models take build settings; {inst} is "
                             f"{sc.instances[inst].source}")
        if len(sub) < 2 or not all(sub):
            raise SweepError(file, f"{section}.{name}", name, "an instance build key is <instance>.build.<section>.<key>")
        from ..robots.controllers import KINDS

        kind = sc.instances[inst].model
        if kind in KINDS and sub[0] == "controller" and sub[1] not in KINDS:
            # this instance builds one controller kind: its controller.<key> is robots/config.py's
            # controller.<kind>.<key> (checked for that kind only, e.g. components.observer)
            sub = ["controller", kind] + sub[1:]
        return Key(name, section, "instance_build", inst=inst, path=tuple(sub))
    return Key(name, section, "start", inst=inst, var=var)


def load_sweep(path: str) -> SweepSpec:
    """Parse and check a sweep file as far as it can be without the FMUs: its keys and values, the base
    scenario, the sub-graph, the points.  Raises SweepError naming the file, the key and the value."""
    file = str(path)
    d = load_toml(file, "sweep", TOP_KEYS, SweepError)
    sw = d.get("sweep", {})
    if not isinstance(sw, dict):
        raise SweepError(file, "sweep", sw, "must be a table")
    for k in sw:
        if k not in SWEEP_KEYS:
            hint = "; sub-graphs are chosen with keep = [instances...]" if k == "controllers" else ""
            raise SweepError(file, f"sweep.{k}", sw[k], f"unknown key; known: {sorted(SWEEP_KEYS)}{hint}")
    if "base" not in sw:
        raise SweepError(file, "sweep.base", None, "the base scenario file is required")
    if not isinstance(sw["base"], str) or not sw["base"]:
        raise SweepError(file, "sweep.base", sw["base"], "must be the path of a scenario file")
    base = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(file)), sw["base"]))
    if not os.path.isfile(base):
        raise SweepError(file, "sweep.base", sw["base"], f"scenario file not found ({base})")
    raw = None
    if base.lower().endswith(".ssp"):
        sc = parse_scenario(base)
    else:
        raw = load_with_base(base)
        sc = scenario_from_dict(copy.deepcopy(raw), base)
    # sub-graph
    keep = sw.get("keep")
    if keep is None:
        kept = list(sc.instances)
    else:
        if not (isinstance(keep, list) and keep and all(isinstance(k, str) for k in keep)):
            raise SweepError(file, "sweep.keep", keep, "a non-empty list of instance names")
        for k in keep:
            if k not in sc.instances:
                raise SweepError(file, "sweep.keep", k, f"no instance {k!r} in {sw['base']} (instances: {', '.join(sc.instances)})")
        kept = subgraph(sc.instances, sc.connections, keep)
    # experiment overrides, checked like the scenario's own [scenario] table but named here
    overrides = {k: sw[k] for k in EXPERIMENT_KEYS if k in sw}
    _experiment(file, sc, overrides)
    finals = sw.get("metrics", [])
    if not (isinstance(finals, list) and all(isinstance(m, str) and "." in m for m in finals)):
        raise SweepError(file, "sweep.metrics", finals, "a list of 'instance.variable' names (final values per run)")
    for m in finals:
        inst = m.split(".", 1)[0]
        if inst not in kept:
            raise SweepError(file, "sweep.metrics", m, f"no instance {inst!r} in the swept graph (instances: {', '.join(kept)})")
    if len(set(finals)) != len(finals):
        raise SweepError(file, "sweep.metrics", finals, "names a variable twice")

    sections = {s: d.get(s, {}) for s in ("grid", "list", "random")}
    for s, t in sections.items():
        if not isinstance(t, dict):
            raise SweepError(file, s, t, "must be a table of key = values")
    rnd = dict(sections["random"])
    samples, seed = rnd.pop("samples", None), rnd.pop("seed", 0)
    seen = {}
    keys: list[Key] = []
    for s, t in (("grid", sections["grid"]), ("list", sections["list"]), ("random", rnd)):
        for name in t:
            if name in seen:
                raise SweepError(file, f"{s}.{name}", t[name], f"also given in [{seen[name]}]; a key is varied in one section only")
            seen[name] = s
            keys.append(_classify(file, s, name, sc, kept))
    if raw is None and any(k.kind != "start" for k in keys):
        k = next(k for k in keys if k.kind != "start")
        raise SweepError(file, k.where, k.name, "an SSP base scenario has no build settings (its instances are FMUs)")
    # values
    grid, lists = sections["grid"], sections["list"]
    for k in keys:
        if k.section == "random":
            continue
        v = (grid if k.section == "grid" else lists)[k.name]
        if not isinstance(v, list) or not v:
            raise SweepError(file, k.where, v, "needs a non-empty list of values")
        for x in v:
            _check_value(file, k, x)
        if k.section == "grid":
            first: dict = {}
            for x in v:
                if first.setdefault(_canon(x), x) is not x:
                    raise SweepError(file, k.where, v, f"the value {x!r} appears twice (it would be one run, not two)")
    lens = {k.name: len(lists[k.name]) for k in keys if k.section == "list"}
    if len(set(lens.values())) > 1:
        raise SweepError(file, "list", lens, "all [list] entries must have the same length (they are zipped)")
    nlist = next(iter(lens.values()), 0)
    if nlist:
        first = {}
        for i in range(nlist):
            j = first.setdefault(_canon([lists[n][i] for n in lens]), i)
            if j != i:
                raise SweepError(file, "list", {n: lists[n][i] for n in lens},
                                 f"entries {j + 1} and {i + 1} are the same point (it would be one run, not two)")
    rkeys = [k for k in keys if k.section == "random"]
    if rkeys or samples is not None:
        if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
            raise SweepError(file, "random.samples", samples, "needs a positive whole number of samples")
        if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
            raise SweepError(file, "random.seed", seed, "must be a whole number >= 0")
        if not rkeys:
            raise SweepError(file, "random", samples, "samples given but no key to draw")
    for k in rkeys:
        spec = rnd[k.name]
        ok = isinstance(spec, dict) and len(spec) == 1 and next(iter(spec)) in ("uniform", "normal")
        a = next(iter(spec.values())) if ok else None
        ok = ok and isinstance(a, list) and len(a) == 2 and all(_is_num(x) for x in a)
        if not ok:
            raise SweepError(file, k.where, spec, "must be { uniform = [low, high] } or { normal = [mean, std] }")
        kind = next(iter(spec))
        if (kind == "uniform" and not a[0] < a[1]) or (kind == "normal" and not a[1] >= 0):
            raise SweepError(file, k.where, spec, "uniform needs low < high; normal needs std >= 0")
        if k.kind != "start":
            raise SweepError(file, k.where, spec, "build keys take listed values ([grid] or [list]); a random draw "
                             "would build an FMU per sample")
    # points = grid x list x random
    n_grid = math.prod(len(grid[k.name]) for k in keys if k.section == "grid")
    total = n_grid * max(nlist, 1) * (samples if rkeys else 1)
    if total > MAX_POINTS:
        raise SweepError(file, "grid", {k.name: len(grid[k.name]) for k in keys if k.section == "grid"},
                         f"gives {total} runs; the limit is {MAX_POINTS}")
    gk = [k.name for k in keys if k.section == "grid"]
    grid_pts = [dict(zip(gk, combo)) for combo in itertools.product(*(grid[n] for n in gk))] if gk else [{}]
    list_pts = [{n: lists[n][i] for n in lens} for i in range(nlist)] if nlist else [{}]
    rnd_pts = [{}]
    if rkeys:
        rng = np.random.default_rng(seed)
        rnd_pts = []
        for _ in range(samples):
            pt = {}
            for k in rkeys:
                kind, (a, b) = next(iter(rnd[k.name].items()))
                pt[k.name] = float(rng.uniform(a, b) if kind == "uniform" else rng.normal(a, b))
            rnd_pts.append(pt)
    points = [{**g, **l, **r} for g in grid_pts for l in list_pts for r in rnd_pts]
    return SweepSpec(file, base, sc, raw, kept, overrides, list(finals), keys, points)


def _check_value(file, k: Key, x):
    """What can be said about a value without the FMU."""
    if k.kind != "start":
        return  # build values are checked by robots/config.py when the variant is parsed
    vals = x if isinstance(x, list) else [x]
    if not vals or not all(isinstance(e, bool) or _is_num(e) for e in vals):
        raise SweepError(file, k.where, x, "a value must be a finite number, true/false, or a list of them")


def _experiment(file, sc, overrides):
    vals = {k: overrides.get(k, getattr(sc, k)) for k in EXPERIMENT_KEYS}
    if "step" in overrides and "output_interval" not in overrides:
        h = overrides["step"]
        vals["output_interval"] = default_output_interval(h) if _is_num(h) and h > 0 else h
    try:
        return check_experiment(file, vals["start_time"], vals["stop_time"], vals["step"], vals["ordering"],
                                vals["output_interval"], vals["bound"], key="sweep")
    except ScenarioError as e:
        raise SweepError(e.file, e.key, e.value, e.reason) from None


# ---------------------------------------------------------------------------------------------
# the plan: variants (distinct builds), FMUs, every key checked against them, one task per point


@dataclass
class Variant:
    index: int
    assign: dict  # build key name -> value (empty: the base build)
    points: list = field(default_factory=list)
    sc: object = None
    fmus: dict = field(default_factory=dict)  # instance -> FMU path
    mds: dict = field(default_factory=dict)
    loops: dict = field(default_factory=dict)  # controller -> {"plant", "trajectory"}
    spec: dict = field(default_factory=dict)  # what a worker needs (shipped once)
    digest: str = ""
    names: dict = field(default_factory=dict)  # instance -> its FMU's variable names
    defaults: dict = field(default_factory=dict)  # instance -> {"m": [...], "I": [...]} (mass_scale)

    def pseudo(self, k: "Key") -> bool:
        """k is mass_scale on a plant without such a parameter (it scales m and I)."""
        return k.kind == "start" and k.var == "mass_scale" and "mass_scale" not in self.names[k.inst]


@dataclass
class Plan:
    spec: SweepSpec
    variants: list
    tasks: list  # one per point, in point order
    fmus: dict  # sha256 -> path
    columns: list
    metric_cols: list
    units: dict  # column or key -> unit
    loops: list  # controller instances with paper loops (table order)
    joints: dict  # controller -> n


def _md_inst(name, md):
    """master._Inst's variable look-up (expand, element counts) on a model description alone."""
    from .master import _Inst

    class _md_inst(_Inst):
        def __init__(self, name, md):  # noqa: D401 - nothing loaded
            self.name, self.md = name, md
            self.fmi = 3 if str(md.fmiVersion).startswith("3") else 2
            self.vars = {v.name: v for v in md.modelVariables}
            self.order = [v.name for v in md.modelVariables]

    return _md_inst(name, md)


def _floats(s) -> list:
    if s is None:
        return []
    if isinstance(s, str):
        return [float(x) for x in s.split()]
    if isinstance(s, (list, tuple)):
        return [float(x) for x in s]
    return [float(s)]


def _elem_starts(es) -> list:
    out = []
    for e in es:
        v = _floats(e.variable.start)
        out += v if len(v) == e.count else v[:1] * e.count
    return out


def _unit_of(var) -> str:
    return getattr(getattr(var, "declaredType", None), "unit", None) or getattr(var, "unit", None) or ""


def _wrap_variant(spec, v: Variant, e):
    """A build variant's error, named by the sweep file and its build keys."""
    keys = [k for k in spec.keys if k.name in v.assign]
    where = ", ".join(k.where for k in keys)
    value = v.assign[keys[0].name] if len(keys) == 1 else {k.name: v.assign[k.name] for k in keys}
    reason = f"{e.key} = {e.value!r}: {e.reason}" if isinstance(e, ScenarioError) else str(e)
    return SweepError(spec.file, where, value, f"gives an invalid scenario: {reason}")


def _failed_variant(e, vs):
    """The variant whose instance an FMU build error names ("instances.<variant>/<name>.model")."""
    m = re.search(r"instances\.(\d+)/", str(getattr(e, "key", "")) + " " + str(e))
    if m and int(m.group(1)) < len(vs):
        v = vs[int(m.group(1))]
        if isinstance(e, ScenarioError):
            e.key = re.sub(r"instances\.\d+/", "instances.", e.key)
        return v
    return None


def _variant_scenario(spec: SweepSpec, v: Variant):
    if not v.assign:
        sc = copy.deepcopy(spec.scenario)
    else:
        d = copy.deepcopy(spec.raw)
        for k in spec.keys:
            if k.name not in v.assign:
                continue
            if k.kind == "build":
                t = d.setdefault("build", {})
            else:
                t = d["instances"][k.inst].setdefault("build", {})
            if not isinstance(t, dict):
                raise SweepError(spec.file, k.where, v.assign[k.name], "the scenario's build setting is not a table")
            for p in k.path[:-1]:
                t = t.setdefault(p, {})
                if not isinstance(t, dict):
                    raise SweepError(spec.file, k.where, v.assign[k.name], f"{p} is not a table in the scenario's build")
            t[k.path[-1]] = copy.deepcopy(v.assign[k.name])
        try:
            sc = scenario_from_dict(d, spec.base)
        except ScenarioError as e:
            raise _wrap_variant(spec, v, e) from None
    # the sub-graph and the experiment of the sweep
    keep = set(spec.kept)
    sc.instances = {n: i for n, i in sc.instances.items() if n in keep}
    sc.connections = [(a, b) for a, b in sc.connections if a.split(".", 1)[0] in keep and b.split(".", 1)[0] in keep]
    if sc.record is not None:
        sc.record = [r for r in sc.record if r.split(".", 1)[0] in keep]
    sc.start_time, sc.stop_time, sc.step, sc.ordering, sc.output_interval, sc.bound = _experiment(spec.file, sc, spec.overrides)
    return sc


def plan_sweep(spec_or_path, cache_dir: str | None = None, log=None) -> Plan:
    """Build (or take from the cache) every distinct FMU, check every key and value against the FMUs'
    variables, and make one task per point.  Nothing is simulated."""
    from . import fmucache
    from .scenario import check_against_fmus, read_descriptions, resolve_fmus
    from ..robots.report import find_loops

    spec = spec_or_path if isinstance(spec_or_path, SweepSpec) else load_sweep(spec_or_path)
    bkeys = [k.name for k in spec.keys if k.kind in ("build", "instance_build")]
    variants: dict[str, Variant] = {}
    for i, pt in enumerate(spec.points):
        assign = {n: pt[n] for n in bkeys}
        c = _canon(assign)
        if c not in variants:
            variants[c] = Variant(len(variants), assign)
        variants[c].points.append(i)
    vs = list(variants.values())
    for v in vs:
        v.sc = _variant_scenario(spec, v)
    # every distinct FMU of every variant, built in parallel
    if bkeys:
        union = copy.copy(vs[0].sc)
        union.instances = {f"{v.index}/{n}": dataclasses.replace(inst, name=f"{v.index}/{n}")
                           for v in vs for n, inst in v.sc.instances.items()}
        try:
            all_fmus = resolve_fmus(union, cache_dir, log, jobs=2)
        except RobofmuError as e:
            bad = _failed_variant(e, vs)
            if bad is not None:
                raise _wrap_variant(spec, bad, e) from None
            raise SweepError(spec.file, ", ".join(k.where for k in spec.keys if k.name in bkeys), "(build variants)",
                             f"an FMU did not build: {e}") from None
    else:
        got = resolve_fmus(vs[0].sc, cache_dir, log, jobs=2)
        all_fmus = {f"0/{n}": p for n, p in got.items()}
    shas: dict[str, str] = {}
    by_path: dict[str, str] = {}
    for v in vs:
        v.fmus = {n: all_fmus[f"{v.index}/{n}"] for n in v.sc.instances}
        try:
            v.mds = read_descriptions(v.sc, v.fmus)
            check_against_fmus(v.sc, v.mds)
        except ScenarioError as e:
            if v.assign:
                raise _wrap_variant(spec, v, e) from None
            raise
        for p in v.fmus.values():
            if p not in by_path:
                by_path[p] = fmucache.file_sha256(p)
                shas[by_path[p]] = p
        v.loops = {c: info for c, info in find_loops(v.sc.connections, v.mds).items()}
        v.names = {n: {x.name for x in md.modelVariables} for n, md in v.mds.items()}
    _check_keys(spec, vs)
    # table layout: paper metrics per loop and joint, then final values
    loops, joints, units = [], {}, {}
    for v in vs:
        for c, info in v.loops.items():
            ci = _md_inst(c, v.mds[c])
            n = sum(e.count for e in ci.expand("z1", spec.file))
            if c not in loops:
                loops.append(c)
            joints[c] = max(joints.get(c, 0), n)
            zu = _unit_of(ci.expand("z1", spec.file)[0].variable)
            tu = _unit_of(ci.expand("tau", spec.file)[0].variable)
            units.update({f"{c}.ss_err": zu, f"{c}.rms_z1": zu, f"{c}.peak_tau": tu,
                          f"{c}.effort": f"({tu})^2.s" if tu else "", f"{c}.settling_time": "s"})
    loops = [c for c in spec.kept if c in loops]
    metric_cols = [f"{c}.{m}[{j + 1}]" for c in loops for m in METRICS for j in range(joints[c])]
    final_names: list[str] = []
    v0 = vs[0]
    for v in vs:
        for m in spec.finals:
            inst, var = m.split(".", 1)
            mi = _md_inst(inst, v.mds[inst])
            try:
                mi.expand(var, spec.file)
            except RobofmuError:
                raise SweepError(spec.file, "sweep.metrics", m, _no_variable(mi, var, ("output", "parameter"))) from None
    for m in spec.finals:
        inst, var = m.split(".", 1)
        for e in _md_inst(inst, v0.mds[inst]).expand(var, spec.file):
            final_names += [f"{inst}.{nm}" for nm in e.names]
            units[f"{FINAL}{m}"] = _unit_of(e.variable)
    metric_cols += [FINAL + nm for nm in final_names]
    for k in spec.keys:
        if k.kind == "start" and not v0.pseudo(k):
            units[k.name] = _unit_of(_md_inst(k.inst, v0.mds[k.inst]).expand(k.var, spec.file)[0].variable)
    columns = ["id", "point", *[k.name for k in spec.keys], "status", "message", "t_last", "wall_s", *metric_cols]
    clash = [k.name for k in spec.keys if k.name in metric_cols or k.name in ("id", "point", "status", "message", "t_last", "wall_s")]
    if clash:
        k = next(k for k in spec.keys if k.name == clash[0])
        raise SweepError(spec.file, k.where, k.name, "the same name as a column of the table")
    # what each worker needs, once per variant
    for v in vs:
        finals = [(m.split(".", 1)[0], m.split(".", 1)[1]) for m in spec.finals]
        record = []
        for c, info in v.loops.items():
            record += [f"{c}.{x}" for x in LOOP_RECORD["controller"]] + [f"{info['plant']}.{x}" for x in LOOP_RECORD["plant"]]
        record += list(spec.finals)
        record = list(dict.fromkeys(record))
        sc = v.sc
        v.spec = {
            "where": f"{os.path.basename(spec.file)} ({os.path.basename(spec.base)})",
            "instances": [(n, by_path[v.fmus[n]], _canon_start(i.start)) for n, i in sc.instances.items()],
            "connections": [list(c) for c in sc.connections],
            "experiment": {"t0": sc.start_time, "t1": sc.stop_time, "h": sc.step, "ordering": sc.ordering,
                           "record_every": sc.record_every, "bound": sc.bound},
            "record": record, "loops": v.loops, "finals": finals, "final_names": final_names,
        }
        # what is simulated (not where the sweep file lives: renaming it must not redo runs)
        v.digest = hashlib.sha256(_canon({k: x for k, x in v.spec.items() if k != "where"}).encode()).hexdigest()
    tasks = []
    ids: dict[str, int] = {}
    for v in vs:
        for i in v.points:
            starts = _point_starts(spec, v, spec.points[i])
            rid = hashlib.sha256((v.digest + _canon(starts)).encode()).hexdigest()[:16]
            if rid in ids:
                raise SweepError(spec.file, "points", {k: spec.points[i][k] for k in spec.points[i]},
                                 f"points {ids[rid]} and {i} give the same run (the same FMUs and start values)")
            ids[rid] = i
            tasks.append({"id": rid, "point": i, "variant": v.index, "starts": starts})
    tasks.sort(key=lambda t: t["point"])
    return Plan(spec, vs, tasks, shas, columns, metric_cols, units, loops, joints)


def _canon_start(start: dict) -> dict:
    return {k: json.loads(_canon(v)) for k, v in sorted(start.items())}


def _check_keys(spec: SweepSpec, vs: list):
    """Every start key and value of every point against the FMU of its variant."""
    file = spec.file
    claimed: dict = {}
    for k in spec.keys:
        if k.kind != "start":
            continue
        for v in vs:
            inst = v.sc.instances[k.inst]
            mi = _md_inst(k.inst, v.mds[k.inst])
            ctx = ""
            if v.assign and len(vs) > 1:
                ctx = " (with " + ", ".join(f"{n} = {json.dumps(x)}" for n, x in v.assign.items()) + ")"
            if v.pseudo(k):
                if not (inst.kind == "builtin" and inst.model == "plant" and "m" in _stems(mi) and "I" in _stems(mi)):
                    raise SweepError(file, k.where, k.name, f"{k.inst} has no parameter mass_scale{ctx}; mass_scale "
                                     "scales m and I of a built-in planar plant, or sets a URDF plant's own parameter")
                for i in v.points:
                    x = spec.points[i][k.name]
                    if not (_is_num(x) and x > 0):
                        raise SweepError(file, k.where, x, "mass_scale must be a number > 0" +
                                         (f" (the draw of point {i})" if k.section == "random" else ""))
                continue
            try:
                es = mi.expand(k.var, file)
            except RobofmuError:
                raise SweepError(file, k.where, k.name, _no_variable(mi, k.var, ("parameter", "input")) + ctx) from None
            bad = [e for e in es if e.causality not in ("parameter", "input")]
            if bad:
                raise SweepError(file, k.where, k.name, f"{k.inst}.{bad[0].name} has causality {bad[0].causality}; only "
                                 "parameters and inputs take start values")
            for a, b in v.sc.connections:
                di, dv = b.split(".", 1)
                if di == k.inst and (dv == k.var or dv.split("[")[0] == k.var.split("[")[0]):
                    raise SweepError(file, k.where, k.name, f"{b} is connected (from {a}); its start value is overwritten")
            names = {(k.inst, nm) for e in es for nm in e.names}
            for other, onames in claimed.items():
                if other != k.name and names & onames:
                    raise SweepError(file, k.where, k.name, f"sets the same variable as {other}")
            claimed[k.name] = names
            total = sum(e.count for e in es)
            kinds = {e.kind for e in es}
            lo = [_floats(getattr(e.variable, "min", None)) for e in es]
            hi = [_floats(getattr(e.variable, "max", None)) for e in es]
            seen = set()
            for i in v.points:
                x = spec.points[i][k.name]
                c = _canon(x)
                if c in seen:
                    continue
                seen.add(c)
                _check_start(file, k, x, es, total, kinds, lo, hi, i)


def _no_variable(mi, var, causalities) -> str:
    """"proposed has no parameter or input 'Kss' (did you mean Ks?); its parameters: ...; inputs: ..." """
    import difflib

    groups = {}
    for n in mi.order:
        c = mi.vars[n].causality
        if c in causalities:
            groups.setdefault(c, []).append(n.split("[", 1)[0])
    have = {c: list(dict.fromkeys(v)) for c, v in groups.items()}
    names = [n for v in have.values() for n in v]
    close = difflib.get_close_matches(var.split("[", 1)[0], names, n=1)
    what = " or ".join(causalities)
    lists = "; ".join(f"its {c}s: {', '.join(v)}" for c, v in have.items()) or f"it has no {what}"
    return f"{mi.name} has no {what} {var!r}" + (f" (did you mean {close[0]}?)" if close else "") + f"; {lists}"


def _stems(mi) -> set:
    return {n.split("[", 1)[0] for n in mi.order}


def _check_start(file, k, x, es, total, kinds, lo, hi, i):
    vals = x if isinstance(x, list) else [x]
    draw = f" (the draw of point {i})" if k.section == "random" else ""
    if len(vals) not in (1, total):
        raise SweepError(file, k.where, x, f"{k.inst}.{k.var} has {total} elements: give {total} values or one for all")
    arr = np.asarray([float(e) for e in vals]) * np.ones(total)
    if kinds != {"real"} and np.any(arr != np.round(arr)):
        raise SweepError(file, k.where, x, f"{k.inst}.{es[0].name} is {es[0].variable.type}: whole numbers only")
    if "real" in kinds and any(isinstance(e, bool) for e in vals):
        raise SweepError(file, k.where, x, f"{k.inst}.{es[0].name} is a number, not true/false")
    j = 0
    for e, l, h in zip(es, lo, hi):
        for m in range(e.count):
            if l and arr[j] < l[min(m, len(l) - 1)]:
                raise SweepError(file, k.where, x, f"below the minimum {l[min(m, len(l) - 1)]:g} of {k.inst}.{e.names[m]}{draw}")
            if h and arr[j] > h[min(m, len(h) - 1)]:
                raise SweepError(file, k.where, x, f"above the maximum {h[min(m, len(h) - 1)]:g} of {k.inst}.{e.names[m]}{draw}")
            j += 1


def _point_starts(spec: SweepSpec, v: Variant, pt: dict) -> dict:
    """{instance: {variable: value}} a point sets on top of the scenario's start values; mass_scale
    turned into m and I (after any m or I the point sets)."""
    out: dict = {}
    scales = []
    for k in spec.keys:
        if k.kind != "start":
            continue
        if v.pseudo(k):
            scales.append(k)
        else:
            out.setdefault(k.inst, {})[k.var] = pt[k.name]
    for k in scales:
        s = float(pt[k.name])
        if k.inst not in v.defaults:  # the FMU's own m and I
            mi = _md_inst(k.inst, v.mds[k.inst])
            v.defaults[k.inst] = {p: _elem_starts(mi.expand(p, spec.file)) for p in ("m", "I")}
        mine = out.setdefault(k.inst, {})
        for p in ("m", "I"):
            d = v.defaults[k.inst][p]
            base = mine.get(p, v.sc.instances[k.inst].start.get(p))
            base = d if base is None else base
            mine[p] = (np.asarray(base, dtype=float) * np.ones(len(d)) * s).tolist()
    return {i: {n: json.loads(_canon(x)) for n, x in sorted(d.items())} for i, d in sorted(out.items())}


# ---------------------------------------------------------------------------------------------
# one run, on a worker


_LOCAL_FMUS: dict[str, str] = {}  # per worker process: sha256 -> extracted FMU directory


def _scratch() -> str:
    try:
        from distributed import get_worker

        return get_worker().local_directory
    except (ImportError, ValueError):
        import tempfile

        d = os.path.join(tempfile.gettempdir(), f"robofmu-sweep-{os.getuid()}")
        os.makedirs(d, exist_ok=True)
        return d


def _local_fmu(sha: str, src) -> str:
    """An extracted directory of the FMU with this sha256 on this machine (made once per process).
    src: the FMU's bytes (remote workers) or the client's path (a local cluster)."""
    d = _LOCAL_FMUS.get(sha)
    if d and os.path.isdir(d):
        return d
    import shutil
    import tempfile
    import zipfile

    from fmpy import extract

    root = _scratch()
    target = os.path.join(root, f"robofmu-fmu-{sha[:24]}")
    if not os.path.isdir(target):
        tmp = tempfile.mkdtemp(dir=root, prefix=".fmu-")
        try:
            if isinstance(src, (bytes, bytearray, memoryview)):
                got = hashlib.sha256(src).hexdigest()
                if got != sha:
                    raise RuntimeError(f"the FMU bytes received have sha256 {got[:12]}..., expected {sha[:12]}...")
                with zipfile.ZipFile(io.BytesIO(bytes(src))) as z:
                    z.extractall(tmp)
            else:
                extract(src, unzipdir=tmp)
            try:
                os.replace(tmp, target)
            except OSError:  # another process got there first
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        for root_, _, files in os.walk(os.path.join(target, "binaries")):
            for f in files:
                os.chmod(os.path.join(root_, f), 0o755)
    _LOCAL_FMUS[sha] = target
    return target


def run_task(task: dict, variant: dict, fmus: dict) -> dict:
    """One co-simulation of the graph with this point's start values; returns its log entry (never raises)."""
    import socket

    from .master import InstanceSpec, Master

    t_start = time.perf_counter()
    out = {"id": task["id"], "point": task["point"], "status": "error", "message": "", "t_last": None,
           "metrics": {}, "host": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        ex = variant["experiment"]
        specs = []
        for name, sha, start in variant["instances"]:
            st = dict(start)
            st.update(task["starts"].get(name, {}))
            specs.append(InstanceSpec(name, _local_fmu(sha, fmus[sha]), st))
        master = Master(specs, [tuple(c) for c in variant["connections"]], ex["h"], ex["t1"], ex["t0"], ex["ordering"],
                        variant["record"], ex["record_every"], ex["bound"], where=variant["where"])
        res = master.run(progress=False)
        out["t_last"] = float(res.time[-1]) if res.time.size else None
        out["status"] = "ok" if res.complete else "diverged"
        out["message"] = "" if res.complete else res.message
        if res.complete:
            out["metrics"] = run_metrics(res, variant)
    except RobofmuError as e:
        out["status"], out["message"] = "error", str(e)
    except Exception as e:  # a run's failure is data, never the sweep's end
        out["status"], out["message"] = "error", f"{type(e).__name__}: {e}"
    out["wall_s"] = time.perf_counter() - t_start
    return out


def run_metrics(res, variant: dict) -> dict:
    """{column: value}: the paper metrics of every loop (robots.reference.summary_metrics over the
    run's own horizon, one value per joint) and the final values asked for."""
    from ..robots.reference import metric_windows, summary_metrics
    from ..robots.report import loop_signals

    ex = variant["experiment"]
    windows = metric_windows(ex["t0"], ex["t1"])
    out = {}
    for c, info in variant["loops"].items():
        sig = loop_signals(res, c, info["plant"], info.get("trajectory"))
        if sig is None:
            continue
        m = summary_metrics(sig, windows=windows)
        for col, key in METRICS.items():
            for j, x in enumerate(m.get(key) or []):
                out[f"{c}.{col}[{j + 1}]"] = None if x is None else float(x)
    k = 0
    for inst, var in variant["finals"]:
        last = res.get(inst, var)[-1]
        for x in np.atleast_1d(last):
            out[FINAL + variant["final_names"][k]] = float(x)
            k += 1
    return out


def dask_setup(worker):  # noqa: D401 - Dask preload hook of the local cluster's workers
    """Local workers ignore Ctrl-C: the client stops them (no worker traceback on the terminal)."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        pass


# ---------------------------------------------------------------------------------------------
# the log (one appended line per finished run) and the table


class RunLog:
    """DIR/sweep-runs.jsonl: one JSON line per finished run, appended with one write() call and never
    rewritten, so a crash loses at most the line being written; a partial last line is cut off when
    the log is opened again.  The latest line of an id wins."""

    def __init__(self, out_dir: str):
        self.path = os.path.join(out_dir, LOG_NAME)
        self.rows: dict[str, dict] = {}
        self.fd = None
        self.skipped = 0
        if os.path.isfile(self.path):
            with open(self.path, "rb") as fh:
                data = fh.read()
            end = data.rfind(b"\n") + 1
            self._cut = end if end < len(data) else None
            for line in data[:end].splitlines():
                try:
                    r = json.loads(line)
                    self.rows[r["id"]] = r
                except (ValueError, KeyError, TypeError):
                    self.skipped += 1

    def open(self):
        if getattr(self, "_cut", None) is not None:
            os.truncate(self.path, self._cut)  # a crash mid-line
            self._cut = None
        self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        return self

    def add(self, row: dict) -> None:
        b = (json.dumps(row, separators=(",", ":"), default=_json_default) + "\n").encode()
        n = os.write(self.fd, b)
        while n < len(b):  # pragma: no cover - a short write (disk full, signal)
            n += os.write(self.fd, b[n:])
        self.rows[row["id"]] = row

    def close(self):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, (int, str)):
        return str(v)
    return json.dumps(v)


def table_rows(plan: Plan, done: dict) -> list[dict]:
    """Every planned run in point order: its recorded row, or status "pending"."""
    rows = []
    keys = [k.name for k in plan.spec.keys]
    for t in plan.tasks:
        r = done.get(t["id"])
        pt = plan.spec.points[t["point"]]
        row = {"id": t["id"], "point": str(t["point"])}
        for k in keys:
            row[k] = _cell(pt[k])
        if r is None:
            row.update({"status": "pending", "message": "", "t_last": "", "wall_s": ""})
        else:
            row.update({"status": r.get("status", "error"), "message": r.get("message", ""),
                        "t_last": _cell(r.get("t_last")), "wall_s": _cell(r.get("wall_s"))})
        m = (r or {}).get("metrics") or {}
        for c in plan.metric_cols:
            row[c] = _cell(m.get(c))
        rows.append(row)
    return rows


def write_table(path: str, rows: list[dict], cols: list) -> None:
    from .results import atomic_write

    def w(fh):
        wr = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        wr.writeheader()
        wr.writerows(rows)

    atomic_write(path, w)


def read_table(path: str) -> list[dict]:
    """DIR/sweep.csv as a list of dicts of strings ([] if absent)."""
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def read_log(out_dir: str) -> dict:
    """{id: row} of the runs recorded in DIR/sweep-runs.jsonl (the latest line of an id)."""
    return RunLog(out_dir).rows


# ---------------------------------------------------------------------------------------------
# running on Dask


def _const(x):
    """A value the scheduler can recompute from its task (unlike scattered data, which dies with the workers)."""
    return x


def _lost_worker(exc) -> bool:
    from distributed import KilledWorker
    from distributed.comm import CommClosedError

    return isinstance(exc, (KilledWorker, CommClosedError, OSError)) or type(exc).__name__ in (
        "CancelledError", "FutureCancelledError")


class _Lock:
    def __init__(self, out_dir):
        import fcntl

        self.fh = open(os.path.join(out_dir, LOCK_NAME), "a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            raise SweepError(out_dir, "--out", out_dir, "another robofmu sweep is writing to this folder") from None

    def release(self):
        self.fh.close()


def run_sweep(path: str, out_dir: str, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, cache_dir: str | None = None, plots: bool = True, stats: dict | None = None,
              connect_timeout: float = 20.0, figures: list | None = None) -> list[dict]:
    """Run (or resume) a sweep; returns the rows of DIR/sweep.csv (dicts of strings).

    Bad input raises SweepError before anything is started.  Ctrl-C writes the table of what finished
    and re-raises KeyboardInterrupt; a lost scheduler prints one line and returns the table, whose
    unfinished runs are "pending" (a rerun resumes them)."""
    from .results import check_out_dir

    stats = stats if stats is not None else {}
    t0 = time.perf_counter()
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise SweepError("--workers", "--workers", workers, "must be a whole number >= 1")
    if scheduler is not None and not re.match(r"^(tcp|tls|inproc|ucx|ws|wss)://[^/\s]+$|^[^/\s:]+:\d+$", scheduler):
        raise SweepError("--scheduler", "--scheduler", scheduler, "must be an address like tcp://HOST:PORT")
    log = (lambda s: print(s, file=sys.stderr)) if progress else None
    spec = load_sweep(path)
    check_out_dir(out_dir)
    lock = _Lock(out_dir)
    try:
        plan = plan_sweep(spec, cache_dir, log)
        stats["plan_s"] = time.perf_counter() - t0
        runlog = RunLog(out_dir).open()
        table = os.path.join(out_dir, TABLE_NAME)
        done = {i: r for i, r in runlog.rows.items() if r.get("status") in DONE}
        todo = [t for t in plan.tasks if t["id"] not in done]
        if progress:
            n_done = len(plan.tasks) - len(todo)
            where = f"scheduler {scheduler}" if scheduler else f"{min(workers or os.cpu_count() or 1, len(todo))} local workers"
            print(f"sweep: {len(plan.tasks)} runs, {n_done} already done, {len(todo)} to run"
                  + (f" on {where}" if todo else ""), file=sys.stderr)
        outcome = None
        try:
            if todo:
                outcome = _execute(plan, todo, runlog, workers, scheduler, progress, stats, connect_timeout)
        finally:
            runlog.close()
            rows = table_rows(plan, runlog.rows)
            write_table(table, rows, plan.columns)
        n_ok = sum(r["status"] in DONE for r in rows)
        if outcome == "scheduler-lost":
            print(f"robofmu sweep: lost the scheduler {scheduler}: {n_ok} of {len(rows)} runs recorded in {table}; "
                  "rerun the same command to resume", file=sys.stderr)
        if plots:
            t1 = time.perf_counter()
            try:
                sweep_plots(rows, plan, out_dir, figures)
            except Exception as e:  # figures are a by-product: never lose the table over them
                print(f"robofmu sweep: figures not drawn: {type(e).__name__}: {e}", file=sys.stderr)
            stats["plots_s"] = time.perf_counter() - t1
        stats["total_s"] = time.perf_counter() - t0
        return rows
    except KeyboardInterrupt:
        p = os.path.join(out_dir, TABLE_NAME)
        n = sum(r["status"] in DONE for r in read_table(p))
        print(f"robofmu sweep: interrupted: {n} finished runs kept in {p}; rerun the same command to resume",
              file=sys.stderr)
        raise
    finally:
        lock.release()


def _quiet_dask():
    """Dask logs connection errors and shutdown noise at ERROR level; a sweep reports its own errors."""
    saved = {}
    for name in ("distributed", "distributed.client", "distributed.worker", "distributed.nanny", "distributed.scheduler",
                 "distributed.core", "distributed.comm", "distributed.batched", "tornado", "asyncio"):
        lg = logging.getLogger(name)
        saved[name] = lg.level
        lg.setLevel(logging.CRITICAL + 1)
    return saved


def _restore_logs(saved):
    for name, lvl in saved.items():
        logging.getLogger(name).setLevel(lvl)


def _execute(plan: Plan, todo: list, runlog: RunLog, workers, scheduler, progress, stats, connect_timeout):
    """Run `todo` on Dask; every finished run goes to the log at once.  Returns None or "scheduler-lost"."""
    import warnings

    from distributed import Client, LocalCluster

    saved = _quiet_dask()
    cluster = client = None
    t0 = time.perf_counter()
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout=f"{connect_timeout}s", set_as_default=False)
            except (OSError, TimeoutError) as e:
                raise SweepError("--scheduler", "--scheduler", scheduler, f"cannot connect: {e}") from None
            ship = True
        else:
            nw = min(workers or os.cpu_count() or 1, len(todo))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cluster = LocalCluster(n_workers=nw, threads_per_worker=1, processes=True, dashboard_address=None,
                                       host="127.0.0.1", silence_logs=logging.CRITICAL, preload=[__name__])
            client = Client(cluster, set_as_default=False)
            ship = False  # same machine: workers read the client's FMU files
        stats["cluster_s"] = time.perf_counter() - t0
        return _loop(plan, todo, runlog, client, ship, progress, stats)
    finally:
        for c in (client, cluster):
            if c is not None:
                try:
                    c.close(timeout=5) if c is client else c.close(timeout=10)
                except BaseException:  # already gone (lost scheduler) or a second Ctrl-C
                    pass
        _restore_logs(saved)


def _loop(plan, todo, runlog, client, ship, progress, stats):
    """Submit, collect, resubmit.  A run whose worker died is resubmitted (MAX_ATTEMPTS in all, on top of
    Dask's own allowed-failures), then recorded as an error; runs cancelled while the scheduler
    connection is down are resubmitted when it is back, or the sweep ends as "scheduler-lost"."""
    from distributed import as_completed

    t0 = time.perf_counter()
    consts: dict = {}
    attempts: dict = {}
    pending: dict = {}  # future key -> task
    owed: list = []  # cancelled while the connection was down

    def const(key, value):
        f = consts.get(key)
        if f is None or f.status in ("cancelled", "error", "lost"):
            f = client.submit(_const, value() if callable(value) else value, key=key, pure=False)
            consts[key] = f
        return f

    def read(path):
        with open(path, "rb") as fh:
            return fh.read()

    def fmu_arg(sha):
        if not ship:
            return plan.fmus[sha]
        return const(f"robofmu-fmu-{sha[:32]}", lambda: read(plan.fmus[sha]))

    def submit(tasks):
        futs = []
        by_v: dict = {}
        for t in tasks:
            by_v.setdefault(t["variant"], []).append(t)
        for vi, ts in by_v.items():
            v = plan.variants[vi]
            g = const(f"robofmu-graph-{v.digest[:32]}", v.spec)
            fm = {sha: fmu_arg(sha) for _, sha, _ in v.spec["instances"]}
            keys = []
            for t in ts:
                attempts[t["id"]] = attempts.get(t["id"], 0) + 1
                keys.append(f"robofmu-run-{t['id']}-{attempts[t['id']]}")
            fs = client.map(run_task, ts, variant=g, fmus=fm, key=keys, pure=False)
            for t, f in zip(ts, fs):
                pending[f.key] = t
            futs += fs
        return futs

    counts: dict = {}
    bar = _bar(len(todo), progress)

    def record(row):
        runlog.add(row)
        counts[row["status"]] = counts.get(row["status"], 0) + 1
        bar(counts)

    ac = as_completed(submit(todo), loop=client.loop, with_results=True, raise_errors=False)
    down_since = None
    last_check, no_worker_since, told = time.monotonic(), None, False
    try:
        while pending or owed:
            batch = ac.next_batch(block=False)
            if not batch:
                now = time.monotonic()
                if client.status != "running":
                    down_since = down_since or now
                    if client.status in ("closed", "closing") or now - down_since > LOST_AFTER_S:
                        return "scheduler-lost"
                elif down_since is not None:
                    down_since = None
                    if owed:  # reconnected: what was cancelled meanwhile runs again
                        ac.update(submit(owed))
                        owed = []
                if now - last_check > 2.0 and down_since is None:
                    last_check = now
                    # the client's own copy, refreshed in the background (scheduler_info() blocks on a lost scheduler)
                    ident = getattr(client, "_scheduler_identity", None)
                    nw = ident.get("n_workers", -1) if isinstance(ident, dict) else -1
                    if nw == 0:
                        no_worker_since = no_worker_since or now
                        if now - no_worker_since > 10 and not told:
                            told = True
                            bar.write("robofmu sweep: no worker is connected; waiting for workers (Ctrl-C stops, "
                                      "finished runs are kept)")
                    else:
                        no_worker_since = None
                time.sleep(0.02)
                continue
            for fut, res in batch:
                t = pending.pop(fut.key, None)
                if t is None:
                    continue
                if fut.status == "finished" and isinstance(res, dict):
                    record(res)
                else:
                    exc = res[1] if isinstance(res, tuple) and len(res) == 3 else res
                    if client.status != "running":
                        owed.append(t)
                        down_since = down_since or time.monotonic()
                    elif _lost_worker(exc) and attempts[t["id"]] < MAX_ATTEMPTS:
                        ac.update(submit([t]))
                    else:
                        how = (f"lost: the worker running it died ({type(exc).__name__}), {attempts[t['id']]} attempts"
                               if _lost_worker(exc) else f"{type(exc).__name__}: {exc}")
                        record({"id": t["id"], "point": t["point"], "status": "error", "message": how, "t_last": None,
                                "metrics": {}, "wall_s": None})
                fut.release()
        stats["run_s"] = time.perf_counter() - t0
        return None
    finally:
        bar(None)  # closed (its last line ended) before any message that follows


class _Bar:
    """tqdm progress on stderr (or nothing): tick(counts), write(line), close() (idempotent)."""

    def __init__(self, total, on):
        self.b = None
        if on:
            from tqdm import tqdm

            self.b = tqdm(total=total, desc="sweep", unit="run", file=sys.stderr, mininterval=0.5)

    def __call__(self, counts):
        if self.b is None:
            return
        if counts is None:
            self.b.close()
            self.b = None
            return
        self.b.set_postfix_str(", ".join(f"{v} {k}" for k, v in sorted(counts.items())), refresh=False)
        self.b.update(1)

    def write(self, line):
        if self.b is not None:
            self.b.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr)


def _bar(total, on) -> _Bar:
    return _Bar(total, on)


# ---------------------------------------------------------------------------------------------
# plots


METRIC_TEXT = {"ss_err": "steady-state error max |z1| over [{ss0:g}, {ss1:g}] s",
               "rms_z1": "RMS of z1 over [{r0:g}, {r1:g}] s",
               "peak_tau": "peak |tau| over [{p0:g}, {p1:g}] s",
               "effort": "control effort integral of tau^2 dt",
               "settling_time": "settling time: |z1| < 1e-4 from then on (missing: never)"}


def _families(plan: Plan) -> list:
    """[(name, label, unit, log, [(series label, column, controller, joint)])]: what the plots show."""
    from ..robots.reference import metric_windows

    sc = plan.variants[0].sc
    w = metric_windows(sc.start_time, sc.stop_time)
    fmt = {"ss0": w["steady_state"][0], "ss1": w["steady_state"][1], "r0": w["rms"][0], "r1": w["rms"][1],
           "p0": w["peak"][0], "p1": w["peak"][1]}
    fams = []
    for m in METRICS:
        series = [(f"{c} joint {j + 1}", f"{c}.{m}[{j + 1}]", c, j) for c in plan.loops for j in range(plan.joints[c])]
        if series:
            unit = plan.units.get(f"{plan.loops[0]}.{m}", "")
            fams.append((m, METRIC_TEXT[m].format(**fmt), unit, m in ("ss_err", "rms_z1"), series))
    for f in plan.spec.finals:
        cols = [c for c in plan.metric_cols if c.startswith(FINAL + f + "[") or c == FINAL + f]
        series = [(c[len(FINAL):], c, f.split(".", 1)[0], j) for j, c in enumerate(cols)]
        fams.append((f, f"{f} at t = {sc.stop_time:g} s", plan.units.get(FINAL + f, ""), False, series))
    return fams


def _num_or_nan(s) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan


def _axis_label(plan, key) -> str:
    u = plan.units.get(key, "")
    k = next(k for k in plan.spec.keys if k.name == key)
    if k.kind == "start" and k.var == "mass_scale" and not u:
        return f"{key} (factor on m and I)"
    return f"{key} [{u}]" if u else key


def sweep_plots(rows: list[dict], plan: Plan, out_dir: str, figures: list | None = None) -> list[str]:
    """sweep_<key>.png: every metric against each varied numeric scalar key (one colour per controller,
    one line style per joint; lines when the key alone sets the run, else points); heatmap_<metric>.png:
    a metric over two grid keys, one panel per controller and joint.  Returns the paths written
    (`figures`, when given, also collects the Figure objects)."""
    from .plots import new_figure, save_figure

    ok = [r for r in rows if r["status"] == "ok"]
    fams = _families(plan)
    paths = []
    if not ok or not fams:
        return paths
    title_base = f"{os.path.basename(plan.spec.file)} on {os.path.basename(plan.spec.base)}"
    colours = {c: f"C{i}" for i, c in enumerate(dict.fromkeys(s[2] for f in fams for s in f[4]))}
    styles = ["-", "--", ":", "-."]
    keys = [k.name for k in plan.spec.keys]
    markers = ["o", "s", "^", "v", "D", "P"]
    pts = plan.spec.points
    for k in keys:
        xs_all = [pts[int(r["point"])][k] for r in ok]
        if not all(_is_num(x) for x in xs_all) or len({float(x) for x in xs_all}) < 2:
            continue  # vectors, booleans, strings: no axis
        others = [o for o in keys if o != k]
        per_x = max(sum(1 for x in xs_all if float(x) == v) for v in {float(x) for x in xs_all})
        fig = new_figure(figsize=(8, 2.2 * len(fams) + 0.9), layout="constrained")
        axs = fig.subplots(len(fams), 1, sharex=True, squeeze=False)[:, 0]
        for ax, (name, label, unit, log, series) in zip(axs, fams):
            allv = []
            for lab, col, ctrl, j in series:
                by_x: dict = {}
                for r in ok:
                    by_x.setdefault(float(pts[int(r["point"])][k]), []).append(_num_or_nan(r.get(col)))
                x = sorted(by_x)
                ys = [[v for v in by_x[xx] if math.isfinite(v)] for xx in x]
                y = np.array([np.median(v) if v else np.nan for v in ys])
                allv += [v for vv in ys for v in vv]
                kw = dict(color=colours[ctrl], ls=styles[j % 4], marker=markers[j % 6], ms=4, lw=1.2, label=lab)
                if per_x > 1:  # other keys vary too: the median, bars from the smallest to the largest
                    lo = np.array([min(v) if v else np.nan for v in ys])
                    hi = np.array([max(v) if v else np.nan for v in ys])
                    ax.errorbar(x, y, yerr=[y - lo, hi - y], capsize=2, elinewidth=0.8, **kw)
                else:
                    ax.plot(x, y, **kw)
            pos = [v for v in allv if v > 0]
            if log and pos and len(pos) == len(allv) and max(pos) / min(pos) > 100:
                ax.set_yscale("log")
            ax.set_ylabel(f"{name} [{unit}]" if unit else name, fontsize=8)
            ax.set_title(label, fontsize=9)
            ax.grid(alpha=0.3)
            if len(series) <= 8:
                ax.legend(fontsize=7, loc="best")
        axs[-1].set_xlabel(_axis_label(plan, k))
        note = (f" Median over the {per_x} runs per value of {k} (bars: smallest to largest; "
                f"{', '.join(others)} {'vary' if len(others) > 1 else 'varies'}).") if per_x > 1 else ""
        fig.suptitle(_wrap(f"Metrics of the ok runs vs {k}: {title_base}.{note}", 8), fontsize=10)
        paths.append(save_figure(fig, os.path.join(out_dir, f"sweep_{_safe(k)}.png")))
        if figures is not None:
            figures.append(fig)
    gk = plan.spec.grid_keys
    if len(gk) == 2:
        paths += _heatmaps(ok, plan, fams, gk, out_dir, title_base, figures)
    return paths


def _wrap(text: str, width_in: float) -> str:
    """A title broken into lines that fit a figure `width_in` inches wide (10 pt text)."""
    import textwrap

    return "\n".join(textwrap.wrap(text, max(30, int(width_in * 12))))


def _safe(k: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", k).replace(".", "_")


def _heatmaps(ok, plan, fams, gk, out_dir, title_base, figures=None) -> list:
    from .plots import new_figure, save_figure

    kx, ky = gk
    grid_vals = {k: [] for k in gk}
    for p in plan.spec.points:
        for k in gk:
            if _canon(p[k]) not in [_canon(v) for v in grid_vals[k]]:
                grid_vals[k].append(p[k])
    xs, ys = grid_vals[kx], grid_vals[ky]
    cx, cy = [_canon(v) for v in xs], [_canon(v) for v in ys]
    if all(_is_num(v) for v in xs):
        order = np.argsort([float(v) for v in xs])
        xs, cx = [xs[i] for i in order], [cx[i] for i in order]
    if all(_is_num(v) for v in ys):
        order = np.argsort([float(v) for v in ys])
        ys, cy = [ys[i] for i in order], [cy[i] for i in order]
    pts = plan.spec.points
    paths = []
    for name, label, unit, log, series in fams:
        ncol = len({s[2] for s in series})
        ctrls = list(dict.fromkeys(s[2] for s in series))
        nrow = max(1 + s[3] for s in series)
        fig = new_figure(figsize=(4.4 * ncol + 0.4, 3.3 * nrow + 0.9))  # no constrained layout: 2x faster
        axs = fig.subplots(nrow, ncol, squeeze=False)
        fig.subplots_adjust(left=0.1 / ncol + 0.03, right=0.97, bottom=0.6 / (3.3 * nrow + 0.9), top=1 - 1.0 / (3.3 * nrow + 0.9),
                            wspace=0.4, hspace=0.5)
        per_cell = 1
        for lab, col, ctrl, j in series:
            cells: dict = {}
            for r in ok:
                p = pts[int(r["point"])]
                cells.setdefault((cy.index(_canon(p[ky])), cx.index(_canon(p[kx]))), []).append(_num_or_nan(r.get(col)))
            Z = np.full((len(ys), len(xs)), np.nan)
            for (i, jx), vals in cells.items():
                per_cell = max(per_cell, len(vals))
                fin = [v for v in vals if math.isfinite(v)]
                if fin:
                    Z[i, jx] = float(np.median(fin))
            use_log = log and np.all(Z[np.isfinite(Z)] > 0) and np.isfinite(Z).any()
            show = np.log10(Z) if use_log else Z
            ax = axs[j, ctrls.index(ctrl)]
            fin = show[np.isfinite(show)]
            flat = fin.size == 0 or float(np.max(fin)) == float(np.min(fin))
            c0 = float(fin[0]) if fin.size else 0.0
            im = ax.imshow(np.ma.masked_invalid(show), origin="lower", aspect="auto", cmap="viridis",
                           **({"vmin": c0 - 1.0, "vmax": c0 + 1.0} if flat else {}))  # constant: mid colour
            im.robofmu_values = Z
            ax.set_xticks(range(len(xs)), [_tick(v) for v in xs], fontsize=8)
            ax.set_yticks(range(len(ys)), [_tick(v) for v in ys], fontsize=8)
            ax.set_xlabel(_axis_label(plan, kx), fontsize=8)
            ax.set_ylabel(_axis_label(plan, ky), fontsize=8)
            ax.set_title(lab, fontsize=9)
            if len(xs) * len(ys) <= 64:  # small grids: the values in the cells (no colour bar)
                for i in range(len(ys)):
                    for jx in range(len(xs)):
                        z = show[i, jx]
                        dark = flat or (math.isfinite(z) and z < np.nanmin(show) + 0.5 * (np.nanmax(show) - np.nanmin(show)))
                        ax.text(jx, i, "-" if not math.isfinite(Z[i, jx]) else f"{Z[i, jx]:.3g}", ha="center",
                                va="center", fontsize=7, color="w" if dark else "k")
            else:
                cb = fig.colorbar(im, ax=ax)
                cb.set_label((f"log10 {name}" if use_log else name) + (f" [{unit}]" if unit else ""), fontsize=8)
        med = f"; median of {per_cell} runs per cell" if per_cell > 1 else ""
        scale = f"colour: log10 {name}" if log else f"colour: {name}"
        title = _wrap(f"{label}{f' [{unit}]' if unit else ''} over {kx} x {ky}: {title_base}{med} ({scale}; "
                      "'-': no ok run)", 4.4 * ncol + 0.4)
        fig.suptitle(title, fontsize=10)
        fig.subplots_adjust(top=1 - (0.45 + 0.19 * (title.count("\n") + 1)) / (3.3 * nrow + 0.9))
        paths.append(save_figure(fig, os.path.join(out_dir, f"heatmap_{_safe(name)}.png")))
        if figures is not None:
            figures.append(fig)
    return paths


def _tick(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if _is_num(v):
        return f"{v:g}"
    return json.dumps(v) if not isinstance(v, str) else v
