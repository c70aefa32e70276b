"""robofmu.cosim.ssp: a scenario as an SSP 1.0 archive (SystemStructure.ssd + the FMUs in resources/).

Every controller run of the scenario becomes two components, `plant_<label>` and `<label>`, wired
by the scenario's connections element by element (`q[1]`, `q[2]`, ...), with the scenario's start
values as inline parameter sets.  The DefaultExperiment carries start/stop time, and an
Open Simulation Platform annotation (`osp:Algorithm/osp:FixedStepAlgorithm`, the form libcosim's
parser requires) carries the communication step with `numWorkerThreads="0"`
(libcosim otherwise hands every step to a worker thread).  SSP has no notion of robofmu's
orderings: importers use their own master algorithm (libcosim and ecos are Jacobi masters).
"""
from __future__ import annotations

import os
import tempfile
import zipfile
from xml.sax.saxutils import quoteattr

from .master import CosimError, InstanceSpec, _Inst
from .scenario import ScenarioError, _check_against_fmus, _inst, _to_inst, build_fmus, parse_scenario

SSD_NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}


def _expand_start(inst: _Inst, start: dict, where: str) -> list[tuple[str, float]]:
    out = []
    for key, val in start.items():
        elems = inst.expand(key, where)
        vals = val if isinstance(val, list) else [val] * len(elems)
        out += [(e.name, float(x)) for e, x in zip(elems, vals)]
    return out


def _connector_xml(var, kind: str) -> str:
    # No unit attribute: an SSP unit must be declared in the .ssd's own Units section; the FMUs'
    # modelDescription.xml already carries every unit.
    return f"        <ssd:Connector name={quoteattr(var.name)} kind=\"{kind}\"><ssc:Real/></ssd:Connector>"


def scenario_ssd(sc, fmus: dict) -> tuple[str, dict]:
    """(SystemStructure.ssd text, {archive path: file on disk})."""
    resources = {"resources/plant.fmu": fmus["plant"]}
    components, connections = [], []
    for run in sc.controllers:
        where = f"{sc.path}: controllers.{run.label}"
        P = _inst("plant", run.label)
        insts = {P: _Inst(InstanceSpec(P, fmus["plant"], {}), fmus["plant"]),
                 run.label: _Inst(InstanceSpec(run.label, fmus[run.label], {}), fmus[run.label])}
        resources[f"resources/{run.label}.fmu"] = fmus[run.label]
        used = {name: {} for name in insts}  # instance -> {variable name: kind}
        for a, b in sc.connections:
            (ia, va), (ib, vb) = (_to_inst(x, run.label).split(".", 1) for x in (a, b))
            ea, eb = insts[ia].expand(va, where), insts[ib].expand(vb, where)
            for x, y in zip(ea, eb):
                connections.append(f'    <ssd:Connection startElement={quoteattr(ia)} startConnector={quoteattr(x.name)} '
                                   f'endElement={quoteattr(ib)} endConnector={quoteattr(y.name)}/>')
                used[ia][x.name] = "output"
                used[ib][y.name] = "input"
        starts = {P: {**sc.plant_start, **run.plant_start}, run.label: run.start}
        for name, inst in insts.items():
            params = _expand_start(inst, starts[name], where)
            conns = [_connector_xml(inst.vars[v], k) for v, k in used[name].items()]
            src = "resources/plant.fmu" if name == P else f"resources/{run.label}.fmu"
            lines = [f'    <ssd:Component name={quoteattr(name)} source={quoteattr(src)} type="application/x-fmu-sharedlibrary">',
                     "      <ssd:Connectors>", *conns, "      </ssd:Connectors>"]
            if params:
                lines += ["      <ssd:ParameterBindings>", "        <ssd:ParameterBinding>", "          <ssd:ParameterValues>",
                          f'            <ssv:ParameterSet version="1.0" name={quoteattr(name + "_start")}>', "              <ssv:Parameters>"]
                lines += [f'                <ssv:Parameter name={quoteattr(v)}><ssv:Real value="{x!r}"/></ssv:Parameter>' for v, x in params]
                lines += ["              </ssv:Parameters>", "            </ssv:ParameterSet>", "          </ssd:ParameterValues>",
                          "        </ssd:ParameterBinding>", "      </ssd:ParameterBindings>"]
            lines.append("    </ssd:Component>")
            components.append("\n".join(lines))
    name = os.path.splitext(os.path.basename(sc.path))[0]
    ns = " ".join(f'xmlns:{k}="{v}"' for k, v in SSD_NS.items())
    ssd = "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<ssd:SystemStructureDescription {ns} version="1.0" name={quoteattr(name)} generationTool="robofmu">',
        f'  <ssd:System name={quoteattr(name)} description={quoteattr(sc.description or "")}>',
        "    <ssd:Elements>", *components, "    </ssd:Elements>",
        "    <ssd:Connections>", *connections, "    </ssd:Connections>",
        "  </ssd:System>",
        f'  <ssd:DefaultExperiment startTime="{sc.start_time!r}" stopTime="{sc.stop_time!r}">',
        "    <ssd:Annotations>",
        '      <ssc:Annotation type="com.opensimulationplatform">',
        "        <osp:Algorithm>",
        f'          <osp:FixedStepAlgorithm baseStepSize="{sc.step!r}" numWorkerThreads="0"/>',
        "        </osp:Algorithm>",
        "      </ssc:Annotation>",
        "    </ssd:Annotations>",
        "  </ssd:DefaultExperiment>",
        "</ssd:SystemStructureDescription>",
        "",
    ])
    return ssd, resources


def validate_ssd(text: str) -> list[str]:
    """Problems of an .ssd against the SSP 1.0 schema shipped with fmpy (empty list: valid)."""
    import fmpy
    from lxml import etree

    xsd = os.path.join(os.path.dirname(fmpy.__file__), "ssp", "schema", "SystemStructureDescription.xsd")
    schema = etree.XMLSchema(etree.parse(xsd))
    doc = etree.fromstring(text.encode("utf-8"))
    if schema.validate(doc):
        return []
    return [f"line {e.line}: {e.message}" for e in schema.error_log]


def export_ssp(scenario_path: str, out_file: str, fmu_cache_dir: str | None = None, quiet: bool = True) -> str:
    """Write the scenario as an SSP archive; nothing is written unless everything resolves and validates."""
    from fmpy import read_model_description

    sc = parse_scenario(scenario_path)
    fmus = build_fmus(sc, fmu_cache_dir, None if quiet else print)
    for key, path in fmus.items():
        if not os.path.isfile(path):
            raise ScenarioError(sc.path, f"fmu.{key}", path, "FMU file not found")
    mds = {k: read_model_description(p) for k, p in fmus.items()}
    for r in sc.controllers:
        _check_against_fmus(sc, r, {"plant": mds["plant"], "controller": mds[r.label]})
    try:
        ssd, resources = scenario_ssd(sc, fmus)
    except CosimError as e:
        raise ScenarioError(sc.path, "scenario", sc.path, str(e)) from None
    problems = validate_ssd(ssd)
    if problems:  # a bug of ours, not the user's: say so plainly
        raise ScenarioError(sc.path, "export-ssp", out_file, "generated SystemStructure.ssd is not valid SSP 1.0: " + "; ".join(problems[:3]))
    out_dir = os.path.dirname(os.path.abspath(out_file))
    os.makedirs(out_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=".tmp-", suffix=".ssp")
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("SystemStructure.ssd", ssd)
            for arc, src in resources.items():
                z.write(src, arc)
        os.replace(tmp, out_file)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return os.path.abspath(out_file)
