"""robofmu.cosim.sweep: many co-simulations of one scenario, in parallel on Dask (local or a cluster).

A sweep file names a base scenario and what to vary:

    [sweep]
    base = "../paper.toml"            # scenario file, relative to the sweep file
    controllers = ["proposed"]        # optional subset of the scenario's controllers
    stop_time = 20.0                  # optional overrides: stop_time, step, ordering
    [grid]                            # full factorial over these
    "controller.Ks" = [1.0, 5.0, 10.0]
    [list]                            # zipped (equal lengths)
    "plant.q0" = [[0.1, 0.2], [0.3, 0.4]]
    [random]                          # Monte Carlo: `samples` draws with `seed`
    samples = 20
    seed = 1
    "plant.mass_scale" = { uniform = [0.7, 1.3] }

Keys: `plant.<parameter>` / `controller.<parameter>` set an FMU parameter (a scalar fills a
vector), `plant.mass_scale` scales the plant's masses and inertias, `plant.disturbance_scale`
scales the disturbance's bias, amplitude and step, `build.<section>.<key>` changes the build
configuration (e.g. the network size), which gives other FMUs.  Points = grid x list x random.

Every distinct FMU is built once, on the client, and shipped to the workers (they never build).
Each run (point x controller) lands in `DIR/sweep.csv` as soon as it finishes (the table is
rewritten atomically); a run that diverges or raises is recorded with its message and never stops
the sweep; rerunning skips runs already recorded as ok or diverged.
"""
from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

from ..codegen.errors import RobofmuError
from .fmucache import fmu_for
from .scenario import ScenarioError, load_toml, parse_scenario, simulate_scenario

SWEEP_KEYS = {"base", "controllers", "stop_time", "step", "ordering"}
TOP_KEYS = {"sweep", "grid", "list", "random"}
PSEUDO = {"plant.mass_scale": ("m", "I"), "plant.disturbance_scale": ("f_bias", "f_amplitude", "f_step")}
METRICS = ("ss_err", "rms_z1", "peak_tau", "settling_time")


class SweepError(ScenarioError):
    pass


# ---------------------------------------------------------------------------------------------
# the sweep file


def _check_key(file, where, key):
    if key in PSEUDO:
        return
    parts = key.split(".")
    if parts[0] in ("plant", "controller") and len(parts) == 2 and parts[1]:
        return
    if parts[0] == "build" and len(parts) >= 3:
        return
    raise SweepError(file, f"{where}.{key}", key,
                     "a varied key is plant.<parameter>, controller.<parameter>, plant.mass_scale, "
                     "plant.disturbance_scale or build.<section>.<key>")


def load_sweep(path: str) -> dict:
    """Parse and check a sweep file; returns {"scenario", "points", "labels", "overrides", ...}."""
    file = str(path)
    d = load_toml(file, "sweep", TOP_KEYS, SweepError)
    sw = d.get("sweep", {})
    for k in sw:
        if k not in SWEEP_KEYS:
            raise SweepError(file, f"sweep.{k}", sw[k], f"unknown key; known: {sorted(SWEEP_KEYS)}")
    if "base" not in sw:
        raise SweepError(file, "sweep.base", None, "the base scenario file is required")
    base = os.path.join(os.path.dirname(os.path.abspath(file)), sw["base"])
    if not os.path.isfile(base):
        raise SweepError(file, "sweep.base", sw["base"], f"scenario file not found ({base})")
    sc = parse_scenario(base)
    labels = [r.label for r in sc.controllers]
    want = sw.get("controllers", labels)
    for lab in want:
        if lab not in labels:
            raise SweepError(file, "sweep.controllers", lab, f"not a controller of {sw['base']} (has: {labels})")
    overrides = {k: sw[k] for k in ("stop_time", "step", "ordering") if k in sw}
    for k in ("stop_time", "step"):
        if k in overrides and not (isinstance(overrides[k], (int, float)) and overrides[k] > 0):
            raise SweepError(file, f"sweep.{k}", overrides[k], "must be a number > 0")

    grid = d.get("grid", {})
    for k, v in grid.items():
        _check_key(file, "grid", k)
        if not isinstance(v, list) or not v:
            raise SweepError(file, f"grid.{k}", v, "needs a non-empty list of values")
    lists = d.get("list", {})
    lens = set()
    for k, v in lists.items():
        _check_key(file, "list", k)
        if not isinstance(v, list) or not v:
            raise SweepError(file, f"list.{k}", v, "needs a non-empty list of values")
        lens.add(len(v))
    if len(lens) > 1:
        raise SweepError(file, "list", sorted(lens), "all [list] entries must have the same length")
    rnd = dict(d.get("random", {}))
    samples = rnd.pop("samples", 0 if not rnd else None)
    seed = rnd.pop("seed", 0)
    if rnd and (not isinstance(samples, int) or samples < 1):
        raise SweepError(file, "random.samples", samples, "needs a positive integer number of samples")
    for k, v in rnd.items():
        _check_key(file, "random", k)
        ok = isinstance(v, dict) and len(v) == 1 and next(iter(v)) in ("uniform", "normal") and \
            isinstance(next(iter(v.values())), list) and len(next(iter(v.values()))) == 2
        if not ok:
            raise SweepError(file, f"random.{k}", v, "must be { uniform = [low, high] } or { normal = [mean, std] }")

    grid_pts = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else [{}]
    list_pts = [{k: v[i] for k, v in lists.items()} for i in range(lens.pop())] if lists else [{}]
    rng = np.random.default_rng(seed)
    rnd_pts = [{}]
    if rnd:
        rnd_pts = []
        for _ in range(samples):
            pt = {}
            for k, spec in rnd.items():
                kind, (a, b) = next(iter(spec.items()))
                pt[k] = float(rng.uniform(a, b) if kind == "uniform" else rng.normal(a, b))
            rnd_pts.append(pt)
    points = [{**g, **l, **r} for g in grid_pts for l in list_pts for r in rnd_pts]
    return {"file": file, "base": base, "scenario": sc, "labels": list(want), "overrides": overrides,
            "points": points, "grid_keys": list(grid), "varied": list(grid) + list(lists) + list(rnd)}


# ---------------------------------------------------------------------------------------------
# runs


def _set_nested(d: dict, path: list, value):
    for p in path[:-1]:
        d = d.setdefault(p, {})
    d[path[-1]] = value


def _run_id(base_text: bytes, label: str, point: dict, overrides: dict) -> str:
    h = hashlib.sha256(base_text)
    h.update(json.dumps([label, point, overrides], sort_keys=True, default=float).encode())
    return h.hexdigest()[:16]


def plan_runs(sw: dict, cache_dir: str | None = None, log=None) -> tuple[list[dict], dict]:
    """Tasks (one per point x controller) and {fmu hash: path}; builds each distinct FMU once."""
    sc = sw["scenario"]
    with open(sw["base"], "rb") as fh:
        base_text = fh.read()
    tasks, fmus = [], {}

    def fmu(build, role, given):
        path = given or fmu_for(build, role, cache_dir, log)
        with open(path, "rb") as fh:
            key = hashlib.sha256(fh.read()).hexdigest()[:20]
        fmus[key] = path
        return key

    for i, pt in enumerate(sw["points"]):
        build = copy.deepcopy(sc.build)
        for k, v in pt.items():
            if k.startswith("build."):
                _set_nested(build, k.split(".")[1:], v)
        for r in sc.controllers:
            if r.label not in sw["labels"]:
                continue
            tasks.append({
                "id": _run_id(base_text, r.label, pt, sw["overrides"]), "point": i, "label": r.label,
                "params": pt, "overrides": sw["overrides"],
                "plant_fmu": fmu(build, "plant", sc.plant_fmu if not any(k.startswith("build.") for k in pt) else None),
                "ctrl_fmu": fmu(build, r.kind, r.fmu if not any(k.startswith("build.") for k in pt) else None),
            })
    return tasks, fmus


_LOCAL_FMUS: dict[str, str] = {}  # per worker process: fmu hash -> file on this machine


def _local_fmu(key: str, blob) -> str:
    path = _LOCAL_FMUS.get(key)
    if path and os.path.isfile(path):
        return path
    if isinstance(blob, str) and os.path.isfile(blob):  # same machine: the client's file
        _LOCAL_FMUS[key] = blob
        return blob
    d = os.path.join(tempfile.gettempdir(), f"robofmu-sweep-{os.getuid()}")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, f"{key}.fmu")
    if not os.path.isfile(path):
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".fmu")
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
        os.replace(tmp, path)
    _LOCAL_FMUS[key] = path
    return path


def sweep_metrics(sig: dict, t_end: float) -> dict:
    """ss_err: max |z1| over the last quarter; rms_z1: RMS over the second half; peak_tau: max |tau|;
    settling_time: first time after which |z1| < 1e-4 for good (NaN: never).  One value per joint."""
    from ..codegen.reference import summary_metrics

    t, z1, tau = sig["time"], sig["z1"], sig["tau"]
    late, half = t >= 0.75 * t_end - 1e-12, t >= 0.5 * t_end - 1e-12
    settle = summary_metrics(sig)["settling_time_1e-4"]
    return {"ss_err": np.max(np.abs(z1[late]), axis=0).tolist(),
            "rms_z1": np.sqrt(np.mean(z1[half] ** 2, axis=0)).tolist(),
            "peak_tau": np.max(np.abs(tau), axis=0).tolist(),
            "settling_time": [math.nan if s is None else s for s in settle]}


def run_task(task: dict, scenario, plant_blob, ctrl_blob) -> dict:
    """One co-simulation on a worker: returns a result row (never raises)."""
    from fmpy import read_model_description

    t0 = time.perf_counter()
    row = {"id": task["id"], "point": task["point"], "controller": task["label"], "params": task["params"]}
    try:
        sc = copy.deepcopy(scenario)
        for k, v in task["overrides"].items():
            setattr(sc, k, v)
        if "step" in task["overrides"]:
            sc.output_interval = sc.step
        sc.reference = False
        run = next(r for r in sc.controllers if r.label == task["label"])
        run.start = dict(run.start)
        run.plant_start = dict(run.plant_start)
        sc.controllers = [run]
        plant = _local_fmu(task["plant_fmu"], plant_blob)
        ctrl = _local_fmu(task["ctrl_fmu"], ctrl_blob)
        md = read_model_description(plant)
        defaults = {}
        for v in md.modelVariables:
            if v.causality == "parameter":
                defaults.setdefault(v.name.split("[")[0], []).append(float(v.start))
        pstart = {**sc.plant_start, **run.plant_start}
        for k, v in task["params"].items():
            role, _, name = k.partition(".")
            if k in PSEUDO:
                for p in PSEUDO[k]:
                    base = np.asarray(pstart.get(p, defaults[p]), dtype=float) * np.ones(len(defaults[p]))
                    pstart[p] = (base * float(v)).tolist()
            elif role == "plant":
                pstart[name] = v
            elif role == "controller":
                run.start[name] = v
        sc.plant_start, run.plant_start = pstart, {}
        res = simulate_scenario(sc, {"plant": plant, run.label: ctrl}, progress=False, quiet=True)
        r = res.runs[run.label]
        row["status"] = "ok" if r.complete else "diverged"
        row["message"] = "" if r.complete else r.message
        sig = res.signals[run.label]
        if r.complete:
            row.update(sweep_metrics(sig, sc.stop_time))
    except RobofmuError as e:
        row["status"], row["message"] = "error", str(e)
    except Exception as e:  # a run's failure is data, never the sweep's end
        row["status"], row["message"] = "error", f"{type(e).__name__}: {e}"
    row["wall_s"] = time.perf_counter() - t0
    return row


# ---------------------------------------------------------------------------------------------
# the table


def _columns(varied: list, n: int) -> list:
    cols = ["id", "point", "controller", *varied, "status", "message"]
    cols += [f"{m}[{j + 1}]" for m in METRICS for j in range(n)]
    return cols + ["wall_s"]


def _flat(row: dict, varied: list, n: int) -> dict:
    out = {k: row.get(k, "") for k in ("id", "point", "controller", "status", "message", "wall_s")}
    for k in varied:
        v = row["params"].get(k, "") if isinstance(row.get("params"), dict) else row.get(k, "")
        out[k] = json.dumps(v) if isinstance(v, list) else v
    for m in METRICS:
        vals = row.get(m) or [""] * n
        for j in range(n):
            out[f"{m}[{j + 1}]"] = vals[j]
    return out


def read_table(path: str) -> list[dict]:
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_table(path: str, rows: list[dict], cols: list) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".csv")
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for r in sorted(rows, key=lambda r: (int(r["point"]), r["controller"])):
                w.writerow(r)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# ---------------------------------------------------------------------------------------------
# running on Dask


def run_sweep(path: str, out_dir: str, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, cache_dir: str | None = None, plots: bool = True) -> list[dict]:
    """Run (or resume) a sweep; returns the rows of DIR/sweep.csv."""
    from dask.distributed import Client, LocalCluster, as_completed

    sw = load_sweep(path)
    os.makedirs(out_dir, exist_ok=True)
    table = os.path.join(out_dir, "sweep.csv")
    tasks, fmus = plan_runs(sw, cache_dir, None if not progress else (lambda s: print(s, file=sys.stderr)))
    from fmpy import read_model_description

    n = sum(1 for v in read_model_description(next(iter(fmus.values()))).modelVariables if v.name.startswith("q0["))
    cols = _columns(sw["varied"], n)
    done = {r["id"]: r for r in read_table(table) if r.get("status") in ("ok", "diverged")}
    rows = list(done.values())
    todo = [t for t in tasks if t["id"] not in done]
    if progress:
        print(f"sweep: {len(tasks)} runs, {len(done)} already done, {len(todo)} to run", file=sys.stderr)
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        nw = workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=nw, threads_per_worker=1, processes=True, dashboard_address=None,
                               host="127.0.0.1", silence_logs=40)
        client = Client(cluster)
    try:
        if todo:
            local = scheduler is None
            blobs = {}
            for key, p in fmus.items():
                if local:
                    blobs[key] = p  # same machine: workers read the client's file
                else:
                    with open(p, "rb") as fh:
                        blobs[key] = client.scatter(fh.read(), broadcast=True)
            sc_f = client.scatter(sw["scenario"], broadcast=True)
            futs = [client.submit(run_task, t, sc_f, blobs[t["plant_fmu"]], blobs[t["ctrl_fmu"]], key=f"run-{t['id']}",
                                  pure=False, retries=2) for t in todo]
            bar = _bar(len(todo), progress)
            for fut in as_completed(futs):
                row = fut.result()
                rows = [r for r in rows if r["id"] != row["id"]] + [_flat(row, sw["varied"], n)]
                write_table(table, rows, cols)
                bar(row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    write_table(table, rows, cols)
    if plots:
        sweep_plots(rows, sw, out_dir, n)
    return read_table(table)


def _bar(total, on):
    if not on:
        return lambda row: None
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="sweep", unit="run", file=sys.stderr)
        return lambda row: (bar.update(1), bar.set_postfix_str(row["status"]))
    except ImportError:  # pragma: no cover
        count = [0]

        def tick(row):
            count[0] += 1
            print(f"\rsweep {count[0]}/{total}", end="", file=sys.stderr)

        return tick


# ---------------------------------------------------------------------------------------------
# plots


def sweep_plots(rows: list[dict], sw: dict, out_dir: str, n: int) -> list[str]:
    """Metric vs parameter for every varied scalar, and a heat map when two grid keys are varied."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .figures import _save

    ok = [r for r in rows if r.get("status") == "ok"]
    paths = []
    if not ok:
        return paths

    def val(r, k):
        try:
            return float(r[k])
        except (TypeError, ValueError):
            return math.nan

    def ss(r):
        return max(val(r, f"ss_err[{j + 1}]") for j in range(n))

    labels = sorted({r["controller"] for r in ok})
    for k in sw["varied"]:
        xs_all = [val(r, k) for r in ok]
        if all(math.isnan(x) for x in xs_all):
            continue  # vector-valued key
        fig, ax = plt.subplots(figsize=(7, 4))
        for lab in labels:
            sel = [r for r in ok if r["controller"] == lab]
            ax.semilogy([val(r, k) for r in sel], [ss(r) for r in sel], "o", label=lab)
        ax.set_xlabel(k)
        ax.set_ylabel("steady-state error max |z1| [rad]")
        ax.legend()
        ax.grid(alpha=0.3)
        paths.append(_save(fig, os.path.join(out_dir, f"ss_err_vs_{k.replace('.', '_')}.png")))
    if len(sw["grid_keys"]) == 2:
        kx, ky = sw["grid_keys"]
        for lab in labels:
            sel = [r for r in ok if r["controller"] == lab]
            xs, ys = sorted({val(r, kx) for r in sel}), sorted({val(r, ky) for r in sel})
            Z = np.full((len(ys), len(xs)), np.nan)
            for r in sel:
                Z[ys.index(val(r, ky)), xs.index(val(r, kx))] = np.log10(ss(r))
            fig, ax = plt.subplots(figsize=(6, 5))
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
            ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
            ax.set_xlabel(kx)
            ax.set_ylabel(ky)
            ax.set_title(f"{lab}: log10 steady-state error")
            fig.colorbar(im, ax=ax)
            paths.append(_save(fig, os.path.join(out_dir, f"heatmap_{lab}_{kx.replace('.', '_')}_{ky.replace('.', '_')}.png")))
    return paths
