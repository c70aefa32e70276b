"""robofmu.robots.stability: the communication step of a robot build, from the general analysis of its loops.

A build table (robots/config.py) makes five FMUs: plant, the proposed and the comparison controller,
trajectory and disturbance.  Each controller's paper loop, trajectory -> controller <-> plant <-
disturbance, is a graph of those FMUs, analysed by robofmu.cosim.analysis exactly as any scenario
graph is: every FMU's communication-step map linearized through its own binary (robofmu FMUs: finite
differences through the editable serialized FMU state), the master's Jacobi exchange replayed on it,
the largest stable step bracketed and bisected to 1 %, at the start state and with the plant started on
the desired trajectory (robots/provider.py operating_points: where the comparison controller's
boundary layer makes it stiffest).  Jacobi is what a plain importer does (held inputs, one step of
delay), and the strictest of the orderings.

`build_report(build, fmus)` turns the smaller of the two Jacobi limits into the build's suggested
step: SAFETY times the limit, rounded down to 1, 2 or 5 x 10^k (docs/model.md, "Communication step of
a build": at that fraction of the limit the paper loops keep max |z1| over the steady-state window
within 2x of the monolithic CVODES reference).  The FMUs are built first with a provisional
DefaultExperiment; the suggested step is then written into each (fmu.build.set_default_experiment:
the binaries and GUIDs stay).  Reports are cached on disk per build table (beside the FMU cache,
`stability/`), so a build table is analysed once.
"""
from __future__ import annotations

import os
import time

from ..codegen.errors import ModelError
from ..cosim.analysis import nice_floor

SAFETY = 0.6  # DefaultExperiment step = SAFETY x the Jacobi limit (measured: docs/model.md)
LOOP_KINDS = ("proposed", "comparison")
PROVISIONAL_STEP = 1e-3  # the DefaultExperiment an FMU is built with before its build's loops are analysed
FORMAT = 2  # of the cached reports (2: from the general analysis of the FMUs)


def suggested_step(jacobi_limit: float) -> float:
    """SAFETY x the Jacobi limit, rounded down to 1, 2 or 5 x 10^k."""
    return nice_floor(SAFETY * jacobi_limit)


def urdf_digest(build: dict) -> str | None:
    """sha256 of the URDF file a build table's [robot] names (None: no URDF arm): what an FMU cache key needs,
    since the same name can hold other dynamics tomorrow."""
    rb = build.get("robot") if isinstance(build, dict) else None
    if not isinstance(rb, dict) or not isinstance(rb.get("urdf"), str):
        return None
    import hashlib

    from .config import resolve_urdf

    try:
        with open(resolve_urdf(rb["urdf"], "robot"), "rb") as fh:
            return hashlib.sha256(fh.read()).hexdigest()
    except (ModelError, OSError):
        return None


# ---------------------------------------------------------------------------------------------
# the cache of build reports


def _cache_path(build: dict, fmi: int) -> str:
    import hashlib
    import json

    from ..cosim.fmucache import default_cache_dir, general_source_hash
    from .provider import sources_digest

    what = {"build": build, "urdf": urdf_digest(build), "fmi": fmi, "format": FORMAT, "safety": SAFETY}
    key = hashlib.sha256((json.dumps(what, sort_keys=True, default=float) + general_source_hash()
                          + sources_digest()).encode()).hexdigest()[:20]
    return os.path.join(os.path.dirname(default_cache_dir()), "stability", key + ".json")


def cached_report(build: dict, fmi: int = 2) -> dict | None:
    """The build table's report if an earlier build analysed it, else None."""
    import json

    try:
        with open(_cache_path(build, fmi), encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def _store(build: dict, fmi: int, report: dict) -> None:
    import json

    from ..cosim.results import atomic_write

    path = _cache_path(build, fmi)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        atomic_write(path, lambda fh: json.dump(report, fh, default=float))
    except OSError:  # a read-only cache: analysed again next time
        pass


# ---------------------------------------------------------------------------------------------
# one loop of a build, analysed through its FMUs


def loop_graph(build: dict, kind: str, fmus: dict, t0: float = 0.0, step: float = PROVISIONAL_STEP):
    """(Scenario, {instance: FMU}) of the paper loop of controller `kind`: trajectory -> controller <-> plant <-
    disturbance, instances named by role, the FMUs of the build ({kind: path})."""
    from ..cosim.graph import Instance, Scenario
    from .reference import loop_connections

    roles = {"trajectory": "trajectory", "disturbance": "disturbance", "plant": "plant", "controller": kind}
    instances = {r: Instance(r, "builtin", model=k, build=build) for r, k in roles.items()}
    sc = Scenario(path=f"the {kind} loop of the build", description="", start_time=t0, stop_time=t0 + 1.0,
                  step=step, ordering="jacobi", output_interval=step, bound=1e6, instances=instances,
                  connections=[tuple(c) for c in loop_connections(kind)], record=None, report="none",
                  reference=False, build=build)
    return sc, {r: fmus[k] for r, k in roles.items()}


def loop_limits(build: dict, kind: str, fmus: dict, t0: float = 0.0, step: float = PROVISIONAL_STEP) -> dict:
    """The Jacobi analysis of one loop (cosim.analysis.analyze at the start and on the desired trajectory):
    {"limits_s": {"jacobi": limit}, "points": {point: limit}, "rho_at_step", "seconds"}."""
    from ..cosim.analysis import analyze

    tic = time.perf_counter()
    sc, paths = loop_graph(build, kind, fmus, t0, step)
    rep = analyze(sc, paths, orderings=["jacobi"], modes=1)
    j = rep["orderings"]["jacobi"]
    if j["limit_s"] is None or j["limit_s"] <= 0.0:
        raise ModelError("stability", kind, "the loop is unstable even at tiny communication steps, or has no "
                         "limit below 10 s (check the gains)")
    return {"limits_s": {"jacobi": j["limit_s"]}, "points": {e["point"]: e["limit_s"] for e in j["per_loop"]},
            "rho_at_step": j["rho_at_step"], "modes": j["modes"], "evaluations": rep["evaluations"],
            "seconds": time.perf_counter() - tic}


def _loop_job(build, kind, fmus, t0):
    """loop_limits in a worker: errors come back as text (robofmu errors do not unpickle)."""
    try:
        return "ok", loop_limits(build, kind, fmus, t0)
    except ModelError as e:
        return "error", (e.field, e.value, e.reason)
    except Exception as e:  # noqa: BLE001
        return "error", ("stability", kind, f"{type(e).__name__}: {e}")


def build_report(build: dict, fmus: dict, executor=None, where: str = "build", fmi: int = 2) -> dict:
    """The step analysis of a build table from its FMUs ({kind: path}; at least both controllers, plant and
    the two sources): {"kinds": {kind: loop_limits}, "jacobi_limit_s", "suggested_step_s", "default_experiment",
    "warnings", "seconds"}.  The loops run on `executor` (a concurrent.futures pool) when given.  Cached on disk
    per build table (cached_report)."""
    from .config import config_from_dict

    tic = time.perf_counter()
    cfg = config_from_dict(build, where=where)
    e = cfg.default_experiment()
    jobs = {k: (executor.submit(_loop_job, build, k, fmus, e["start_time"]) if executor is not None else None)
            for k in LOOP_KINDS}
    kinds = {}
    for k, fut in jobs.items():
        status, val = fut.result() if fut is not None else _loop_job(build, k, fmus, e["start_time"])
        if status != "ok":
            raise ModelError(f"{where}: {val[0]}", val[1], val[2])
        kinds[k] = val
    limit = min(r["limits_s"]["jacobi"] for r in kinds.values())
    h = suggested_step(limit)
    step = e["step"] if e["step"] is not None else h
    data = {"kinds": kinds, "jacobi_limit_s": limit, "suggested_step_s": h, "safety": SAFETY,
            "default_experiment": {"start_time": e["start_time"], "stop_time": e["stop_time"],
                                   "tolerance": e["tolerance"], "step_size": step},
            "warnings": [], "seconds": time.perf_counter() - tic}
    if step > limit:
        data["warnings"].append(
            f"{where}: experiment.step = {step:g} s exceeds the Jacobi stability limit {limit:.3g} s of the loop "
            f"(linearized at the start state and on the desired trajectory); suggested step {h:g} s")
    _store(build, fmi, data)
    return data


def provisional_experiment(build: dict, fmi: int = 2, where: str = "build") -> tuple:
    """(the DefaultExperiment to build the FMUs with, whether it is final): final when [experiment] step is
    given or an earlier build analysed this table; else the provisional step, replaced after the analysis."""
    from .config import config_from_dict

    e = config_from_dict(build, where=where).default_experiment()
    de = {"start_time": e["start_time"], "stop_time": e["stop_time"], "tolerance": e["tolerance"]}
    if e["step"] is not None:
        return {**de, "step_size": e["step"]}, True
    rep = cached_report(build, fmi)
    if rep is not None:
        return dict(rep["default_experiment"]), True
    return {**de, "step_size": PROVISIONAL_STEP}, False
