"""The paper's three FMUs (plant, proposed and comparison controller) built by robofmu.robots.project.

One build of the three FMUs per session (with -Werror), shared by every test.  Everything that
loads an FMU binary runs in a subprocess with a timeout (a crash in C fails one test, not pytest):
each `sc_*` function is a scenario executed by `run_scenario` in a fresh interpreter and returns
JSON-able observations; the tests assert.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import zipfile

import pytest

from isolated import run_isolated

TESTS = os.path.dirname(os.path.abspath(__file__))
STEMS = ("plant", "controller_proposed", "controller_comparison", "trajectory", "disturbance")
MISMATCH_TOML = '[model]\npreset = "paper_2link"\nmass_scale = 1.3\n'


def run_scenario(name: str, *args, timeout: float = 120):
    return run_isolated("test_fmu_paper", name, *args, timeout=timeout)


# ------------------------------------------------------------------------------------------
# scenarios (executed in the subprocess)
# ------------------------------------------------------------------------------------------

def _instance(fmu_path, start=None, name="inst"):
    from fmpy import extract
    from robofmu.fmu.verify import LogCapture, load_slave

    d = extract(fmu_path)
    md, s = load_slave(d, name)
    cap = LogCapture()
    s.instantiate(callbacks=cap.callbacks)
    s._cap = cap
    s.setupExperiment(startTime=0.0)
    if start:
        s.setReal(list(start), list(start.values()))
    s.enterInitializationMode()
    s.exitInitializationMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return md, s, vr


U_NAMES = ("q[1]", "q[2]", "qd[1]", "qd[2]", "xd[1]", "xd[2]", "xd_dot[1]", "xd_dot[2]", "xd_ddot[1]", "xd_ddot[2]")


def _trajectory(t):
    """The paper's x_d(t) = [0.14 sin(0.5 t), 0.14 cos(0.5 t)] and its first two derivatives."""
    return [0.14 * math.sin(0.5 * t), 0.14 * math.cos(0.5 * t), 0.07 * math.cos(0.5 * t), -0.07 * math.sin(0.5 * t),
            -0.035 * math.sin(0.5 * t), -0.035 * math.cos(0.5 * t)]


def _u(k):
    """Controller inputs [q, qd, x_d, x_d', x_d''] at step k: the measurement near the desired trajectory (so that
    the RBF inputs stay near the centres and the weights adapt visibly)."""
    t = 1e-3 * k
    xd = _trajectory(t)
    return [xd[0] + 0.05 * math.sin(7.0 * t), xd[1] - 0.04 * math.cos(5.0 * t),
            xd[2] + 0.35 * math.cos(7.0 * t), xd[3] + 0.2 * math.sin(5.0 * t)] + xd


def _steps(s, vr, vr_all, k0, n, t, h=1e-3):
    vr_u = [vr[n] for n in U_NAMES]
    rec = []
    for k in range(k0, k0 + n):
        s.setReal(vr_u, _u(k))
        s.doStep(t, h)
        t += h
        rec.append(s.getReal(vr_all))
    return rec, t


def sc_verify_all(out_dir):
    from robofmu.robots.project import verify_all
    from robofmu.fmu.verify import format_report

    reports = verify_all(out_dir, n_random=5, duration=2.0)
    return {"text": format_report(reports),
            "reports": [{"id": r.model_identifier, "ok": r.ok, "max_err": r.max_err, "bit": r.bit_identical,
                         "failures": r.failures, "steps": r.steps,
                         "compared": {k: q.compared for k, q in r.quantities.items()}} for r in reports]}


def sc_simulate_alone(out_dir):
    from fmpy import simulate_fmu

    out = {}
    r = simulate_fmu(os.path.join(out_dir, "plant.fmu"), stop_time=0.5, step_size=1e-3, output_interval=1e-3,
                     start_values={"tau[1]": 1.0, "tau[2]": -0.5})
    out["plant"] = {n: [float(r[n][0]), float(r[n][-1])] for n in ("time", "q[1]", "q[2]", "qd[1]")}
    for stem in ("controller_proposed", "controller_comparison"):
        r = simulate_fmu(os.path.join(out_dir, stem + ".fmu"), stop_time=0.5, step_size=1e-3, output_interval=1e-3,
                         start_values={"q[1]": 0.1, "q[2]": 0.2, "qd[1]": 0.0, "qd[2]": 0.0},
                         output=["tau[1]", "tau[2]", "W_norm[1]", "W_norm[2]"])
        out[stem] = {n: [float(v) for v in (r[n][0], r[n][-1])] for n in r.dtype.names}
        out[stem]["finite"] = bool(all(math.isfinite(float(v)) for n in r.dtype.names for v in r[n]))
    return out


def sc_controller_state(out_dir):
    """FMU state get/set/serialize of the proposed controller after 300 varying steps; tau vs Block."""
    import numpy as np
    from robofmu.robots.project import blocks_from_config

    md, s, vr = _instance(os.path.join(out_dir, "controller_proposed.fmu"))
    vr_u = [vr[n] for n in U_NAMES]
    names = [v.name for v in md.modelVariables if v.causality in ("output", "local")]
    vr_all = [vr[n] for n in names]
    x_names = [n for n in names if n.startswith("x.")]
    _, t = _steps(s, vr, vr_all, 0, 300, 0.0)
    xa = s.getReal([vr[n] for n in x_names])
    w = [v for n, v in zip(x_names, xa) if n.startswith("x.W[")]
    st = s.getFMUstate()
    a, ta = _steps(s, vr, vr_all, 300, 100, t)
    s.setFMUstate(st)
    x_restored = s.getReal([vr[n] for n in x_names])
    b, tb = _steps(s, vr, vr_all, 300, 100, t)
    blob = s.serializeFMUstate(st)
    s.freeFMUstate(st)
    st2 = s.deSerializeFMUstate(blob)
    s.setFMUstate(st2)
    x_deser = s.getReal([vr[n] for n in x_names])
    c, tc = _steps(s, vr, vr_all, 300, 100, t)
    s.freeFMUstate(st2)
    # tau from the FMU vs the Block's output Function at the same (t, x, u, p)
    blk = blocks_from_config({})["controller_proposed"]
    u = [0.37, -0.41, 1.3, -0.7] + _trajectory(tc)
    s.setReal(vr_u, u)
    y_fmu = s.getReal([vr[v.name] for v in md.modelVariables if v.causality == "output"])
    x_now = np.array(s.getReal([vr[n] for n in x_names]))
    y_ref = np.array(blk.output(tc, x_now, np.array(u), blk.p0())).ravel()
    s.terminate()
    s.freeInstance()
    return {"w_max": float(np.max(np.abs(w))), "w_nonzero": int(np.sum(np.abs(w) > 1e-9)), "n_w": len(w),
            "obs": [v for n, v in zip(x_names, xa) if n.startswith("x.gamma_obs")],
            "xi": [v for n, v in zip(x_names, xa) if n.startswith("x.xi")],
            "get_set_same": a == b, "deser_same": a == c, "t": [ta, tb, tc],
            "x_restored_same": x_restored == xa, "x_deser_same": x_deser == xa, "blob_len": len(blob),
            "y_fmu": list(y_fmu), "y_ref": y_ref.tolist(), "y_names": [v.name for v in md.modelVariables
                                                                       if v.causality == "output"]}


def sc_mismatch(paper_fmu, mismatch_fmu, p_mismatch_names, p_mismatch_values):
    """tau of the paper and the mismatched controller at the same inputs; then the paper FMU with the
    mismatched parameter values."""
    u = [0.3, -0.2, 0.5, -0.4] + _trajectory(0.0)
    out = {}
    for key, path, start in (("paper", paper_fmu, None), ("mismatch", mismatch_fmu, None),
                             ("paper_with_mismatch_params", paper_fmu, dict(zip(p_mismatch_names, p_mismatch_values)))):
        md, s, vr = _instance(path)
        if start:
            s.terminate()
            s.freeInstance()
            md, s, vr = _instance(path, start={vr[n]: v for n, v in start.items()})
        s.setReal([vr[n] for n in U_NAMES], u)
        taus = [s.getReal([vr["tau[1]"], vr["tau[2]"]])]
        for k in range(10):
            s.doStep(k * 1e-3, 1e-3)
            taus.append(s.getReal([vr["tau[1]"], vr["tau[2]"]]))
        out[key] = taus
        s.terminate()
        s.freeInstance()
    return out


# ------------------------------------------------------------------------------------------
# fixtures
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def paper(tmp_path_factory):
    from robofmu.robots.project import build_all

    out = tmp_path_factory.mktemp("paper_fmus")
    results = build_all(str(out), None, jobs=2, extra_cflags=["-Werror"])
    return str(out), results


@pytest.fixture(scope="session")
def controller_state(paper):
    return run_scenario("sc_controller_state", paper[0])


# ------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------

def test_build_all_writes_fmus_and_build_json(paper):
    from robofmu.robots.project import read_build_json

    out, results = paper
    assert list(results) == list(STEMS)
    data = read_build_json(out)
    assert data["config"] == {} and data["config_path"] is None
    assert data["step_size"] == data["default_experiment"]["step_size"] == 1e-4  # the computed Jacobi-safe step
    assert data["tools"]["cflags"].endswith("-O2 -fPIC -fvisibility=hidden -O3 -Werror")
    for stem in STEMS:
        r = results[stem]
        assert os.path.isfile(os.path.join(out, stem + ".fmu"))
        e = data["fmus"][stem]
        assert e["guid"] == r.guid and e["model_identifier"] == stem and e["file"] == stem + ".fmu"
        assert e["c_bytes"] == r.c_bytes > 0 and e["compile_seconds"] > 0
        assert r.compiler_warnings == ""  # -Wall -Wextra -pedantic -Werror, only -Wno-unused-parameter on casadi.c
    # x = [xi, W (256 x 2), gamma_obs]; u = [q, qd, xd, xd_dot, xd_ddot]; p: gains, nominal model, W0, ...
    assert data["fmus"]["controller_proposed"]["sizes"] == {"nx": 516, "nu": 10, "np": 540, "ny": 18}
    assert not [f for f in os.listdir(out) if f.endswith(".part")]
    # compact C: the mapped RBF node and the MX calls of deriv keep the controller (with its Model Exchange,
    # directional-derivative, output-derivative and input-ramp functions) below 500 kB
    assert results["controller_proposed"].c_bytes < 500_000


def test_verify_all_bit_identical(paper):
    r = run_scenario("sc_verify_all", paper[0], timeout=240)
    assert len(r["reports"]) == len(STEMS), r["text"]
    for rep in r["reports"]:
        assert rep["ok"], r["text"]
        assert rep["max_err"] <= 1e-12, r["text"]
        assert rep["steps"] >= 5 * 5 + 2000  # random cases + the 2 s trajectory (+ the FMU's own defaults)
        assert rep["compared"]["output"] > 0
        assert rep["compared"]["state"] > 0 or rep["id"] in ("trajectory", "disturbance")  # sources have no state
    print(r["text"])


def test_verify_all_reports_stale_guid(paper, tmp_path):
    from robofmu.robots.project import BUILD_JSON, read_build_json, verify_all

    out = paper[0]
    for f in ("plant.fmu", BUILD_JSON):
        shutil.copyfile(os.path.join(out, f), tmp_path / f)
    data = read_build_json(str(tmp_path))
    data["fmus"]["plant"]["guid"] = "{00000000-0000-5000-8000-000000000000}"
    data["fmus"] = {"plant": data["fmus"]["plant"]}
    (tmp_path / BUILD_JSON).write_text(json.dumps(data))
    # files build.json does not list: a faithful copy, a copy with a changed default, junk, a foreign model
    shutil.copyfile(os.path.join(out, "plant.fmu"), tmp_path / "plant_copy.fmu")
    with zipfile.ZipFile(os.path.join(out, "plant.fmu")) as zi, \
            zipfile.ZipFile(tmp_path / "plant_tampered.fmu", "w", zipfile.ZIP_DEFLATED) as zo:
        for info in zi.infolist():
            data_ = zi.read(info.filename)
            if info.filename == "modelDescription.xml":
                txt = data_.decode()
                i = txt.index('name="m[1]"')
                j = txt.index('start="', i) + len('start="')
                k = txt.index('"', j)
                assert float(txt[j:k]) == 2.0
                data_ = (txt[:j] + "2.1" + txt[k:]).encode()  # m[1] = 2 -> 2.1 in the XML only
            zo.writestr(info, data_)
    (tmp_path / "junk.fmu").write_text("not an FMU")
    shutil.copyfile(os.path.join(out, "trajectory.fmu"), tmp_path / "trajectory_other.fmu")
    reps = {os.path.basename(r.fmu_path): r for r in verify_all(str(tmp_path))}
    assert set(reps) == {"plant.fmu", "plant_copy.fmu", "plant_tampered.fmu", "junk.fmu", "trajectory_other.fmu"}
    assert not reps["plant.fmu"].ok and "GUID" in reps["plant.fmu"].failures[0]
    assert reps["plant_copy.fmu"].ok and reps["trajectory_other.fmu"].ok, reps["plant_copy.fmu"].failures
    from robofmu.fmu.verify import format_report

    assert not reps["plant_tampered.fmu"].ok and "m[1] at modelDescription.xml start" in format_report(reps["plant_tampered.fmu"])
    assert not reps["junk.fmu"].ok and "not listed" in reps["junk.fmu"].failures[0]


def test_fmpy_validation(paper):
    from fmpy.validation import validate_fmu

    for stem in STEMS:
        assert validate_fmu(os.path.join(paper[0], stem + ".fmu")) == [], stem


def test_fmutool_check_compliant(paper):
    exe = os.path.join(os.path.dirname(sys.executable), "fmutool")
    if not os.path.isfile(exe):
        pytest.skip("fmutool not installed")
    for stem in STEMS:
        p = subprocess.run([exe, "-input", os.path.join(paper[0], stem + ".fmu"), "-check"], capture_output=True,
                           text=True, timeout=60)
        text = p.stdout + p.stderr
        assert p.returncode == 0, text
        assert "compliant with FMI-2.0" in text, text
        assert "No semantic error" in text, text
        assert "ERROR" not in text.upper().replace("NO SEMANTIC ERROR", ""), text


def test_simulate_each_fmu_alone(paper):
    r = run_scenario("sc_simulate_alone", paper[0])
    assert r["plant"]["time"] == [0.0, 0.5]
    assert r["plant"]["q[1]"][0] == 0.1 and r["plant"]["q[2]"][0] == 0.2  # eq. (39)
    assert r["plant"]["q[1]"][1] != 0.1
    for stem in ("controller_proposed", "controller_comparison"):
        c = r[stem]
        assert c["finite"], c
        assert c["time"] == [0.0, 0.5]
        assert c["W_norm[1]"][0] == 0.0 and c["W_norm[1]"][1] > 0.0  # the network adapts


def test_controller_fmu_state_bit_identical(controller_state):
    r = controller_state
    assert r["n_w"] == 512 and r["w_nonzero"] > 400 and r["w_max"] > 1e-4, r  # non-trivial weights
    assert any(abs(v) > 1e-6 for v in r["obs"]) and any(abs(v) > 1e-6 for v in r["xi"])
    assert r["x_restored_same"] and r["x_deser_same"]  # weights, integral and observer state restored
    assert r["get_set_same"] and r["deser_same"]  # 100 further steps: every output and local identical
    assert r["t"][0] == r["t"][1] == r["t"][2]
    assert r["blob_len"] > 516 * 8


def test_controller_tau_equals_block_output(controller_state):
    r = controller_state
    assert r["y_names"][:2] == ["tau[1]", "tau[2]"]
    assert r["y_fmu"] == r["y_ref"]  # bit-identical, all 22 outputs
    assert any(abs(v) > 1e-3 for v in r["y_fmu"][:2])


def test_mismatched_nominal_model_changes_tau(paper, tmp_path):
    import numpy as np
    from robofmu.robots.config import load_config
    from robofmu.fmu.build import build_fmu
    from fmpy import read_model_description

    cfg_path = tmp_path / "mismatch.toml"
    cfg_path.write_text(MISMATCH_TOML)
    blk = load_config(str(cfg_path)).controller_block("proposed")
    paper_fmu = os.path.join(paper[0], "controller_proposed.fmu")
    mis_fmu = str(tmp_path / "controller_proposed.fmu")
    res = build_fmu(blk, mis_fmu, model_identifier="controller_proposed", extra_cflags=["-Werror"])
    assert res.guid != paper[1]["controller_proposed"].guid
    md_p, md_m = read_model_description(paper_fmu), read_model_description(mis_fmu)
    start_p = {v.name: v.start for v in md_p.modelVariables if v.causality == "parameter"}
    start_m = {v.name: v.start for v in md_m.modelVariables if v.causality == "parameter"}
    differ = sorted(n for n in start_p if float(start_p[n]) != float(start_m[n]))
    assert differ == ["I[1]", "I[2]", "m[1]", "m[2]"], differ
    r = run_scenario("sc_mismatch", paper_fmu, mis_fmu, differ, [float(start_m[n]) for n in differ])
    tp, tm, tpm = (np.array(r[k]) for k in ("paper", "mismatch", "paper_with_mismatch_params"))
    assert np.all(np.abs(tp - tm) > 1e-6), (tp, tm)  # the nominal model matters
    assert np.array_equal(tm, tpm)  # ... and only through its parameters


def test_model_structure(paper):
    from fmpy import read_model_description

    out = paper[0]
    md = read_model_description(os.path.join(out, "plant.fmu"))

    def inputs_of(o):  # ModelStructure lists states too (Model Exchange); the inputs are what a master orders by
        return sorted(d.name for d in o.dependencies if not d.name.startswith("x."))

    deps = {o.variable.name: inputs_of(o) for o in md.outputs}
    # no direct feedthrough of tau; the end-effector force reaches tau_f = J^T f directly
    assert all(not any(d.startswith("tau[") for d in v) for v in deps.values()), deps
    assert deps["q[1]"] == [] and deps["tau_f[1]"] == ["f[1]", "f[2]"], deps
    for stem in ("controller_proposed", "controller_comparison"):
        md = read_model_description(os.path.join(out, stem + ".fmu"))
        deps = {o.variable.name: inputs_of(o) for o in md.outputs}
        for i in (1, 2):
            assert {"q[1]", "q[2]", "qd[1]", "qd[2]", "xd[1]", "xd[2]"} <= set(deps[f"tau[{i}]"]), deps
        assert deps["z1[1]"] == ["q[1]", "xd[1]"], deps  # z1 = q - x_d, element by element
        names = {v.name: v for v in md.modelVariables}
        assert names["W0[256,2]"].causality == "parameter" and names["x.W[256,2]"].causality == "local"
        assert md.coSimulation.canHandleVariableCommunicationStepSize


def test_bad_config_raises_before_codegen(tmp_path, monkeypatch):
    from robofmu.codegen.errors import ModelError, RobofmuError
    from robofmu.fmu import build as fmu_build
    from robofmu.robots.project import build_all

    def no_codegen(*a, **k):  # pragma: no cover - must not be reached
        raise AssertionError("C generated for a bad config")

    monkeypatch.setattr(fmu_build, "generate_c", no_codegen)
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nK1 = [-1, 1]\n")
    out = tmp_path / "out"
    with pytest.raises(ModelError) as ei:
        build_all(str(out), str(bad), jobs=1)
    assert isinstance(ei.value, RobofmuError)
    msg = str(ei.value)
    assert "controller.K1" in msg and "positive definite" in msg, msg
    assert not out.exists()
    with pytest.raises(ModelError, match="file not found"):
        build_all(str(out), str(tmp_path / "missing.toml"), jobs=1)
    (tmp_path / "typo.toml").write_text("[controller]\nK3 = 1\n")
    with pytest.raises(ModelError, match="controller.K3"):
        build_all(str(out), str(tmp_path / "typo.toml"), jobs=1)


def test_compiler_failure_in_worker_raises_fmu_build_error(paper, tmp_path):
    from robofmu.fmu.build import FmuBuildError
    from robofmu.robots.project import BUILD_JSON, build_all

    out = tmp_path / "out"
    out.mkdir()
    shutil.copyfile(os.path.join(paper[0], BUILD_JSON), out / BUILD_JSON)  # a stale record
    with pytest.raises(FmuBuildError) as ei:
        build_all(str(out), None, jobs=2, extra_cflags=["-include", "robofmu_missing_header.h"])
    assert str(ei.value).split(":")[0] in STEMS and ei.value.stderr, str(ei.value)
    assert not (out / BUILD_JSON).exists()
    assert not [f for f in os.listdir(out) if f.endswith(".fmu")]
