"""robofmu.codegen.loader: `MODEL.py[:NAME]` -> the Model it declares.

The file is run as a Python module (it may import robofmu and anything installed).  NAME is a
module-level Model, or a function that takes no arguments and returns one; without NAME the file
stem is tried, then the only Model or Model-returning function `model()` in the file.  Every
failure is a ModelError naming the file (and the line, for a syntax or runtime error in it).
"""
from __future__ import annotations

import os
import runpy
import traceback

from .errors import ModelError
from .model import Model


def split_spec(spec: str) -> tuple[str, str | None]:
    """"path/to/m.py:NAME" -> ("path/to/m.py", "NAME"); "m.py" -> ("m.py", None)."""
    head, sep, tail = spec.rpartition(":")
    if sep and head.endswith(".py") and tail and "/" not in tail and "\\" not in tail:
        return head, tail
    return spec, None


def model_name(path: str, name: str | None) -> str:
    return name or os.path.splitext(os.path.basename(path))[0]


def _where(path: str, exc: BaseException) -> str:
    tb = [f for f in traceback.extract_tb(exc.__traceback__) if os.path.abspath(f.filename) == os.path.abspath(path)]
    return f" (line {tb[-1].lineno})" if tb else ""


def load_model(path: str, name: str | None = None) -> Model:
    """The Model declared in `path` (see the module docstring)."""
    if not os.path.isfile(path):
        raise ModelError("model file", path, "not found")
    if not path.endswith(".py"):
        raise ModelError("model file", path, "a model file is a Python file (.py)")
    try:
        ns = runpy.run_path(path, run_name=f"robofmu_model_{model_name(path, None)}")
    except SyntaxError as e:
        raise ModelError(f"{path}:{e.lineno}", (e.text or "").strip(), f"syntax error: {e.msg}") from None
    except ModelError as e:
        raise ModelError(f"{path}{_where(path, e)}: {e.field}", e.value, e.reason) from None
    except Exception as e:  # the user's code failed while running
        raise ModelError(f"{path}{_where(path, e)}", type(e).__name__, f"running the model file failed: {e}") from None
    if name is not None:
        if name not in ns:
            found = sorted(k for k, v in ns.items() if isinstance(v, Model) or (callable(v) and not k.startswith("_")
                                                                               and getattr(v, "__module__", "") == ns["__name__"]))
            raise ModelError(f"{path}:{name}", name, f"no such name in the file (models and functions there: {found})")
        obj = ns[name]
    else:
        stem = model_name(path, None)
        obj = ns.get(stem)
        if obj is None:
            models = [v for v in ns.values() if isinstance(v, Model)]
            if len(models) == 1:
                obj = models[0]
            elif callable(ns.get("model")):
                obj = ns["model"]
            else:
                raise ModelError(path, stem, f"name the model: {path}:NAME (no Model or function named {stem!r} or "
                                 "'model', and not exactly one Model in the file)")
    label = f"{path}:{name or model_name(path, None)}"
    if isinstance(obj, Model):
        return obj
    if callable(obj):
        try:
            m = obj()
        except ModelError as e:
            raise ModelError(f"{path}{_where(path, e)}: {e.field}", e.value, e.reason) from None
        except TypeError as e:
            raise ModelError(label, "call", f"a model function must take no arguments: {e}") from None
        except Exception as e:
            raise ModelError(f"{path}{_where(path, e)}", type(e).__name__, f"building the model failed: {e}") from None
        if not isinstance(m, Model):
            raise ModelError(label, type(m).__name__, "the function must return a robofmu.codegen.model.Model")
        return m
    raise ModelError(label, type(obj).__name__, "must be a Model or a function returning one")


__all__ = ["load_model", "split_spec", "model_name"]
