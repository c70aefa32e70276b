"""robofmu.codegen.mcu: the controllers as a standalone embedded C library, and processor-in-the-loop runs.

`export_mcu(controller, real, target, out_dir)` writes

    <name>.h / <name>.c                the integration API: <name>_init, <name>_step, sizes, layouts
    <name>_casadi.h / <name>_casadi.c  CasADi's C for the Block's init, output and step Functions

from the very Block the controller FMU is built from (`BuildConfig().controller_block(kind)`), so the
discretization is the FMU's: `block.step` = classic RK4 over one sample with [q, qd] held (zero-order
hold), `tau` = `block.output` at the start of the sample (the Gauss-Seidel order of docs/cosim.md).
Static memory only, `int` indices; with real='float' every math call is its float form (expf, sinf,
...) and every literal is f-suffixed, so the code is clean under -Wdouble-promotion -Wfloat-conversion.

PIL: `run_pil` records (t, q, qd, tau) from a host closed loop (plant.step + controller output/step at
dt, Gauss-Seidel zero-order hold: exactly the FMU co-simulation), builds firmware for QEMU's mps2-an386
(Cortex-M4F) or mps2-an385 (Cortex-M3) with the recorded inputs in a C array, runs it, and compares the
target's tau with the host's (double: 1e-12 relative; float: `float_tolerance`).  See docs/mcu.md.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..codegen.block import Block
from ..codegen.cgen import dense_function
from .config import BuildConfig, load_config
from ..codegen.errors import RobofmuError

CONTROLLERS = ("proposed", "comparison")
REALS = ("float", "double")
TEMPLATES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "mcu_templates")
INSTALL_HINT = "apt-get install -y gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm"

# Largest sample period [s] for which the closed loop (paper plant, paper scenario, Gauss-Seidel
# zero-order hold, controller = block.step) stays stable, measured by bisection with the FMU
# co-simulation (bench/bench_mcu.py --stability, docs/mcu.md): bounded and max|z1| on [30, 40] s
# < 1e-2 rad.  The limits below are the measured limits rounded down.
# Largest sample period at which the closed loop (plant on RK4 substeps, tau held over the sample)
# stays bounded and tracking, per (controller, discretization) (bench/bench_mcu.py --stability).
DT_MAX = {("proposed", "rk4"): 1.4e-3, ("comparison", "rk4"): 1.2e-3,
          ("proposed", "exponential-euler"): 1.39e-3, ("comparison", "exponential-euler"): 1.2e-3}
DEFAULT_DISCRETIZATION = "exponential-euler"  # one network evaluation per sample (docs/mcu.md)
DOUBLE_RTOL = 1e-12
INSTRUCTIONS_PER_TICK = 40.0  # QEMU -icount shift=0 (1 ns per instruction), SysTick at 25 MHz
FLOAT_EPS = 2.0**-24  # unit roundoff of IEEE single
FLOAT_TOL_FACTOR = 16.0  # see float_tolerance


class McuError(RobofmuError):
    """Embedded export / PIL failure."""


class McuInputError(McuError, ValueError):
    """A bad argument to export_mcu / run_pil (unknown controller, target, real, dt)."""


class McuStabilityError(McuInputError):
    """The requested sample period is beyond the closed loop's stability limit."""


class McuToolchainError(McuError):
    """arm-none-eabi-gcc, its newlib or qemu-system-arm is missing, or a compile/run failed."""


@dataclass(frozen=True)
class Target:
    name: str
    cflags: tuple
    machine: str
    qemu_cpu: str


TARGETS = {
    "cortex-m4f": Target("cortex-m4f", ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"),
                         "mps2-an386", "cortex-m4"),
    "cortex-m3": Target("cortex-m3", ("-mcpu=cortex-m3", "-mthumb", "-mfloat-abi=soft"), "mps2-an385", "cortex-m3"),
}
WARN_FLAGS = ("-Wall", "-Wextra", "-Wdouble-promotion", "-Wfloat-conversion")


def _cflags(real: str) -> list[str]:
    # double: no FMA contraction, so host, target and CasADi's VM round alike
    return ["-std=c99", "-O2", *WARN_FLAGS, "-ffunction-sections", "-fdata-sections"] + (
        ["-ffp-contract=off"] if real == "double" else [])


@dataclass
class McuExport:
    """What export_mcu wrote."""

    name: str
    controller: str
    real: str
    target: str
    dt: float
    directory: str
    files: list[str]
    block: Block
    sizes: dict  # nx, nu, np, ny, sz_arg, sz_res, sz_iw, sz_w
    p_default: np.ndarray = field(repr=False, default=None)

    @property
    def discretization(self) -> str:
        return self.block.options["discretization"]

    @property
    def c_files(self) -> list[str]:
        return [f for f in self.files if f.endswith(".c")]

    def state_bytes(self) -> int:
        """sizeof(<name>_t) on a 32-bit target."""
        r = 4 if self.real == "float" else 8
        s = self.sizes
        return r * (s["nx"] + s["ny"] + s["nu"] + s["sz_w"]) + 4 * (s["sz_iw"] + s["sz_arg"] + s["sz_res"] + 1)


# ---------------------------------------------------------------------------------------------
# checks


def _check_choice(what: str, value, known) -> None:
    if value not in known:
        raise McuInputError(f"{what} = {value!r}: unknown; known: {list(known)}")


def check_dt(controller: str, dt: float, discretization: str = DEFAULT_DISCRETIZATION) -> float:
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise McuInputError(f"dt = {dt!r}: must be a number of seconds") from None
    if not (math.isfinite(dt) and dt > 0):
        raise McuInputError(f"dt = {dt!r}: the sample period must be a finite time > 0 s")
    lim = DT_MAX[(controller, discretization)]
    if dt > lim:
        raise McuStabilityError(
            f"dt = {dt:g} s: the closed loop with the {controller} controller ({discretization} state update, tau held "
            f"over the sample) is unstable beyond {lim:g} s (measured, docs/mcu.md); use a sample period "
            f"<= {lim:g} s, e.g. the default 1e-3 s (1 kHz)")
    return dt


def require_tool(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        raise McuToolchainError(f"{tool} not found on PATH: install the embedded toolchain with `{INSTALL_HINT}`")
    return path


def _resolve_config(config) -> BuildConfig:
    if config is None:
        return BuildConfig()
    if isinstance(config, BuildConfig):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load_config(os.fspath(config))
    raise McuInputError(f"config = {config!r}: expected None, a BuildConfig or a TOML path")


# ---------------------------------------------------------------------------------------------
# C generation

_MATH = ("sin|cos|tan|asin|acos|atan|atan2|sinh|cosh|tanh|asinh|acosh|atanh|exp|expm1|log|log1p|log10|log2|"
         "sqrt|cbrt|fabs|fmax|fmin|pow|floor|ceil|fmod|erf|erfc|copysign|round|trunc|hypot")
_MATH_RE = re.compile(r"(?<![\w.])(%s)\s*\(" % _MATH)
_LIT_RE = re.compile(r"(?<![\w.])((?:\d+\.\d*|\.\d+)(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")
_FN_RE = re.compile(r"^((?:static |CASADI_SYMBOL_EXPORT )?int \w+\(const casadi_real\*\* arg, casadi_real\*\* res, "
                    r"casadi_int\* iw, casadi_real\* w, int mem\)\s*\{)", re.M)
FLT_MIN = 1.17549435e-38


def _float_literal(m: re.Match) -> str:
    s = m.group(1)
    v = float(s)
    if v != 0.0 and abs(v) < FLT_MIN:
        # e.g. fmax(bl, 1e-300): keep "tiny but positive" instead of flushing to 0
        return "1.17549435e-38f"
    if abs(v) > 3.4028234e38:
        return "3.40282347e+38f"
    return s + "f"


def floatify_c(src: str) -> str:
    """CasADi C with casadi_real = float -> every math call in its float form, f-suffixed literals."""
    src = _MATH_RE.sub(lambda m: m.group(1) + "f(", src)
    return _LIT_RE.sub(_float_literal, src)


def _silence_unused(src: str) -> str:
    """CasADi's evaluation functions all take (arg, res, iw, w, mem); mark them used (-Wextra)."""
    src = _FN_RE.sub(lambda m: m.group(1) + "\n  (void)arg; (void)res; (void)iw; (void)w; (void)mem;", src)
    return re.sub(r"(_release\(int mem\)\s*\{)", r"\1\n  (void)mem;", src)


def _fmt(v: float, real: str) -> str:
    if real == "float":
        s = "%.9g" % float(np.float32(v))
        if not any(c in s for c in ".en"):
            s += ".0"
        return s + "f"
    s = repr(float(v))
    if not any(c in s for c in ".en"):
        s += ".0"
    return s


def _layout_macros(uname: str, tag: str, signals) -> str:
    lines, k = [], 0
    for s in signals:
        key = re.sub(r"\W", "_", s.name).upper()
        shape = f", {s.shape[0]} x {s.shape[1]} column-major" if s.shape else ""
        lines.append(f"#define {uname}_{tag}_{key} {k}  /* size {s.size}{shape} [{s.unit}] {s.description} */")
        lines.append(f"#define {uname}_{tag}_{key}_SIZE {s.size}")
        k += s.size
    return "\n".join(lines)


def mcu_block(controller: str, config=None, discretization: str | None = None) -> Block:
    """The controller Block the library is generated from.

    The discretization is `discretization`, else the config's `[controller] discretization`, else
    exponential Euler (one network evaluation per sample).  A controller FMU built from a config with
    the same `[controller] discretization` computes exactly what the library computes.
    """
    _check_choice("controller", controller, CONTROLLERS)
    cfg = _resolve_config(config)
    d = discretization or cfg.per_controller.get(controller, {}).get("discretization") \
        or cfg.controller.get("discretization") or DEFAULT_DISCRETIZATION
    cfg = dataclasses.replace(cfg, controller={**cfg.controller, "discretization": d},
                              per_controller={k: {kk: vv for kk, vv in v.items() if kk != "discretization"}
                                              for k, v in cfg.per_controller.items()})
    return cfg.controller_block(controller)


def export_mcu(controller: str, real: str, target: str, out_dir: str, config=None, dt: float = 1e-3,
               name: str | None = None, compile_check: bool = True, discretization: str | None = None) -> McuExport:
    """Write the embedded C library for `controller` into out_dir (see module docstring).

    compile_check: compile it with arm-none-eabi-gcc for `target` and fail on any warning (needs the
    toolchain; McuToolchainError says what to install).  Returns an McuExport (.files = paths written).
    """
    _check_choice("controller", controller, CONTROLLERS)
    _check_choice("real", real, REALS)
    _check_choice("target", target, TARGETS)
    block = mcu_block(controller, config, discretization)
    dt = check_dt(controller, dt, block.options["discretization"])
    if not out_dir:
        raise McuInputError("out_dir: an explicit output directory is required")
    name = name or f"rf_{controller}"
    if not re.fullmatch(r"[A-Za-z_]\w*", name):
        raise McuInputError(f"name = {name!r}: not a C identifier")
    if compile_check:
        require_tool("arm-none-eabi-gcc")
    out_dir = os.path.abspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    cg = f"{name}_cg"
    funcs = {k: dense_function(getattr(block, k), f"{cg}_{k}") for k in ("init", "output", "step")}
    base = f"{name}_casadi"
    gen = ca.CodeGenerator(base + ".c", {"casadi_int": "int", "with_header": True, "casadi_real": real})
    for k in ("init", "output", "step"):
        gen.add(funcs[k])
    gen.generate(os.path.join(out_dir, ""))
    c_cas = os.path.join(out_dir, base + ".c")
    with open(c_cas) as fh:
        src = fh.read()
    src = _silence_unused(src)
    if real == "float":
        src = floatify_c(src)
    with open(c_cas, "w") as fh:
        fh.write(src)
    sizes = {"nx": block.nx, "nu": block.nu, "np": block.np, "ny": block.ny,
             "sz_arg": max(int(f.sz_arg()) for f in funcs.values()),
             "sz_res": max(int(f.sz_res()) for f in funcs.values()),
             "sz_iw": max(1, max(int(f.sz_iw()) for f in funcs.values())),
             "sz_w": max(1, max(int(f.sz_w()) for f in funcs.values()))}
    p0 = block.p0()
    uname = name.upper()
    n = block.options["n"]
    subs = block.options.get("substeps", 1)
    rep = {
        "NAME": name, "UNAME": uname, "CG": cg, "KIND": controller, "REAL": real, "TARGET": target,
        "BLOCK": block.name, "DESCR": block.description,
        "DISC": f"classic RK4, {subs} substep(s) per sample, inputs held",
        "NQ": str(n), "NX": str(sizes["nx"]), "NU": str(sizes["nu"]), "NP": str(sizes["np"]), "NY": str(sizes["ny"]),
        "SZ_ARG": str(sizes["sz_arg"]), "SZ_RES": str(sizes["sz_res"]), "SZ_IW": str(sizes["sz_iw"]),
        "SZ_W": str(sizes["sz_w"]), "DT_DEFAULT": repr(dt), "DT_MAX": repr(DT_MAX[(controller, block.options["discretization"])]),
        "X_LAYOUT": _layout_macros(uname, "X", block.states),
        "P_LAYOUT": _layout_macros(uname, "P", block.parameters),
        "Y_LAYOUT": _layout_macros(uname, "Y", block.outputs),
        "P_DEFAULT": ",\n".join("  " + ", ".join(_fmt(v, real) for v in p0[i:i + 8]) for i in range(0, p0.size, 8)),
    }
    files = [c_cas, os.path.join(out_dir, base + ".h")]
    for tpl, out in (("controller.h.in", f"{name}.h"), ("controller.c.in", f"{name}.c")):
        with open(os.path.join(TEMPLATES, tpl)) as fh:
            text = fh.read()
        for k, v in rep.items():
            text = text.replace(f"@{k}@", v)
        path = os.path.join(out_dir, out)
        with open(path, "w") as fh:
            fh.write(text)
        files.insert(0, path)
    files = [files[1], files[0], c_cas, os.path.join(out_dir, base + ".h")]  # .h, .c, casadi .c, casadi .h
    exp = McuExport(name, controller, real, target, dt, out_dir, files, block, sizes, p0)
    if compile_check:
        compile_library(exp, cross=True, werror=True)
    return exp


# ---------------------------------------------------------------------------------------------
# compiling


def _run(cmd: list[str], cwd: str | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def compile_library(exp: McuExport, cross: bool = True, werror: bool = True, obj_dir: str | None = None,
                    extra: tuple = ()) -> dict:
    """Compile the library's C files to objects (arm-none-eabi-gcc for exp.target, or host gcc).

    Returns {"objects": [...], "warnings": str, "stack_usage": {function: bytes}}.  werror: a
    warning raises McuToolchainError quoting it."""
    cc = require_tool("arm-none-eabi-gcc" if cross else "gcc")
    obj_dir = obj_dir or os.path.join(exp.directory, "obj-" + (exp.target if cross else "host"))
    os.makedirs(obj_dir, exist_ok=True)
    flags = _cflags(exp.real) + (list(TARGETS[exp.target].cflags) if cross else []) + ["-fstack-usage", *extra]
    objs, warnings, su = [], [], {}
    for c in exp.c_files:
        o = os.path.join(obj_dir, os.path.basename(c)[:-2] + ".o")
        r = _run([cc, *flags, "-I", exp.directory, "-c", c, "-o", o])
        if r.returncode != 0:
            raise McuToolchainError(f"{cc} failed on {c}:\n{r.stderr[-4000:]}")
        if "warning:" in r.stderr:
            warnings.append(r.stderr)
        objs.append(o)
        su.update(read_stack_usage(o[:-2] + ".su"))
    text = "".join(warnings)
    if werror and text:
        raise McuToolchainError(f"{cc} warnings on the generated library (must be clean):\n{text[-4000:]}")
    return {"objects": objs, "warnings": text, "stack_usage": su}


def read_stack_usage(path: str) -> dict:
    out = {}
    if os.path.isfile(path):
        with open(path) as fh:
            for line in fh:
                parts = line.rstrip("\n").split("\t")
                if len(parts) >= 2:
                    out[parts[0].split(":")[-1]] = int(parts[1])
    return out


def host_shared_library(exp: McuExport, path: str | None = None) -> str:
    """The library compiled with host gcc as a shared object (tests: ctypes)."""
    gcc = require_tool("gcc")
    path = path or os.path.join(exp.directory, f"lib{exp.name}_host.so")
    r = _run([gcc, *_cflags(exp.real), "-fPIC", "-shared", "-I", exp.directory, *exp.c_files, "-o", path, "-lm"])
    if r.returncode != 0:
        raise McuToolchainError(f"gcc failed:\n{r.stderr[-4000:]}")
    if "warning:" in r.stderr:
        raise McuToolchainError(f"host gcc warnings on the generated library:\n{r.stderr[-4000:]}")
    return path


class HostController:
    """ctypes driver of a host-compiled library: init(q, qd), step(q, qd, t, dt) -> tau."""

    def __init__(self, exp: McuExport, so_path: str | None = None):
        import ctypes

        self.exp = exp
        self.lib = ctypes.CDLL(so_path or host_shared_library(exp))
        self.ct = ctypes.c_float if exp.real == "float" else ctypes.c_double
        self.np_t = np.float32 if exp.real == "float" else np.float64
        self.mem = ctypes.create_string_buffer(exp.state_bytes() * 2 + 64)  # >= sizeof(t) on 64-bit hosts
        ptr = ctypes.POINTER(self.ct)
        self._init = getattr(self.lib, f"{exp.name}_init")
        self._init.argtypes = [ctypes.c_void_p, ptr, ptr, ptr]
        self._step = getattr(self.lib, f"{exp.name}_step")
        self._step.argtypes = [ctypes.c_void_p, ptr, ptr, self.ct, self.ct, ptr]
        self.ptr = ptr
        self.ctypes = ctypes

    def _arr(self, a):
        a = np.ascontiguousarray(np.asarray(a, dtype=self.np_t))
        return a, a.ctypes.data_as(self.ptr)

    def init(self, q, qd, p=None) -> int:
        q, qp = self._arr(q)
        qd, qdp = self._arr(qd)
        self._p_keep = None
        pp = None
        if p is not None:
            self._p_keep, pp = self._arr(p)
        return self._init(self.mem, pp, qp, qdp)

    def step(self, q, qd, t, dt):
        q, qp = self._arr(q)
        qd, qdp = self._arr(qd)
        tau = np.zeros(self.exp.block.options["n"], dtype=self.np_t)
        rc = self._step(self.mem, qp, qdp, self.ct(t), self.ct(dt), tau.ctypes.data_as(self.ptr))
        return rc, tau.astype(float)


# ---------------------------------------------------------------------------------------------
# host recording and reference


@dataclass
class Recording:
    t: np.ndarray  # (K,)
    q: np.ndarray  # (K, n)
    qd: np.ndarray
    tau: np.ndarray  # host tau (double Block)
    dt: float
    X: np.ndarray | None = None  # controller states x_k (K, nx)


def record_closed_loop(controller: str, config=None, t_end: float = 2.0, dt: float = 1e-3) -> Recording:
    """Host closed loop: plant.step and controller output/step at dt, Gauss-Seidel zero-order hold
    (tau_k = output(t_k, x_k, q_k, qd_k), both advanced over [t_k, t_k + dt] with inputs held).
    The same loop as the FMU co-simulation with ordering gauss-seidel, step dt."""
    cfg = _resolve_config(config)
    ctrl = mcu_block(controller, cfg)
    plant = cfg.plant_block()
    n = plant.options["n"]
    K = int(round(t_end / dt))
    pp, pc = plant.p0(), ctrl.p0()
    xp = np.asarray(plant.init(pp, plant.u0())).ravel()
    u = xp[: 2 * n]
    xc = np.asarray(ctrl.init(pc, u)).ravel()
    T, Q, QD, TAU, X = (np.zeros(K), np.zeros((K, n)), np.zeros((K, n)), np.zeros((K, n)), np.zeros((K, ctrl.nx)))
    out, stc, stp = ctrl.output, ctrl.step, plant.step
    for k in range(K):
        t = k * dt
        u = xp[: 2 * n]
        tau = np.asarray(out(t, xc, u, pc)).ravel()[:n]
        T[k], Q[k], QD[k], TAU[k], X[k] = t, u[:n], u[n:], tau, xc
        xc = np.asarray(stc(t, dt, xc, u, pc)).ravel()
        xp = np.asarray(stp(t, dt, xp, tau, pp)).ravel()
    return Recording(T, Q, QD, TAU, dt, X)


def replay_block(block: Block, t, q, qd, dt: float, p=None) -> tuple[np.ndarray, np.ndarray]:
    """Block output/step driven by recorded inputs (double): (tau (K, n), states (K, nx))."""
    n = block.options["n"]
    p = block.p0() if p is None else p
    K = len(t)
    x = np.asarray(block.init(p, np.concatenate([q[0], qd[0]]))).ravel()
    tau, X = np.zeros((K, n)), np.zeros((K, block.nx))
    for k in range(K):
        u = np.concatenate([q[k], qd[k]])
        X[k] = x
        tau[k] = np.asarray(block.output(t[k], x, u, p)).ravel()[:n]
        x = np.asarray(block.step(t[k], dt, x, u, p)).ravel()
    return tau, X


def tau_condition(block: Block, t, q, qd, X, p=None) -> tuple[np.ndarray, np.ndarray]:
    """(cond_k, condx_k): cond_k = max_i (sum_j |d tau_i/d v_j| |v_j| + |tau_i|) over v = (t, x, u), the
    first-order change of tau under relative perturbations of size 1 of every input, state entry and of
    tau itself; condx_k the same sum over the state entries only."""
    n = block.options["n"]
    p = block.p0() if p is None else p
    ts, xs, us = ca.MX.sym("t"), ca.MX.sym("x", block.nx), ca.MX.sym("u", block.nu)
    tau = block.output(ts, xs, us, p)[:n]
    f = ca.Function("cond", [ts, xs, us], [ca.jacobian(tau, ts), ca.jacobian(tau, xs), ca.jacobian(tau, us), tau])
    K = len(t)
    U = np.hstack([q, qd])
    fm = f.map(K)
    Jt, Jx, Ju, T = fm(np.asarray(t)[None, :], X.T, U.T)
    Jt = np.asarray(Jt).reshape(n, K, order="F")
    # nan_to_num: AD through the W_norm output (sqrt at W = 0) poisons the shared graph with 0 * inf;
    # tau itself does not depend on W_norm
    Jx = np.nan_to_num(np.asarray(Jx), nan=0.0).reshape(n, block.nx, K, order="F")
    Ju = np.asarray(Ju).reshape(n, block.nu, K, order="F")
    T = np.asarray(T)
    cx = np.einsum("ijk,jk->ik", np.abs(Jx), np.abs(X.T))
    c = np.abs(Jt) * np.abs(np.asarray(t))[None, :] + cx + np.einsum("ijk,jk->ik", np.abs(Ju), np.abs(U.T)) + np.abs(T)
    return c.max(axis=0), cx.max(axis=0)


def float_tolerance(cond: np.ndarray, condx: np.ndarray) -> np.ndarray:
    """Absolute tau tolerance per sample k for float builds:

        tol_k = FLOAT_TOL_FACTOR * 2^-24 * (cond_k + k * condx_k)

    Rounding every input, state entry and tau to float moves tau by <= 2^-24 cond_k (first order).
    The state is integrated in float: x_{j+1} = fl(x_j + dt f_j) adds a rounding of up to 2^-24 |x_j|
    per sample, which in the worst case (same sign every sample, as for the observer state, a pure
    integrator of magnitude ~10-100 N.m) grows linearly, k 2^-24 |x|, and reaches tau through
    d tau/d x: the k * condx_k term.  The factor covers the few roundings per operation inside one
    evaluation; the measured ratios are in docs/mcu.md."""
    k = np.arange(len(cond), dtype=float)
    return FLOAT_TOL_FACTOR * FLOAT_EPS * (np.asarray(cond) + k * np.asarray(condx))


def reference_for(exp: McuExport, rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(inputs t, q, qd as the target sees them (rounded to exp.real), tau_ref, tol) for a PIL run."""
    if exp.real == "float":
        t = rec.t.astype(np.float32).astype(float)
        q = rec.q.astype(np.float32).astype(float)
        qd = rec.qd.astype(np.float32).astype(float)
        p = exp.p_default.astype(np.float32).astype(float)
        dt = float(np.float32(rec.dt))
        tau, X = replay_block(exp.block, t, q, qd, dt, p)
        tol = float_tolerance(*tau_condition(exp.block, t, q, qd, X, p))
    else:
        t, q, qd, tau = rec.t, rec.q, rec.qd, rec.tau
        tol = DOUBLE_RTOL * np.maximum(np.abs(tau).max(axis=1), 1.0)
    return t, q, qd, tau, tol


# ---------------------------------------------------------------------------------------------
# firmware and QEMU


def _c_array(name: str, ctype: str, a: np.ndarray, real: str) -> str:
    a = np.asarray(a)
    dims = "".join(f"[{d}]" for d in a.shape)
    flat = a.ravel()
    body = ",\n".join("  " + ", ".join(_fmt(v, real) for v in flat[i:i + 6]) for i in range(0, flat.size, 6))
    if a.ndim == 2:  # nested braces for 2-D arrays
        rows = [", ".join(_fmt(v, real) for v in row) for row in a]
        body = ",\n".join("  {" + r + "}" for r in rows)
    return f"const {ctype} {name}{dims} = {{\n{body}\n}};\n"


def write_pil_data(exp: McuExport, t, q, qd, tau_ref, tol, out_dir: str) -> list[str]:
    rt = f"{exp.name}_real"
    K, n = q.shape
    h = (f"#ifndef PIL_DATA_H\n#define PIL_DATA_H\n#include \"{exp.name}.h\"\n#define PIL_K {K}\n"
         f"#define PIL_DT {_fmt(exp.dt, exp.real)}\n"
         f"extern const {rt} pil_t[{K}];\nextern const {rt} pil_q[{K}][{n}];\nextern const {rt} pil_qd[{K}][{n}];\n"
         f"extern const double pil_tau_ref[{K}][{n}];\nextern const double pil_tol[{K}];\n#endif\n")
    c = ("#include \"pil_data.h\"\n" + _c_array("pil_t", rt, t, exp.real) + _c_array("pil_q", rt, q, exp.real)
         + _c_array("pil_qd", rt, qd, exp.real) + _c_array("pil_tau_ref", "double", tau_ref, "double")
         + _c_array("pil_tol", "double", tol, "double"))
    ph, pc = os.path.join(out_dir, "pil_data.h"), os.path.join(out_dir, "pil_data.c")
    with open(ph, "w") as fh:
        fh.write(h)
    with open(pc, "w") as fh:
        fh.write(c)
    return [ph, pc]


def build_firmware(exp: McuExport, out_dir: str, data_files: list[str], main_template: str = "pil_main.c") -> dict:
    """Link startup + PIL main + data + library for exp.target: {"elf", "objects", "stack_usage", "lib_objects"}."""
    cc = require_tool("arm-none-eabi-gcc")
    os.makedirs(out_dir, exist_ok=True)
    for f in ("startup.c", "pil_support.h", "mps2.ld"):
        shutil.copy(os.path.join(TEMPLATES, f), os.path.join(out_dir, f))
    with open(os.path.join(TEMPLATES, main_template)) as fh:
        text = fh.read().replace("@NAME@", exp.name).replace("@UNAME@", exp.name.upper())
    main_c = os.path.join(out_dir, "pil_main.c")
    with open(main_c, "w") as fh:
        fh.write(text)
    lib = compile_library(exp, cross=True, werror=True, obj_dir=os.path.join(out_dir, "obj"))
    tflags = list(TARGETS[exp.target].cflags)
    objs = list(lib["objects"])
    su = dict(lib["stack_usage"])
    for c in [os.path.join(out_dir, "startup.c"), main_c] + [f for f in data_files if f.endswith(".c")]:
        o = os.path.join(out_dir, "obj", os.path.basename(c)[:-2] + ".o")
        r = _run([cc, "-std=c99", "-O2", *WARN_FLAGS, *tflags, "-ffunction-sections", "-fdata-sections",
                  "-fstack-usage", "-I", exp.directory, "-I", out_dir, "-c", c, "-o", o])
        if r.returncode != 0 or "warning:" in r.stderr:
            raise McuToolchainError(f"{cc} on {c}:\n{r.stderr[-4000:]}")
        objs.append(o)
        su.update(read_stack_usage(o[:-2] + ".su"))
    elf = os.path.join(out_dir, f"{exp.name}_{exp.target}.elf")
    r = _run([cc, *tflags, "-T", os.path.join(out_dir, "mps2.ld"), "-nostartfiles", "--specs=nano.specs",
              "--specs=nosys.specs", "-Wl,--gc-sections", "-Wl,-Map=" + elf[:-4] + ".map", *objs, "-lm", "-o", elf])
    if r.returncode != 0:
        hint = f" (is libnewlib-arm-none-eabi installed? `{INSTALL_HINT}`)" if "cannot find" in r.stderr else ""
        raise McuToolchainError(f"linking {elf} failed{hint}:\n{r.stderr[-4000:]}")
    return {"elf": elf, "objects": objs, "lib_objects": lib["objects"], "stack_usage": su}


@dataclass
class QemuRun:
    returncode: int
    stdout: str
    stderr: str
    info: dict  # parsed "pil <key> <int>" lines
    tau: np.ndarray | None
    ticks: np.ndarray | None


def run_qemu(elf: str, target: str, cwd: str, timeout: float = 300, icount: bool = False) -> QemuRun:
    """Run firmware in qemu-system-arm (semihosting to the host file system, files in cwd)."""
    qemu = require_tool("qemu-system-arm")
    tg = TARGETS[target]
    cmd = [qemu, "-M", tg.machine, "-cpu", tg.qemu_cpu, "-nographic", "-monitor", "none", "-serial", "none",
           "-semihosting-config", "enable=on,target=native", "-kernel", elf]
    if icount:
        cmd[1:1] = ["-icount", "shift=0"]
    try:
        r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise McuToolchainError(f"{' '.join(cmd)} did not finish within {timeout} s") from None
    info = {}
    for line in (r.stdout + "\n" + r.stderr).splitlines():  # QEMU sends the semihosting console to stderr
        parts = line.split()
        if len(parts) == 3 and parts[0] == "pil":
            info[parts[1]] = int(parts[2])
    tau = ticks = None
    ft, fk = os.path.join(cwd, "pil_tau.bin"), os.path.join(cwd, "pil_ticks.bin")
    if os.path.isfile(ft):
        tau = np.fromfile(ft, dtype="<f8")
    if os.path.isfile(fk):
        ticks = np.fromfile(fk, dtype="<u4")
    return QemuRun(r.returncode, r.stdout, r.stderr, info, tau, ticks)


@dataclass
class PilResult:
    controller: str
    real: str
    target: str
    passed: bool
    returncode: int
    samples: int
    max_abs_err: float
    max_err_over_tol: float
    max_rel_err: float  # max_k ||dtau_k|| / max(||tau_ref_k||, 1 N.m)
    instructions_per_step: dict  # mean, min, max (SysTick ticks x calibrated instructions per tick)
    stack_used: int | None
    elf: str
    info: dict
    tau: np.ndarray | None = field(repr=False, default=None)
    tau_ref: np.ndarray | None = field(repr=False, default=None)


def run_pil(controller: str, real: str, target: str, work_dir: str, config=None, dt: float = 1e-3,
            t_end: float = 2.0, recording: Recording | None = None, timeout: float = 300,
            icount: bool = False, samples: int | None = None) -> PilResult:
    """Export, record (or reuse `recording`), build firmware, run in QEMU, compare tau with the host.

    icount: run QEMU with `-icount shift=0` (1 instruction = 1 ns of virtual time), so the SysTick
    ticks per step give instructions per step (about 4x slower).  samples: use only the first ones."""
    for tool in ("arm-none-eabi-gcc", "qemu-system-arm"):
        require_tool(tool)
    exp = export_mcu(controller, real, target, os.path.join(work_dir, "lib"), config=config, dt=dt)
    rec = recording or record_closed_loop(controller, config, t_end, dt)
    if samples is not None:
        rec = Recording(rec.t[:samples], rec.q[:samples], rec.qd[:samples], rec.tau[:samples], rec.dt,
                        None if rec.X is None else rec.X[:samples])
    t, q, qd, tau_ref, tol = reference_for(exp, rec)
    fw_dir = os.path.join(work_dir, "fw")
    os.makedirs(fw_dir, exist_ok=True)
    data = write_pil_data(exp, t, q, qd, tau_ref, tol, fw_dir)
    fw = build_firmware(exp, fw_dir, data)
    for f in ("pil_tau.bin", "pil_ticks.bin"):
        if os.path.exists(os.path.join(fw_dir, f)):
            os.unlink(os.path.join(fw_dir, f))
    run = run_qemu(fw["elf"], target, fw_dir, timeout=timeout, icount=icount)
    K, n = q.shape
    tau = run.tau.reshape(-1, n) if run.tau is not None and run.tau.size == K * n else None
    if tau is None:
        raise McuToolchainError(f"PIL run wrote no complete tau file (exit {run.returncode}):\n{run.stdout}\n{run.stderr}")
    err = np.abs(tau - tau_ref)
    # -icount shift=0: 1 guest instruction = 1 ns of virtual time; SysTick on the processor clock of
    # the mps2 boards (SYSCLK 25 MHz, QEMU hw/arm/mps2.c) ticks every 40 ns = 40 instructions
    ipt = INSTRUCTIONS_PER_TICK
    ticks = run.ticks.astype(float) if run.ticks is not None else np.array([np.nan])
    ips = {"mean": float(ticks.mean() * ipt), "min": float(ticks.min() * ipt), "max": float(ticks.max() * ipt),
           "instructions_per_tick": ipt} if icount else {}
    return PilResult(controller, real, target, run.returncode == 0, run.returncode, K, float(err.max()),
                     float((err.max(axis=1) / tol).max()),
                     float((err.max(axis=1) / np.maximum(np.abs(tau_ref).max(axis=1), 1.0)).max()),
                     ips, run.info.get("stack_used_bytes"), fw["elf"], run.info, tau, tau_ref)


def run_pil_closed_loop(controller: str, real: str, target: str, work_dir: str, config=None, dt: float = 1e-3,
                        t_end: float = 2.0, timeout: float = 600) -> dict:
    """Plant on the host (plant.step at dt), controller in QEMU, one sample per exchange over two FIFOs
    through semihosting.  Returns {"t", "q", "qd", "tau", "z1", "host": Recording of the all-host loop,
    "max_abs_dq", "max_abs_dtau", "max_abs_z1_target", "max_abs_z1_host", "returncode"}."""
    for tool in ("arm-none-eabi-gcc", "qemu-system-arm"):
        require_tool(tool)
    cfg = _resolve_config(config)
    exp = export_mcu(controller, real, target, os.path.join(work_dir, "lib"), config=cfg, dt=dt)
    fw_dir = os.path.join(work_dir, "fw_cl")
    fw = build_firmware(exp, fw_dir, [], main_template="pil_closed_loop.c")
    fin, fout = os.path.join(fw_dir, "pil_in"), os.path.join(fw_dir, "pil_out")
    for f in (fin, fout):
        if os.path.exists(f):
            os.unlink(f)
        os.mkfifo(f)
    tg = TARGETS[target]
    proc = subprocess.Popen([require_tool("qemu-system-arm"), "-M", tg.machine, "-cpu", tg.qemu_cpu, "-nographic",
                             "-monitor", "none", "-serial", "none", "-semihosting-config", "enable=on,target=native",
                             "-kernel", fw["elf"]], cwd=fw_dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    plant = cfg.plant_block()
    n = plant.options["n"]
    pp = plant.p0()
    xp = np.asarray(plant.init(pp, plant.u0())).ravel()
    K = int(round(t_end / dt))
    T, Q, QD, TAU = np.zeros(K), np.zeros((K, n)), np.zeros((K, n)), np.zeros((K, n))
    try:
        with open(fin, "wb", buffering=0) as wi, open(fout, "rb", buffering=0) as ro:
            for k in range(K):
                t = k * dt
                wi.write(np.concatenate([[t], xp[: 2 * n]]).astype("<f8").tobytes())
                buf = b""
                while len(buf) < 8 * n:
                    chunk = ro.read(8 * n - len(buf))
                    if not chunk:
                        raise McuToolchainError(f"QEMU closed the FIFO at sample {k}: {proc.stderr.read().decode()[-2000:]}")
                    buf += chunk
                tau = np.frombuffer(buf, dtype="<f8")
                T[k], Q[k], QD[k], TAU[k] = t, xp[:n], xp[n: 2 * n], tau
                xp = np.asarray(plant.step(t, dt, xp, tau, pp)).ravel()
            wi.write(np.full(1 + 2 * n, -1.0).astype("<f8").tobytes())
        rc = proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    host = record_closed_loop(controller, cfg, t_end, dt)
    blk = exp.block
    xd = np.array([np.asarray(blk.output(T[k], np.zeros(blk.nx), np.zeros(blk.nu), blk.p0())).ravel()[n:2 * n]
                   for k in range(K)])
    z1, z1h = Q - xd, host.q - xd
    late = T >= 0.75 * t_end
    return {"t": T, "q": Q, "qd": QD, "tau": TAU, "z1": z1, "host": host, "returncode": rc,
            "max_abs_dq": float(np.abs(Q - host.q).max()), "max_abs_dtau": float(np.abs(TAU - host.tau).max()),
            "max_abs_z1_target_late": np.abs(z1[late]).max(axis=0).tolist(),
            "max_abs_z1_host_late": np.abs(z1h[late]).max(axis=0).tolist()}


def section_sizes(objects: list[str]) -> dict:
    """Summed ELF section sizes of objects: text (code + rodata), data, bss (arm-none-eabi-size -A)."""
    size = require_tool("arm-none-eabi-size")
    tot = {"text": 0, "data": 0, "bss": 0}
    for o in objects:
        r = _run([size, "-A", o])
        for line in r.stdout.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[1].isdigit():
                sec, sz = parts[0], int(parts[1])
                if sec.startswith(".text") or sec.startswith(".rodata"):
                    tot["text"] += sz
                elif sec.startswith(".data"):
                    tot["data"] += sz
                elif sec.startswith(".bss") or sec == "COMMON":
                    tot["bss"] += sz
    return tot


# ---------------------------------------------------------------------------------------------
# CLI


def cli_mcu(controller: str, real: str, target: str, out: str, config: str | None = None, dt: float = 1e-3,
            discretization: str | None = None) -> int:
    """`robofmu mcu`: export, compile-check for the target, print files and sizes.  0 ok, 2 error."""
    try:
        exp = export_mcu(controller, real, target, out, config=config, dt=dt, discretization=discretization)
        lib = compile_library(exp, cross=True, werror=True)
        sz = section_sizes(lib["objects"])
    except RobofmuError as e:
        print(f"robofmu mcu: {e}", file=sys.stderr)
        return 2
    for f in exp.files:
        print(f)
    print(f"{exp.name}: {controller}, {real}, {target}, dt = {exp.dt:g} s (max {DT_MAX[(controller, exp.discretization)]:g} s, {exp.discretization}); "
          f"flash {sz['text'] + sz['data']} B, instance sizeof({exp.name}_t) = {exp.state_bytes()} B, "
          f"worst frame {max(lib['stack_usage'].values(), default=0)} B")
    return 0
