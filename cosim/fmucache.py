"""robofmu.cosim.fmucache: build plant/controller FMUs from a build-config table, cached by content hash.

Cache key = sha256 over (the canonical JSON of the build-config table, the role, the robofmu
sources that shape an FMU: codegen/*.py, fmu/{build,spec,glue,cgen}.py, fmu/c/*).  Location:
$ROBOFMU_CACHE or ~/.cache/robofmu/fmus, then <key>/<role>.fmu.  A build writes to a temporary
name and renames (fmu/build.py), so concurrent runs never see half an FMU.
"""
from __future__ import annotations

import glob
import hashlib
import json
import os

_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)
_SOURCE_HASH: str | None = None


def default_cache_dir() -> str:
    env = os.environ.get("ROBOFMU_CACHE")
    if env:
        return os.path.abspath(env)
    return os.path.join(os.path.expanduser("~"), ".cache", "robofmu", "fmus")


def _source_hash() -> str:
    global _SOURCE_HASH
    if _SOURCE_HASH is None:
        import robofmu.codegen as cg
        import robofmu.fmu as fm

        cgd, fmd = os.path.dirname(cg.__file__), os.path.dirname(fm.__file__)
        files = sorted(glob.glob(os.path.join(cgd, "*.py")))
        files += [os.path.join(fmd, f) for f in ("build.py", "spec.py", "glue.py")]
        files += sorted(glob.glob(os.path.join(fmd, "c", "*.[ch]")))
        h = hashlib.sha256()
        for f in files:
            if os.path.isfile(f):
                h.update(os.path.basename(f).encode() + b"\0")
                with open(f, "rb") as fh:
                    h.update(fh.read())
        _SOURCE_HASH = h.hexdigest()
    return _SOURCE_HASH


def _canon(obj):
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)


def cache_key(build: dict, role: str) -> str:
    h = hashlib.sha256()
    h.update(_canon(build).encode())
    h.update(b"\0" + role.encode() + b"\0" + _source_hash().encode())
    return h.hexdigest()[:20]


def fmu_for(build: dict, role: str, cache_dir: str | None = None, log=None) -> str:
    """Path of the cached FMU for `role` ("plant" or a controller kind), building it if missing."""
    from robofmu.codegen.config import config_from_dict
    from robofmu.fmu.build import build_fmu

    cache_dir = os.path.abspath(cache_dir) if cache_dir else default_cache_dir()
    key = cache_key(build, role)
    path = os.path.join(cache_dir, key, role.replace("-", "_") + ".fmu")
    if os.path.isfile(path):
        return path
    cfg = config_from_dict(build, where="build")
    if role == "plant":
        blk = cfg.plant_block()
    else:
        blk = cfg.controller_block(role)
    if log:
        log(f"building {role} FMU -> {path}")
    build_fmu(blk, path, step_size=1e-3)
    with open(os.path.join(cache_dir, key, role.replace("-", "_") + ".build.json"), "w") as fh:
        json.dump({"build": build, "role": role}, fh, indent=1, default=float)
    return path
