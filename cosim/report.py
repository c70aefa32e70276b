"""robofmu.cosim.report: what a run reports besides its table: metrics in summary.json and figures.

`report = "auto"` (the default) applies the paper report (robots/report.py: the paper's metrics per
controller loop and Figures 3-10) when the graph has paper loops whose signals were recorded, and
generic plots (cosim/plots.py: every recorded variable, one figure per instance) otherwise;
"paper" insists on the paper report (an error if the graph has no loop), "generic" always draws the
generic plots, "none" draws nothing.  Metric windows follow the scenario's own horizon.
"""
from __future__ import annotations

import os

from ..codegen.errors import RobofmuError


class ReportError(RobofmuError):
    pass


def final_variables(sc, mds) -> list:
    """What the paper report reads at the end of a run: the learned weights x.W of every loop's controller."""
    if sc.report not in ("auto", "paper"):
        return []
    from ..robots.report import find_loops

    out = []
    for c in find_loops(sc.connections, mds):
        if any(v.name.startswith("x.W[") for v in mds[c].modelVariables):
            out.append(f"{c}.x.W")
    return out


def paper_loops(sc, res, mds) -> dict:
    """{controller instance: signal dict} of the graph's paper loops (robots/report.py)."""
    from ..robots.report import add_network_target, find_loops, loop_signals

    out = {}
    for c, info in find_loops(sc.connections, mds).items():
        sig = loop_signals(res, c, info["plant"], info["trajectory"])
        if sig is None:
            continue
        P, C = sc.instances[info["plant"]], sc.instances[c]
        kind = C.model if C.kind == "builtin" else None
        if P.kind == "builtin" and P.model == "plant" and kind and res.time.size:
            try:
                add_network_target(sig, P.build, P.start, kind)
            except RobofmuError:
                pass  # eps is a diagnostic only
        if f"{c}.x.W" in res.final:
            sig["W_final"] = res.final[f"{c}.x.W"]
        sig["_kind"], sig["_plant"] = kind, info["plant"]
        out[c] = sig
    return out


def report_loops(sc, res, mds) -> dict:
    """The paper loops the report covers (paper_loops; none unless report is "auto" or "paper"); a
    ReportError when report = "paper" and the graph has none."""
    loops = paper_loops(sc, res, mds) if sc.report in ("auto", "paper") else {}
    if sc.report == "paper" and not loops:
        raise ReportError(f"{sc.path}: scenario.report = 'paper': the graph has no paper loop (a controller "
                          "with inputs q, qd, xd and outputs tau, z1 fed by a plant with outputs q, qd, tau_f, tau_bias)")
    return loops


def add_metrics(sc, res, summary: dict, loops: dict) -> None:
    """summary["windows"] and summary["controllers"] (the paper metrics per loop, and the CVODES
    reference's when the scenario asks for it)."""
    from ..robots.reference import metric_windows, summary_metrics

    windows = metric_windows(sc.start_time, sc.stop_time)
    summary["windows"] = windows
    for c, sig in loops.items():
        m = None
        if res.time.size >= 2:
            m = summary_metrics(sig, windows=windows)
        summary["controllers"][c] = {"kind": sig.get("_kind"), "plant": sig.get("_plant"), "metrics": m}
    if sc.reference and loops:
        for c, sig in loops.items():
            summary["controllers"][c]["reference_metrics"] = _reference(sc, c, sig, windows)


def start_figures(sc, res, loops: dict, out_dir: str):
    """Start drawing the report's figures into out_dir in forked processes (cosim/plots.py Drawing: its
    wait() returns the paths), or None when there is nothing to draw."""
    if sc.report == "none" or not res.time.size:
        return None
    if loops:
        from ..robots.report import start_paper_figures

        return start_paper_figures(loops, out_dir)
    from .plots import start_generic_figures

    return start_generic_figures(res, out_dir, title=os.path.basename(sc.path))


def apply_reports(sc, res, summary: dict, mds: dict, out_dir: str | None) -> dict:
    """Fill summary["controllers"] (paper metrics per loop), draw figures into out_dir (None: none) and
    wait for them.  cosim/scenario.py run calls the steps itself, to write the results while the figures
    are drawn."""
    loops = report_loops(sc, res, mds)
    drawing = start_figures(sc, res, loops, out_dir) if out_dir is not None else None
    try:
        add_metrics(sc, res, summary, loops)
        figures = drawing.wait() if drawing is not None else []
    except BaseException:
        if drawing is not None:
            drawing.cancel()
        raise
    summary["figures"] = [os.path.basename(f) for f in figures]
    return loops


def _reference(sc, c, sig, windows):
    """CVODES reference metrics of one loop of built-in models with the scenario's start values."""
    from ..robots.config import config_from_dict
    from ..robots.reference import closed_loop_signals, paper_loop, simulate_cvodes, summary_metrics

    C, P = sc.instances[c], sc.instances[sig["_plant"]]
    if C.kind != "builtin" or P.kind != "builtin":
        return {"error": "the reference needs built-in plant and controller models"}
    cfg = config_from_dict(C.build, where="build")
    starts = {"plant": P.start, "controller": C.start}
    for a, b in sc.connections:
        if b.startswith(f"{c}.xd"):
            T = sc.instances[a.split(".", 1)[0]]
            starts["trajectory"] = T.start
        if b.startswith(f"{P.name}.f"):
            starts["disturbance"] = sc.instances[a.split(".", 1)[0]].start
    try:
        cl = paper_loop(cfg, C.model, starts)
        tr = simulate_cvodes(cl, sc.stop_time - sc.start_time, sc.output_interval)
        return summary_metrics(closed_loop_signals(cl, tr), windows=windows)
    except RobofmuError as e:
        return {"error": str(e)}
