"""FMU features beyond plain Co-Simulation (FMI 2.0): tunable parameters, complete model descriptions,
stopTime, logging, input/output derivatives, Model Exchange, directional derivatives, verify's
default checks.  Each is compared with an independent reference: closed-form solutions, central
finite differences through the FMU itself, fmpy's own CVode, hand-written formulas.

Every call into an FMU binary runs in a subprocess (`sc_*` scenarios, see test_fmu_runtime.py).
"""
from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest

import toy_blocks as tb
from isolated import run_isolated

TESTS = os.path.dirname(os.path.abspath(__file__))


@pytest.fixture(scope="session")
def root(tmp_path_factory):
    d = tmp_path_factory.getbasetemp() / "toys"
    d.mkdir(exist_ok=True)
    return str(d)


def fmu(root, tag, v=2):
    return tb.built(root, tag, v)


def run_scenario(name, *args, timeout=90):
    return run_isolated("test_fmu_features", name, *args, timeout=timeout)


# ------------------------------------------------------------------------------------------
# helpers for the scenarios (subprocess side)
# ------------------------------------------------------------------------------------------

def _st(f, *a):
    from fmpy.fmi1 import FMICallException

    try:
        r = f(*a)
        return int(r) if isinstance(r, int) else 0
    except FMICallException as e:
        return e.status


def _inst(d, kind="CoSimulation", loggingOn=False, init=True, start=None, stop=None, name="inst"):
    from robofmu.fmu.verify import LogCapture, load_slave

    md, s = load_slave(d, name, kind)
    cap = LogCapture()
    s.instantiate(callbacks=cap.callbacks, loggingOn=loggingOn)
    s._cap = cap
    vr = {v.name: v.valueReference for v in md.modelVariables}
    if init:
        s.setupExperiment(startTime=0.0, stopTime=stop)
        if start:
            s.setReal([vr[k] for k in start], list(start.values()))
        s.enterInitializationMode()
        s.exitInitializationMode()
        if kind == "ModelExchange":
            s.newDiscreteStates()
            s.enterContinuousTimeMode()
    return md, s, cap, vr


def _raw(s, name, argtypes, *args):
    """Call an FMI function that fmpy's class for this interface type does not bind."""
    from ctypes import c_int

    f = getattr(s.dll, name)
    f.argtypes, f.restype = argtypes, c_int
    return f(*args)


def _snapshot(s):
    st = s.getFMUstate()
    blob = s.serializeFMUstate(st)
    s.freeFMUstate(st)
    return blob


def dc_closed_form(t, V, J=0.01, b=0.1, K=0.01, R=1.0, L=0.5, x0=(0.0, 0.0), ramp=0.0):
    """x = [w, i] of J w' = K i - b w, L i' = V(t) - R i - K w, V(t) = V + ramp t, by the eigen-decomposition
    of the 2x2 system matrix A: x(t) = x_p(t) + T e^(Lambda t) T^-1 (x0 - x_p(0)), with the particular
    solution x_p(t) = -A^-1 B (V + ramp t) - A^-2 B ramp for the ramp input."""
    A = np.array([[-b / J, K / J], [-K / L, -R / L]])
    B = np.array([0.0, 1.0 / L])
    lam, T = np.linalg.eig(A)
    Ai = np.linalg.inv(A)
    t = np.atleast_1d(np.asarray(t, dtype=float))
    xp0 = -Ai @ B * V - Ai @ Ai @ B * ramp
    c = np.linalg.solve(T, np.asarray(x0, dtype=float) - xp0)
    out = []
    for tk in t:
        xp = -Ai @ B * (V + ramp * tk) - Ai @ Ai @ B * ramp
        out.append(xp + (T @ (np.exp(lam * tk) * c)).real)
    return np.array(out)


# ------------------------------------------------------------------------------------------
# scenarios
# ------------------------------------------------------------------------------------------

def sc_tunable(d):
    md, s, cap, vr = _inst(d)
    out = {"var": {n: v.variability for n, v in ((v.name, v) for v in md.modelVariables) if n in ("k[1]", "m[1]")}}
    xs = ["x.q[1]", "x.q[2]", "x.qdot[1]", "x.qdot[2]"]
    for k in range(5):
        s.doStep(k * 1e-3, 1e-3)
    e_before = s.getReal([vr["energy"]])[0]
    out["set_k"] = _st(s.setReal, [vr["k[1]"], vr["kc"]], [6.5, 2.0])
    x = s.getReal([vr[n] for n in xs])
    out["x_after_set"] = x
    out["e_after"] = s.getReal([vr["energy"]])[0]
    out["e_before"] = e_before
    cap.clear()
    out["set_m"] = [_st(s.setReal, [vr["m[1]"]], [3.0]), cap.text(), s.getReal([vr["m[1]"]])[0]]
    s.doStep(5e-3, 1e-3)
    out["x6"] = s.getReal([vr[n] for n in xs])
    out["p"] = s.getReal([v.valueReference for v in md.modelVariables if v.causality == "parameter"])
    s.terminate()
    s.freeInstance()
    # Model Exchange: tunable in eventMode only
    md, s, cap, vr = _inst(d, kind="ModelExchange")
    cap.clear()
    out["me_ctm"] = [_st(s.setReal, [vr["k[1]"]], [5.0]), cap.text()]
    s.enterEventMode()
    out["me_event"] = _st(s.setReal, [vr["k[1]"]], [5.0])
    s.freeInstance()
    return out


def sc_stop_time(d):
    md, s, cap, vr = _inst(d, stop=0.01)
    h = 1e-3
    for k in range(10):
        s.doStep(k * h, h)  # t = k*h, as a master computes it
    t_end = 10 * h
    before = _snapshot(s)
    cap.clear()
    out = {"past": [_st(s.doStep, t_end, h), cap.text()], "unchanged": _snapshot(s) == before,
           "time": s.getRealStatus(2)}
    s.terminate()
    s.freeInstance()
    md, s, cap, vr = _inst(d, stop=None)  # no stopTime: no limit
    out["no_stop"] = [_st(s.doStep, 0.0, 100.0)]
    s.freeInstance()
    from fmpy import simulate_fmu

    r = simulate_fmu(d, stop_time=0.0123, output_interval=1e-3)  # fmpy passes stopTime and ends on it
    out["fmpy_end"] = float(r["time"][-1])
    return out


def sc_logging(d, n):
    import time

    out = {}
    for mode in ("off", "on", "calls", "all"):
        md, s, cap, vr = _inst(d, loggingOn=(mode != "off"), init=False)
        if mode == "calls":
            s.setDebugLogging(True, ["logCalls"])
        elif mode == "all":
            s.setDebugLogging(True, ["logAll"])
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        cap.clear()
        for k in range(n):
            s.doStep(k * 1e-3, 1e-3)
        out[mode] = [len(cap.messages), sorted({c for _, c, _ in cap.messages})]
        s.freeInstance()
    return out


def sc_ramps(d, runs):
    return [sc_ramp(d, *r) for r in runs]


def sc_ramp(d, h, n, V0, slope, mode):
    """dc_motor CS with V(t) = V0 + slope t: mode 'foh' sets du = slope, 'zoh' none, 'zero' sets du = 0,
    'order' sets the derivative before the value."""
    md, s, cap, vr = _inst(d)
    xs = []
    for k in range(n):
        t = k * h
        if mode == "order":
            s.setRealInputDerivatives([vr["V"]], [1], [slope])
            s.setReal([vr["V"]], [V0 + slope * t])
        else:
            s.setReal([vr["V"]], [V0 + slope * t])
            if mode == "foh":
                s.setRealInputDerivatives([vr["V"]], [1], [slope])
            elif mode == "zero":
                s.setRealInputDerivatives([vr["V"]], [1], [0.0])
        s.doStep(t, h)
        xs.append(s.getReal([vr["x.w"], vr["x.i"]]))
    s.freeInstance()
    return xs


def sc_input_derivative_errors(d):
    md, s, cap, vr = _inst(d)
    out = {}
    base = _snapshot(s)
    cases = {"nan": ([vr["tau[1]"]], [1], [float("nan")]), "inf": ([vr["tau[2]"]], [1], [float("inf")]),
             "output": ([vr["q[1]"]], [1], [1.0]), "param": ([vr["k[1]"]], [1], [1.0]),
             "order2": ([vr["tau[1]"]], [2], [1.0]), "order0": ([vr["tau[1]"]], [0], [1.0]),
             "unknown": ([4242], [1], [1.0]), "mixed": ([vr["tau[1]"], vr["tau[2]"]], [1, 1], [0.5, float("nan")])}
    for k, (vrs, order, vals) in cases.items():
        cap.clear()
        out[k] = [_st(s.setRealInputDerivatives, vrs, order, vals), cap.text(), _snapshot(s) == base]
    cap.clear()
    out["outder"] = {}
    for k, (vrs, order) in {"input": ([vr["tau[1]"]], [1]), "order2": ([vr["q[1]"]], [2]),
                            "order0": ([vr["q[1]"]], [0]), "unknown": ([4242], [1])}.items():
        cap.clear()
        out["outder"][k] = [_st(s.getRealOutputDerivatives, vrs, order), cap.text(), _snapshot(s) == base]
    s.freeInstance()
    md, s, cap, vr = _inst(d, kind="ModelExchange")
    cap.clear()
    from ctypes import c_double, c_int, c_size_t, c_void_p

    out["on_me"] = [_raw(s, "fmi2SetRealInputDerivatives", [c_void_p, c_void_p, c_size_t, c_void_p, c_void_p],
                         s.component, None, 0, None, None),
                    _raw(s, "fmi2DoStep", [c_void_p, c_double, c_double, c_int], s.component, 0.0, 1e-3, 1), cap.text()]
    s.freeInstance()
    return out


def sc_output_derivatives(d, steps):
    md, s, cap, vr = _inst(d)
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    res = []
    for k in range(steps):
        s.doStep(k * 1e-2, 1e-2)
        res.append([(k + 1) * 1e-2] + s.getRealOutputDerivatives([vr[n] for n in outs], [1] * len(outs))
                   + s.getReal([vr[n] for n in outs]))
    s.freeInstance()
    return {"names": outs, "res": res}


def sc_filter_output_derivative(d):
    md, s, cap, vr = _inst(d)
    out = []
    for k, (u, du) in enumerate(((0.3, 2.0), (0.1, -1.0), (-0.4, 0.5))):
        s.setReal([vr["u"]], [u])
        s.setRealInputDerivatives([vr["u"]], [1], [du])
        yd = s.getRealOutputDerivatives([vr["y"], vr["dy"]], [1, 1])
        p = s.getReal([vr["K"], vr["T"], vr["x.y"]])
        out.append([u, du] + p + yd)
        s.doStep(k * 1e-2, 1e-2)
    s.freeInstance()
    return out


def sc_me_simulate(d, rtol):
    from fmpy import simulate_fmu

    t = np.linspace(0.0, 2.0, 201)
    me = simulate_fmu(d, fmi_type="ModelExchange", solver="CVode", start_values={"V": 1.0}, stop_time=2.0,
                      output_interval=0.01, relative_tolerance=rtol, output=["w", "i"])
    # fmpy's CS loop steps at the output interval: 1e-3 (RK4, h*|lambda| = 0.01), every 10th sample compared
    cs = simulate_fmu(d, fmi_type="CoSimulation", start_values={"V": 1.0}, stop_time=2.0, output_interval=1e-3,
                      output=["w", "i"])[::10]
    return {"t_me": list(map(float, me["time"])), "me": [list(map(float, me["w"])), list(map(float, me["i"]))],
            "t_cs": list(map(float, cs["time"])), "cs": [list(map(float, cs["w"])), list(map(float, cs["i"]))],
            "t": list(t)}


def sc_me_machine(d):
    md, s, cap, vr = _inst(d, kind="ModelExchange", init=False)
    from ctypes import c_double

    nx = md.numberOfContinuousStates
    buf = (c_double * nx)()
    out = {"nominals": None}
    s.getNominalsOfContinuousStates(buf, nx)
    out["nominals"] = list(buf)
    cap.clear()
    out["deriv_instantiated"] = [_st(s.getDerivatives, buf, nx), cap.text()]
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    out["deriv_init"] = _st(s.getDerivatives, buf, nx)
    s.exitInitializationMode()
    cap.clear()
    out["setx_event"] = [_st(s.setContinuousStates, buf, nx), cap.text()]
    out["newdisc"] = list(s.newDiscreteStates())
    s.enterContinuousTimeMode()
    cap.clear()
    out["nx_wrong"] = [_st(s.getDerivatives, buf, nx - 1), cap.text()]
    cap.clear()
    out["ni_wrong"] = [_st(s.getEventIndicators, buf, 1), cap.text()]
    out["ni_zero"] = _st(s.getEventIndicators, buf, 0)
    bad = (c_double * nx)(*([float("nan")] + [0.0] * (nx - 1)))
    before = _snapshot(s)
    cap.clear()
    out["setx_nan"] = [_st(s.setContinuousStates, bad, nx), cap.text(), _snapshot(s) == before]
    out["settime_nan"] = _st(s.setTime, float("nan"))
    from ctypes import c_int, c_size_t, c_void_p

    out["cs_call"] = [_raw(s, "fmi2DoStep", [c_void_p, c_double, c_double, c_int], s.component, 0.0, 1e-3, 1),
                      _raw(s, "fmi2GetRealOutputDerivatives", [c_void_p, c_void_p, c_size_t, c_void_p, c_void_p],
                           s.component, None, 0, None, None)]
    out["completed"] = list(s.completedIntegratorStep())
    # setReal of a continuous state in continuousTimeMode (FMI 2.0.1 rule 5) and of an output (refused)
    out["set_state"] = _st(s.setReal, [vr["x.q[1]"]], [0.25])
    s.getContinuousStates(buf, nx)
    out["x_after"] = list(buf)
    out["set_der"] = _st(s.setReal, [vr["der(x.q[1])"]], [0.25])
    st = s.getFMUstate()
    blob = s.serializeFMUstate(st)
    s.freeFMUstate(st)
    s.terminate()
    s.freeInstance()
    md2, c, cap2, vr2 = _inst(d)  # a Co-Simulation instance refuses a Model Exchange state
    cap2.clear()
    out["cross_state"] = [_st(c.deSerializeFMUstate, blob), cap2.text()]
    c.freeInstance()
    return out


def sc_jacobians(d, seed):
    """Directional derivatives of the FMU against central finite differences through the FMU itself:
    ME instance (unknowns y, der(x); knowns x, u) and initializationMode (unknowns y, x, der; knowns p, u)."""
    from ctypes import c_double

    rng = np.random.default_rng(seed)
    md, s, cap, vr = _inst(d, kind="ModelExchange")
    nx = md.numberOfContinuousStates
    kinds = {v.name: v for v in md.modelVariables}
    xs = [v.name for v in md.modelVariables if v.name.startswith("x.")]
    us = [v.name for v in md.modelVariables if v.causality == "input"]
    ys = [v.name for v in md.modelVariables if v.causality == "output"]
    ds = [v.name for v in md.modelVariables if v.name.startswith("der(")]
    ps = [v.name for v in md.modelVariables if v.causality == "parameter"]
    buf = (c_double * nx)()
    s.getContinuousStates(buf, nx)
    x = np.array(buf[:]) + 0.1 * rng.standard_normal(nx)
    u = rng.uniform(-0.5, 0.5, len(us))
    t = 0.37

    def evaluate(xv, uv):
        s.setTime(t)
        s.setContinuousStates((c_double * nx)(*xv), nx)
        if us:
            s.setReal([vr[n] for n in us], list(uv))
        return np.array(s.getReal([vr[n] for n in ys + ds]))

    f0 = evaluate(x, u)
    J = np.array([s.getDirectionalDerivative([vr[n] for n in ys + ds], [vr[k]], [1.0]) for k in xs + us]).T
    fd = []
    for j in range(nx + len(us)):
        z = np.concatenate([x, u])
        e = 1e-6 * max(1.0, abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += e
        zm[j] -= e
        fd.append((evaluate(zp[:nx], zp[nx:]) - evaluate(zm[:nx], zm[nx:])) / (2 * e))
    fd = np.array(fd).T
    evaluate(x, u)
    seedv = rng.standard_normal(nx + len(us))
    comb = s.getDirectionalDerivative([vr[n] for n in ys + ds], [vr[k] for k in xs + us], list(seedv))
    # refused calls leave the instance unchanged
    before = _snapshot(s)
    bad = {}
    for key, args in {"unknown_vr": ([99999], [vr[xs[0]]], [1.0]), "known_vr": ([vr[ys[0]]], [77777], [1.0]),
                      "unknown_is_input": ([vr[us[0]]] if us else [vr[ps[0]]], [vr[xs[0]]], [1.0]),
                      "known_is_output": ([vr[ys[0]]], [vr[ys[0]]], [1.0]),
                      "known_is_param": ([vr[ys[0]]], [vr[ps[0]]], [1.0]),
                      "nan_seed": ([vr[ys[0]]], [vr[xs[0]]], [float("nan")])}.items():
        cap.clear()
        bad[key] = [_st(s.getDirectionalDerivative, *args), cap.text(), _snapshot(s) == before]
    s.freeInstance()
    # initializationMode: knowns p and u, through x0 = init(p, u)
    md, s, cap, vr = _inst(d, init=False)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    if us:
        s.setReal([vr[n] for n in us], list(u))
    p0 = np.array(s.getReal([vr[n] for n in ps]))
    unk = ys + xs + ds
    Ji = np.array([s.getDirectionalDerivative([vr[n] for n in unk], [vr[k]], [1.0]) for k in ps + us]).T
    z0 = np.concatenate([p0, u])
    fdi = []
    for j in range(len(z0)):
        e = 1e-6 * max(1.0, abs(z0[j]))
        vals = []
        for sgn in (1, -1):
            z = z0.copy()
            z[j] += sgn * e
            s.setReal([vr[n] for n in ps + us], list(z))
            vals.append(np.array(s.getReal([vr[n] for n in unk])))
        fdi.append((vals[0] - vals[1]) / (2 * e))
    s.freeInstance()
    return {"J": J.tolist(), "fd": fd.tolist(), "f0": f0.tolist(), "comb": comb, "combref": (J @ seedv).tolist(),
            "bad": bad, "Ji": Ji.tolist(), "fdi": np.array(fdi).T.tolist(), "kinds": len(kinds)}


def sc_cs_jacobian(d):
    """CS instance after a few steps: directional derivatives at the instance's own point vs the Block's
    Functions differentiated by central finite differences in Python (CasADi evaluation, no AD)."""
    md, s, cap, vr = _inst(d)
    for k in range(7):
        s.setReal([vr["tau[1]"], vr["tau[2]"]], [0.3 * k, -0.1 * k])
        s.doStep(k * 1e-3, 1e-3)
    xs = [v.name for v in md.modelVariables if v.name.startswith("x.")]
    ys = [v.name for v in md.modelVariables if v.causality == "output"]
    ds = [v.name for v in md.modelVariables if v.name.startswith("der(")]
    us = ["tau[1]", "tau[2]"]
    J = [s.getDirectionalDerivative([vr[n] for n in ys + ds], [vr[k]], [1.0]) for k in xs + us]
    x = s.getReal([vr[n] for n in xs])
    u = s.getReal([vr[n] for n in us])
    p = s.getReal([v.valueReference for v in md.modelVariables if v.causality == "parameter"])
    s.freeInstance()
    return {"J": J, "x": x, "u": u, "p": p, "t": 7e-3}


# ------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------

def test_model_description_complete(root):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    f = fmu(root, "filter")
    md = read_model_description(f["fmu"], validate=True)
    assert (md.author, md.version, md.license, md.copyright) == ("robofmu tests", "2.1", "MIT", "(c) robofmu tests")
    v = {x.name: x for x in md.modelVariables}
    assert v["K"].variability == "tunable" and v["T"].variability == "fixed" and v["K"].min == "0.0"
    assert v["u"].displayUnit == "deg" and v["y"].displayUnit == "deg" and v["x.y"].displayUnit is None
    units = {u.name: u for u in md.unitDefinitions}
    assert [d.name for d in units["rad"].displayUnits] == ["deg"] and units["s"].baseUnit.s == 1
    assert validate_fmu(f["fmu"]) == []
    p = read_model_description(fmu(root, "plant")["fmu"])
    pv = {x.name: x for x in p.modelVariables}
    assert pv["tau[1]"].min == "-50.0" and pv["tau[1]"].max == "50.0" and pv["m[2]"].nominal == "1.0"
    assert pv["x.qdot[2]"].nominal == "4.0" and pv["q[1]"].displayUnit == "deg" and pv["qdot[1]"].displayUnit == "rpm"
    assert pv["energy"].min == "0.0" and pv["energy"].unit == "J"
    bu = {u.name: u.baseUnit for u in p.unitDefinitions}["J"]
    assert (bu.kg, bu.m, bu.s) == (1, 2, -2)


def test_default_experiment_arguments(tmp_path, monkeypatch):
    from fmpy import read_model_description

    from robofmu.codegen.errors import ModelError
    from robofmu.fmu.build import build_fmu
    from robofmu.fmu.spec import make_spec

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")
    r = build_fmu(tb.toy_source(), str(tmp_path / "src.fmu"), step_size=0.02, start_time=1.0, stop_time=3.5,
                  tolerance=1e-8)
    md = read_model_description(r.path)
    de = md.defaultExperiment
    assert (float(de.startTime), float(de.stopTime), float(de.stepSize), float(de.tolerance)) == (1.0, 3.5, 0.02, 1e-8)
    assert md.generationDateAndTime == "1970-01-01T00:00:00Z"
    for kw in ({"tolerance": 0.0}, {"stop_time": 0.0}, {"step_size": float("nan")}):
        with pytest.raises(ModelError):
            make_spec(tb.toy_source(), **kw)


def test_tunable_parameters_settable_after_init(root):
    f = fmu(root, "plant")
    r = run_scenario("sc_tunable", f["dir"])
    assert r["var"] == {"k[1]": "tunable", "m[1]": "fixed"}
    assert r["set_k"] == 0
    # outputs are recomputed with the new parameters: energy from the (unchanged) state, by hand
    q1, q2, qd1, qd2 = r["x_after_set"]
    m = (1.0, 0.5)
    e = 0.5 * (m[0] * qd1 ** 2 + m[1] * qd2 ** 2) + 0.5 * (6.5 * q1 ** 2 + 9.0 * q2 ** 2) + 0.5 * 2.0 * (q1 - q2) ** 2
    assert r["e_after"] == pytest.approx(e, rel=1e-14) and r["e_after"] != r["e_before"]
    assert r["set_m"][0] == 3 and "fmi2SetReal: Variable m[1] is a fixed parameter and cannot be set in state " \
        "stepComplete" in r["set_m"][1] and r["set_m"][2] == 1.0
    # the next step uses the new value: compare with the Block's step at p with k1 = 6.5, kc = 2.0
    block = f["block"]
    p = np.array(r["p"])
    assert p[2] == 6.5 and p[6] == 2.0
    x6 = np.array(block.step(5e-3, 1e-3, r["x_after_set"], [0.0, 0.0], p)).ravel()
    assert np.array_equal(x6, np.array(r["x6"]))
    assert r["me_ctm"][0] == 3 and "tunable parameter and cannot be set in state continuousTimeMode" in r["me_ctm"][1]
    assert r["me_event"] == 0


def test_stop_time_enforced(root):
    r = run_scenario("sc_stop_time", fmu(root, "plant")["dir"])
    assert r["past"][0] == 3 and "fmi2DoStep: the step from t = 0.01" in r["past"][1] and "after stopTime = 0.01" \
        in r["past"][1]
    assert r["unchanged"] and r["time"] == pytest.approx(0.01, abs=1e-15)
    assert r["no_stop"] == [0]
    assert r["fmpy_end"] == pytest.approx(0.0123, abs=1e-12)


def test_logging_costs_nothing_unless_asked(root):
    r = run_scenario("sc_logging", fmu(root, "plant")["dir"], 50)
    assert r["off"] == [0, []]
    assert r["on"] == [0, []]  # loggingOn = true (libcosim) logs no per-call messages
    assert r["calls"][0] == 50 and r["calls"][1] == ["logCalls"]
    assert r["all"][0] == 50 and r["all"][1] == ["logCalls"]
    # the per-call check is a flag test in the wrapper's RF_BEGIN macro
    src = open(os.path.join(os.path.dirname(TESTS), "fmu", "c", "fmi2_wrapper.c")).read()
    assert "if (S->log_mask & RF_LOG_CALLS) rf_log_call(S, #fname);" in src


def test_input_derivatives_first_order_hold_dc_motor(root):
    """V(t) = V0 + s t: with fmi2SetRealInputDerivatives the CS FMU follows the closed-form ramp response to
    RK4 accuracy; without (zero-order hold) it is first-order wrong."""
    d = fmu(root, "dc")["dir"]
    h, n, V0, slope = 0.02, 100, 0.5, 3.0
    t = h * np.arange(1, n + 1)
    exact = dc_closed_form(t, V0, ramp=slope)
    runs = [(h, n, V0, slope, m) for m in ("foh", "zoh", "zero", "order")] + [(h / 2, 2 * n, V0, slope, "foh")]
    foh, zoh, zero, order, foh2 = (np.array(x) for x in run_scenario("sc_ramps", d, runs))
    scale = np.max(np.abs(exact), axis=0)
    e_foh = np.max(np.abs(foh - exact) / scale)
    e_zoh = np.max(np.abs(zoh - exact) / scale)
    assert e_foh < 2e-6, e_foh  # RK4 with stage inputs: O(h^4)
    assert e_zoh > 1e-3 and e_zoh > 500 * e_foh, (e_zoh, e_foh)
    assert np.array_equal(zero, zoh)  # du = 0: the plain step, bit for bit
    assert np.array_equal(order, foh)  # fmi2SetReal does not reset the derivative (FMI 2.0 has no such rule)
    # half the step: the error drops ~16x (fourth order)
    foh2 = foh2[1::2]
    e2 = np.max(np.abs(foh2 - exact) / scale)
    assert 8 < e_foh / e2 < 32, (e_foh, e2)


def test_input_and_output_derivative_errors(root):
    r = run_scenario("sc_input_derivative_errors", fmu(root, "plant")["dir"])
    msgs = {"nan": "Variable tau[1]: derivative value nan is not finite; nothing stored",
            "inf": "tau[2]: derivative value inf is not finite",
            "output": "Variable q[1] (vr 15) is an output: only inputs have derivatives",
            "param": "Variable k[1] (vr 2) is a parameter: only inputs",
            "order2": "Variable tau[1]: derivative order 2 is not supported",
            "order0": "derivative order 0 is not supported", "unknown": "unknown value reference 4242",
            "mixed": "tau[2]: derivative value nan is not finite; nothing stored"}
    for k, frag in msgs.items():
        status, log, unchanged = r[k]
        assert status == 3 and log.startswith("fmi2SetRealInputDerivatives: ") and frag in log, (k, log)
        assert unchanged, k
    for k, frag in {"input": "Variable tau[1] (vr 13) is an input, not an output",
                    "order2": "derivative order 2 is not available (maxOutputDerivativeOrder = 1)",
                    "order0": "derivative order 0 is not available", "unknown": "unknown value reference 4242"}.items():
        status, log, unchanged = r["outder"][k]
        assert status == 3 and log.startswith("fmi2GetRealOutputDerivatives: ") and frag in log and unchanged, k
    assert r["on_me"][:2] == [3, 3]
    assert "fmi2SetRealInputDerivatives: a Co-Simulation function, called on a Model Exchange instance" in r["on_me"][2]
    assert "fmi2DoStep: a Co-Simulation function, called on a Model Exchange instance" in r["on_me"][2]


def test_output_derivatives_exact_for_source_and_states(root):
    # time-only source: dy/dt = a w cos(w t) exactly; z = x is a state: dz/dt = xdot = y
    r = run_scenario("sc_output_derivatives", fmu(root, "source")["dir"], 20)
    assert r["names"] == ["y", "z"]
    a, w, b = 0.7, 3.0, 0.2
    for t, ydot, zdot, y, z in r["res"]:
        assert ydot == pytest.approx(a * w * math.cos(w * t), rel=1e-14, abs=1e-15)
        assert zdot == pytest.approx(a * math.sin(w * t) + b, rel=1e-14) and zdot == pytest.approx(y, rel=1e-14)
    # dc motor: outputs are the states, so their derivatives are the motor equations at the FMU's point
    r = run_scenario("sc_output_derivatives", fmu(root, "dc")["dir"], 10)
    assert r["names"] == ["w", "i"]
    J, bb, K, R, L, V = 0.01, 0.1, 0.01, 1.0, 0.5, 0.0
    for t, wd, idot, w_, i_ in r["res"]:
        assert wd == pytest.approx((K * i_ - bb * w_) / J, rel=1e-13, abs=1e-300)
        assert idot == pytest.approx((V - R * i_ - K * w_) / L, rel=1e-13, abs=1e-300)


def test_output_derivative_with_feedthrough_and_input_derivative(root):
    """toy_filter: dy = (K u - y)/T depends on u directly, so d(dy)/dt = (K du - dy)/T uses the input derivative."""
    rows = run_scenario("sc_filter_output_derivative", fmu(root, "filter")["dir"])
    for u, du, K, T, y, yd, dyd in rows:
        ydot = (K * u - y) / T
        assert yd == pytest.approx(ydot, rel=1e-14)
        assert dyd == pytest.approx((K * du - ydot) / T, rel=1e-13)


def test_model_exchange_dc_motor_cvode_matches_closed_form_and_cs(root):
    d = fmu(root, "dc")["dir"]
    rtol = 1e-8
    r = run_scenario("sc_me_simulate", d, rtol)
    exact_me = dc_closed_form(r["t_me"], 1.0)
    me = np.array(r["me"]).T
    cs = np.array(r["cs"]).T
    assert r["t_me"] == pytest.approx(r["t_cs"], abs=1e-12) and len(r["t_me"]) == 201
    scale = np.max(np.abs(exact_me), axis=0)
    e_me = np.max(np.abs(me - exact_me) / scale)
    e_cs = np.max(np.abs(cs - exact_me) / scale)
    assert e_me < 100 * rtol, e_me  # CVode at rtol 1e-8
    assert e_cs < 1e-9, e_cs  # RK4 at h = 1e-3
    assert np.max(np.abs(me - cs) / scale) < 100 * rtol
    # the closed form itself: w(0) = 0, steady state w = K V / (b R + K^2), i = b V / (b R + K^2)
    ss = dc_closed_form([0.0, 200.0], 1.0)
    assert np.allclose(ss[0], 0.0, atol=1e-15)
    assert ss[1] == pytest.approx([0.01 / (0.1 + 1e-4), 0.1 / (0.1 + 1e-4)], rel=1e-12)


def test_model_exchange_state_machine(root):
    r = run_scenario("sc_me_machine", fmu(root, "plant")["dir"])
    assert r["nominals"] == [1.0, 1.0, 2.0, 4.0]
    assert r["deriv_instantiated"][0] == 3 and "illegal call sequence: called in state instantiated" in \
        r["deriv_instantiated"][1]
    assert r["deriv_init"] == 0
    assert r["setx_event"][0] == 3 and "fmi2SetContinuousStates: illegal call sequence: called in state eventMode" \
        in r["setx_event"][1]
    assert r["newdisc"] == [False, False, False, False, False, 0.0]
    assert r["nx_wrong"][0] == 3 and "nx = 3, but this FMU has 4 continuous states" in r["nx_wrong"][1]
    assert r["ni_wrong"][0] == 3 and "ni = 1, but this FMU has 0 event indicators" in r["ni_wrong"][1]
    assert r["ni_zero"] == 0
    assert r["setx_nan"][0] == 3 and "x[0] (x.q[1]) = nan is not finite; states unchanged" in r["setx_nan"][1]
    assert r["setx_nan"][2] and r["settime_nan"] == 3
    assert r["cs_call"] == [3, 3] and r["completed"] == [False, False]
    assert r["set_state"] == 0 and r["x_after"][0] == 0.25 and r["set_der"] == 3
    assert r["cross_state"][0] == 3 and "belongs to a Model Exchange instance; this is a Co-Simulation" in \
        r["cross_state"][1]


@pytest.mark.parametrize("tag", ["plant", "ctrl", "dc"])
def test_directional_derivatives_match_finite_differences(root, tag):
    r = run_scenario("sc_jacobians", fmu(root, tag)["dir"], 3)
    J, fd = np.array(r["J"]), np.array(r["fd"])
    scale = max(1.0, np.max(np.abs(J)))
    assert np.max(np.abs(J - fd)) < 1e-6 * scale, np.max(np.abs(J - fd))
    assert np.allclose(r["comb"], r["combref"], rtol=1e-12, atol=1e-12 * scale)
    Ji, fdi = np.array(r["Ji"]), np.array(r["fdi"])
    assert np.max(np.abs(Ji - fdi)) < 1e-6 * max(1.0, np.max(np.abs(Ji)))
    for key, frag in {"unknown_vr": "unknown value reference 99999 (vUnknown_ref[0])",
                      "known_vr": "unknown value reference 77777 (vKnown_ref[0])",
                      "unknown_is_input": "not an unknown in state continuousTimeMode",
                      "known_is_output": "is an output, not a known in state continuousTimeMode",
                      "known_is_param": "is a parameter, not a known in state continuousTimeMode",
                      "nan_seed": "dvKnown[0] = nan"}.items():
        status, log, unchanged = r["bad"][key]
        assert status == 3 and log.startswith("fmi2GetDirectionalDerivative: ") and frag in log and unchanged, (key,
                                                                                                                log)


def test_directional_derivatives_co_simulation(root):
    f = fmu(root, "plant")
    r = run_scenario("sc_cs_jacobian", f["dir"])
    out = f["block"].output
    der = f["block"].deriv

    def g(z):
        x, u = z[:4], z[4:]
        return np.concatenate([np.array(out(r["t"], x, u, r["p"])).ravel(), np.array(der(r["t"], x, u, r["p"])).ravel()])

    z0 = np.concatenate([r["x"], r["u"]])
    fd = []
    for j in range(z0.size):
        e = 1e-6 * max(1.0, abs(z0[j]))
        zp, zm = z0.copy(), z0.copy()
        zp[j] += e
        zm[j] -= e
        fd.append((g(zp) - g(zm)) / (2 * e))
    assert np.max(np.abs(np.array(r["J"]) - np.array(fd))) < 1e-6 * max(1.0, np.max(np.abs(fd)))


# ------------------------------------------------------------------------------------------
# verify: the FMU's own defaults
# ------------------------------------------------------------------------------------------

def _rezip(src_fmu, dst_fmu, replace: dict):
    with zipfile.ZipFile(src_fmu) as zin, zipfile.ZipFile(dst_fmu, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = replace.get(item.filename, zin.read(item.filename))
            zout.writestr(item, data)


def test_verify_detects_edited_xml_start_value(root, tmp_path):
    from robofmu.fmu.verify import format_report, verify_fmu

    f = fmu(root, "plant")
    xml = zipfile.ZipFile(f["fmu"]).read("modelDescription.xml").decode()
    line = re.search(r'<ScalarVariable name="k\[1\]".*', xml).group(0)
    assert 'start="4.0"' in line
    tampered = xml.replace(line, line.replace('start="4.0"', 'start="4.5"'))
    bad = tmp_path / "xml_tampered.fmu"
    _rezip(f["fmu"], bad, {"modelDescription.xml": tampered.encode()})
    r = verify_fmu(f["block"], str(bad), n_random=1, duration=0.01)
    assert not r.ok, format_report(r)
    assert r.quantities["xml_start"].max_err > 0.1 and "k[1]" in r.quantities["xml_start"].worst
    others = {k: q.max_err for k, q in r.quantities.items() if k != "xml_start"}
    assert max(others.values()) == 0.0 and not r.failures  # the binary itself is unchanged


def test_verify_detects_default_changed_in_sources_and_rebuilt(root, tmp_path):
    from robofmu.fmu.build import compile_sources
    from robofmu.fmu.verify import format_report, verify_fmu

    f = fmu(root, "plant")
    work = tmp_path / "tree"
    shutil.copytree(f["dir"], work)
    model_c = (work / "sources" / "model.c").read_text()
    table = re.search(r"const double rf_p_start\[13\] = \{[^}]*\};", model_c).group(0)
    assert "4.0, 9.0" in table
    (work / "sources" / "model.c").write_text(model_c.replace(table, table.replace("4.0, 9.0", "4.0, 9.5")))
    so = work / "binaries" / "linux64" / "toy_plant.so"
    so.unlink()
    compile_sources(str(work / "sources"), ["fmi2_wrapper.c", "model.c", "toy_plant_casadi.c"],
                    ["toy_plant_casadi.c"], str(so), str(tmp_path / "obj"), ["-Werror"])
    bad = tmp_path / "rebuilt.fmu"
    _rezip(f["fmu"], bad, {"binaries/linux64/toy_plant.so": so.read_bytes()})
    r = verify_fmu(f["block"], str(bad), n_random=1, duration=0.01)
    text = format_report(r)
    assert not r.ok, text
    assert r.quantities["defaults"].max_err > 1e-6, text
    assert r.quantities["xml_start"].max_err == 0.0  # the XML still says 9.0
    # every case that sets all parameters explicitly cannot see it
    assert r.quantities["state"].max_err == 0.0 and r.quantities["init"].max_err == 0.0
