"""robofmu.fmu.docs: the documentation/ folder of every FMU, generated from the same spec as the XML.

    documentation/index.html                the FMU's page (FMI 2.0 section 2.3, FMI 3.0 section 2.5.1)
    documentation/licenses/license.txt      the licence entry point (FMI 3.0 section 2.5.1): which part
                                            of the FMU is under which licence
    documentation/licenses/robofmu-BSD-3-Clause.txt    robofmu's licence (the FMI wrapper, the glue)
    documentation/licenses/FMI-headers-BSD-2-Clause.txt the licence of the FMI headers in sources/,
                                            taken word for word from the headers themselves

FMI 2.0 FMUs get the same layout (FMI 2.0 allows any files under documentation/).

index.html has: the description and metadata, the interfaces with their capability flags (read back
from the modelDescription.xml written for the same spec, so the page cannot claim what the XML does
not), the DefaultExperiment, every variable (FMI 2.0: every ScalarVariable; FMI 3.0: every variable
with its dimensions) with causality, variability, initial, start, unit, display unit, min, max,
nominal and description, the unit definitions, the equations of a declared Model (`der(x) = ...`,
`y = ...`, shortened past EQUATION_CHARS characters) or, for any Block, a summary of its Functions
(sizes, CasADi instruction counts, the integrator, direct feedthrough), the platforms the FMU has
binaries for, and the licences.  The binaries table sits between two markers
(<!-- robofmu:binaries --> ... <!-- /robofmu:binaries -->) so that add_platforms rewrites only it; its
`data-extra-cflags` attribute records the extra compiler flags of the build, which add_platforms
reuses.
"""
from __future__ import annotations

import html
import os
import re
import shlex
from xml.etree import ElementTree as ET

from .spec import FmuSpec, fmt_real

EQUATION_CHARS = 400
BEGIN, END = "<!-- robofmu:binaries -->", "<!-- /robofmu:binaries -->"

ROBOFMU_LICENSE = """robofmu is released under the BSD 3-Clause License:

Copyright (c) the robofmu authors. All rights reserved.

Redistribution and use in source and binary forms, with or without modification, are permitted
provided that the following conditions are met:

1. Redistributions of source code must retain the above copyright notice, this list of conditions
   and the following disclaimer.

2. Redistributions in binary form must reproduce the above copyright notice, this list of
   conditions and the following disclaimer in the documentation and/or other materials provided
   with the distribution.

3. Neither the name of the copyright holder nor the names of its contributors may be used to
   endorse or promote products derived from this software without specific prior written
   permission.

THIS SOFTWARE IS PROVIDED BY THE COPYRIGHT HOLDERS AND CONTRIBUTORS "AS IS" AND ANY EXPRESS OR
IMPLIED WARRANTIES, INCLUDING, BUT NOT LIMITED TO, THE IMPLIED WARRANTIES OF MERCHANTABILITY AND
FITNESS FOR A PARTICULAR PURPOSE ARE DISCLAIMED. IN NO EVENT SHALL THE COPYRIGHT HOLDER OR
CONTRIBUTORS BE LIABLE FOR ANY DIRECT, INDIRECT, INCIDENTAL, SPECIAL, EXEMPLARY, OR CONSEQUENTIAL
DAMAGES (INCLUDING, BUT NOT LIMITED TO, PROCUREMENT OF SUBSTITUTE GOODS OR SERVICES; LOSS OF USE,
DATA, OR PROFITS; OR BUSINESS INTERRUPTION) HOWEVER CAUSED AND ON ANY THEORY OF LIABILITY, WHETHER
IN CONTRACT, STRICT LIABILITY, OR TORT (INCLUDING NEGLIGENCE OR OTHERWISE) ARISING IN ANY WAY OUT
OF THE USE OF THIS SOFTWARE, EVEN IF ADVISED OF THE POSSIBILITY OF SUCH DAMAGE.
"""

ROBOFMU_LICENSE_FILE = "robofmu-BSD-3-Clause.txt"
HEADERS_LICENSE_FILE = "FMI-headers-BSD-2-Clause.txt"

# what a binary for each platform was made with and how robofmu checked it (docs/other_tools.md)
PLATFORM_NOTES = {
    "x86_64-linux": "gcc; loaded by fmpy, libcosim, ecos and robofmu's master in the test suite",
    "aarch64-linux": "GCC (aarch64-linux-gnu-gcc with -ffp-contract=off when cross-compiled); run under "
                     "qemu-aarch64 by robofmu's tests",
    "x86_64-windows": "x86_64-w64-mingw32-gcc, static libgcc, imports only KERNEL32.dll and msvcrt.dll; "
                      "run under wine by robofmu's tests",
    "x86_64-darwin": "zig cc (macOS 11.0 and later); checked as a Mach-O dylib with the FMI exports, "
                     "not run on a Mac",
    "aarch64-darwin": "zig cc (macOS 11.0 and later); checked as a Mach-O dylib with the FMI exports, "
                      "not run on a Mac",
}


def _e(x) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def _num(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (tuple, list)):
        return " ".join(fmt_real(x) for x in v)
    return fmt_real(v)


def headers_license(header_dir: str, fmi_version: int) -> str:
    """The licence text of the FMI headers, cut from the comment at the top of fmi<2|3>Functions.h: from
    its copyright line to the end of the disclaimer (the headers carry it themselves)."""
    path = os.path.join(header_dir, f"fmi{fmi_version}Functions.h")
    with open(path, encoding="utf-8", errors="replace") as fh:
        text = fh.read()
    m = re.search(r"^[ \t]*Copyright \(C\).*?POSSIBILITY OF SUCH DAMAGE\.", text, re.S | re.M)
    if not m:
        raise ValueError(f"{path}: no licence text found in its header comment")
    lines = [ln.rstrip() for ln in m.group(0).splitlines()]
    indent = min((len(ln) - len(ln.lstrip()) for ln in lines if ln.strip()), default=0)
    body = "\n".join(ln[indent:] for ln in lines)
    return (f"The FMI {fmi_version}.0 headers in sources/ (fmi{fmi_version}*.h, as distributed with FMPy) "
            f"carry this licence:\n\n{body}\n")


def license_entry(spec: FmuSpec, fmi_version: int) -> str:
    """documentation/licenses/license.txt: which part of the FMU is under which licence."""
    lic = spec.meta.get("license") or "not stated"
    owner = spec.meta.get("copyright") or spec.meta.get("author") or "its author"
    return "\n".join([
        f"Licences of the FMU {spec.model_name} (modelIdentifier {spec.model_identifier}), built by robofmu.",
        "",
        f"* The model (its declaration and the C generated from it: sources/model.c, sources/model.h, "
        f"sources/{spec.model_identifier}_casadi.c/.h and the compiled binaries' model part): "
        f"{lic}, as declared by {owner} (the license attribute of modelDescription.xml).",
        "  The CasADi C contains template code from CasADi, which its header states to be under MIT-0.",
        f"* The FMI wrapper and glue from robofmu (sources/fmi{fmi_version}_wrapper.c, rf_core.h, "
        f"robofmu_model.h, and their part of every binary): BSD-3-Clause, text in {ROBOFMU_LICENSE_FILE}.",
        f"* The FMI {fmi_version}.0 headers (sources/fmi{fmi_version}*.h): BSD-2-Clause, "
        f"text in {HEADERS_LICENSE_FILE}.",
        "",
    ])


# ------------------------------------------------------------------------------------------------
# the page
# ------------------------------------------------------------------------------------------------

def _table(head: list[str], rows: list[list[str]], attrs: str = "") -> list[str]:
    L = [f"<table{attrs}>", "<thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr></thead>", "<tbody>"]
    L += ["<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows]
    L += ["</tbody>", "</table>"]
    return L


def _variable_rows(spec: FmuSpec, fmi_version: int) -> list[list[str]]:
    rows = []
    if fmi_version == 2:
        for v in spec.variables:
            rows.append([_e(v.name), str(v.value_reference), _e(v.causality), _e(v.variability), _e(v.initial or ""),
                         "", _num(v.start), _e(v.unit), _e(v.display_unit or ""), _num(v.min), _num(v.max),
                         _num(v.nominal), _e(v.description)])
    else:
        for v in spec.variables3:
            rows.append([_e(v.name), str(v.value_reference), _e(v.causality), _e(v.variability), _e(v.initial or ""),
                         _e("x".join(map(str, v.dims))), _num(v.start), _e(v.unit), _e(v.display_unit or ""),
                         _num(v.min), _num(v.max), _num(v.nominal), _e(v.description)])
    return rows


def _short_expr(expr) -> str:
    s = str(expr)
    if len(s) <= EQUATION_CHARS:
        return s
    try:
        import casadi as ca

        n = ca.Function("n", ca.symvar(expr), [expr]).n_instructions()
        return f"{s[:EQUATION_CHARS]} ... (shortened; {len(s)} characters, {n} CasADi instructions)"
    except Exception:  # noqa: BLE001 - a summary only
        return f"{s[:EQUATION_CHARS]} ... (shortened; {len(s)} characters)"


def _equations(block) -> list[str]:
    """`der(x) = ...`, `x(t+h) = ...`, `y = ...` and `x(t0) = ...` of a declared Model, else []."""
    model = getattr(block, "model", None)
    der = getattr(model, "_der", None)
    if model is None or der is None or not hasattr(model, "of_kind"):
        return []
    upd = getattr(model, "_update", {}) or {}
    L = []
    for v in model.of_kind("state"):
        st = v.start_numeric()
        L.append(f"{v.name}(t0) = " + (_num(tuple(float(x) for x in st)) if st is not None else _short_expr(v.start)))
    for v in model.of_kind("state"):
        L.append(f"der({v.name}) = {_short_expr(der[v.name])}")
    for v in model.of_kind("state"):
        if v.name in upd:
            L.append(f"{v.name}(t + step_size) = {_short_expr(upd[v.name])}   (update equation)")
    for v in model.of_kind("output"):
        L.append(f"{v.name} = {_short_expr(v.sym)}")
    return L


def _functions(block, spec: FmuSpec) -> list[list[str]]:
    rows = []
    for name in ("init", "output", "deriv", "step", "output_step"):
        f = getattr(block, name, None)
        if f is None:
            continue
        ins = ", ".join(f"{f.name_in(i)}[{f.size1_in(i) * f.size2_in(i)}]" for i in range(f.n_in()))
        outs = ", ".join(f"{f.name_out(i)}[{f.size1_out(i) * f.size2_out(i)}]" for i in range(f.n_out()))
        try:
            n = str(f.n_instructions())
        except Exception:  # noqa: BLE001 - MX Functions of some kinds do not count
            n = ""
        rows.append([_e(name), _e(f"({ins}) -> ({outs})"), n])
    return rows


def _feedthrough(spec: FmuSpec) -> list[str]:
    """One line per output that depends directly on inputs (FMI 2.0 element names)."""
    out = []
    for i in range(spec.ny):
        deps = spec.output_input_deps[i]
        if deps:
            out.append(f"{spec.var('y', i).name} depends directly on "
                       + ", ".join(spec.var("u", j).name for j in deps))
    return out


def binaries_html(binaries: dict, fmi_version: int, extra_cflags) -> str:
    """The marked binaries table: platform, file in the archive, how it was made and checked."""
    from .platforms import PLATFORMS

    order = [n for n in PLATFORMS if n in binaries]
    rows = [[_e(n), f"<code>{_e(binaries[n])}</code>", _e(PLATFORM_NOTES.get(n, ""))] for n in order]
    flags = shlex.join(list(extra_cflags or []))
    L = [BEGIN, f"<p>This FMU has binaries for {len(order)} platform{'s' if len(order) != 1 else ''}: "
         + ", ".join(f"<span class=\"platform\">{_e(n)}</span>" for n in order) + ".</p>"]
    L += _table(["platform", "binary", "made with, and how robofmu checked it"], rows,
                f' id="binaries" data-extra-cflags="{_e(flags)}"')
    L.append(END)
    return "\n".join(L)


def recorded_extra_cflags(page: str) -> list[str]:
    """The extra compiler flags that index.html's binaries table records (data-extra-cflags)."""
    m = re.search(r'id="binaries" data-extra-cflags="([^"]*)"', page)
    return shlex.split(html.unescape(m.group(1))) if m else []


def with_binaries(page: str, binaries: dict, fmi_version: int) -> str:
    """`page` with its binaries table replaced by one for `binaries` (the same extra flags)."""
    i, j = page.find(BEGIN), page.find(END)
    if i < 0 or j < i:
        raise ValueError("documentation/index.html has no robofmu binaries section")
    return page[:i] + binaries_html(binaries, fmi_version, recorded_extra_cflags(page)) + page[j + len(END):]


def index_html(spec: FmuSpec, block, fmi_version: int, guid: str, date: str, model_description: str,
               binaries: dict, extra_cflags) -> str:
    m = spec.meta
    md = ET.fromstring(model_description)
    title = f"{spec.model_name}: FMI {fmi_version}.0 FMU"
    L = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">', f"<title>{_e(title)}</title>",
         "<style>body{font-family:sans-serif;max-width:72em;margin:1em auto;padding:0 1em}"
         "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:2px 6px;"
         "text-align:left;vertical-align:top}code,pre{font-size:90%}</style>",
         "</head>", "<body>", f"<h1>{_e(spec.model_name)}</h1>", f'<p id="description">{_e(spec.description)}</p>']
    token = "GUID" if fmi_version == 2 else "instantiationToken"
    info = [("FMI version", f"{fmi_version}.0"), ("modelIdentifier", spec.model_identifier), (token, guid),
            ("author", m.get("author")), ("version", m.get("version")), ("license", m.get("license")),
            ("copyright", m.get("copyright")), ("generation tool", "robofmu"), ("generated", date)]
    L.append("<h2>Model</h2>")
    L += _table(["", ""], [[_e(k), _e(v)] for k, v in info if v], ' id="model"')

    L.append("<h2>Interfaces and capabilities</h2>")
    L.append("<p>Both interfaces share the modelIdentifier and the binaries. Attributes as in modelDescription.xml:</p>")
    rows = []
    for tag in ("CoSimulation", "ModelExchange"):
        el = md.find(tag)
        if el is not None:
            attrs = "<br>".join(f"{_e(k)} = {_e(v)}" for k, v in el.attrib.items() if k != "modelIdentifier")
            rows.append([_e(tag), attrs])
    L += _table(["interface", "capabilities"], rows, ' id="capabilities"')
    if fmi_version == 2:
        L.append("<p>numberOfEventIndicators = 0; FMU state get, set and serialize; directional derivatives; "
                 "Co-Simulation input interpolation (fmi2SetRealInputDerivatives, order 1) and output "
                 "derivatives of order up to maxOutputDerivativeOrder.</p>")
    else:
        L.append("<p>No event indicators, no clocks, no event mode in Co-Simulation; FMU state get, set and "
                 "serialize; directional derivatives (no adjoint derivatives).</p>")

    L.append("<h2>Default experiment</h2>")
    L += _table(["startTime [s]", "stopTime [s]", "stepSize [s]", "tolerance"],
                [[fmt_real(spec.start_time), fmt_real(spec.stop_time), fmt_real(spec.step_size),
                  fmt_real(spec.tolerance)]], ' id="experiment"')

    L.append("<h2>Variables</h2>")
    nvars = len(spec.variables) if fmi_version == 2 else len(spec.variables3)
    L.append(f"<p>{nvars} variables; in scalars: {spec.np} parameters, {spec.nu} inputs, {spec.ny} outputs, "
             f"{spec.nx} continuous states and their {spec.nx} derivatives"
             + (", the FMI 3.0 arrays serialized row-major" if fmi_version == 3 else "") + ".</p>")
    L += _table(["name", "valueReference", "causality", "variability", "initial", "dimensions", "start", "unit",
                 "displayUnit", "min", "max", "nominal", "description"], _variable_rows(spec, fmi_version),
                ' id="variables"')

    used = sorted({v.unit for v in (spec.variables if fmi_version == 2 else spec.variables3) if v.unit})
    if used:  # the <UnitDefinitions> of this version's XML
        L.append("<h2>Units</h2>")
        urows = []
        for name in used:
            base = spec.units[name]
            urows.append([_e(name), _e(" ".join(f"{k}={v}" for k, v in base.attributes().items()) or "1")])
        L += _table(["unit", "SI base unit (FMI BaseUnit attributes)"], urows, ' id="units"')

    L.append("<h2>Equations</h2>")
    eqs = _equations(block)
    if eqs:
        L.append("<p>As declared (CasADi notation; vectors and matrices column-major):</p>")
        L.append('<pre id="equations">' + _e("\n".join(eqs)) + "</pre>")
    else:
        L.append("<p>The Block's equations are CasADi Functions (no declaration to print); their summary:</p>")
    integ = spec.options.get("integrator")
    if integ:
        held = "inputs held, or following their derivatives (fmi2SetRealInputDerivatives)" if fmi_version == 2 \
            else "inputs held"
        L.append(f"<p>Co-Simulation step (fmi{fmi_version}DoStep): {_e(integ)}, "
                 f"{_e(spec.options.get('substeps', 1))} substep(s) per communication step, {held}.</p>")
        tp = spec.tolerance_parameter()
        if tp is not None:
            init = "fmi2SetupExperiment" if fmi_version == 2 else "fmi3EnterInitializationMode"
            L.append(f"<p>The integrator's relative tolerance is the parameter "
                     f"<code>{_e(spec.options['rtol_parameter'])}</code>: a tolerance given in {init} sets it "
                     f"(within its range {_e(fmt_real(tp[1]))} .. {_e(fmt_real(tp[2]))}), unless the importer sets "
                     "the parameter itself.</p>")
    L += _table(["Function", "signature", "CasADi instructions"], _functions(block, spec), ' id="functions"')
    ft = _feedthrough(spec)
    L.append("<p>Direct feedthrough: " + ("; ".join(_e(x) for x in ft) if ft else "no output depends directly on an "
                                          "input") + ".</p>")
    L.append("<h2>Platforms</h2>")
    L.append(binaries_html(binaries, fmi_version, extra_cflags))
    L.append("<p>sources/ holds everything to compile the binary for any other platform "
             + ("(the file list is in modelDescription.xml)" if fmi_version == 2 else "(sources/buildDescription.xml)")
             + ".</p>")

    L.append("<h2>Licences</h2>")
    L.append(f"<p>Model: {_e(m.get('license') or 'not stated')}. robofmu's FMI wrapper and glue: BSD-3-Clause "
             f'(<a href="licenses/{ROBOFMU_LICENSE_FILE}">text</a>). FMI headers: BSD-2-Clause '
             f'(<a href="licenses/{HEADERS_LICENSE_FILE}">text</a>). Overview: '
             '<a href="licenses/license.txt">licenses/license.txt</a>.</p>')
    L += ["</body>", "</html>", ""]
    return "\n".join(L)


def write_documentation(root: str, spec: FmuSpec, block, fmi_version: int, guid: str, date: str, binaries: dict,
                        extra_cflags, license_sources: dict) -> None:
    """Write documentation/ into the unzipped FMU tree `root` (after modelDescription.xml)."""
    d = os.path.join(root, "documentation")
    lic = os.path.join(d, "licenses")
    os.makedirs(lic, exist_ok=True)
    with open(os.path.join(root, "modelDescription.xml"), encoding="utf-8") as fh:
        xml = fh.read()
    files = {
        os.path.join(d, "index.html"): index_html(spec, block, fmi_version, guid, date, xml, binaries, extra_cflags),
        os.path.join(lic, "license.txt"): license_entry(spec, fmi_version),
        os.path.join(lic, ROBOFMU_LICENSE_FILE): ROBOFMU_LICENSE,
        os.path.join(lic, HEADERS_LICENSE_FILE): headers_license(license_sources["fmi_headers"], fmi_version),
    }
    for path, text in files.items():
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text)


__all__ = ["write_documentation", "index_html", "binaries_html", "with_binaries", "recorded_extra_cflags",
           "headers_license", "license_entry", "ROBOFMU_LICENSE", "PLATFORM_NOTES"]


def with_experiment(page: str, values: dict) -> str:
    """`page` with its DefaultExperiment table showing `values` (startTime, stopTime, stepSize, tolerance as
    written in modelDescription.xml)."""
    i = page.find(' id="experiment"')
    if i < 0:
        raise ValueError("documentation/index.html has no experiment table")
    start = page.rfind("<table", 0, i)
    end = page.find("</table>", i) + len("</table>")
    row = [_e(values.get(k) or "") for k in ("startTime", "stopTime", "stepSize", "tolerance")]
    table = "\n".join(_table(["startTime [s]", "stopTime [s]", "stepSize [s]", "tolerance"], [row], ' id="experiment"'))
    return page[:start] + table + page[end:]
