"""robofmu._api: the functions behind `import robofmu` (see the package docstring and docs/api.md)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Result:
    """A run's results in memory: `table` {column: (K,) array} with "time", `units` {column: unit},
    `summary` (the dict of summary.json), `loops` {controller: paper signals} where the graph has them."""

    table: dict
    units: dict
    summary: dict
    loops: dict = field(default_factory=dict)
    out_dir: str | None = None

    @property
    def complete(self) -> bool:
        return bool(self.summary.get("complete"))

    @property
    def time(self) -> np.ndarray:
        return self.table["time"]

    def get(self, name: str) -> np.ndarray:
        """(K, n) array of "instance.var" (a vector name collects its elements)."""
        keys = [k for k in self.table if k == name or (k.startswith(name + "[") and k.endswith("]"))]
        if not keys:
            raise KeyError(f"{name} was not recorded (columns: {sorted(self.table)[:12]} ...)")
        return np.column_stack([self.table[k] for k in keys])

    def plot(self) -> list:
        """matplotlib Figures: the paper's Figures 3-10 where the graph has paper loops, else one figure
        per instance.  Nothing is written and no backend is selected."""
        if self.loops:
            from .robots.report import paper_figures

            return paper_figures(self.loops, None)
        from .cosim.master import CosimResult
        from .cosim.plots import generic_figures

        cols = [c for c in self.table if c != "time"]
        res = CosimResult(self.time, np.column_stack([self.table[c] for c in cols]) if cols else
                          np.zeros((self.time.size, 0)), cols, self.complete, self.summary.get("message", ""), 0, 0.0,
                          0.0, "", self.units)
        return generic_figures(res, None)


def run(scenario: str, out: str | None = None, *, stop_time: float | None = None, step: float | None = None,
        set: dict | None = None, csv: bool = False, plots: bool = True, progress: bool = False,
        cache_dir: str | None = None) -> Result:
    """Co-simulate a scenario (.toml or .ssp); write `out` if given, else keep everything in memory.

    set: {"instance": {"name": value}} start values, like `robofmu run --set instance.name=value`.
    """
    from .cosim.graph import ScenarioError
    from .cosim.run import parse_scenario
    from .cosim.run import run as _run

    if str(scenario).lower().endswith(".ssp"):
        from .cosim.ssp import import_ssp

        sc = import_ssp(str(scenario), step=step, stop_time=stop_time)
    else:
        sc = parse_scenario(scenario)
    for inst, vals in (set or {}).items():
        if inst not in sc.instances:
            raise ScenarioError(str(scenario), f"set.{inst}", vals, f"no instance {inst!r} (instances: {list(sc.instances)})")
        sc.instances[inst].start.update(vals)
    overrides = {k: v for k, v in (("stop_time", stop_time), ("step", step)) if v is not None}
    r = _run(sc, out, fmu_cache_dir=cache_dir, progress=progress, overrides=overrides, quiet=True,
             formats=("parquet", "csv") if csv else ("parquet",), plots=plots and out is not None)
    res = r.result
    table = {"time": res.time, **{c: res.data[:, j] for j, c in enumerate(res.columns)}}
    return Result(table, {"time": "s", **res.units}, r.summary, r.loops, r.out_dir or None)


def export(model: str, out: str, *, fmi: int = 2, step: float | None = None) -> str:
    """A Model file (MODEL.py[:NAME]) -> out/NAME.fmu, verified; returns the report text."""
    from .cosim.export import export_model

    return export_model(model, out, fmi=fmi, step=step)


def reference(controller: str = "proposed", *, t_end: float = 40.0, dt_out: float = 1e-3, config: str | None = None,
              rk4: float | None = None) -> Result:
    """The monolithic closed loop of the paper (CVODES, or RK4 with step rk4) as a Result (signals in `loops`)."""
    from .robots.config import load_config
    from .robots.reference import (closed_loop_signals, metric_windows, paper_loop, simulate_cvodes, simulate_rk4,
                                   summary_metrics)

    cl = paper_loop(load_config(config), controller)
    tr = simulate_cvodes(cl, t_end, dt_out) if rk4 is None else simulate_rk4(cl, rk4, t_end, dt_out)
    sig = closed_loop_signals(cl, tr)
    summ = summary_metrics(sig, windows=metric_windows(0.0, t_end))
    summ.update({"controller": controller, "method": tr.method, "complete": tr.complete, "message": tr.message})
    table = {"time": sig["time"]}
    for k, v in sig.items():  # the per-joint time series (not the peak record, the variant label)
        if k != "time" and isinstance(v, np.ndarray) and v.ndim == 2 and v.shape[0] == sig["time"].size:
            table.update({f"{k}[{j + 1}]": v[:, j] for j in range(v.shape[1])})
    return Result(table, {}, {"complete": tr.complete, "message": tr.message,
                              "controllers": {controller: {"metrics": summ}}}, {controller: sig})


def build(out: str, *, config: str | None = None, fmi: int = 2) -> dict:
    """The paper's FMUs into `out` (robofmu build); returns {stem: BuildResult}."""
    from .robots.project import build_all

    kw = {"fmi_version": fmi} if fmi != 2 else {}
    return build_all(out, config_path=config, **kw)


def sweep(file: str, out: str, *, workers: int | None = None, scheduler: str | None = None) -> list:
    """Run (or resume) a sweep file; returns the rows of out/sweep.csv with numbers as numbers (None where
    the table cell is empty; cosim/sweep/runlog.py typed_rows)."""
    from .cosim.sweep import run_sweep, typed_rows

    return typed_rows(run_sweep(file, out, workers=workers, scheduler=scheduler, progress=False))


def analyze(scenario: str, *, at=(), step: float | None = None, stop_time: float | None = None,
            set: dict | None = None, cache_dir: str | None = None) -> dict:
    """The stability analysis of a scenario graph (`robofmu analyze`; cosim/analysis.py): per ordering the
    largest stable step `orderings[o]["limit_s"]`, the spectral radius at the scenario's step and the slowest
    modes.  at: further operating points (times a run of the scenario reaches)."""
    from .cosim.analysis import analyze_cached
    from .cosim.graph import ScenarioError
    from .cosim.run import parse_scenario, prepare

    if str(scenario).lower().endswith(".ssp"):
        from .cosim.ssp import import_ssp

        sc = import_ssp(str(scenario), step=step, stop_time=stop_time)
    else:
        sc = parse_scenario(scenario)
    for inst, vals in (set or {}).items():
        if inst not in sc.instances:
            raise ScenarioError(str(scenario), "set", inst, f"no instance {inst!r} (instances: {list(sc.instances)})")
        sc.instances[inst].start.update(vals)
    overrides = {k: v for k, v in (("stop_time", stop_time), ("step", step)) if v is not None}
    sc, fmus, _ = prepare(sc, cache_dir, None, overrides)
    return analyze_cached(sc, fmus, at=list(at))
