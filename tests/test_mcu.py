"""Embedded C export (codegen/mcu.py): host library == Block, warning-clean cross builds, QEMU PIL, bad inputs."""
from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from robofmu.codegen import mcu
from robofmu.cosim.cli import main as cli_main
from robofmu.codegen.errors import RobofmuError

HAVE_ARM = shutil.which("arm-none-eabi-gcc") is not None
HAVE_QEMU = shutil.which("qemu-system-arm") is not None
needs_arm = pytest.mark.skipif(not HAVE_ARM, reason="arm-none-eabi-gcc not installed (" + mcu.INSTALL_HINT + ")")
needs_qemu = pytest.mark.skipif(not (HAVE_ARM and HAVE_QEMU),
                                reason="arm-none-eabi-gcc / qemu-system-arm not installed (" + mcu.INSTALL_HINT + ")")


@pytest.fixture(scope="module")
def recording():
    """2 s at 1 kHz of (t, q, qd, tau) from the host closed loop (paper scenario, Gauss-Seidel ZOH)."""
    return mcu.record_closed_loop("proposed", t_end=2.0, dt=1e-3)


def _host_replay(exp, rec):
    hc = mcu.HostController(exp)
    assert hc.init(rec.q[0], rec.qd[0]) == 0
    out = []
    for k in range(len(rec.t)):
        rc, tau = hc.step(rec.q[k], rec.qd[k], rec.t[k], rec.dt)
        assert rc == 0
        out.append(tau)
    return np.array(out)


def test_host_double_library_equals_block(tmp_path, recording):
    exp = mcu.export_mcu("proposed", "double", "cortex-m4f", tmp_path, compile_check=False)
    tau = _host_replay(exp, recording)
    rel = np.abs(tau - recording.tau).max(axis=1) / np.maximum(np.abs(recording.tau).max(axis=1), 1.0)
    assert rel.max() <= 1e-12
    # the recorded closed loop is the controller FMU's co-simulation: it tracks
    assert np.abs(recording.tau[:100]).max() > 50  # the paper's initial torque transient (108 N.m)


def test_host_float_library_within_tolerance(tmp_path, recording):
    exp = mcu.export_mcu("proposed", "float", "cortex-m4f", tmp_path, compile_check=False)
    rec = recording
    sub = mcu.Recording(rec.t[:500], rec.q[:500], rec.qd[:500], rec.tau[:500], rec.dt, rec.X[:500])
    tau = _host_replay(exp, mcu.Recording(*(np.asarray(a, dtype=np.float32).astype(float) if i < 3 else a
                                            for i, a in enumerate((sub.t, sub.q, sub.qd, sub.tau))), sub.dt))
    _, _, _, ref, tol = mcu.reference_for(exp, sub)
    assert np.all(np.abs(tau - ref).max(axis=1) <= tol)


def test_float_source_uses_float_math(tmp_path):
    exp = mcu.export_mcu("proposed", "float", "cortex-m4f", tmp_path, compile_check=False)
    src = open(exp.files[2]).read()
    code = re.sub(r"/\*.*?\*/", "", src, flags=re.S)
    assert re.search(r"(?<![\w.])(exp|sin|cos|sqrt|fabs|fmax|fmin)\(", code) is None
    assert "expf(" in code and "sinf(" in code
    lib = re.sub(r"/\*.*?\*/", "", open(exp.files[1]).read() + open(exp.files[0]).read(), flags=re.S)
    for bad in ("malloc", "printf", "stdio.h", "stdlib.h"):
        assert bad not in lib + code


@pytest.mark.parametrize("real", ["float", "double"])
def test_host_gcc_warning_clean(tmp_path, real):
    exp = mcu.export_mcu("comparison", real, "cortex-m3", tmp_path, compile_check=False)
    out = mcu.compile_library(exp, cross=False, werror=False)
    assert out["warnings"] == ""


@needs_arm
@pytest.mark.parametrize("real,target", [("float", "cortex-m4f"), ("float", "cortex-m3"), ("double", "cortex-m4f")])
def test_cross_warning_clean_static_only(tmp_path, real, target):
    exp = mcu.export_mcu("proposed", real, target, tmp_path)  # compile_check raises on any warning
    lib = mcu.compile_library(exp, cross=True, werror=True)
    undefined = set()
    for o in lib["objects"]:
        r = subprocess.run(["arm-none-eabi-nm", "-u", o], capture_output=True, text=True, check=True)
        undefined |= {line.split()[-1] for line in r.stdout.splitlines() if line.strip()}
    assert not undefined & {"malloc", "free", "calloc", "realloc", "printf", "puts", "fopen", "sbrk", "_sbrk"}
    if real == "float":
        assert not undefined & {"exp", "sin", "cos", "sqrt", "__aeabi_d2f", "__aeabi_f2d", "__aeabi_dmul"}
    sz = mcu.section_sizes(lib["objects"])
    assert sz["data"] == 0 and sz["bss"] == 0  # all state lives in the caller's instance struct


@needs_qemu
@pytest.mark.parametrize("real,target", [("double", "cortex-m4f"), ("float", "cortex-m4f"),
                                         ("double", "cortex-m3"), ("float", "cortex-m3")])
def test_qemu_pil(tmp_path, recording, real, target):
    r = mcu.run_pil("proposed", real, target, str(tmp_path), recording=recording)
    assert r.samples == 2000
    assert r.returncode == 0, (r.info, r.max_err_over_tol)
    assert r.max_err_over_tol <= 1.0
    if real == "double":
        assert r.max_rel_err <= 1e-12


@pytest.mark.parametrize("kw,exc,words", [
    ({"controller": "model-based"}, mcu.McuInputError, "controller"),
    ({"real": "half"}, mcu.McuInputError, "real"),
    ({"target": "cortex-m0"}, mcu.McuInputError, "target"),
    ({"dt": 2e-3}, mcu.McuStabilityError, "unstable"),
    ({"dt": 0.0}, mcu.McuInputError, "dt"),
    ({"dt": float("nan")}, mcu.McuInputError, "dt"),
])
def test_bad_inputs(tmp_path, kw, exc, words):
    args = {"controller": "proposed", "real": "float", "target": "cortex-m4f", "out_dir": str(tmp_path),
            "compile_check": False}
    args.update(kw)
    with pytest.raises(exc) as ei:
        mcu.export_mcu(**args)
    assert isinstance(ei.value, RobofmuError)
    assert words in str(ei.value)


def test_missing_toolchain_is_clear(monkeypatch, tmp_path):
    monkeypatch.setattr(mcu.shutil, "which", lambda tool: None)
    with pytest.raises(mcu.McuToolchainError, match="apt-get install -y gcc-arm-none-eabi"):
        mcu.export_mcu("proposed", "float", "cortex-m4f", str(tmp_path))


def test_library_rejects_bad_dt_and_nan(tmp_path):
    exp = mcu.export_mcu("proposed", "double", "cortex-m4f", tmp_path, compile_check=False)
    hc = mcu.HostController(exp)
    assert hc.init([0.0, 0.14], [0.07, 0.0]) == 0
    assert hc.step([0.0, 0.14], [0.07, 0.0], 0.0, 2e-3)[0] == -2
    assert hc.step([0.0, 0.14], [0.07, 0.0], 0.0, 0.0)[0] == -2
    assert hc.step([float("nan"), 0.14], [0.07, 0.0], 0.0, 1e-3)[0] == -3
    assert hc.step([0.0, 0.14], [0.07, 0.0], 0.0, 1e-3)[0] == 0


def test_cli(tmp_path, capsys):
    if not HAVE_ARM:
        assert cli_main(["mcu", "--controller", "proposed", "--out", str(tmp_path)]) == 2
        return
    assert cli_main(["mcu", "--controller", "comparison", "--real", "float", "--target", "cortex-m3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "rf_comparison.h" in out and "flash" in out
    assert cli_main(["mcu", "--controller", "proposed", "--dt", "0.01", "--out", str(tmp_path)]) == 2


@needs_qemu
def test_qemu_closed_loop_float_m4f(tmp_path):
    """Plant on the host, float controller in QEMU, 2 s: tracks like the all-host (double) loop."""
    r = mcu.run_pil_closed_loop("proposed", "float", "cortex-m4f", str(tmp_path), t_end=2.0)
    assert r["returncode"] == 0
    assert r["max_abs_dq"] < 1e-6  # measured 7.2e-9 rad
    for a, b in zip(r["max_abs_z1_target_late"], r["max_abs_z1_host_late"]):
        assert abs(a - b) <= 0.01 * b  # measured 1e-5 relative


def test_exponential_euler_fmu_variant_computes_what_the_library_computes(tmp_path, recording):
    """The microcontroller's discretization as a controller FMU: co-simulated through fmpy (Gauss-Seidel,
    1 ms, as the library runs), its tau equals the host closed loop the PIL tests replay."""
    from robofmu.cosim.scenario import run_scenario

    assert mcu.mcu_block("proposed").options["discretization"] == "exponential-euler"
    scen = tmp_path / "ee.toml"
    scen.write_text('[scenario]\nstop_time = 2.0\nstep = 1e-3\nordering = "gauss-seidel"\n'
                    '[build.controller]\ndiscretization = "exponential-euler"\n[controllers.proposed]\n')
    res = run_scenario(str(scen), str(tmp_path / "out"), fmu_cache_dir=str(tmp_path / "fmus"), progress=False, quiet=True)
    tau = res.runs["proposed"].get("proposed", "tau")[:-1]  # t_0 .. t_{K-1}, as recorded
    assert tau.shape == recording.tau.shape
    rel = np.abs(tau - recording.tau).max() / np.abs(recording.tau).max()
    assert rel <= 1e-12, rel
    # the default (RK4) controller FMU is a different discretization: the same check fails on it
    scen.write_text(scen.read_text().replace("exponential-euler", "rk4"))
    rk = run_scenario(str(scen), str(tmp_path / "out2"), fmu_cache_dir=str(tmp_path / "fmus"), progress=False, quiet=True)
    assert np.abs(rk.runs["proposed"].get("proposed", "tau")[:-1] - recording.tau).max() / np.abs(recording.tau).max() > 1e-6
