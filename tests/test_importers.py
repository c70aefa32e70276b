"""The paper scenario as SSP in libcosim, ecos and fmpy.ssp against robofmu's jacobi master.

Short horizon (0.1 s at h = 2e-4, and 1e-4 for the O(h) checks). Every importer runs in a
subprocess with a time limit (cosim/importers.py); an importer is skipped only when its package
cannot be imported.
"""
import os

import numpy as np
import pytest

from robofmu.cosim.importers import (ImporterError, compare, read_ssd, robofmu_columns, run_importer, scenario_variant,
                                     tool_available)
from robofmu.cosim.scenario import run_scenario
from robofmu.cosim.ssp import export_ssp

SCEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenarios")
STOP = 0.1
TOL = 1e-9


@pytest.fixture(scope="module")
def fmucache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("importers_fmucache"))


@pytest.fixture(scope="module")
def cases(tmp_path_factory, fmucache):
    """{h: (ssp path, robofmu jacobi columns)}, built lazily."""
    root = tmp_path_factory.mktemp("importers")
    cache = fmucache
    done = {}

    def get(h):
        if h not in done:
            d = root / f"h{h:g}"
            scen = scenario_variant(os.path.join(SCEN, "paper.toml"), str(d / "s.toml"), stop_time=STOP, step=h,
                                    ordering="jacobi", output_interval=h, record=["controller.q"], plots=[])
            ssp = export_ssp(scen, str(d / "s.ssp"), fmu_cache_dir=cache)
            jac = robofmu_columns(run_scenario(scen, str(d / "jac"), fmu_cache_dir=cache, progress=False, quiet=True))
            done[h] = (ssp, jac)
        return done[h]

    return get


def need(tool):
    ok, why = tool_available(tool)
    if not ok:
        pytest.skip(why)


@pytest.mark.parametrize("tool", ["libcosim", "ecos"])
def test_jacobi_importers_match_robofmu_jacobi(tool, cases):
    need(tool)
    ssp, jac = cases(2e-4)
    res = run_importer(tool, ssp, timeout=120)
    assert len(res.time) == round(STOP / 2e-4) + 1
    assert set(res.columns) == {f"{i}.{v}[{j}]" for i in ("plant_proposed", "proposed", "plant_comparison", "comparison")
                                for v in ("q", "tau") for j in (1, 2)}
    c = compare(res, jac)
    exact = [r for r in c["rows"] if r[2] == "exact"]
    assert len(exact) == (16 if tool == "libcosim" else 12)
    # libcosim's times are integer nanoseconds (t_k and h are a few ulps off robofmu's t0 + k h): 1e-12
    tol = 1e-12 if tool == "libcosim" else TOL
    bad = [r for r in exact if not r[3] <= tol]
    assert not bad, f"{tool} differs from robofmu jacobi: {bad}"


def test_ecos_controller_tau_is_read_after_the_exchange_and_converges(cases):
    """ecos reads the controller's tau after setting q_k on it: tau(x_c,k, q_k) instead of robofmu
    jacobi's tau(x_c,k, q_{k-1}); the difference is O(h)."""
    need("ecos")
    rel = {}
    for h in (2e-4, 1e-4):
        ssp, jac = cases(h)
        rel[h] = compare(run_importer("ecos", ssp, timeout=120), jac)["tau_other"]
    assert 1e-3 < rel[2e-4] < 1.0
    assert 0.35 < rel[1e-4] / rel[2e-4] < 0.65, rel


def test_fmpy_ssp_differs_only_by_its_start_and_converges(cases):
    """fmpy.ssp: Jacobi, but no exchange in initialization mode and 0.0 on every input over the first
    step. Row k (after relabelling) holds q_k and the torque for [t_k, t_{k+1}]; the q difference and
    the late torque difference halve with h."""
    need("fmpy-ssp")
    q, tl = {}, {}
    for h in (2e-4, 1e-4):
        ssp, jac = cases(h)
        res = run_importer("fmpy-ssp", ssp, timeout=120)
        assert np.isnan(res.data[0]).all() and np.isfinite(res.data[1:]).all()
        c = compare(res, jac)
        q[h] = c["q_other"]
        tl[h] = compare(res, jac, t_from=0.05)["tau_other"]
    assert q[2e-4] < 2e-2 and tl[2e-4] < 1e-2, (q, tl)
    assert 0.35 < q[1e-4] / q[2e-4] < 0.65, q
    assert 0.3 < tl[1e-4] / tl[2e-4] < 0.7, tl


def test_a_crash_is_an_error_with_the_tools_output(cases, tmp_path):
    """A broken FMU binary: the importer fails in its subprocess; the error carries its output."""
    import shutil
    import zipfile

    ssp, _ = cases(2e-4)
    d = tmp_path / "broken"
    with zipfile.ZipFile(ssp) as z:
        z.extractall(d)
    fmu = d / "resources" / "plant.fmu"
    tmp = tmp_path / "plant_unzipped"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(tmp)
    for so in (tmp / "binaries" / "linux64").iterdir():
        so.write_bytes(b"\x7fELF garbage")
    fmu.unlink()
    shutil.make_archive(str(fmu)[:-4], "zip", tmp)
    os.rename(str(fmu)[:-4] + ".zip", fmu)
    assert read_ssd(str(d)).step == 2e-4
    tools = [t for t in ("libcosim", "ecos", "fmpy-ssp") if tool_available(t)[0]]
    if not tools:
        pytest.skip("no importer can be imported")
    for tool in tools:
        with pytest.raises(ImporterError) as e:
            run_importer(tool, str(d), timeout=60)
        assert e.value.tool == tool and e.value.output, (tool, str(e.value))


def test_timeout_is_an_error(cases):
    tools = [t for t in ("ecos", "fmpy-ssp", "libcosim") if tool_available(t)[0]]
    if not tools:
        pytest.skip("no importer can be imported")
    ssp, _ = cases(2e-4)
    with pytest.raises(ImporterError, match="timed out"):
        run_importer(tools[0], ssp, timeout=0.05)


@pytest.mark.parametrize("tool", ["libcosim", "ecos", "fmpy-ssp"])
def test_start_values_reach_every_importer(tool, tmp_path, fmucache):
    """The .ssd's inline start values (plant q0, controller K2) are applied: libcosim by itself, ecos
    and fmpy.ssp through importers.py (set_real before init / parameter_set)."""
    need(tool)
    scen = tmp_path / "s.toml"
    scen.write_text('[scenario]\nstop_time = 0.01\nstep = 2e-4\nordering = "jacobi"\noutput_interval = 2e-4\n'
                    'record = ["controller.q"]\nplots = []\n[plant.start]\nq0 = [0.3, -0.1]\n'
                    '[controllers.proposed]\nstart = { K2 = [20.0, 25.0] }\n')
    cache = fmucache
    ssp = export_ssp(str(scen), str(tmp_path / "s.ssp"), fmu_cache_dir=cache)
    jac = robofmu_columns(run_scenario(str(scen), str(tmp_path / "jac"), fmu_cache_dir=cache, progress=False, quiet=True))
    res = run_importer(tool, ssp, timeout=60)
    q = res.get("plant_proposed", "q")
    assert np.allclose(q[1], [0.3, -0.1], atol=1e-3), q[:2]
    c = compare(res, jac)
    if tool == "fmpy-ssp":
        assert c["q_other"] < 0.05
    else:
        assert c["q_exact"] <= TOL and c["tau_exact"] <= TOL, c["rows"]
