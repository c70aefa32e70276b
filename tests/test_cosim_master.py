"""Co-simulation master and scenario files: validation, failure handling, convergence of both orderings.

FMUs are built once per session into a temporary cache (ROBOFMU_CACHE), about 5 s.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from robofmu.codegen.errors import RobofmuError
from robofmu.cosim.scenario import ScenarioError, parse_scenario, run_scenario

HERE = os.path.dirname(os.path.abspath(__file__))
SCEN = os.path.join(os.path.dirname(HERE), "scenarios")


@pytest.fixture(scope="session")
def cache(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("fmucache"))
    from robofmu.cosim.fmucache import fmu_for

    for role in ("plant", "proposed", "comparison"):
        fmu_for({}, role, d)
    return d


@pytest.fixture(scope="session")
def reference_2s():
    """CVODES monolithic reference, paper setup, 2 s (both controllers)."""
    from robofmu.codegen.config import BuildConfig
    from robofmu.codegen.reference import closed_loop, closed_loop_signals, simulate_cvodes

    cfg = BuildConfig()
    out = {}
    for kind in ("proposed",):
        cl = closed_loop(cfg.plant_block(), cfg.controller_block(kind))
        out[kind] = closed_loop_signals(cl, simulate_cvodes(cl, 2.0, 1e-3))
    return out


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


BASE = """
[scenario]
stop_time = 1.0
step = 1e-3
{extra}
[controllers.proposed]
{ctrl}
"""


def scen(tmp_path, extra="", ctrl="", tail=""):
    return write(tmp_path, BASE.format(extra=extra, ctrl=ctrl) + tail)


# ---------------------------------------------------------------------------------------------
# validation: every bad input fails before simulating, naming file, key and value




BAD_PARSE = [
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\nstpe = 2e-3\n[controllers.proposed]\n', "scenario.stpe", "0.002"),
    ('[scenario]\nstop_time = 1.0\nstep = 0.0\n[controllers.proposed]\n', "scenario.step", "0.0"),
    ('[scenario]\nstop_time = 1.0\nstep = -1e-3\n[controllers.proposed]\n', "scenario.step", "-0.001"),
    ('[scenario]\nstop_time = -2.0\nstep = 1e-3\n[controllers.proposed]\n', "scenario.stop_time", "-2.0"),
    ('[scenario]\nstop_time = 1.0\nstep = 3e-1\n[controllers.proposed]\n', "scenario.step", "0.3"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\nordering = "sideways"\n[controllers.proposed]\n', "scenario.ordering", "sideways"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[plant]\nfmu = "missing_plant.fmu"\n[controllers.proposed]\n', "plant.fmu", "missing_plant.fmu"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[controllers.proposed]\nkind = "pid"\n', "controllers.proposed.kind", "pid"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[controllers.proposed]\ngain = 3\n', "controllers.proposed.gain", "3"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[build.controller]\nK9 = 3\n[controllers.proposed]\n', "build", "K9"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\nconnections = [["robot.q", "controller.q"]]\n[controllers.proposed]\n', "scenario.connections", "robot.q"),
    ('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[plant.start]\nq0 = "high"\n[controllers.proposed]\n', "plant.start.q0", "high"),
]


@pytest.mark.parametrize("text, key, value", BAD_PARSE)
def test_bad_scenario_fails_before_anything(tmp_path, text, key, value):
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(p)
    msg = str(ei.value)
    assert isinstance(ei.value, RobofmuError)
    assert p in msg and key in msg and value in msg, msg


BAD_FMU = [
    ('connections = [["plant.qq", "controller.q"], ["plant.qd", "controller.qd"], ["controller.tau", "plant.tau"]]',
     "", "scenario.connections", "qq"),
    ('connections = [["plant.q", "controller.q"], ["plant.qd", "controller.qd"], ["controller.tau", "plant.q"]]',
     "", "scenario.connections", "causality"),
    ('connections = [["controller.q", "plant.tau"], ["plant.qd", "controller.qd"]]', "", "scenario.connections", "controller.q"),
    ('connections = [["plant.q", "controller.q"], ["plant.qd", "controller.qd"]]', "", "scenario.connections",
     "plant.tau[1] is neither connected nor given a start value"),
    ('', "start = { K7 = 1.0 }", "controllers.proposed.start.K7", "1.0"),
    ('', "start = { z1 = 1.0 }", "controllers.proposed.start.z1", "causality"),
    ('record = ["plant.nothing"]', "", "scenario.record", "plant.nothing"),
]


@pytest.mark.parametrize("extra, ctrl, key, value", BAD_FMU)
def test_bad_connections_fail_before_simulating(tmp_path, cache, extra, ctrl, key, value):
    p = scen(tmp_path, extra, ctrl)
    out = tmp_path / "out"
    with pytest.raises(ScenarioError) as ei:
        run_scenario(p, str(out), fmu_cache_dir=cache, progress=False, quiet=True)
    msg = str(ei.value)
    assert p in msg and key in msg and value in msg, msg
    assert not out.exists()  # nothing simulated, nothing written


def test_unconnected_input_with_start_value_is_fine(tmp_path, cache):
    p = scen(tmp_path, 'stop_time = 0.05\nconnections = [["plant.q", "controller.q"], ["plant.qd", "controller.qd"]]',
             tail="[plant.start]\ntau = [0.0, 0.0]\n")
    p = write(tmp_path, open(p).read().replace("stop_time = 1.0\n", ""), "s2.toml")
    r = run_scenario(p, str(tmp_path / "o"), fmu_cache_dir=cache, progress=False, quiet=True)
    assert r.complete


# ---------------------------------------------------------------------------------------------
# failure mid-run: partial results written, marked incomplete


def test_blow_up_stops_run_and_writes_partial_results(tmp_path, cache):
    # K2 = 300 makes the explicit coupling unstable at h = 1 ms: it grows ~8x per step
    p = scen(tmp_path, "", "start = { K2 = [300, 300] }")
    out = tmp_path / "out"
    r = run_scenario(p, str(out), fmu_cache_dir=cache, progress=False, quiet=True)
    assert not r.complete
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False
    e = s["controllers"]["proposed"]
    assert e["complete"] is False
    msg = e["message"]
    assert ("blew up" in msg or "fmi2Discard" in msg or "fmi2Error" in msg) and "t = " in msg
    assert ("plant_proposed" in msg or "proposed" in msg)
    assert 0 < e["t_last"] < 1.0
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0].startswith("time,plant_proposed.q[1]")
    assert 2 <= len(rows) - 1 < 1001


def test_discard_status_is_caught(tmp_path, cache):
    """A bound so large that only non-finite values (the FMU's fmi2Discard or a NaN output) stop the run."""
    p = scen(tmp_path, "bound = 1e300", "start = { K2 = [1e4, 1e4] }")
    r = run_scenario(p, str(tmp_path / "out"), fmu_cache_dir=cache, progress=False, quiet=True)
    msg = r.summary["controllers"]["proposed"]["message"]
    assert not r.complete
    assert ("fmi2Discard" in msg or "non-finite" in msg) and "plant_proposed" in msg and "t = " in msg, msg


# ---------------------------------------------------------------------------------------------
# accuracy and convergence against the monolithic CVODES reference (2 s)


def _errors(tmp_path, cache, ref, ordering, h, T=2.0):
    r = run_scenario(os.path.join(SCEN, "paper.toml"), str(tmp_path / f"{ordering}_{h:g}"), fmu_cache_dir=cache,
                     progress=False, quiet=True, overrides={"stop_time": T, "step": h, "ordering": ordering})
    # the comparison run is not needed here; proposed only
    sig = r.signals["proposed"]
    assert r.runs["proposed"].complete, r.runs["proposed"].message
    idx = np.rint(sig["time"] / 1e-3).astype(int)
    late = sig["time"] >= 0.5
    return (float(np.abs(sig["q"] - ref["q"][idx]).max()), float(np.abs(sig["tau"] - ref["tau"][idx])[late].max()))


def test_paper_scenario_matches_reference_short(tmp_path, cache, reference_2s):
    eq, et = _errors(tmp_path, cache, reference_2s["proposed"], "gauss-seidel", 1e-3)
    # docs/cosim.md: first order, max |q error| ~ 1.05 h over [0, 40] s
    assert eq < 2e-3 and et < 5e-2, (eq, et)


@pytest.mark.parametrize("ordering, h", [("gauss-seidel", 1e-3), ("jacobi", 2e-4), ("gauss-seidel-pc", 5e-4)])
def test_orderings_converge(tmp_path, cache, reference_2s, ordering, h):
    ref = reference_2s["proposed"]
    e1, _ = _errors(tmp_path, cache, ref, ordering, h, T=1.0)
    e2, _ = _errors(tmp_path, cache, ref, ordering, h / 2, T=1.0)
    order = math.log2(e1 / e2)
    expect = 2.0 if ordering.endswith("-pc") else 1.0
    assert order > expect - 0.3, (ordering, e1, e2, order)


# --------------------------------------------------------------------------------------------
# the compiled inner loop (cosim/c/stepper.c) against the Python reference loop


@pytest.mark.parametrize("ordering, h, t_end", [("gauss-seidel", 1e-3, 2.0), ("jacobi", 2e-4, 1.0),
                                                ("gauss-seidel-pc", 2e-4, 1.0)])
def test_compiled_loop_is_bit_identical_to_python_loop(ordering, h, t_end):
    from robofmu.cosim import cstep
    from robofmu.cosim.fmucache import fmu_for
    from robofmu.cosim.master import InstanceSpec, Master

    assert cstep.load() is not None  # gcc is a requirement of robofmu; the C loop must build
    pl, pc = fmu_for({}, "plant"), fmu_for({}, "proposed")
    conns = [("plant.q", "ctrl.q"), ("plant.qd", "ctrl.qd"), ("ctrl.tau", "plant.tau")]
    rec = ["plant.q", "plant.qd", "ctrl.tau", "ctrl.omega_hat", "ctrl.W_norm"]
    runs = [Master([InstanceSpec("plant", pl), InstanceSpec("ctrl", pc)], conns, h, t_end, ordering=ordering,
                   record=rec, record_every=3, compiled=c).run() for c in (False, True)]
    a, b = runs
    assert a.complete and b.complete and a.steps == b.steps
    assert np.array_equal(a.time, b.time) and np.array_equal(a.data, b.data)
    assert a.data.shape[0] == int(round(t_end / h)) // 3 + 1 + (1 if int(round(t_end / h)) % 3 else 0)


def test_compiled_loop_reports_a_blow_up_like_the_python_loop():
    from robofmu.cosim.fmucache import fmu_for
    from robofmu.cosim.master import InstanceSpec, Master

    pl, pc = fmu_for({}, "plant"), fmu_for({}, "proposed")
    conns = [("plant.q", "ctrl.q"), ("plant.qd", "ctrl.qd"), ("ctrl.tau", "plant.tau")]
    # Jacobi at 1 ms is beyond its stability limit (docs/cosim.md): it blows up within 0.05 s
    a, b = (Master([InstanceSpec("plant", pl), InstanceSpec("ctrl", pc)], conns, 1e-3, 0.2, ordering="jacobi",
                   record=["plant.q", "ctrl.tau"], compiled=c).run() for c in (False, True))
    assert not a.complete and not b.complete
    assert a.message == b.message and "blew up" in a.message
    assert a.steps == b.steps and np.array_equal(a.data, b.data, equal_nan=True)
