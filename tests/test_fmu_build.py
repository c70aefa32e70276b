"""FMU layer: code generation, spec/XML, build, GUID, compiler hygiene, validators."""
from __future__ import annotations

import dataclasses
import os
import re
import shutil
import subprocess
import sys
import zipfile

import pytest

import toy_blocks as tb

VENV_BIN = os.path.dirname(sys.executable)


# ------------------------------------------------------------------------------------------
# codegen
# ------------------------------------------------------------------------------------------

def test_generate_c_names_sizes_and_dense_outputs(tmp_path):
    import casadi as ca

    from robofmu.codegen.cgen import generate_c

    block = tb.toy_plant()
    g = generate_c(block, str(tmp_path / "gen"), "toyp")
    assert g.function_names == {k: f"toyp_{k}" for k in ("init", "output", "deriv", "step")}
    src = open(g.c_file).read()
    hdr = open(g.h_file).read()
    for name in g.function_names.values():
        assert f"int {name}(const casadi_real** arg" in src
        assert f"int {name}(const casadi_real** arg" in hdr
    assert "#define casadi_int int" in src and "#define casadi_real double" in src
    assert g.c_bytes == os.path.getsize(g.c_file) > 0
    assert g.sz_w == max(w[3] for w in g.work.values()) and g.sz_arg >= 5
    assert not os.path.exists("toyp_casadi.c")  # never the CWD
    # sparse output (a structural zero) is densified
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.vertcat(x[0], ca.SX(1, 1))])
    assert not f.sparsity_out(0).is_dense()
    from robofmu.codegen.cgen import dense_function

    assert dense_function(f, "g").sparsity_out(0).is_dense()


def test_generate_c_float_and_bad_prefix(tmp_path):
    from robofmu.codegen.cgen import CodegenError, generate_c
    from robofmu.codegen.errors import RobofmuError

    g = generate_c(tb.toy_controller(), str(tmp_path), "tc", real="float")
    assert "#define casadi_real float" in open(g.c_file).read() and g.real == "float"
    with pytest.raises(CodegenError):
        generate_c(tb.toy_controller(), str(tmp_path), "not-an-identifier")
    assert issubclass(CodegenError, RobofmuError)


# ------------------------------------------------------------------------------------------
# spec and modelDescription
# ------------------------------------------------------------------------------------------

def test_spec_value_references_and_names():
    from robofmu.fmu.spec import make_spec

    block = tb.toy_controller()
    spec = make_spec(block)
    assert [v.value_reference for v in spec.variables] == list(range(len(spec.variables)))
    assert len(spec.variables) == block.np + block.nu + block.ny + block.nx
    assert spec.by_name("W0[3,2]").causality == "parameter" and spec.by_name("W0[3,2]").index == 11 + 4 + 2
    assert spec.by_name("x.W[1,1]").causality == "local"
    assert spec.by_name("tau[1]").initial == "calculated"
    assert spec.by_name("q[1]").causality == "input" and spec.by_name("q[1]").initial is None
    assert spec.by_name("Kp[2]").start == 15.0 and spec.by_name("Kp[2]").variability == "fixed"


def test_spec_rejects_bad_names():
    from robofmu.codegen.block import Signal
    from robofmu.codegen.errors import ModelError
    from robofmu.fmu.spec import make_spec

    b = tb.toy_plant()
    with pytest.raises(ModelError, match="used twice"):
        make_spec(dataclasses.replace(b, parameters=b.parameters[:-1] + [Signal("tau", 2, start=(0, 0))]))
    with pytest.raises(ModelError, match="identifiers"):
        make_spec(dataclasses.replace(b, parameters=b.parameters[:-1] + [Signal("q d0", 2, start=(0, 0))]))
    with pytest.raises(ModelError, match="C identifier"):
        make_spec(b, model_identifier="9lives")


def _md(path):
    from fmpy import read_model_description

    return read_model_description(path, validate=True)


def test_model_structure_dependencies_exact(toys):
    md = _md(toys["plant"]["fmu"])
    assert {o.variable.name: [d.name for d in o.dependencies] for o in md.outputs} == {
        "q[1]": [], "q[2]": [], "qdot[1]": [], "qdot[2]": [], "energy": []}
    assert all(v.causality != "local" for v in (o.variable for o in md.outputs))
    md = _md(toys["ctrl"]["fmu"])
    deps = {o.variable.name: [d.name for d in o.dependencies] for o in md.outputs}
    assert deps["tau[1]"] == ["q[1]", "q[2]", "qdot[1]", "qdot[2]"]
    assert deps["diag[1]"] == [] and deps["diag[2]"] == ["qdot[1]", "qdot[2]"]
    init = {u.variable.name: [d.name for d in u.dependencies] for u in md.initialUnknowns}
    assert set(init) == {"tau[1]", "tau[2]", "diag[1]", "diag[2]"}
    assert "W0[1,1]" in init["tau[1]"] and "W0[1,2]" not in init["tau[1]"] and "Kp[1]" in init["tau[1]"]


def test_model_description_content(toys):
    md = _md(toys["ctrl"]["fmu"])
    cs = md.coSimulation
    assert md.fmiVersion == "2.0" and md.generationTool == "robofmu"
    assert md.variableNamingConvention == "structured"
    assert cs.modelIdentifier == "toy_ctrl" and cs.canHandleVariableCommunicationStepSize
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate and not cs.canNotUseMemoryManagementFunctions
    files = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    assert files == ["fmi2_wrapper.c", "model.c", "toy_ctrl_casadi.c"]
    de = md.defaultExperiment
    assert float(de.startTime) == 0 and float(de.stopTime) == 40 and float(de.stepSize) == 1e-3
    assert {u.name for u in md.unitDefinitions} == {v.unit for v in md.modelVariables if v.unit}
    assert [c.name for c in md.logCategories] == ["logEvents", "logCalls", "logStatusWarning", "logStatusDiscard",
                                            "logStatusError", "logStatusFatal", "logAll"]
    # the C wrapper knows exactly the declared categories
    wrapper = open(os.path.join(toys["ctrl"]["dir"], "sources", "fmi2_wrapper.c")).read()
    for c in md.logCategories:
        assert f'"{c.name}"' in wrapper


def test_validate_fmu_no_problems(toys):
    from fmpy.validation import validate_fmu

    for tag in ("plant", "ctrl"):
        assert validate_fmu(toys[tag]["fmu"]) == []


def test_archive_layout(toys):
    with zipfile.ZipFile(toys["ctrl"]["fmu"]) as zf:
        names = set(zf.namelist())
    assert {"modelDescription.xml", "binaries/linux64/toy_ctrl.so", "sources/fmi2_wrapper.c",
            "sources/robofmu_model.h", "sources/model.c", "sources/model.h", "sources/toy_ctrl_casadi.c",
            "sources/toy_ctrl_casadi.h", "sources/fmi2Functions.h", "sources/fmi2FunctionTypes.h",
            "sources/fmi2TypesPlatform.h"} == names


# ------------------------------------------------------------------------------------------
# GUID, compiler hygiene, atomic build
# ------------------------------------------------------------------------------------------

def test_guid_reproducible_and_content_sensitive(toys, tmp_path):
    from robofmu.fmu.build import build_fmu

    first = toys["plant"]["result"]
    again = build_fmu(tb.toy_plant(), str(tmp_path / "again.fmu"))
    assert again.guid == first.guid
    with zipfile.ZipFile(toys["plant"]["fmu"]) as a, zipfile.ZipFile(again.path) as b:
        for n in ("modelDescription.xml", "sources/model.c", "sources/model.h", "sources/toy_plant_casadi.c"):
            assert a.read(n) == b.read(n)
    changed = build_fmu(tb.toy_plant(k=(4.0, 9.000001)), str(tmp_path / "changed.fmu"))
    assert changed.guid != first.guid
    assert re.fullmatch(r"\{[0-9a-f]{8}-[0-9a-f]{4}-5[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}\}", changed.guid)
    model_h = zipfile.ZipFile(changed.path).read("sources/model.h").decode()
    assert f'#define RF_GUID "{changed.guid}"' in model_h


def test_warning_clean_with_werror(toys):
    # the fixture built with -Werror on top of -std=c99 -Wall -Wextra -pedantic
    from robofmu.fmu.build import CASADI_SUPPRESS, CFLAGS

    assert {"-std=c99", "-Wall", "-Wextra", "-pedantic"} <= set(CFLAGS)
    assert CASADI_SUPPRESS == ["-Wno-unused-parameter"]
    for tag in ("plant", "ctrl"):
        assert toys[tag]["result"].compiler_warnings == ""


def test_wrapper_and_glue_compile_without_any_suppression(toys, tmp_path):
    src = os.path.join(toys["ctrl"]["dir"], "sources")
    for f in ("fmi2_wrapper.c", "model.c"):
        r = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2", "-fPIC",
                            "-I", src, "-c", os.path.join(src, f), "-o", str(tmp_path / (f + ".o"))],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def test_only_fmi2_symbols_exported(toys):
    so = os.path.join(toys["ctrl"]["dir"], "binaries", "linux64", "toy_ctrl.so")
    out = subprocess.run(["nm", "-D", "--defined-only", so], capture_output=True, text=True, check=True).stdout
    syms = {line.split()[-1] for line in out.splitlines() if line.strip()}
    assert syms and all(s.startswith("fmi2") for s in syms), sorted(s for s in syms if not s.startswith("fmi2"))
    assert len(syms) == 44  # every FMI 2.0 function: 25 common + 10 ME + 9 CS


def test_compiler_failure_is_clear_and_atomic(toys, tmp_path):
    from robofmu.codegen.errors import RobofmuError
    from robofmu.fmu.build import FmuBuildError, build_fmu

    target = tmp_path / "plant.fmu"
    shutil.copyfile(toys["plant"]["fmu"], target)
    before = target.read_bytes()
    with pytest.raises(FmuBuildError) as ei:
        build_fmu(tb.toy_plant(), str(target), extra_cflags=["-DRF_NX=(", "-Werror"])
    assert isinstance(ei.value, RobofmuError)
    assert "error" in ei.value.stderr and "compiling" in str(ei.value)
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["plant.fmu"]  # no half-written temporary left


# ------------------------------------------------------------------------------------------
# external checkers
# ------------------------------------------------------------------------------------------

def test_fmutool_check_compliant(toys):
    fmutool = os.path.join(VENV_BIN, "fmutool")
    if not os.path.exists(fmutool):
        pytest.skip("fmu_manipulation_toolbox is not installed (pip install fmu_manipulation_toolbox)")
    for tag in ("plant", "ctrl"):
        r = subprocess.run([fmutool, "-input", toys[tag]["fmu"], "-check"], capture_output=True, text=True,
                           timeout=120)
        out = r.stdout + r.stderr
        assert r.returncode == 0, out
        assert "seems to be compliant with FMI-2.0" in out, out
        assert "No semantic error" in out, out
        assert "ERROR" not in out, out
