"""The paper scenario (scenarios/paper.toml) from the FMUs, 40 s, default step (about 55 s).

The co-simulation's steady-state error, max|z1| over [30, 40] s, must equal the monolithic CVODES
reference within 10 % (issue 6). The reference is recomputed here from the same Blocks, not copied.
The default (gauss-seidel-pc, h = 2e-4) measured ratios of 1.002/0.988 (proposed) and 1.000/1.000
(comparison).
"""
from __future__ import annotations

import json
import os

import numpy as np

from robofmu.cosim.scenario import run_scenario, signals_for_figures

SCEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenarios")


def _reference_steady_state(kind):
    from robofmu.codegen.config import BuildConfig
    from robofmu.codegen.reference import closed_loop, closed_loop_signals, simulate_cvodes, summary_metrics

    cfg = BuildConfig()
    cl = closed_loop(cfg.plant_block(), cfg.controller_block(kind))
    sig = closed_loop_signals(cl, simulate_cvodes(cl, 40.0, 1e-3))
    return np.asarray(summary_metrics(sig)["max_abs_z1_30_40"])


def test_paper_scenario_40s(tmp_path):
    cache = str(tmp_path / "cache")
    r = run_scenario(os.path.join(SCEN, "paper.toml"), str(tmp_path / "out"), fmu_cache_dir=cache, progress=False, quiet=True)
    assert r.complete
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["complete"] is True
    for label in ("proposed", "comparison"):
        ss = np.asarray(s["controllers"][label]["metrics"]["max_abs_z1_30_40"])
        np.testing.assert_allclose(ss, _reference_steady_state(label), rtol=0.1)
    figs = signals_for_figures(r)
    assert set(figs) == {"proposed", "comparison"}
    for k in ("time", "q", "qd", "xd", "xd_dot", "z1", "tau", "omega", "omega_hat", "W_norm", "eps"):
        assert k in figs["proposed"], k
    assert figs["proposed"]["q"].shape == (40001, 2) and figs["proposed"]["time"].shape == (40001,)
    assert "omega_hat" not in figs["comparison"]
    head = (tmp_path / "out" / "results.csv").open().readline().strip().split(",")
    assert head[0] == "time" and "plant_proposed.q[1]" in head and "comparison.tau[2]" in head
