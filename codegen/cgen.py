"""robofmu.codegen.cgen: C emission of a Block's four CasADi Functions.

`generate_c(block, directory, prefix)` writes one C file and its header with CasADi's
`CodeGenerator`:

    <prefix>_casadi.c / <prefix>_casadi.h   with the entry points
    <prefix>_init, <prefix>_output, <prefix>_deriv, <prefix>_step

using CasADi's calling convention `int f(const casadi_real** arg, casadi_real** res,
casadi_int* iw, casadi_real* w, int mem)`.  Every Function is first wrapped so that its
inputs are dense column vectors of `numel` entries and its outputs are dense column vectors
(CasADi passes nonzeros only; a structurally sparse output would otherwise leave entries of
the caller's buffer untouched).  The work sizes reported are the maxima over the four
wrapped Functions, so one fixed-size work area fits every call.

`real='float'` only switches CasADi's `casadi_real` typedef (option `casadi_real`); the math
library calls in the generated code stay the double versions (`sin`, `exp`, ...), i.e. they
are evaluated in double and rounded to float.  The FMU layer (robofmu.fmu) only accepts
`real='double'`.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import casadi as ca

from .block import Block
from .errors import RobofmuError

FUNCTION_KINDS = ("init", "output", "deriv", "step")


class CodegenError(RobofmuError):
    """C code generation of a Block failed (bad prefix, CasADi error, ...)."""


@dataclass
class GeneratedC:
    """What `generate_c` wrote."""

    directory: str
    prefix: str
    c_file: str  # absolute path of the generated .c
    h_file: str  # absolute path of the generated .h
    function_names: dict[str, str]  # kind ('init', ...) -> C function name
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    c_bytes: int  # size of the generated .c file
    seconds: float  # wall time of wrapping + generation
    real: str = "double"
    work: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)  # per kind (arg, res, iw, w)

    @property
    def files(self) -> list[str]:
        return [self.c_file, self.h_file]


def _is_c_identifier(name: str) -> bool:
    return bool(name) and (name[0].isalpha() or name[0] == "_") and all(c.isalnum() or c == "_" for c in name) and name.isascii()


def dense_function(f: ca.Function, name: str) -> ca.Function:
    """`f` with dense column-vector inputs (numel entries each) and dense column-vector outputs.

    SX Functions are re-traced in SX (one flat C function); other Functions are called
    symbolically from an MX wrapper (CasADi emits the callee as a nested function).
    """
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    ins = [sym.sym(f.name_in(i), f.numel_in(i)) for i in range(f.n_in())]
    args = []
    for i, v in enumerate(ins):
        shaped = ca.reshape(v, f.size1_in(i), f.size2_in(i))
        if not f.sparsity_in(i).is_dense():
            shaped = ca.project(shaped, f.sparsity_in(i))
        args.append(shaped)
    outs = f.call(args)
    outs = [ca.densify(ca.vec(o)) for o in outs]
    return ca.Function(name, ins, outs, [f.name_in(i) for i in range(f.n_in())],
                       [f.name_out(i) for i in range(f.n_out())])


def dense_functions(block: Block, prefix: str) -> dict[str, ca.Function]:
    """The four Functions of `block`, densified and named `<prefix>_<kind>`."""
    return {kind: dense_function(getattr(block, kind), f"{prefix}_{kind}") for kind in FUNCTION_KINDS}


def generate_c(block: Block, directory: str, prefix: str, real: str = "double") -> GeneratedC:
    """Write `<prefix>_casadi.c/.h` for `block` into `directory` (created if needed; never the CWD)."""
    if not _is_c_identifier(prefix):
        raise CodegenError(f"prefix {prefix!r} is not a valid C identifier")
    if real not in ("double", "float"):
        raise CodegenError(f"real = {real!r}: expected 'double' or 'float'")
    if not directory:
        raise CodegenError("an explicit output directory is required")
    block.check()
    t0 = time.perf_counter()
    directory = os.path.abspath(directory)
    os.makedirs(directory, exist_ok=True)
    funcs = dense_functions(block, prefix)
    basename = f"{prefix}_casadi"
    opts = {"casadi_int": "int", "with_header": True, "casadi_real": real}
    try:
        gen = ca.CodeGenerator(basename + ".c", opts)
        for kind in FUNCTION_KINDS:
            gen.add(funcs[kind])
        gen.generate(os.path.join(directory, ""))
    except RuntimeError as e:  # CasADi raises RuntimeError for non-codegenable Functions
        raise CodegenError(f"block {block.name}: CasADi code generation failed: {e}") from e
    c_file = os.path.join(directory, basename + ".c")
    h_file = os.path.join(directory, basename + ".h")
    if not (os.path.isfile(c_file) and os.path.isfile(h_file)):
        raise CodegenError(f"block {block.name}: CasADi did not write {c_file} and {h_file}")
    work = {k: (int(f.sz_arg()), int(f.sz_res()), int(f.sz_iw()), int(f.sz_w())) for k, f in funcs.items()}
    return GeneratedC(
        directory=directory,
        prefix=prefix,
        c_file=c_file,
        h_file=h_file,
        function_names={k: f"{prefix}_{k}" for k in FUNCTION_KINDS},
        sz_arg=max(w[0] for w in work.values()),
        sz_res=max(w[1] for w in work.values()),
        sz_iw=max(w[2] for w in work.values()),
        sz_w=max(w[3] for w in work.values()),
        c_bytes=os.path.getsize(c_file),
        seconds=time.perf_counter() - t0,
        real=real,
        work=work,
    )
