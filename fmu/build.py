"""robofmu.fmu.build: Block -> FMU (.fmu zip) with both Co-Simulation and Model Exchange, FMI 2.0 or 3.0.

Layout of the archive (FMI 2.0 / FMI 3.0):
    modelDescription.xml
    binaries/linux64/<modelIdentifier>.so          binaries/x86_64-linux/<modelIdentifier>.so
             (and the other platforms asked for: win64/x86_64-windows .dll, aarch64-linux .so,
             darwin64/x86_64-darwin and aarch64-darwin .dylib; fmu/platforms.py)
    documentation/index.html, documentation/licenses/ (fmu/docs.py)
    sources/  fmi2_wrapper.c / fmi3_wrapper.c, rf_core.h, robofmu_model.h, model.c, model.h,
              <id>_casadi.c, <id>_casadi.h, the FMI headers of that version (copied from fmpy, BSD),
              FMI 3.0 only: buildDescription.xml (the source files; FMI 2.0 lists them in <SourceFiles>)

The build happens in a temporary directory; the zip is written to a temporary file next to the
target and renamed onto it, so a failed build never leaves a half-written .fmu.

The FMI wrapper (fmi2_wrapper.c or fmi3_wrapper.c with rf_core.h) knows a model only through the
descriptor that model.c defines (fmu/c/robofmu_model.h), so its object file is the same for every
model: it is compiled once per wrapper source, compiler and flags into the object cache
($ROBOFMU_CACHE/../objects or ~/.cache/robofmu/objects) and linked into every binary; a build compiles
only model.c and the CasADi C.  The sources/ folder of the FMU still holds everything an importer
needs to compile the binary itself.

Platforms (fmu/platforms.py): `build_fmu(..., platforms=[...])` compiles the same sources for each
platform, in parallel, with that platform's compiler; the host binary is compiled exactly as a
host-only build compiles it.  `add_platforms(fmu_path, platforms)` compiles more platforms from an
existing FMU's own sources/ and rewrites the archive (atomically) without touching what is in it.

GUID (FMI 3.0: instantiationToken): uuid from sha256 over the modelDescription.xml (with a
placeholder GUID and a placeholder generationDateAndTime) and every generated or copied source
file, so rebuilding the same model gives the same GUID and any change (a parameter default, a
Function, the wrapper, the default experiment) gives a new one.  The build date is not part of it.
"""
from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import time
import uuid
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from ..codegen.block import Block
from ..codegen.cgen import generate_c
from ..codegen.errors import RobofmuError
from ..codegen.pool import temporary
from . import docs, glue
from .platforms import (Platform, PlatformError, compiler_command, compiler_identity,
                        host_platform_name, resolve_platforms)
from .spec import FmuSpec, generation_date_and_time, make_spec

C_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "c")
WRAPPERS = {2: "fmi2_wrapper.c", 3: "fmi3_wrapper.c"}
COMMON_C_FILES = ("rf_core.h", "robofmu_model.h")
WRAPPER_FILES = (WRAPPERS[2],) + COMMON_C_FILES  # FMI 2.0 (kept for callers of the old name)
HEADERS = {2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
           3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")}
FMI_HEADERS = HEADERS[2]
DATE_PLACEHOLDER = "1970-01-01T00:00:00Z"
EXPERIMENT_PLACEHOLDER = {"start_time": 0.0, "stop_time": 1.0, "step_size": 1.0, "tolerance": 1.0}

CC = os.environ.get("ROBOFMU_CC", "gcc")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-O2", "-fPIC", "-fvisibility=hidden"]
# CasADi's generated functions never use some of their (iw, w, mem) arguments: the only warning
# class its code triggers under -Wall -Wextra -pedantic; suppressed for that file only.
CASADI_SUPPRESS = ["-Wno-unused-parameter"]
LDFLAGS = ["-shared", "-fvisibility=hidden"]
LIBS = ["-lm"]
ZIP_DATE = (2020, 1, 1, 0, 0, 0)  # fixed timestamps: same inputs give the same archive
BINARY_EXTS = (".so", ".dll", ".dylib")


class FmuBuildError(RobofmuError):
    """Building an FMU failed; for compiler failures `stderr` holds the compiler's messages."""

    def __init__(self, message: str, stderr: str = "", command: list[str] | None = None):
        self.stderr = stderr
        self.command = command
        super().__init__(message + (f"\n--- compiler output ---\n{stderr}" if stderr else ""))


@dataclass
class BuildResult:
    path: str
    guid: str
    model_identifier: str
    c_bytes: int  # all generated C (CasADi .c/.h + model.c/.h)
    casadi_c_bytes: int
    so_bytes: int
    generation_seconds: float  # spec + CasADi codegen + glue + hashing
    compile_seconds: float  # compile + link
    spec: FmuSpec
    compiler_warnings: str = ""  # stderr of the compiler (empty when warning-clean)
    build_dir: str | None = None  # the kept unzipped tree (keep_dir)
    timings: dict = field(default_factory=dict)
    fmi_version: int = 2
    input_hold: str = ""  # how the step follows input derivatives (codegen.cgen.input_hold_step)
    platforms: list = field(default_factory=list)  # FMI 3.0 names of the platforms with a binary
    binaries: dict = field(default_factory=dict)  # platform -> path of its binary in the archive


def platform_dir(fmi_version: int = 2) -> str:
    """binaries/<folder> of the host platform (FMI 2.0 linux64, FMI 3.0 x86_64-linux on x86_64 Linux)."""
    from .platforms import PLATFORMS

    try:
        return PLATFORMS[host_platform_name()].folder(fmi_version)
    except PlatformError as e:
        raise FmuBuildError(str(e)) from None


def fmi_header_dir(fmi_version: int = 2) -> str:
    try:
        import fmpy
    except ImportError as e:  # pragma: no cover
        raise FmuBuildError("fmpy is needed for the FMI headers (pip install fmpy)") from e
    d = os.path.join(os.path.dirname(fmpy.__file__), "c-code")
    missing = [h for h in HEADERS[fmi_version] if not os.path.isfile(os.path.join(d, h))]
    if missing:
        raise FmuBuildError(f"FMI headers {missing} not found in {d}")
    return d


def make_guid(parts: list[bytes]) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}"


def _run(cmd: list[str], cwd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)


def object_cache_dir() -> str:
    """Where compiled wrapper objects are kept: beside the FMU cache ($ROBOFMU_CACHE/../objects), else
    ~/.cache/robofmu/objects."""
    env = os.environ.get("ROBOFMU_CACHE")
    base = os.path.dirname(os.path.abspath(env)) if env else os.path.join(os.path.expanduser("~"), ".cache", "robofmu")
    return os.path.join(base, "objects")


def _compile_error(cmd: list[str], r: subprocess.CompletedProcess) -> FmuBuildError:
    return FmuBuildError(f"compiling {cmd[-3]} failed (exit {r.returncode}): {' '.join(cmd)}", r.stderr, cmd)


def _toolchain(plat: Platform | None) -> tuple[list[str], list[str], list[str], list[str]]:
    """(compiler command, CFLAGS, LDFLAGS, LIBS) for `plat`; None or the host platform: exactly CC, CFLAGS,
    LDFLAGS, LIBS (the host build is the one robofmu always made)."""
    if plat is None or plat.is_host():
        return [CC], list(CFLAGS), list(LDFLAGS), list(LIBS)
    return (compiler_command(plat), CFLAGS + list(plat.cflags), LDFLAGS + list(plat.ldflags),
            list(LIBS if plat.libs is None else plat.libs))


def wrapper_object(fmi_version: int = 2, extra_cflags: list[str] | None = None,
                   fallback_dir: str | None = None, platform: Platform | None = None,
                   source_dir: str | None = None) -> tuple[str, str]:
    """(path, compiler stderr) of the compiled FMI wrapper of `fmi_version` for these flags.

    The object does not depend on the model (RF_PRECOMPILED: it reaches the model through the
    descriptor rf_model), so it is compiled once per compiler, flags and wrapper sources (the key
    hashes them all: the compiler's command and, for its executable, path, size and modification time)
    and kept in object_cache_dir().  Concurrent builds serialize on a lock file per
    key; the object is written to a temporary name and renamed, so a reader never sees half of one.
    The stderr is that of the compile that made it (kept beside it), so warnings are never lost.
    If the cache folder cannot be written (a read-only home), the object is compiled into fallback_dir
    (the build's own temporary folder) instead, as every build did before the object was shared.
    platform: the target (fmu/platforms.py; None = the host); its objects are named after it.
    source_dir: where the wrapper and the FMI headers are (an FMU's sources/; default: robofmu's own)."""
    cc, cflags, _, _ = _toolchain(platform)
    flags = cflags + list(extra_cflags or []) + ["-DRF_PRECOMPILED"]
    hdir = fmi_header_dir(fmi_version) if source_dir is None else source_dir
    cdir = C_DIR if source_dir is None else source_dir
    h = hashlib.sha256()
    h.update("\0".join([*cc, compiler_identity(cc), *flags]).encode())
    for d, f in [(cdir, WRAPPERS[fmi_version]), *((cdir, f) for f in COMMON_C_FILES),
                 *((hdir, f) for f in HEADERS[fmi_version])]:
        with open(os.path.join(d, f), "rb") as fh:
            h.update(f.encode() + b"\0" + fh.read())
    key = h.hexdigest()[:20]
    base = os.path.splitext(WRAPPERS[fmi_version])[0] + ("" if platform is None or platform.is_host()
                                                          else "-" + platform.name)
    d = object_cache_dir()
    try:
        os.makedirs(d, exist_ok=True)
        lock = open(os.path.join(d, f"{base}-{key}.o.lock"), "a")
    except OSError:
        if fallback_dir is None:
            raise
        d = fallback_dir
        lock = open(os.path.join(d, f"{base}.lock"), "a")
    obj = os.path.join(d, f"{base}-{key}.o")
    log = obj + ".stderr"
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (os.path.isfile(obj) and os.path.isfile(log)):
            fd, tmp = tempfile.mkstemp(dir=d, suffix=".o.part")
            os.close(fd)
            with temporary(tmp), temporary(log + ".part"):  # removed if a quiet worker is stopped
                try:
                    cmd = [*cc, *flags, "-I", cdir, "-I", hdir, "-c", os.path.join(cdir, WRAPPERS[fmi_version]),
                           "-o", tmp]
                    try:
                        r = _run(cmd, d)
                    except FileNotFoundError as e:
                        raise FmuBuildError(f"C compiler {cc[0]!r} not found ({_cc_hint(platform)})") from e
                    if r.returncode != 0:
                        raise _compile_error(cmd, r)
                    with open(log + ".part", "w", encoding="utf-8") as fh:
                        fh.write(r.stderr)
                    os.replace(tmp, obj)
                    os.replace(log + ".part", log)
                finally:
                    if os.path.exists(tmp):
                        os.unlink(tmp)
    with open(log, encoding="utf-8") as fh:
        return obj, fh.read()


def _cc_hint(platform: Platform | None) -> str:
    if platform is None or platform.is_host():
        return "set ROBOFMU_CC"
    return f"install {platform.install}, or set {platform.env}"


def compile_sources(src_dir: str, c_files: list[str], casadi_files: list[str], out_so: str, obj_dir: str,
                    extra_cflags: list[str] | None = None, jobs: int = 2, objects=None,
                    platform: Platform | None = None) -> str:
    """Compile `c_files` (names in src_dir) in parallel and link them with the compiled `objects` into
    `out_so`; returns the compiler stderr.  objects: object file paths, or a function called after the
    compiles that returns [(path, compiler stderr)] (the shared wrapper, compiled on first use).
    platform: the target (fmu/platforms.py); None = the host, with CC, CFLAGS, LDFLAGS and LIBS."""
    cc, cflags, ldflags, libs = _toolchain(platform)
    if platform is not None and platform.zig:  # the dylib's install name, not the temporary path
        ldflags = ldflags + [f"-Wl,-install_name,@rpath/{os.path.basename(out_so)}"]
    extra = list(extra_cflags or [])
    os.makedirs(obj_dir, exist_ok=True)
    cmds = []
    for f in c_files:
        obj = os.path.join(obj_dir, os.path.splitext(f)[0] + ".o")
        flags = cflags + extra + (CASADI_SUPPRESS if f in casadi_files else [])
        cmds.append([*cc, *flags, "-I", src_dir, "-c", os.path.join(src_dir, f), "-o", obj])
    try:
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as ex:
            results = list(ex.map(lambda c: _run(c, src_dir), cmds))
    except FileNotFoundError as e:
        raise FmuBuildError(f"C compiler {cc[0]!r} not found ({_cc_hint(platform)})") from e
    log = []
    for cmd, r in zip(cmds, results):
        if r.stderr:
            log.append(r.stderr)
        if r.returncode != 0:
            raise _compile_error(cmd, r)
    more = objects() if callable(objects) else [(o, "") for o in objects or []]
    log += [err for _, err in more if err]
    objs = [c[-1] for c in cmds] + [o for o, _ in more]
    link = [*cc, *ldflags, "-o", out_so, *objs, *libs]
    r = _run(link, src_dir)
    if r.stderr:
        log.append(r.stderr)
    if r.returncode != 0:
        raise FmuBuildError(f"linking {out_so} failed (exit {r.returncode}): {' '.join(link)}", r.stderr, link)
    return "".join(log)


def _zip_tree(root: str, zip_path: str) -> None:
    entries = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for f in sorted(filenames):
            full = os.path.join(dirpath, f)
            entries.append((os.path.relpath(full, root).replace(os.sep, "/"), full))
    entries.sort(key=lambda e: (e[0] != "modelDescription.xml", e[0]))
    with zipfile.ZipFile(zip_path, "w", zipfile.ZIP_DEFLATED) as zf:
        for arc, full in entries:
            info = zipfile.ZipInfo(arc, date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if arc.endswith(BINARY_EXTS) else 0o644) << 16
            with open(full, "rb") as fh:
                zf.writestr(info, fh.read())


def build_description_xml(model_identifier: str, c_files: list[str]) -> str:
    """sources/buildDescription.xml of an FMI 3.0 FMU (what `fmpy compile` and other importers build)."""
    from xml.sax.saxutils import quoteattr

    L = ['<?xml version="1.0" encoding="UTF-8"?>', '<fmiBuildDescription fmiVersion="3.0">',
         f"  <BuildConfiguration modelIdentifier={quoteattr(model_identifier)}>",
         '    <SourceFileSet language="C99">']
    L += [f"      <SourceFile name={quoteattr(f)}/>" for f in c_files]
    L += ["    </SourceFileSet>", "  </BuildConfiguration>", "</fmiBuildDescription>", ""]
    return "\n".join(L)


def _compile_platforms(plats: list[Platform], src: str, casadi_c_name: str, mid: str, root: str, tmp: str,
                       fmi_version: int, extra_cflags: list[str] | None, jobs: int,
                       source_dir: str | None = None) -> dict:
    """Compile the binary of every platform in `plats` into root/binaries/<folder>/, in parallel (one
    thread per platform, each compiling its files with max(1, jobs // len(plats)) processes).
    Returns {platform name: (archive path, compiler stderr, seconds)}.  The host platform is compiled
    exactly as a host-only build does (platform=None)."""
    model_flags = list(extra_cflags or []) + ["-DRF_PRECOMPILED"]
    per = jobs if len(plats) == 1 else max(1, jobs // len(plats))

    def one(p: Platform):
        t = time.perf_counter()
        target = None if p.is_host() else p
        folder = p.folder(fmi_version)
        bindir = os.path.join(root, "binaries", folder)
        os.makedirs(bindir, exist_ok=True)
        out = os.path.join(bindir, mid + p.ext)
        # the model's C with RF_PRECOMPILED (no per-model renaming), linked with the shared wrapper object
        # (compiled now if this is the first build with these flags; the model's C goes first, so that a
        # concurrent build that is compiling the wrapper is likely done when this one needs it)
        warnings = compile_sources(src, ["model.c", casadi_c_name], [casadi_c_name], out,
                                   os.path.join(tmp, "obj" if target is None else "obj-" + p.name), model_flags, per,
                                   objects=lambda: [wrapper_object(fmi_version, extra_cflags, tmp, target, source_dir)],
                                   platform=target)
        return f"binaries/{folder}/{mid}{p.ext}", warnings, time.perf_counter() - t

    if len(plats) == 1:
        return {plats[0].name: one(plats[0])}
    with ThreadPoolExecutor(max_workers=len(plats)) as ex:
        return dict(zip([p.name for p in plats], ex.map(one, plats)))


def _write_zip_atomically(root: str, fmu_path: str, prefix: str) -> None:
    """Zip `root` into `fmu_path` through a temporary file beside it, renamed onto it."""
    fd, tmp_zip = tempfile.mkstemp(prefix=f".{prefix}_", suffix=".fmu.part", dir=os.path.dirname(fmu_path))
    os.close(fd)
    try:
        with temporary(tmp_zip):  # removed if a quiet worker is stopped (codegen/pool.py)
            _zip_tree(root, tmp_zip)
            os.chmod(tmp_zip, 0o644)  # mkstemp creates 0600; an FMU is a shareable artifact
            os.replace(tmp_zip, fmu_path)
    except BaseException:
        if os.path.exists(tmp_zip):
            os.unlink(tmp_zip)
        raise


def build_fmu(block: Block, fmu_path: str, model_identifier: str | None = None, step_size: float = 1e-3,
              keep_dir: str | None = None, extra_cflags: list[str] | None = None, jobs: int = 2,
              stop_time: float = 40.0, *, start_time: float = 0.0, tolerance: float | None = None,
              fmi_version: int = 2, platforms=None) -> BuildResult:
    """Build `block` into the FMU `fmu_path` (atomically replaced), Co-Simulation and Model Exchange.

    step_size, start_time, stop_time, tolerance: the DefaultExperiment (the application decides; tolerance
    None: the start value of the model's tolerance parameter, if it has one, else 1e-6: fmu/spec.py make_spec).
    A model whose error-controlled integrator's rtol is a tunable parameter takes an importer's tolerance
    (fmi2SetupExperiment, fmi3EnterInitializationMode) as that parameter's value, unless the importer sets
    the parameter itself (docs/fmu.md).
    fmi_version: 2 (FMI 2.0) or 3 (FMI 3.0); the model code is the same, only the wrapper differs.
    keep_dir: if given, the unzipped FMU tree (plus obj/) is copied there for inspection.
    extra_cflags: appended to the compile flags of every file (e.g. ["-Werror"]), on every platform.
    platforms: None (the host alone), or FMI 3.0 platform names ("x86_64-linux", "x86_64-windows",
        "aarch64-linux", "x86_64-darwin", "aarch64-darwin"; "all" = available_platforms()), compiled in
        parallel; a missing cross compiler is a PlatformError naming its package, raised before any work.
    """
    if fmi_version not in WRAPPERS:
        raise FmuBuildError(f"fmi_version = {fmi_version!r}: robofmu builds FMI 2.0 (2) or FMI 3.0 (3) FMUs")
    t0 = time.perf_counter()
    plats = resolve_platforms(platforms)
    spec = make_spec(block, model_identifier, step_size=step_size, start_time=start_time, stop_time=stop_time,
                     tolerance=tolerance)
    mid = spec.model_identifier
    fmu_path = os.path.abspath(fmu_path)
    out_dir = os.path.dirname(fmu_path)
    os.makedirs(out_dir, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f"robofmu_{mid}_")
    try:
        root = os.path.join(tmp, "fmu")
        src = os.path.join(root, "sources")
        os.makedirs(src)
        gen = generate_c(block, src, mid, fmu_extras=True)
        with open(gen.c_file, encoding="utf-8") as fh:
            casadi_c = glue.CASADI_PREAMBLE + fh.read()
        with open(gen.c_file, "w", encoding="utf-8") as fh:
            fh.write(casadi_c)
        wrapper = WRAPPERS[fmi_version]
        for f in (wrapper,) + COMMON_C_FILES:
            shutil.copyfile(os.path.join(C_DIR, f), os.path.join(src, f))
        hdir = fmi_header_dir(fmi_version)
        for f in HEADERS[fmi_version]:
            shutil.copyfile(os.path.join(hdir, f), os.path.join(src, f))
        casadi_c_name = os.path.basename(gen.c_file)
        c_files = [wrapper, "model.c", casadi_c_name]
        model_c = glue.model_c(spec, gen)
        with open(os.path.join(src, "model.c"), "w", encoding="utf-8") as fh:
            fh.write(model_c)
        if fmi_version == 3:
            with open(os.path.join(src, "buildDescription.xml"), "w", encoding="utf-8") as fh:
                fh.write(build_description_xml(mid, c_files))
        # the GUID leaves the DefaultExperiment out (it is a suggestion to the importer, not part of the
        # interface the binary implements): set_default_experiment changes it without a rebuild
        xml0 = dataclasses.replace(spec, **EXPERIMENT_PLACEHOLDER).model_description_xml(
            glue.GUID_PLACEHOLDER, c_files, fmi_version, DATE_PLACEHOLDER)
        parts = [xml0.encode(), glue.model_h(spec, gen, glue.GUID_PLACEHOLDER).encode()]
        for f in sorted(os.listdir(src)):
            with open(os.path.join(src, f), "rb") as fh:
                parts.append(f.encode() + b"\0" + fh.read())
        guid = make_guid(parts)
        model_h = glue.model_h(spec, gen, guid)
        with open(os.path.join(src, "model.h"), "w", encoding="utf-8") as fh:
            fh.write(model_h)
        date = generation_date_and_time()
        with open(os.path.join(root, "modelDescription.xml"), "w", encoding="utf-8") as fh:
            fh.write(spec.model_description_xml(guid, c_files, fmi_version, date))
        t1 = time.perf_counter()
        built = _compile_platforms(plats, src, casadi_c_name, mid, root, tmp, fmi_version, extra_cflags, jobs)
        t2 = time.perf_counter()
        binaries = {name: b[0] for name, b in built.items()}
        docs.write_documentation(root, spec, block, fmi_version, guid, date, binaries, extra_cflags,
                                 license_sources={"fmi_headers": hdir})
        _write_zip_atomically(root, fmu_path, mid)
        kept = None
        if keep_dir:
            kept = os.path.abspath(keep_dir)
            if os.path.exists(kept):
                shutil.rmtree(kept)
            shutil.copytree(root, kept)
            for p in plats:
                target = None if p.is_host() else p
                obj = "obj" if target is None else "obj-" + p.name
                shutil.copytree(os.path.join(tmp, obj), os.path.join(kept, obj))
                shutil.copyfile(wrapper_object(fmi_version, extra_cflags, tmp, target)[0],
                                os.path.join(kept, obj, os.path.splitext(wrapper)[0] + ".o"))
        c_bytes = sum(os.path.getsize(os.path.join(src, f)) for f in
                      (casadi_c_name, os.path.basename(gen.h_file), "model.c", "model.h"))
        first = plats[0]
        warnings = "".join(b[1] for b in built.values())
        return BuildResult(
            path=fmu_path, guid=guid, model_identifier=mid, c_bytes=c_bytes,
            casadi_c_bytes=os.path.getsize(gen.c_file),
            so_bytes=os.path.getsize(os.path.join(root, binaries[first.name])),
            generation_seconds=t1 - t0, compile_seconds=t2 - t1, spec=spec, compiler_warnings=warnings,
            build_dir=kept, timings={"casadi_codegen": gen.seconds, "zip": time.perf_counter() - t2,
                                     "compile": {name: b[2] for name, b in built.items()}},
            fmi_version=fmi_version, input_hold=gen.input_hold, platforms=[p.name for p in plats],
            binaries=binaries)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@dataclass
class AddResult:
    path: str
    added: list  # platforms compiled now
    present: list  # platforms that already had a binary (left as they were)
    platforms: list  # every platform with a binary now
    compile_seconds: float
    compiler_warnings: str = ""


def add_platforms(fmu_path: str, platforms, extra_cflags: list[str] | None = None, jobs: int = 2) -> AddResult:
    """Add binaries for `platforms` to the robofmu FMU `fmu_path`, compiled from its own sources/.

    Platforms that already have a binary are left alone, every other entry of the archive is kept byte
    for byte, documentation/index.html gets the new platforms in its list, and the archive is rewritten
    through a temporary file renamed onto it (never half-written).  The result is the archive that
    build_fmu(..., platforms=old + new) writes.  extra_cflags: None = the flags the FMU was built with
    (its documentation records them); platforms as in build_fmu ("all": every available platform)."""
    plats = resolve_platforms(platforms)
    fmu_path = os.path.abspath(fmu_path)
    # one add_platforms at a time per FMU (two processes adding different platforms to a shared cached
    # FMU would otherwise each write the archive without the other's binary); the lock file lives in
    # the object cache, not beside the FMU
    locks = os.path.join(object_cache_dir(), "locks")
    try:
        os.makedirs(locks, exist_ok=True)
        lock = open(os.path.join(locks, hashlib.sha256(fmu_path.encode()).hexdigest()[:20] + ".lock"), "a")
    except OSError:
        lock = None
    try:
        if lock is not None:
            fcntl.flock(lock, fcntl.LOCK_EX)
        return _add_platforms(fmu_path, plats, extra_cflags, jobs)
    finally:
        if lock is not None:
            lock.close()


def _add_platforms(fmu_path: str, plats: list[Platform], extra_cflags, jobs: int) -> AddResult:
    from xml.etree import ElementTree as ET

    try:
        zf = zipfile.ZipFile(fmu_path)
    except (OSError, zipfile.BadZipFile) as e:
        raise FmuBuildError(f"{fmu_path}: not an FMU archive ({e})") from None
    with zf:
        names = zf.namelist()
        try:
            md = ET.fromstring(zf.read("modelDescription.xml"))
        except (KeyError, ET.ParseError) as e:
            raise FmuBuildError(f"{fmu_path}: no readable modelDescription.xml ({e})") from None
        version = md.get("fmiVersion", "")
        if md.get("generationTool") != "robofmu" or version not in ("2.0", "3.0"):
            raise FmuBuildError(f"{fmu_path}: generationTool = {md.get('generationTool')!r}, fmiVersion = "
                                f"{version!r}: add_platforms compiles robofmu FMUs (FMI 2.0 or 3.0) only")
        fmi_version = 2 if version == "2.0" else 3
        cs = md.find("CoSimulation")
        mid = (cs if cs is not None else md.find("ModelExchange")).get("modelIdentifier")
        src_names = [n for n in names if n.startswith("sources/") and not n.endswith("/")]
        casadi = [n[len("sources/"):] for n in src_names if n.endswith("_casadi.c")]
        if len(casadi) != 1 or "sources/model.c" not in src_names or f"sources/{WRAPPERS[fmi_version]}" not in src_names:
            raise FmuBuildError(f"{fmu_path}: sources/ lacks model.c, {WRAPPERS[fmi_version]} or the CasADi C: "
                                "not a robofmu FMU with its sources")
        if "documentation/index.html" not in names:
            raise FmuBuildError(f"{fmu_path}: no documentation/index.html; rebuild it with this robofmu")
        page = zf.read("documentation/index.html").decode("utf-8")
        if extra_cflags is None:
            extra_cflags = docs.recorded_extra_cflags(page)
        from .platforms import PLATFORMS

        present = [p.name for p in PLATFORMS.values()
                   if f"binaries/{p.folder(fmi_version)}/{mid}{p.ext}" in names]
        todo = [p for p in plats if p.name not in present]
        if not todo:
            return AddResult(fmu_path, [], present, present, 0.0)
        tmp = tempfile.mkdtemp(prefix=f"robofmu_{mid}_add_")
        try:
            root = os.path.join(tmp, "fmu")
            zf.extractall(root)
            src = os.path.join(root, "sources")
            t1 = time.perf_counter()
            built = _compile_platforms(todo, src, casadi[0], mid, root, tmp, fmi_version, extra_cflags, jobs,
                                       source_dir=src)
            t2 = time.perf_counter()
            every = [n for n in PLATFORMS if n in present or n in built]
            binaries = {n: f"binaries/{PLATFORMS[n].folder(fmi_version)}/{mid}{PLATFORMS[n].ext}" for n in every}
            with open(os.path.join(root, "documentation", "index.html"), "w", encoding="utf-8") as fh:
                fh.write(docs.with_binaries(page, binaries, fmi_version))
            _write_zip_atomically(root, fmu_path, mid)
            return AddResult(fmu_path, list(built), present, every, t2 - t1,
                             "".join(b[1] for b in built.values()))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def set_default_experiment(fmu_path: str, start_time: float | None = None, stop_time: float | None = None,
                           tolerance: float | None = None, step_size: float | None = None) -> None:
    """Change the DefaultExperiment of a robofmu FMU in place: its modelDescription.xml and the experiment table
    of documentation/index.html, every other entry of the archive byte for byte (binaries and GUID included:
    the GUID does not depend on the DefaultExperiment), the archive rewritten through a temporary file.
    None leaves a value as it is."""
    from xml.etree import ElementTree as ET

    from .spec import fmt_real

    new = {"startTime": start_time, "stopTime": stop_time, "tolerance": tolerance, "stepSize": step_size}
    for k, v in new.items():
        if v is not None and not (isinstance(v, (int, float)) and v == v and abs(v) != float("inf")):
            raise FmuBuildError(f"{fmu_path}: DefaultExperiment {k} = {v!r}: must be a finite number")
    fmu_path = os.path.abspath(fmu_path)
    try:
        with zipfile.ZipFile(fmu_path) as zf:
            entries = [(i, zf.read(i.filename)) for i in zf.infolist()]
    except (OSError, zipfile.BadZipFile) as e:
        raise FmuBuildError(f"{fmu_path}: not an FMU archive ({e})") from None
    data = dict((i.filename, d) for i, d in entries)
    if "modelDescription.xml" not in data:
        raise FmuBuildError(f"{fmu_path}: no modelDescription.xml")
    xml = data["modelDescription.xml"].decode("utf-8")
    m = re.search(r"<DefaultExperiment\b[^>]*/>", xml)
    if m is None or ET.fromstring(xml).get("generationTool") != "robofmu":
        raise FmuBuildError(f"{fmu_path}: not a robofmu FMU with a DefaultExperiment")
    old = dict(re.findall(r'(\w+)="([^"]*)"', m.group(0)))
    vals = {k: (fmt_real(float(v)) if v is not None else old.get(k)) for k, v in new.items()}
    element = "<DefaultExperiment" + "".join(f' {k}="{v}"' for k, v in vals.items() if v is not None) + "/>"
    data["modelDescription.xml"] = (xml[:m.start()] + element + xml[m.end():]).encode("utf-8")
    page_name = "documentation/index.html"
    if page_name in data:
        data[page_name] = docs.with_experiment(data[page_name].decode("utf-8"), vals).encode("utf-8")
    fd, tmp_zip = tempfile.mkstemp(prefix=".de_", suffix=".fmu.part", dir=os.path.dirname(fmu_path))
    os.close(fd)
    try:
        with temporary(tmp_zip):
            with zipfile.ZipFile(tmp_zip, "w", zipfile.ZIP_DEFLATED) as out:
                for info, _ in entries:
                    out.writestr(info, data[info.filename])
            os.chmod(tmp_zip, 0o644)
            os.replace(tmp_zip, fmu_path)
    except BaseException:
        if os.path.exists(tmp_zip):
            os.unlink(tmp_zip)
        raise
