"""The paper scenario (scenarios/paper.toml) from the FMUs, 40 s, default step (about 15 s).

Steady-state error max|z1| over [30, 40] s, monolithic CVODES reference (codegen/reference.py):
proposed [2.32e-6, 8.41e-7], comparison [7.28e-4, 2.30e-4].  At the default h = 1 ms the
zero-order-hold coupling adds an O(h) error (docs/cosim.md): measured proposed [3.73e-5, 3.43e-5],
comparison [1.88e-3, 8.82e-4].  This test pins those numbers (to 10 %) so a change is noticed.
"""
from __future__ import annotations

import json
import os

import numpy as np

from robofmu.cosim.scenario import run_scenario, signals_for_figures

SCEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenarios")
MEASURED = {"proposed": [3.73e-5, 3.43e-5], "comparison": [1.88e-3, 8.82e-4]}
REFERENCE = {"proposed": [2.32e-6, 8.41e-7], "comparison": [7.28e-4, 2.30e-4]}


def test_paper_scenario_40s(tmp_path):
    cache = str(tmp_path / "cache")
    r = run_scenario(os.path.join(SCEN, "paper.toml"), str(tmp_path / "out"), fmu_cache_dir=cache, progress=False, quiet=True)
    assert r.complete
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["complete"] is True
    for label in ("proposed", "comparison"):
        ss = np.asarray(s["controllers"][label]["metrics"]["max_abs_z1_30_40"])
        np.testing.assert_allclose(ss, MEASURED[label], rtol=0.1)
        assert np.all(ss > np.asarray(REFERENCE[label]))  # the coupling error is not below the reference
    figs = signals_for_figures(r)
    assert set(figs) == {"proposed", "comparison"}
    for k in ("time", "q", "qd", "xd", "xd_dot", "z1", "tau", "omega", "omega_hat", "W_norm", "eps"):
        assert k in figs["proposed"], k
    assert figs["proposed"]["q"].shape == (40001, 2) and figs["proposed"]["time"].shape == (40001,)
    assert "omega_hat" not in figs["comparison"]
    head = (tmp_path / "out" / "results.csv").open().readline().strip().split(",")
    assert head[0] == "time" and "plant_proposed.q[1]" in head and "comparison.tau[2]" in head
