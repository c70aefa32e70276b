"""robofmu.cosim.metrics: numbers about the recorded signals of any run.

`signal_metrics(res)`: for every recorded column, over the recorded rows,

    min, max          the extreme recorded values
    mean, rms         time averages over the recorded span: trapezoidal integrals of x and x^2 divided by
                      the span (one row: the value itself); a signal held constant between exchanges is
                      thereby averaged as if linear between the output points
    final             the last recorded value
    t_max_abs         the time of the largest |x| (the first, if it repeats)

Non-finite values make every statistic of that column null (JSON null).  summary.json "signals" holds
these for every run.

`scenario_metrics(spec, res)`: the scenario's optional `[metrics]` table, one named metric per sub-table
(docs/scenario.md, "[metrics]"):

    [metrics.<name>]
    signal = "instance.variable"          a recorded variable; a vector name gives one value per element
    stat = "max_abs"                      min | max | mean | rms | max_abs | final | integral |
                                          integral_square | settling_time
    window = [t_from, t_to]               optional, default the whole run; the run must reach t_to, else
                                          the metric is null
    tolerance = 1e-4                      settling_time: the first time after which |x - target| stays
    target = 0.0                          below tolerance (target: default 0); null if it never settles

`check_metrics_table(file, table)` validates the table (ScenarioError naming file and key).
"""
from __future__ import annotations

import math

import numpy as np

STATS = ("min", "max", "mean", "rms", "max_abs", "final", "integral", "integral_square", "settling_time")
METRIC_KEYS = {"signal", "stat", "window", "tolerance", "target"}


def _trapz(t: np.ndarray, y: np.ndarray) -> float:
    if t.size < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def column_stats(t: np.ndarray, x: np.ndarray) -> dict:
    """min, max, mean, rms, final, t_max_abs of one signal (module docstring)."""
    if x.size == 0:
        return {"min": None, "max": None, "mean": None, "rms": None, "final": None, "t_max_abs": None}
    if not np.all(np.isfinite(x)):
        return {"min": None, "max": None, "mean": None, "rms": None,
                "final": float(x[-1]) if math.isfinite(float(x[-1])) else None, "t_max_abs": None}
    span = float(t[-1] - t[0]) if t.size > 1 else 0.0
    if span > 0:
        mean = _trapz(t, x) / span
        ms = _trapz(t, x * x) / span
    else:
        mean, ms = float(x[0]), float(x[0]) ** 2
    k = int(np.argmax(np.abs(x)))
    return {"min": float(np.min(x)), "max": float(np.max(x)), "mean": float(mean), "rms": math.sqrt(max(ms, 0.0)),
            "final": float(x[-1]), "t_max_abs": float(t[k])}


def signal_metrics(res) -> dict:
    """{column: column_stats} of every recorded column of a CosimResult (or anything with time, data,
    columns)."""
    t = np.asarray(res.time, dtype=float)
    return {c: column_stats(t, np.asarray(res.data[:, j], dtype=float)) for j, c in enumerate(res.columns)}


def check_metrics_table(file: str, table) -> dict:
    """The [metrics] table, checked: {name: {signal, stat, window, tolerance, target}}."""
    from .graph import ScenarioError, _NAME_RE

    if not isinstance(table, dict):
        raise ScenarioError(file, "metrics", table, "must be a table of [metrics.<name>] tables")
    out = {}
    for name, m in table.items():
        key = f"metrics.{name}"
        if not _NAME_RE.match(name):
            raise ScenarioError(file, key, name, "a metric name must be an identifier (letters, digits, _)")
        if not isinstance(m, dict):
            raise ScenarioError(file, key, m, "must be a table with signal and stat")
        for k in m:
            if k not in METRIC_KEYS:
                raise ScenarioError(file, f"{key}.{k}", m[k], f"unknown key; known: {sorted(METRIC_KEYS)}")
        sig = m.get("signal")
        if not (isinstance(sig, str) and "." in sig):
            raise ScenarioError(file, f"{key}.signal", sig, "required: 'instance.variable'")
        stat = m.get("stat")
        if stat not in STATS:
            raise ScenarioError(file, f"{key}.stat", stat, f"required, one of {list(STATS)}")
        window = m.get("window")
        if window is not None:
            ok = (isinstance(window, list) and len(window) == 2
                  and all(isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) for w in window)
                  and window[1] > window[0])
            if not ok:
                raise ScenarioError(file, f"{key}.window", window, "must be [t_from, t_to] with t_to > t_from")
            window = [float(window[0]), float(window[1])]
        spec = {"signal": sig, "stat": stat, "window": window}
        for k, default in (("tolerance", None), ("target", 0.0)):
            v = m.get(k, default)
            if k in m and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise ScenarioError(file, f"{key}.{k}", v, "must be a finite number")
            if k == "tolerance" and k in m and v <= 0:
                raise ScenarioError(file, f"{key}.{k}", v, "must be > 0")
            if k in m and stat != "settling_time":
                raise ScenarioError(file, f"{key}.{k}", v, "only settling_time takes a tolerance and a target")
            spec[k] = None if v is None else float(v)
        if stat == "settling_time" and spec["tolerance"] is None:
            raise ScenarioError(file, f"{key}.tolerance", None, "settling_time needs a tolerance > 0")
        out[name] = spec
    return out


def columns_of(res, signal: str) -> list:
    """Indices of the recorded columns of "instance.var" (a vector name gives its elements)."""
    return [j for j, c in enumerate(res.columns) if c == signal or (c.startswith(signal + "[") and c.endswith("]"))]


def one_metric(spec: dict, t: np.ndarray, x: np.ndarray):
    """The value of one [metrics] entry for one signal element (None when its window is not reached)."""
    w = spec.get("window")
    if t.size == 0:
        return None
    if w is not None:
        if t[-1] < w[1] - 1e-9 * max(1.0, abs(w[1])):
            return None
        sel = (t >= w[0] - 1e-12) & (t <= w[1] + 1e-12)
        t, x = t[sel], x[sel]
        if t.size == 0:
            return None
    if not np.all(np.isfinite(x)):
        return None
    stat = spec["stat"]
    if stat == "settling_time":
        bad = np.nonzero(np.abs(x - spec.get("target", 0.0)) >= spec["tolerance"])[0]
        if bad.size == 0:
            return float(t[0])
        k = int(bad[-1])
        return float(t[k + 1]) if k + 1 < t.size else None
    if stat == "integral":
        return _trapz(t, x)
    if stat == "integral_square":
        return _trapz(t, x * x)
    if stat == "max_abs":
        return float(np.max(np.abs(x)))
    s = column_stats(t, x)
    return s[stat]


def scenario_metrics(table: dict, res) -> dict:
    """{name: value, or a list (one per element) for a vector signal} of a checked [metrics] table."""
    t = np.asarray(res.time, dtype=float)
    out = {}
    for name, spec in table.items():
        idx = columns_of(res, spec["signal"])
        vals = [one_metric(spec, t, np.asarray(res.data[:, j], dtype=float)) for j in idx]
        out[name] = None if not idx else vals[0] if len(idx) == 1 and res.columns[idx[0]] == spec["signal"] else vals
    return out


def held_integral(t, x, window=None, square: bool = False):
    """The exact integral over `window` = [a, b] (default: the recorded span) of a *held* signal: x[k] over
    [t[k], t[k+1]), the zero-order hold a co-simulation master applies to an exchanged value over each
    communication step (the last row is the value at the end and holds over no interval).  square:
    the integral of x^2 (a control effort, integral of tau^2 dt).  One value per column of a 2-D x;
    None if the window leaves the recorded span, fewer than two rows are recorded, or a value is not finite.

    It is exact when the rows are the hold instants (every exchange recorded); the trapezoidal rule on the
    same rows (one_metric's "integral") is exact for a signal linear between them instead."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    vec = x.ndim == 2
    x2 = x if vec else x[:, None]
    if t.size < 2 or x2.shape[0] != t.size:
        return None
    a, b = (float(t[0]), float(t[-1])) if window is None else (float(window[0]), float(window[1]))
    tol = 1e-9 * max(1.0, abs(float(t[-1])))
    if a < t[0] - tol or b > t[-1] + tol or b < a:
        return None
    dt = np.clip(np.minimum(t[1:], b) - np.maximum(t[:-1], a), 0.0, None)  # each hold interval's part of [a, b]
    used = dt > 0
    v = x2[:-1][used]
    if not np.all(np.isfinite(v)):
        return None
    v = v * v if square else v
    out = (dt[used][:, None] * v).sum(axis=0)
    return [float(s) for s in out] if vec else float(out[0])
