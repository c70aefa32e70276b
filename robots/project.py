"""robofmu.robots.project: the FMUs of one arm (plant, proposed and comparison controller, trajectory and
disturbance sources) in one call: the paper's 2-link arm, any planar table, or a URDF arm.

    build_all(out_dir, config_path=None, robot=None)  -> {"plant": BuildResult, "controller_proposed": ..., ...}
        writes out_dir/plant.fmu, controller_proposed.fmu, controller_comparison.fmu, trajectory.fmu,
        disturbance.fmu and out_dir/build.json (guid, sizes, timings per FMU, the build configuration, the
        step analysis and the DefaultExperiment written into every FMU).
        robot = {"urdf": "ARM.urdf", "joints": [...], "tip": "LINK"}: the [robot] table (robots/config.py),
        over the configuration's (the CLI's --urdf/--joints/--tip).

The DefaultExperiment (startTime, stopTime, tolerance, stepSize) is the same in every FMU of a build, but
the plant's tolerance is its integrator's rtol ([plant] rtol, by default [experiment] tolerance: an importer
that passes the DefaultExperiment's tolerance sets that parameter, docs/fmu.md), and the step is robots.stability.suggested_step of the Jacobi stability limit of the loops
trajectory -> controller <-> plant <- disturbance of both controllers (smallest of the two),
unless [experiment] step or step_size is given; a step above the limit is built but warned about
(stderr and build.json "warnings").
    verify_all(out_dir, config_path=None) -> [VerifyReport, ...]
        rebuilds the Blocks from the configuration recorded in build.json (or from config_path) and runs
        verify_fmu on each FMU.

The configuration (the paper preset when config_path is None, else a TOML file in the robots/config.py
format) is parsed and every value checked *before* anything is written, so a bad value raises
ModelError naming `section.key` and no C is generated.

The builds run in worker processes (fork; each builds its Block from the configuration and
calls build_fmu), `jobs` of them at a time, each compiling with one gcc job.  CasADi's Python
bindings release the GIL, so CasADi is never called from two threads of one process.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

from ..codegen.errors import ModelError, RobofmuError
from ..codegen.pool import quiet_worker
from ..fmu.build import CC, CFLAGS, BuildResult, FmuBuildError, build_fmu
from ..fmu.verify import VerifyError, VerifyReport, format_report, verify_fmu
from .config import BuildConfig, config_from_dict, load_config

BUILD_JSON = "build.json"
FORMAT = "robofmu-build/1"

# FMU file stem (= modelIdentifier) -> how its Block is made from a BuildConfig
FMUS: dict[str, str] = {
    "plant": "plant",
    "controller_proposed": "proposed",
    "controller_comparison": "comparison",
    "trajectory": "trajectory",
    "disturbance": "disturbance",
}
# every built-in model's stem: the build's five (FMUS) and the model-based tau_0 of eq. 13, which a scenario
# may use (an ideal baseline, docs/claims.md) but `robofmu build` does not write
STEMS: dict[str, str] = {**FMUS, "controller_model_based": "model-based"}


# Appended to build.CFLAGS (-O2 ...) for the paper FMUs: -O3 (loop vectorization of the 256-node RBF
# loops and the 512-element weight updates) makes a controller doStep ~1.6x faster for +0.2 s of gcc
# and stays bit-identical to CasADi (ISO C mode: no FMA contraction, no reassociation); see docs/fmu.md.
PAPER_CFLAGS = ["-O3"]


class ProjectError(RobofmuError):
    """build.json is missing or does not describe the FMUs in the directory."""


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------

def read_config(config_path: str | None, robot: dict | None = None) -> tuple[dict, BuildConfig]:
    """(raw TOML table, checked BuildConfig); None gives the paper preset ({}).  robot: a [robot] table
    laid over the file's.  A relative [robot] urdf is resolved against the config file's folder (or the
    working directory) and recorded absolute, so that build.json rebuilds the same arm."""
    raw = {}
    where = "config"
    if config_path is not None:
        load_config(config_path)  # raises ModelError for a missing file, bad TOML or any bad value
        from .config import tomllib

        with open(config_path, "rb") as fh:
            raw = tomllib.load(fh)
        where = str(config_path)
        _json_check(raw, where)
    base_dir = os.path.dirname(os.path.abspath(config_path)) if config_path is not None else None
    if robot is not None:
        if not isinstance(robot, dict):
            raise ModelError("robot", robot, "a table {urdf = ..., joints = [...], tip = ...}")
        raw = dict(raw)
        raw["robot"] = {**raw.get("robot", {}), **{k: v for k, v in robot.items() if v is not None}}
        if robot.get("urdf") is not None:
            base_dir = None  # a command-line path is relative to the working directory
            _check_urdf_arg(robot["urdf"])
        where = f"{where} + --urdf" if config_path is not None else "--urdf"
    cfg = config_from_dict(raw, where=where, base_dir=base_dir)
    if "robot" in raw:
        raw = {**raw, "robot": {**raw["robot"], "urdf": cfg.arm.path}}
    return raw, cfg


def _check_urdf_arg(value) -> None:
    """--urdf DIR: say that it is a folder and what to give instead (the .urdf files in it, the examples)."""
    if not isinstance(value, str) or not os.path.isdir(value):
        return
    from .config import URDF_DIR

    inside = sorted(f for f in os.listdir(value) if f.lower().endswith(".urdf"))
    examples = sorted(p.stem for p in URDF_DIR.glob("*.urdf"))
    hint = (f"give one of its .urdf files ({', '.join(os.path.join(value, f) for f in inside[:5])}"
            f"{', ...' if len(inside) > 5 else ''})" if inside else "it holds no .urdf file; give the path of a .urdf file")
    raise ModelError("--urdf", value, f"is a folder ({os.path.abspath(value)}), not a URDF file: {hint}, or the name of "
                                      f"a shipped example ({', '.join(examples)})")


def _json_check(raw, where: str) -> None:
    try:
        json.dumps(raw)
    except TypeError as e:  # TOML dates/times: not a model value anywhere
        raise ModelError(where, "TOML value", f"cannot be recorded in {BUILD_JSON}: {e}") from None


def make_block(cfg: BuildConfig, stem: str):
    return cfg.make_block(STEMS[stem], stem)


def blocks_from_config(raw: dict, where: str = "config") -> dict:
    cfg = config_from_dict(raw, where=where)
    return {stem: make_block(cfg, stem) for stem in FMUS}


# --------------------------------------------------------------------------------------------
# build
# --------------------------------------------------------------------------------------------

def _build_worker(raw: dict, stem: str, fmu_path: str, experiment: dict, cc_jobs: int, extra_cflags, fmi_version=2):
    """_build_one in a worker process: robofmu errors come back as data (their constructors do not
    unpickle), and are raised again in the parent by _unwrap."""
    try:
        return "ok", _build_one(raw, stem, fmu_path, experiment, cc_jobs, extra_cflags, fmi_version)
    except FmuBuildError as e:
        return "FmuBuildError", (str(e).split("\n--- compiler output ---")[0], e.stderr, e.command)
    except RobofmuError as e:
        return "RobofmuError", (f"{type(e).__name__}: {e}",)


def _unwrap(stem: str, out):
    kind, val = out
    if kind == "ok":
        return val
    if kind == "FmuBuildError":
        raise FmuBuildError(f"{stem}: {val[0]}", val[1], val[2])
    raise ProjectError(f"building {stem}: {val[0]}")


def _build_one(raw: dict, stem: str, fmu_path: str, experiment: dict, cc_jobs: int, extra_cflags, fmi_version=2):
    t0 = time.perf_counter()
    cfg = config_from_dict(raw)
    block = make_block(cfg, stem)
    t1 = time.perf_counter()
    kw = {"fmi_version": fmi_version} if fmi_version != 2 else {}
    if block.options.get("rtol_parameter"):  # the plant: its DefaultExperiment tolerance is its rtol (build_fmu)
        experiment = {k: v for k, v in experiment.items() if k != "tolerance"}
    res = build_fmu(block, fmu_path, model_identifier=stem, jobs=cc_jobs, extra_cflags=extra_cflags, **experiment, **kw)
    res.timings["block_seconds"] = t1 - t0
    res.timings["wall_seconds"] = time.perf_counter() - t0
    res.timings["kind"] = block.options.get("kind")
    res.timings["sizes"] = {"nx": block.nx, "nu": block.nu, "np": block.np, "ny": block.ny}
    return res


def _gcc_version() -> str:
    try:
        return subprocess.run([CC, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    except Exception:  # pragma: no cover
        return "unknown"


def _robofmu_version() -> str:
    try:
        from importlib.metadata import version

        return version("robofmu")
    except Exception:  # pragma: no cover
        return "unknown"


def _write_json_atomic(path: str, data: dict) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".build_", suffix=".json.part", dir=d)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, sort_keys=False)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


KINDS_OF = {kind: stem for stem, kind in STEMS.items()}  # built-in kind -> file stem


def build_set(raw: dict, targets: dict, fmi_version: int = 2, extra_cflags=None, executor=None,
              step_size: float | None = None, where: str = "build", extra: dict | None = None, log=None,
              analyse: bool = False, existing: dict | None = None) -> tuple:
    """Build the FMUs of one build table, {kind: path} (kinds of FMUS), with the build's DefaultExperiment:
    ({kind: BuildResult}, report or None).

    The step is step_size, else the table's [experiment] step, else the suggested step of its loops
    (robots/stability.py build_report, cached per table): when no earlier build analysed the table, every FMU
    is built with a provisional step, the loops are analysed through them (`extra`: {kind: path} of FMUs
    to build for the analysis besides the targets, `existing`: FMUs of the table built before, used as they
    are; the loops need both controllers, the plant and the sources) and the step is written into each
    built FMU (fmu.build.set_default_experiment).  analyse: report the loops'
    limits even when the step is known (robofmu build's build.json).  executor: a process pool
    (fork) for the builds and the two loop analyses, else everything runs here.  Raises ModelError,
    FmuBuildError or ProjectError."""
    from ..fmu.build import set_default_experiment
    from .stability import LOOP_KINDS, build_report, provisional_experiment

    experiment, final = provisional_experiment(raw, fmi_version, where)
    if step_size is not None:
        experiment, final = {**experiment, "step_size": float(step_size)}, final
    extra, existing = dict(extra or {}), dict(existing or {})
    todo = {**targets, **{k: p for k, p in extra.items() if k not in targets}}
    have = {**existing, **todo}
    if not final or analyse:
        missing = [k for k in ("plant", "trajectory", "disturbance") + LOOP_KINDS if k not in have]
        if missing:
            raise ProjectError(f"{where}: the step analysis needs the FMUs of {missing} too")
    cflags = PAPER_CFLAGS + list(extra_cflags or [])
    order = sorted(todo, key=lambda k: (k not in LOOP_KINDS, k != "plant"))  # the controllers' C is the largest
    for k in order:
        if log:
            log(f"building {KINDS_OF[k]}.fmu -> {todo[k]}")
    results = {}
    if executor is None:
        for k in order:
            results[k] = _build_one(raw, KINDS_OF[k], todo[k], experiment, 2, cflags, fmi_version)
    else:
        futs = {k: executor.submit(_build_worker, raw, KINDS_OF[k], todo[k], experiment, 1, cflags, fmi_version)
                for k in order}
        for k, fut in futs.items():
            results[k] = _unwrap(KINDS_OF[k], fut.result())
    report = None
    if not final or analyse or step_size is not None:
        from .stability import cached_report

        report = cached_report(raw, fmi_version)
        if report is None:
            if log:
                log("analysing the loops trajectory -> controller <-> plant <- disturbance (Jacobi)")
            report = build_report(raw, have, executor, where, fmi_version)
        de = dict(report["default_experiment"])
        if step_size is not None:
            de["step_size"] = float(step_size)
            if step_size > report["jacobi_limit_s"]:
                report["warnings"] = [f"step = {step_size:g} s exceeds the Jacobi stability limit "
                                      f"{report['jacobi_limit_s']:.3g} s of the loops (linearized at the start state "
                                      f"and on the desired trajectory); suggested step {report['suggested_step_s']:g} s"]
            else:
                report["warnings"] = []
        if de != experiment:
            for k in todo:  # the tolerance as built (a plant's is its rtol, _build_one)
                set_default_experiment(todo[k], **{**de, "tolerance": None})
                results[k].spec.step_size = de["step_size"]
        experiment = de
    for r in results.values():
        r.timings["default_experiment"] = experiment
    return {k: results[k] for k in targets}, report


def build_all(out_dir: str, config_path: str | None = None, step_size: float | None = None, jobs: int = 2,
              extra_cflags: list[str] | None = None, fmi_version: int = 2, robot: dict | None = None,
              warn=None, log=None, platforms=None) -> dict[str, BuildResult]:
    """Build plant.fmu, controller_proposed.fmu, controller_comparison.fmu, the two sources and build.json in out_dir.

    config_path: TOML build configuration (robots/config.py format); None = the paper preset.
    robot: a [robot] table (urdf, joints, tip, ...) laid over the configuration's: the arm of a URDF file.
    step_size: the DefaultExperiment step; None = [experiment] step, else the suggested step of the
    loops' Jacobi stability limit (robots/stability.py, from the built FMUs).  A step above the limit is
    warned about.
    jobs: number of FMUs built at the same time (worker processes, one gcc job each); 1 = one after
    the other in this process (two gcc jobs each).
    extra_cflags: appended to every compile after PAPER_CFLAGS (-O3); the tests pass ["-Werror"].
    warn: called with each warning text (default: printed to stderr as "robofmu build: warning: ...").
    log: called with each stage's text as it starts (default: nothing).
    platforms: binaries for these platforms besides the host's (fmu/platforms.py names, "all"), compiled from
    each FMU's sources after the build (fmu.build.add_platforms).
    Returns {"plant": BuildResult, "controller_proposed": ..., "controller_comparison": ...}.
    Raises ModelError (bad configuration: before anything is written), FmuBuildError (compiler) or
    ProjectError; an old build.json is removed first, so a failed build leaves none.
    """
    t0 = time.perf_counter()
    if step_size is not None and not (isinstance(step_size, (int, float)) and step_size > 0 and step_size == step_size
                                      and step_size < float("inf")):
        raise ModelError("step_size", step_size, "must be a finite number > 0")
    if fmi_version not in (2, 3):
        raise ModelError("fmi_version", fmi_version, "robofmu builds FMI 2.0 (2) or FMI 3.0 (3) FMUs")
    raw, cfg = read_config(config_path, robot)
    if platforms is not None:
        from ..fmu.platforms import with_host

        platforms = with_host(platforms)  # a missing cross compiler: an error before any build
    for stem in FMUS:  # every Block is built (and checked) before any C is generated
        make_block(cfg, stem)
    where = str(config_path) if config_path is not None else ("--urdf" if robot else "config")
    warn = warn or (lambda s: print(f"robofmu build: warning: {s}", file=sys.stderr))
    out_dir = os.path.abspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    targets = {kind: os.path.join(out_dir, stem + ".fmu") for stem, kind in FMUS.items()}
    record = os.path.join(out_dir, BUILD_JSON)
    if os.path.exists(record):  # a failed build must not leave a record describing other FMUs
        os.unlink(record)
    jobs = max(1, int(jobs))
    if jobs == 1:
        by_kind, report = build_set(raw, targets, fmi_version, extra_cflags, None, step_size, where, log=log,
                                    analyse=True)
    else:
        ctx = mp.get_context("fork") if sys.platform.startswith("linux") else mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(FMUS)), mp_context=ctx, initializer=quiet_worker) as ex:
            by_kind, report = build_set(raw, targets, fmi_version, extra_cflags, ex, step_size, where, log=log,
                                        analyse=True)
    results = {KINDS_OF[k]: r for k, r in by_kind.items()}
    if not extra_cflags:  # the FMU cache's own flags: a scenario with this build table uses these FMUs
        from ..cosim import fmucache

        for k, r in by_kind.items():
            fmucache.share(fmucache.builtin_what(k, raw, fmi_version), KINDS_OF[k], r.path)
    if platforms is not None:
        from ..fmu.build import add_platforms

        for stem, r in results.items():
            if log:
                log(f"adding binaries for {', '.join(platforms)} to {stem}.fmu")
            added = add_platforms(r.path, platforms)
            r.platforms = list(added.platforms)
    experiment = next(iter(by_kind.values())).timings["default_experiment"]
    report = report or {"kinds": {}, "jacobi_limit_s": None, "suggested_step_s": None, "warnings": [], "seconds": 0.0}
    report = {**report, "warnings": [f"{where}: {w}" for w in cfg.warnings()] + list(report["warnings"])}
    for w in report["warnings"]:
        warn(w)
    cflags = PAPER_CFLAGS + list(extra_cflags or [])
    stab_seconds = report.get("seconds", 0.0)
    wall = time.perf_counter() - t0
    import casadi

    data = {
        "format": FORMAT,
        "robofmu": _robofmu_version(),
        "config_path": None if config_path is None else os.path.abspath(str(config_path)),
        "config": raw,
        "config_sha256": hashlib.sha256(json.dumps(raw, sort_keys=True).encode()).hexdigest(),
        "step_size": experiment["step_size"],
        "default_experiment": experiment,
        "stability": {"kinds": report["kinds"], "jacobi_limit_s": report["jacobi_limit_s"],
                      "suggested_step_s": report["suggested_step_s"], "seconds": stab_seconds},
        "warnings": report["warnings"],
        "arm": _arm_json(cfg),
        "fmi_version": fmi_version,
        "build_seconds": wall,
        "jobs": jobs,
        "tools": {"python": platform.python_version(), "casadi": casadi.__version__, "cc": _gcc_version(),
                  "cflags": " ".join(CFLAGS + cflags)},
        "fmus": {stem: _result_json(r, out_dir) for stem, r in results.items()},
    }
    _write_json_atomic(record, data)
    return results


def _arm_json(cfg: BuildConfig) -> dict:
    arm = cfg.arm
    if hasattr(arm, "joints"):
        return {"urdf": arm.path, "name": arm.name, "n": arm.n, "joints": list(arm.joints), "tip": arm.tip,
                "base": arm.base, "locked": list(arm.locked), "gravity": list(arm.gravity)}
    return {"name": getattr(arm, "name", "arm"), "n": arm.n, "planar": True}


def _result_json(r: BuildResult, out_dir: str) -> dict:
    t = dict(r.timings)
    return {
        "file": os.path.relpath(r.path, out_dir),
        "guid": r.guid,
        "model_identifier": r.model_identifier,
        "kind": t.pop("kind", None),
        "sizes": t.pop("sizes", {}),
        "c_bytes": r.c_bytes,
        "casadi_c_bytes": r.casadi_c_bytes,
        "so_bytes": r.so_bytes,
        "fmu_bytes": os.path.getsize(r.path),
        "generation_seconds": r.generation_seconds,
        "compile_seconds": r.compile_seconds,
        "timings": t,
        "compiler_warnings": r.compiler_warnings,
    }


def read_build_json(out_dir: str) -> dict:
    path = os.path.join(os.path.abspath(out_dir), BUILD_JSON)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise ProjectError(f"{path} not found: build the FMUs first (robofmu build --out {out_dir})") from None
    except json.JSONDecodeError as e:
        raise ProjectError(f"{path} is not valid JSON: {e}") from None
    if data.get("format") != FORMAT or not isinstance(data.get("fmus"), dict):
        raise ProjectError(f"{path}: not a robofmu build record (format {data.get('format')!r}, expected {FORMAT!r})")
    return data


def format_build(results: dict[str, BuildResult], total_seconds: float | None = None) -> str:
    """One line per FMU: path, GUID, C size, generation and compile time."""
    lines = [f"{'FMU':<24} {'C kB':>7} {'.so kB':>7} {'gen s':>6} {'cc s':>6}  guid"]
    for stem, r in results.items():
        lines.append(f"{stem:<24} {r.c_bytes / 1e3:>7.1f} {r.so_bytes / 1e3:>7.1f} {r.generation_seconds:>6.2f} "
                     f"{r.compile_seconds:>6.2f}  {r.guid}")
        if r.compiler_warnings:
            lines.append(f"  compiler warnings:\n{r.compiler_warnings}")
    if total_seconds is not None:
        lines.append(f"total build time {total_seconds:.2f} s")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# verify
# --------------------------------------------------------------------------------------------

def verify_all(out_dir: str, config_path: str | None = None, n_random: int = 5, seed: int = 0,
               duration: float = 2.0, h: float | None = None, skip=(), **kw) -> list[VerifyReport]:
    """verify_fmu for each FMU in out_dir against Blocks rebuilt from build.json's configuration.

    config_path: use this TOML file instead of the recorded configuration.  h: the verification step
    (default 1 ms, whatever the DefaultExperiment says).  A GUID different from build.json's, or a
    missing FMU, is reported as a failure of that FMU.  Every other .fmu in out_dir is verified too, against
    the model its modelIdentifier names (a copy of plant.fmu against the plant), or reported as a failure
    that says why it cannot be verified, unless it is in `skip` (paths verified otherwise: the FMUs an
    export.json beside build.json lists, cosim/export.py).  Extra keywords go to verify_fmu.
    """
    from fmpy import read_model_description

    data = read_build_json(out_dir)
    out_dir = os.path.abspath(out_dir)
    if config_path is not None:
        raw, _ = read_config(config_path)
        where = str(config_path)
    else:
        raw, where = data.get("config", {}), f"{os.path.join(out_dir, BUILD_JSON)}: config"
    blocks = blocks_from_config(raw, where=where)
    step = float(h if h is not None else 1e-3)  # the code is verified at any step; 1 ms keeps it quick
    reports = []
    for stem, entry in data["fmus"].items():
        if stem not in blocks:
            raise ProjectError(f"{BUILD_JSON} lists an unknown FMU {stem!r}; known: {list(FMUS)}")
        fmu_path = os.path.join(out_dir, entry.get("file", stem + ".fmu"))
        block = blocks[stem]
        try:
            guid = read_model_description(fmu_path).guid if os.path.isfile(fmu_path) else None
        except Exception as e:  # not a readable FMU
            guid, err = None, e
        else:
            err = None
        if guid is None or guid != entry.get("guid"):
            r = VerifyReport(fmu_path=fmu_path, model_identifier=stem, block_name=block.name, n_random=n_random,
                             seed=seed, duration=duration, h=step, rtol=kw.get("rtol", 1e-12), floor=kw.get("floor", 1e-6))
            if not os.path.isfile(fmu_path):
                r.failures.append(f"{fmu_path} does not exist")
            elif err is not None:
                r.failures.append(f"{fmu_path} cannot be read: {err}")
            else:
                r.failures.append(f"GUID {guid} differs from {BUILD_JSON} ({entry.get('guid')}): the FMU was rebuilt "
                                  f"or replaced after build.json was written")
            reports.append(r)
            continue
        try:
            reports.append(verify_fmu(block, fmu_path, n_random=n_random, seed=seed, duration=duration, h=step, **kw))
        except VerifyError as e:
            r = VerifyReport(fmu_path=fmu_path, model_identifier=stem, block_name=block.name, n_random=n_random,
                             seed=seed, duration=duration, h=step, rtol=kw.get("rtol", 1e-12), floor=kw.get("floor", 1e-6))
            r.failures.append(str(e))
            reports.append(r)
    # every other .fmu in the folder: verified against the declaration its modelIdentifier names, or
    # reported as not verifiable (a file nobody checked must not pass as verified)
    listed = {os.path.abspath(os.path.join(out_dir, e.get("file", st + ".fmu"))) for st, e in data["fmus"].items()}
    listed |= {os.path.abspath(p) for p in skip}
    for name in sorted(os.listdir(out_dir)):
        fmu_path = os.path.join(out_dir, name)
        if not name.endswith(".fmu") or not os.path.isfile(fmu_path) or os.path.abspath(fmu_path) in listed:
            continue
        try:
            ident = read_model_description(fmu_path).coSimulation.modelIdentifier
        except Exception as e:  # noqa: BLE001 - any unreadable file is reported, not raised
            ident, err = None, f"{fmu_path} is not listed in {BUILD_JSON} and cannot be read: {e}"
        else:
            err = None if ident in blocks else (
                f"{fmu_path} is not listed in {BUILD_JSON} and its model {ident!r} is none of this build's "
                f"({', '.join(blocks)}): it cannot be verified here")
        if err is None:
            try:
                reports.append(verify_fmu(blocks[ident], fmu_path, n_random=n_random, seed=seed, duration=duration,
                                          h=step, **kw))
                continue
            except VerifyError as e:
                err = str(e)
        r = VerifyReport(fmu_path=fmu_path, model_identifier=ident or name[:-4], block_name=ident or "-",
                         n_random=n_random, seed=seed, duration=duration, h=step, rtol=kw.get("rtol", 1e-12),
                         floor=kw.get("floor", 1e-6))
        r.failures.append(err)
        reports.append(r)
    return reports


# --------------------------------------------------------------------------------------------
# CLI helpers (robofmu build / robofmu verify)
# --------------------------------------------------------------------------------------------

def cli_build(out_dir: str, config_path: str | None = None, jobs: int = 2, step_size: float | None = None,
              robot: dict | None = None) -> int:
    """`robofmu build --out DIR [--config FILE] [--urdf F --joints a,b --tip L]`: build, print a summary; 0 on
    success, 1 on a robofmu error."""
    t0 = time.perf_counter()
    try:
        results = build_all(out_dir, config_path, step_size=step_size, jobs=jobs, robot=robot)
    except RobofmuError as e:
        print(f"robofmu build: error: {e}", file=sys.stderr)
        return 1
    print(format_build(results, time.perf_counter() - t0))
    print(f"wrote {', '.join(os.path.basename(r.path) for r in results.values())} and {BUILD_JSON} in "
          f"{os.path.abspath(out_dir)}")
    return 0


def verify_folder(out_dir: str, config_path: str | None = None, n_random: int = 5, duration: float = 2.0) -> list:
    """`robofmu verify DIR`: every FMU in a folder of robofmu FMUs, whatever made them: those export.json lists
    (robofmu export, cosim/export.py) against their model files, those build.json lists (robofmu build)
    against the build's configuration; any other .fmu is a failure that says it cannot be verified.  A folder
    with neither record nor FMU is a ProjectError."""
    from ..cosim.export import EXPORT_JSON, unverifiable, verify_exports

    d = os.path.abspath(out_dir)
    if not os.path.isdir(d):
        raise ProjectError(f"{out_dir}: no such folder (give the --out folder of robofmu build or robofmu export)")
    reports, covered = verify_exports(d, n_random=n_random)
    if os.path.isfile(os.path.join(d, BUILD_JSON)):
        reports += verify_all(d, config_path, n_random=n_random, duration=duration, skip=covered)
    else:
        if config_path is not None:
            raise ProjectError(f"{out_dir}: --config applies to a folder of robofmu build, and there is no {BUILD_JSON}")
        reports += unverifiable(d, covered)
    if not reports:
        raise ProjectError(f"{out_dir}: no FMU and no {BUILD_JSON} or {EXPORT_JSON} (give the --out folder of robofmu "
                           "build or robofmu export)")
    return reports


def cli_verify(out_dir: str, config_path: str | None = None, n_random: int = 5, duration: float = 2.0) -> int:
    """`robofmu verify DIR`: verify every FMU (verify_folder), print the reports; 0 if all pass, 1 otherwise."""
    try:
        reports = verify_folder(out_dir, config_path, n_random=n_random, duration=duration)
    except RobofmuError as e:
        print(f"robofmu verify: error: {e}", file=sys.stderr)
        return 1
    print(format_report(reports))
    ok = all(r.ok for r in reports)
    print(f"{sum(r.ok for r in reports)}/{len(reports)} FMUs pass" + ("" if ok else " -- VERIFICATION FAILED"))
    return 0 if ok else 1


__all__ = ["build_all", "verify_all", "verify_folder", "cli_build", "cli_verify", "format_build", "read_build_json", "read_config",
           "blocks_from_config", "ProjectError", "FMUS", "BUILD_JSON"]
