"""robofmu.robots.ablation: the ablation and sensitivity sweep tables -> bar chart, sensitivity plot, Markdown.

    python -m robofmu.robots.ablation OUT_ROOT --figures DIR

reads OUT_ROOT/ablation/sweep.csv and OUT_ROOT/sensitivity_<name>/sweep.csv, as written by
`robofmu sweep scenarios/sweeps/ablation.toml --out OUT_ROOT/ablation` and
`robofmu sweep scenarios/sweeps/sensitivity_<name>.toml --out OUT_ROOT/sensitivity_<name>`, and
writes DIR/ablation.png (steady-state error and control effort per controller variant and
condition), DIR/sensitivity.png (the same metrics against every network setting and the observer
gain) and DIR/tables.md (every run's numbers), and prints the tables.

A row's variant is read from its components columns (`proposed.build.controller.components.<part>`),
its condition from `plant_proposed.mass_scale` and `disturbance.scale`.  Figures are drawn without
pyplot (cosim/plots.py) and written to a temporary name and renamed.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys

import numpy as np

from ..cosim.plots import new_figure, save_figure

PARTS = ("integral", "network", "learning", "observer", "model_term")
COMPONENT = "proposed.build.controller.components."
MASS, DIST = "plant_proposed.mass_scale", "disturbance.scale"
CONDITIONS = [((1.0, 1.0), "nominal"), ((1.3, 1.0), "mass x 1.3"), ((1.0, 2.0), "disturbance x 2"),
              ((1.3, 2.0), "mass x 1.3 and disturbance x 2")]
COND_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
COND_MARKERS = ("o", "s", "^", "D")
METRIC_LABEL = {  # (label, unit) over a run of T seconds
    "ss_err": ("max |z1| over [0.75 T, T]", "rad"),
    "rms_z1": ("RMS z1 over [0.5 T, T]", "rad"),
    "peak_tau": ("max |tau| over [0, 0.1] s", "N m"),
    "effort": ("control effort, integral of tau^2 over [0, T]", "N^2 m^2 s"),
}
# sensitivity sweeps: name -> (the varied column, axis label with unit, x of a row, the paper's value)
SENSITIVITY = {
    "eta": ("proposed.eta", "RBF width eta (eq. 3) [SI units of Z]", lambda v: float(v), 10.0),
    "gamma": ("proposed.gamma", "adaptation gain gamma, Gamma_i = gamma I (eq. 18) [N m/rad]", lambda v: float(v), 0.1),
    "sigma": ("proposed.sigma", "leakage sigma (eq. 18) [rad/(N m s)]", lambda v: float(v), 0.2),
    "L0": ("proposed.L0", "observer gain L0 / paper's [100, 10] N m s [-]", lambda v: json.loads(v)[0] / 100.0, 1.0),
    "centres": ("proposed.build.network.high", "centres at {-r, +r}^8: r [SI units of Z]",
                lambda v: float(v), 1.0),
    "nodes": ("proposed.build.network.nodes", "nodes N, random centres in [-1, 1]^8 [-]", lambda v: float(v), 256.0),
}


# what the reference value of a sweep is: the paper's, or robofmu's default where the paper gives none
REFERENCE_TEXT = {"centres": "robofmu's default", "nodes": "the paper's N; random layout here"}


def read_rows(path: str) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _f(s) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan


def variant_label(row: dict) -> str:
    """'full' or the removed parts, '-observer -model_term'."""
    off = [p for p in PARTS if row.get(COMPONENT + p, "true") == "false"]
    return "full" if not off else " ".join("-" + p for p in off)


def condition_label(row: dict) -> str:
    key = (_f(row.get(MASS, 1.0)), _f(row.get(DIST, 1.0)))
    for k, name in CONDITIONS:
        if np.allclose(k, key):
            return name
    return f"mass x {key[0]:g}, disturbance x {key[1]:g}"


def metric(row: dict, name: str, joint: int, loop: str = "proposed") -> float:
    """A row's metric (nan where the run is not ok or the value is empty)."""
    if row.get("status") != "ok":
        return math.nan
    return _f(row.get(f"{loop}.{name}[{joint}]"))


def ablation_table(rows: list[dict]) -> tuple[list[str], list[str], dict]:
    """(variants in file order, conditions in order, {(variant, condition): row})."""
    variants, conds, cells = [], [], {}
    for r in rows:
        v, c = variant_label(r), condition_label(r)
        if v not in variants:
            variants.append(v)
        if c not in conds:
            conds.append(c)
        cells[(v, c)] = r
    order = [name for _, name in CONDITIONS]
    conds.sort(key=lambda c: order.index(c) if c in order else len(order))
    return variants, conds, cells


def ablation_chart(rows: list[dict], path: str | None = None, stop_time: float = 20.0,
                   source: str = "scenarios/sweeps/ablation.toml"):
    """Grouped bars: per controller variant (x) and condition (colour), the steady-state error (top, log) and
    the control effort (bottom), joint 1 left, joint 2 right.  Returns the path (or the Figure if path is None)."""
    variants, conds, cells = ablation_table(rows)
    fig = new_figure(figsize=(13, 11), layout="constrained")
    axs = fig.subplots(3, 2, sharex=True)
    x = np.arange(len(variants))
    w = 0.8 / max(len(conds), 1)
    titles = {"ss_err": "steady-state tracking error", "effort": "control effort",
              "effort_rel": "control effort relative to the full controller in the same condition"}
    for col, joint in enumerate((1, 2)):
        for row_i, name in enumerate(("ss_err", "effort", "effort_rel")):
            ax = axs[row_i, col]
            for k, c in enumerate(conds):
                vals = np.array([metric(cells[(v, c)], name.removesuffix("_rel"), joint) if (v, c) in cells else math.nan
                                 for v in variants])
                if name == "effort_rel":
                    full = metric(cells[("full", c)], "effort", joint) if ("full", c) in cells else math.nan
                    vals = vals / full
                ax.bar(x - 0.4 + (k + 0.5) * w, vals, w, color=COND_COLOURS[k % len(COND_COLOURS)], label=c)
            if name == "effort_rel":
                ax.set_ylabel("effort / effort of the full controller [-]", fontsize=8)
                ax.axhline(1.0, color="0.3", lw=0.8)
                finite = [b.get_height() for b in ax.patches if math.isfinite(b.get_height())]
                if finite:
                    lo, hi = min(finite), max(finite)
                    pad = 0.1 * max(hi - lo, 1e-3)
                    ax.set_ylim(lo - pad, hi + pad)
            else:
                ax.set_ylabel(f"{_window_text(name, stop_time)} [{METRIC_LABEL[name][1]}]", fontsize=8)
            if name == "ss_err":
                ax.set_yscale("log")
            ax.grid(axis="y", alpha=0.3, which="both")
            ax.set_title(f"joint {joint}: {titles[name]}", fontsize=9)
        axs[-1, col].set_xticks(x)
        axs[-1, col].set_xticklabels(variants, rotation=60, ha="right", fontsize=8)
        axs[-1, col].set_xlabel("controller variant (parts removed from the proposed controller)")
    axs[0, 0].legend(fontsize=8, loc="upper left", title="condition", title_fontsize=8)
    fig.suptitle(f"Ablation of the proposed controller: tracking error and control effort per variant and condition\n"
                 f"({source}, {stop_time:g} s runs; 'learning' off freezes W at W(0) = 0)", fontsize=10)
    return fig if path is None else save_figure(fig, path)


def _window_text(name: str, T: float) -> str:
    if name == "ss_err":
        return f"max |z1| over [{0.75 * T:g}, {T:g}] s"
    if name == "rms_z1":
        return f"RMS z1 over [{0.5 * T:g}, {T:g}] s"
    if name == "peak_tau":
        return "max |tau| over [0, 0.1] s"
    return f"integral of tau^2 over [0, {T:g}] s"


def sensitivity_series(rows: list[dict], name: str) -> dict:
    """{condition: (x values sorted, {metric: (K, 2) array of the joints' values, median over other keys (seeds)},
    x of diverged or failed runs)}."""
    col, _, xf, _ = SENSITIVITY[name]
    out = {}
    for cond in [c for _, c in CONDITIONS]:
        sel = [r for r in rows if condition_label(r) == cond]
        if not sel:
            continue
        xs = sorted({xf(r[col]) for r in sel})
        vals = {}
        for m in METRIC_LABEL:
            arr = np.full((len(xs), 2), math.nan)
            for i, xv in enumerate(xs):
                at = [r for r in sel if xf(r[col]) == xv]
                for j in (1, 2):
                    v = [metric(r, m, j) for r in at]
                    v = [a for a in v if math.isfinite(a)]
                    if v:
                        arr[i, j - 1] = float(np.median(v))
            vals[m] = arr
        bad = sorted({xf(r[col]) for r in sel if r.get("status") != "ok"})
        out[cond] = (np.array(xs), vals, bad)
    return out


def sensitivity_plot(tables: dict, path: str | None = None, stop_time: float = 20.0,
                     metrics=("ss_err", "effort_rel")):
    """One column per swept setting (tables: {name in SENSITIVITY: rows}), one row per metric ("effort_rel":
    the effort relative to the paper's setting in the same condition); a colour and marker per condition,
    joint 1 solid, joint 2 dashed, the paper's value dotted, runs that did not finish marked x at the top."""
    names = [n for n in SENSITIVITY if n in tables]
    fig = new_figure(figsize=(3.1 * max(len(names), 1), 3.0 * len(metrics) + 0.8), layout="constrained")
    axs = np.atleast_2d(fig.subplots(len(metrics), max(len(names), 1), squeeze=False))
    for ci, name in enumerate(names):
        series = sensitivity_series(tables[name], name)
        _, xlabel, _, paper = SENSITIVITY[name]
        for ri, m in enumerate(metrics):
            ax = axs[ri, ci]
            for k, (cond, (xs, vals, bad)) in enumerate(series.items()):
                ki = [c for _, c in CONDITIONS].index(cond)
                colour, marker = COND_COLOURS[ki % len(COND_COLOURS)], COND_MARKERS[ki % len(COND_MARKERS)]
                y = vals[m.removesuffix("_rel")]
                if m.endswith("_rel"):
                    at = np.nonzero(np.isclose(xs, paper))[0]
                    y = 100.0 * (y / y[at[0]] - 1.0) if at.size else y * math.nan
                for j, ls in ((0, "-"), (1, "--")):
                    ax.plot(_plot_x(xs), y[:, j], color=colour, ls=ls, marker=marker, ms=3.5, lw=1, mfc="none" if j else colour,
                            label=f"{cond}, joint {j + 1}" if ci == 0 and ri == 0 else None)
                for b in _plot_x(np.asarray(bad, dtype=float)):
                    ax.plot([b], [1.0], marker="x", color=colour, ms=8, transform=ax.get_xaxis_transform(), clip_on=False)
            ax.axvline(paper, color="0.3", ls=":", lw=1)
            ax.set_xscale("log")
            xs_all = np.concatenate([s[0] for s in series.values()]) if series else np.ones(1)
            if np.any(xs_all <= 0):  # sigma = 0 (no leakage): drawn one decade left of the smallest value
                ticks = sorted(set(_plot_x(xs_all).tolist()))
                ax.set_xticks(ticks, ["0" if t0 <= 0 else f"{t0:g}" for t0 in sorted(set(xs_all.tolist()))],
                              fontsize=7, rotation=45)
                ax.minorticks_off()
            if m in ("ss_err", "rms_z1"):
                ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
            if m.endswith("_rel"):
                ax.set_ylabel(f"{METRIC_LABEL[m.removesuffix('_rel')][0].split(',')[0]}: change from the dotted "
                              "value [%]", fontsize=7)
                ax.axhline(0.0, color="0.6", lw=0.6)
                ax.ticklabel_format(axis="y", useOffset=False, style="sci", scilimits=(-2, 3))
            else:
                ax.set_ylabel(f"{_window_text(m, stop_time)} [{METRIC_LABEL[m][1]}]", fontsize=7)
            if ri == len(metrics) - 1:
                ax.set_xlabel(xlabel, fontsize=7)
            if ri == 0:
                ax.set_title(f"{name} ({REFERENCE_TEXT.get(name, 'paper').split(';')[0]}: {paper:g}, dotted)", fontsize=9)
    if names:
        fig.legend(loc="outside lower center", ncol=4, fontsize=7)
    fig.suptitle("Sensitivity of the proposed controller to the network settings and the observer gain: "
                 "steady-state error (top) and change of the control effort from the paper's setting (bottom)\n"
                 f"({stop_time:g} s runs of scenarios/sweeps/sensitivity_*.toml, one column per file; x at the top: a run "
                 "that did not finish)", fontsize=10)
    return fig if path is None else save_figure(fig, path)


def _plot_x(xs):
    """x positions on a log axis: a 0 (sigma = 0) goes one decade left of the smallest positive value."""
    xs = np.asarray(xs, dtype=float)
    pos = xs[xs > 0]
    return np.where(xs > 0, xs, (pos.min() if pos.size else 1.0) / 10.0)


def _g(v: float, d: int = 3) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{d}g}"


def ablation_markdown(rows: list[dict]) -> str:
    variants, conds, cells = ablation_table(rows)
    lines = ["| variant | " + " | ".join(f"max abs z1 [rad], {c}" for c in conds) + " |",
             "|---|" + "---|" * len(conds)]
    for v in variants:
        lines.append(f"| {v} | " + " | ".join(
            (f"{_g(metric(cells[(v, c)], 'ss_err', 1))}, {_g(metric(cells[(v, c)], 'ss_err', 2))}" if (v, c) in cells
             else "-") for c in conds) + " |")
    lines += ["", "| variant | " + " | ".join(f"ss_err / ss_err nominal, {c}" for c in conds[1:]) + " |",
              "|---|" + "---|" * (len(conds) - 1)]
    for v in variants:
        n = cells.get((v, conds[0]))
        lines.append(f"| {v} | " + " | ".join(
            "/".join(_g(metric(cells[(v, c)], "ss_err", j) / metric(n, "ss_err", j), 3) for j in (1, 2))
            if n is not None and (v, c) in cells else "-" for c in conds[1:]) + " |")
    lines += ["", "| variant | peak_tau [N m], nominal | effort [N^2 m^2 s], nominal | effort / full, " + ", ".join(conds) + " |",
              "|---|---|---|---|"]
    for v in variants:
        r = cells.get((v, conds[0]))
        rel = []
        for c in conds:
            full = cells.get(("full", c))
            rel.append("/".join(_g(metric(cells[(v, c)], "effort", j) / metric(full, "effort", j), 4)
                                for j in (1, 2)) if full is not None and (v, c) in cells else "-")
        lines.append(f"| {v} | " + (", ".join(_g(metric(r, "peak_tau", j)) for j in (1, 2)) if r else "-") + " | "
                     + (", ".join(_g(metric(r, "effort", j), 6) for j in (1, 2)) if r else "-") + " | " + "; ".join(rel) + " |")
    lines += ["", "| variant | condition | status | ss_err [rad] | rms_z1 [rad] | peak_tau [N m] | effort [N^2 m^2 s] |",
              "|---|---|---|---|---|---|---|"]
    for v in variants:
        for c in conds:
            r = cells.get((v, c))
            if r is None:
                continue
            cell = [", ".join(_g(metric(r, m, j), 6 if m == "effort" else 3) for j in (1, 2))
                    for m in ("ss_err", "rms_z1", "peak_tau", "effort")]
            lines.append(f"| {v} | {c} | {r.get('status')} | " + " | ".join(cell) + " |")
    return "\n".join(lines)


def sensitivity_markdown(rows: list[dict], name: str) -> str:
    col, xlabel, xf, paper = SENSITIVITY[name]
    conds = [c for _, c in CONDITIONS if any(condition_label(r) == c for r in rows)]
    head = ["| " + xlabel + " | " + " | ".join(f"ss_err [rad], {c}" for c in conds) + " | effort [N^2 m^2 s], nominal |",
            "|---|" + "---|" * (len(conds) + 1)]
    series = sensitivity_series(rows, name)
    xs = sorted({xf(r[col]) for r in rows})
    lines = list(head)
    for xv in xs:
        cells = []
        for c in conds:
            sx, vals, bad = series[c]
            i = int(np.nonzero(sx == xv)[0][0])
            cells.append("did not finish" if xv in bad and not np.isfinite(vals["ss_err"][i]).any() else
                         f"{_g(vals['ss_err'][i, 0])}, {_g(vals['ss_err'][i, 1])}")
        sx, vals, _ = series[conds[0]]
        i = int(np.nonzero(sx == xv)[0][0])
        mark = f" ({REFERENCE_TEXT.get(name, 'paper')})" if xv == paper else ""
        lines.append(f"| {xv:g}{mark} | " + " | ".join(cells) + f" | {_g(vals['effort'][i, 0], 6)}, {_g(vals['effort'][i, 1], 5)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robofmu.robots.ablation",
                                 description="Ablation bar chart, sensitivity plot and tables from the sweep tables "
                                             "(OUT_ROOT/ablation/sweep.csv, OUT_ROOT/sensitivity_<name>/sweep.csv).")
    ap.add_argument("root", help="folder holding the sweeps' output folders")
    ap.add_argument("--figures", required=True, help="where to write ablation.png, sensitivity.png and tables.md")
    ap.add_argument("--stop-time", type=float, default=20.0, help="the sweeps' horizon [s] (for the labels)")
    a = ap.parse_args(argv)
    os.makedirs(a.figures, exist_ok=True)
    md = []
    p = os.path.join(a.root, "ablation", "sweep.csv")
    if os.path.isfile(p):
        rows = read_rows(p)
        print("ablation:", ablation_chart(rows, os.path.join(a.figures, "ablation.png"), a.stop_time), file=sys.stderr)
        md += ["## Ablation (scenarios/sweeps/ablation.toml)", "", ablation_markdown(rows), ""]
    tables = {}
    for name in SENSITIVITY:
        p = os.path.join(a.root, f"sensitivity_{name}", "sweep.csv")
        if os.path.isfile(p):
            tables[name] = read_rows(p)
            md += [f"## Sensitivity: {name} (scenarios/sweeps/sensitivity_{name}.toml)", "",
                   sensitivity_markdown(tables[name], name), ""]
    if tables:
        print("sensitivity:", sensitivity_plot(tables, os.path.join(a.figures, "sensitivity.png"), a.stop_time),
              file=sys.stderr)
    text = "\n".join(md)
    with open(os.path.join(a.figures, "tables.md"), "w") as fh:
        fh.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
