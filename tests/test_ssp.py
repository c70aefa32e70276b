"""SSP export: schema-valid .ssd, the scenario's wiring and start values, no partial file on error."""
import os
import zipfile

import pytest
from lxml import etree

from robofmu.cosim.scenario import ScenarioError
from robofmu.cosim.ssp import SSD_NS, export_ssp, validate_ssd

SCEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenarios")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("fmucache"))


def test_paper_scenario_exports_valid_ssp(tmp_path, cache):
    out = export_ssp(os.path.join(SCEN, "paper.toml"), str(tmp_path / "paper.ssp"), fmu_cache_dir=cache)
    with zipfile.ZipFile(out) as z:
        names = set(z.namelist())
        ssd = z.read("SystemStructure.ssd").decode()
    assert names == {"SystemStructure.ssd", "resources/plant.fmu", "resources/proposed.fmu", "resources/comparison.fmu"}
    assert validate_ssd(ssd) == []
    doc = etree.fromstring(ssd.encode())
    comps = {c.get("name"): c.get("source") for c in doc.iterfind(".//ssd:Component", SSD_NS)}
    assert comps == {"plant_proposed": "resources/plant.fmu", "proposed": "resources/proposed.fmu",
                     "plant_comparison": "resources/plant.fmu", "comparison": "resources/comparison.fmu"}
    conns = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
             for c in doc.iterfind(".//ssd:Connection", SSD_NS)}
    for lab in ("proposed", "comparison"):
        for j in (1, 2):
            assert (f"plant_{lab}", f"q[{j}]", lab, f"q[{j}]") in conns
            assert (f"plant_{lab}", f"qd[{j}]", lab, f"qd[{j}]") in conns
            assert (lab, f"tau[{j}]", f"plant_{lab}", f"tau[{j}]") in conns
    assert len(conns) == 12
    algo = doc.find(".//osp:FixedStepAlgorithm", SSD_NS)
    assert float(algo.get("baseStepSize")) == 2e-4 and algo.get("numWorkerThreads") == "0"


def test_start_values_become_parameter_sets(tmp_path, cache):
    scen = tmp_path / "s.toml"
    scen.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[plant.start]\nq0 = [0.3, -0.1]\n'
                    '[controllers.proposed]\nstart = { K2 = [20.0, 25.0] }\n')
    out = export_ssp(str(scen), str(tmp_path / "s.ssp"), fmu_cache_dir=cache)
    ssd = zipfile.ZipFile(out).read("SystemStructure.ssd").decode()
    assert validate_ssd(ssd) == []
    doc = etree.fromstring(ssd.encode())
    vals = {}
    for comp in doc.iterfind(".//ssd:Component", SSD_NS):
        for p in comp.iterfind(".//ssv:Parameter", SSD_NS):
            vals[(comp.get("name"), p.get("name"))] = float(p.find("ssv:Real", SSD_NS).get("value"))
    assert vals == {("plant_proposed", "q0[1]"): 0.3, ("plant_proposed", "q0[2]"): -0.1,
                    ("proposed", "K2[1]"): 20.0, ("proposed", "K2[2]"): 25.0}


def test_validator_catches_a_broken_ssd():
    assert validate_ssd('<ssd:SystemStructureDescription xmlns:ssd="%s" version="1.0" name="x"/>' % SSD_NS["ssd"])


def test_unresolved_connection_fails_and_writes_nothing(tmp_path, cache):
    scen = tmp_path / "bad.toml"
    scen.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-3\n'
                    'connections = [["plant.q", "controller.q"], ["plant.qd", "controller.qd"], ["controller.torque", "plant.tau"]]\n'
                    '[controllers.proposed]\n')
    target = tmp_path / "bad.ssp"
    with pytest.raises(ScenarioError) as e:
        export_ssp(str(scen), str(target), fmu_cache_dir=cache)
    assert "torque" in str(e.value) and "bad.toml" in str(e.value)
    assert not target.exists() and not [p for p in os.listdir(tmp_path) if p.endswith(".ssp")]


def test_missing_fmu_fails_and_writes_nothing(tmp_path):
    scen = tmp_path / "nofmu.toml"
    scen.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[plant]\nfmu = "does/not/exist.fmu"\n[controllers.proposed]\n')
    target = tmp_path / "x.ssp"
    with pytest.raises(ScenarioError) as e:
        export_ssp(str(scen), str(target))
    assert "exist.fmu" in str(e.value)
    assert not target.exists()
