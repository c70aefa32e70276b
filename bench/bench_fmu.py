"""Benchmark of the paper's FMUs: generated C size and compile time, doStep at -O2 / -O3 / -O3 -march=native,
CasADi VM against the generated C.  Prints numbers; asserts nothing.

    .venv/bin/python bench/bench_fmu.py [--rounds 5] [--compile-rounds 3] [--kinds plant,proposed,...]
                                        [--no-callgrind] [--json FILE]

The FMUs are the paper scenario's built-in models (robots/config.py, the paper preset: plant, proposed,
comparison, trajectory, disturbance), built with fmu/build.py build_fmu as the FMU cache builds them
(one gcc job each) at three flag sets: -O2 (the builder's own), -O3 (what the cache uses) and
-O3 -march=native.

1. Generated C: bytes of all generated C (CasADi .c/.h + model.c/.h) and of the CasADi .c, and the .so,
   of the FMU as built (Co-Simulation + Model Exchange, directional and output derivatives:
   codegen/cgen.py generate_c(fmu_extras=True)) against the CasADi .c of the four core Functions only
   (fmu_extras=False, what an FMU carried before); compile time of each CasADi .c alone
   (gcc <the builder's flags> -O3 -c), paired: --compile-rounds rounds, both files per round, ratio
   within the round.  And build_fmu's own generation and compile+link seconds (one build, -O3).
2. doStep: bench/c_master/dostep.c (no Python in the loop) calls fmi2DoStep N times at h = 1 ms with
   the inputs at their start values; --rounds paired rounds, every flag set once per round (order
   rotating), ratios within a round; median [min, max] and the load average.  Beside it the CasADi VM
   on the Block's `step` Function: as one Python call per step, and inside the VM (step.mapaccum(K)
   evaluated once for K steps); ratios VM / FMU (-O3) within a round.
3. Instruction counts (valgrind --tool=callgrind, repeatable under load): Ir per doStep =
   (Ir(2N) - Ir(N)) / N of the C harness, -O2 and -O3 (-march=native emits AVX-512 here, which valgrind
   does not run).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
HARNESS = os.path.join(HERE, "c_master", "dostep.c")
KINDS = ("plant", "proposed", "comparison", "trajectory", "disturbance")
VARIANTS = {"-O2": [], "-O3": ["-O3"], "-O3 -march=native": ["-O3", "-march=native"]}
H = 1e-3


def load() -> float:
    return os.getloadavg()[0]


def stats(v):
    return statistics.median(v), min(v), max(v)


def fmt(s, f="{:.3f}"):
    return f"{f.format(s[0])} [{f.format(s[1])}, {f.format(s[2])}]"


def block_of(kind: str):
    from robofmu.cosim.fmucache import builtin_stem
    from robofmu.robots.config import BuildConfig

    return BuildConfig().make_block(kind, builtin_stem(kind))


def build_variants(kinds, tmp: str) -> dict:
    from robofmu.fmu.build import build_fmu

    out = {}
    for kind in kinds:
        blk = block_of(kind)
        for v, flags in VARIANTS.items():
            path = os.path.join(tmp, f"{kind}_{v.replace(' ', '').replace('-', '_')}.fmu")
            r = build_fmu(blk, path, extra_cflags=flags, jobs=1)
            out[(kind, v)] = r
        print(f"built {kind} at {', '.join(VARIANTS)}", flush=True)
    return out


def extract(r, tmp: str) -> dict:
    from fmpy import extract as fx, read_model_description

    d = str(fx(r.path, unzipdir=os.path.join(tmp, "x_" + os.path.basename(r.path)[:-4])))
    md = read_model_description(d)
    import pathlib

    return {"so": os.path.join(d, "binaries", "linux64", md.coSimulation.modelIdentifier + ".so"), "guid": md.guid,
            "res": pathlib.Path(d, "resources").as_uri()}


def compile_harness(tmp: str) -> str:
    exe = os.path.join(tmp, "dostep")
    r = subprocess.run(["gcc", "-O2", "-std=c99", "-Wall", "-o", exe, HARNESS, "-ldl"], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr)
    return exe


def harness(exe: str, x: dict, n: int, prefix=()) -> dict:
    r = subprocess.run([*prefix, exe, x["so"], x["guid"], x["res"], repr(H), str(n), "0"], capture_output=True,
                       text=True, timeout=3600)
    if r.returncode:
        raise SystemExit(f"dostep harness failed: {r.stderr[-2000:]}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    if res["status"] > 1:
        raise SystemExit(f"{x['so']}: a call returned status {res['status']}")
    return res


def callgrind_ir(exe: str, x: dict, n: int, tmp: str) -> float:
    ir = []
    for k in (n, 2 * n):
        f = os.path.join(tmp, f"cg_{os.path.basename(x['so'])}_{k}.out")
        harness(exe, x, k, ("valgrind", "--tool=callgrind", f"--callgrind-out-file={f}"))
        with open(f) as fh:
            ir.append(next(int(line.split()[1]) for line in fh if line.startswith(("summary:", "totals:"))))
    # the harness's warm-up is n/10 + 1 doSteps: (2n + 2n/10) - (n + n/10) = 1.1 n doSteps apart
    return (ir[1] - ir[0]) / (1.1 * n)


class VM:
    """The Block's step Function in the CasADi VM: a Python call per step, and mapaccum over K steps."""

    def __init__(self, blk, K: int):
        import casadi as ca

        self.f = blk.step
        self.p = blk.p0()
        self.u = blk.u0()
        self.x = np.asarray(blk.init(self.p, self.u)).ravel()
        xs, ts, hs = ca.MX.sym("x", blk.nx), ca.MX.sym("t"), ca.MX.sym("h")
        us, ps = ca.MX.sym("u", blk.nu), ca.MX.sym("p", blk.np)
        g = ca.Function("g", [xs, ts, hs, us, ps], [self.f(ts, hs, xs, us, ps)])
        self.K = K
        self.acc = g.mapaccum("acc", K)
        self.T = H * np.arange(K).reshape(1, K)
        self.Hs = np.full((1, K), H)
        self.U = np.tile(self.u.reshape(-1, 1), (1, K))
        self.P = np.tile(self.p.reshape(-1, 1), (1, K))

    def mapaccum_ns(self) -> float:
        t = time.perf_counter()
        self.acc(self.x, self.T, self.Hs, self.U, self.P)
        return (time.perf_counter() - t) / self.K * 1e9

    def python_ns(self, n: int) -> float:
        import casadi as ca

        x = ca.DM(self.x)
        t = time.perf_counter()
        for k in range(n):
            x = self.f(k * H, H, x, self.u, self.p)
        return (time.perf_counter() - t) / n * 1e9


def c_sizes_and_compile(kinds, tmp: str, rounds: int) -> dict:
    """CasADi .c with and without the FMU extras: bytes, and gcc -O3 -c seconds in paired rounds."""
    from robofmu.codegen.cgen import generate_c
    from robofmu.fmu import build as B

    out = {}
    for kind in kinds:
        blk = block_of(kind)
        files = {}
        for extras in (False, True):
            d = os.path.join(tmp, f"gen_{kind}_{int(extras)}")
            g = generate_c(blk, d, "m", fmu_extras=extras)
            files[extras] = g.c_file
        times = {False: [], True: []}
        loads = []
        for r in range(rounds):
            loads.append(load())
            for extras in ((False, True) if r % 2 == 0 else (True, False)):
                cmd = [B.CC, *B.CFLAGS, "-O3", *B.CASADI_SUPPRESS, "-c", files[extras], "-o", files[extras] + ".o"]
                t = time.perf_counter()
                subprocess.run(cmd, check=True, capture_output=True)
                times[extras].append(time.perf_counter() - t)
        out[kind] = {"bytes_core": os.path.getsize(files[False]), "bytes_fmu": os.path.getsize(files[True]),
                     "cc_core_s": stats(times[False]), "cc_fmu_s": stats(times[True]),
                     "cc_ratio": stats([b / a for a, b in zip(times[False], times[True])]), "load": [min(loads), max(loads)]}
        o = out[kind]
        print(f"{kind:12} CasADi .c core {o['bytes_core'] / 1e3:8.1f} kB, with FMU extras {o['bytes_fmu'] / 1e3:8.1f} kB "
              f"({o['bytes_fmu'] / o['bytes_core']:.2f} x); gcc -O3 -c: core {fmt(o['cc_core_s'], '{:.2f}')} s, "
              f"extras {fmt(o['cc_fmu_s'], '{:.2f}')} s, ratio {fmt(o['cc_ratio'], '{:.2f}')} (load {min(loads):.1f}..{max(loads):.1f})",
              flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--compile-rounds", type=int, default=3)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--target-seconds", type=float, default=0.2, help="length of one timed doStep run")
    ap.add_argument("--no-callgrind", action="store_true")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    kinds = a.kinds.split(",")
    tmp = tempfile.mkdtemp(prefix="bench_fmu_")
    rep: dict = {"rounds": a.rounds, "cores": os.cpu_count()}
    try:
        import casadi as ca

        print(f"casadi {ca.__version__}, gcc {subprocess.run(['gcc', '-dumpfullversion'], capture_output=True, text=True).stdout.strip()}, "
              f"{os.cpu_count()} cores, load {load():.2f}", flush=True)
        print("\n1. generated C", flush=True)
        rep["c"] = c_sizes_and_compile(kinds, tmp, a.compile_rounds)
        t = time.perf_counter()
        built = build_variants(kinds, tmp)
        print(f"(built {len(built)} FMUs in {time.perf_counter() - t:.1f} s)")
        print(f"\n{'FMU (-O3)':12} {'nx':>5} {'np':>6} {'all C kB':>9} {'CasADi kB':>10} {'.so kB':>8} {'gen s':>6} {'cc+ld s':>8}")
        rep["build"] = {}
        for kind in kinds:
            r = built[(kind, "-O3")]
            blk = block_of(kind)
            rep["build"][kind] = {"nx": blk.nx, "np": blk.np, "c_bytes": r.c_bytes, "casadi_c_bytes": r.casadi_c_bytes,
                                  "so_bytes": r.so_bytes, "generation_s": r.generation_seconds, "compile_s": r.compile_seconds}
            print(f"{kind:12} {blk.nx:5d} {blk.np:6d} {r.c_bytes / 1e3:9.1f} {r.casadi_c_bytes / 1e3:10.1f} "
                  f"{r.so_bytes / 1e3:8.1f} {r.generation_seconds:6.2f} {r.compile_seconds:8.2f}")

        print(f"\n2. doStep, {a.rounds} paired rounds", flush=True)
        exe = compile_harness(tmp)
        xs = {key: extract(r, tmp) for key, r in built.items()}
        names = list(VARIANTS)
        rep["dostep"] = {}
        for kind in kinds:
            probe = harness(exe, xs[(kind, "-O3")], 2000)
            n = int(max(2000, a.target_seconds / (probe["ns_per_dostep"] * 1e-9)))
            vm = VM(block_of(kind), max(200, min(n, 20000)))
            ns = {v: [] for v in names}
            vm_acc, vm_py, loads = [], [], []
            for r in range(a.rounds):
                loads.append(load())
                for v in names[r % len(names):] + names[:r % len(names)]:
                    ns[v].append(harness(exe, xs[(kind, v)], n)["ns_per_dostep"])
                vm_acc.append(vm.mapaccum_ns())
                vm_py.append(vm.python_ns(max(50, min(2000, n // 20))))
                loads.append(load())
            o3 = ns["-O3"]
            d = {"n": n, "ns": {v: stats(ns[v]) for v in names},
                 "ratio_vs_O2": {v: stats([x / y for x, y in zip(ns[v], ns["-O2"])]) for v in names},
                 "vm_mapaccum_ns": stats(vm_acc), "vm_python_ns": stats(vm_py),
                 "vm_mapaccum_vs_O3": stats([x / y for x, y in zip(vm_acc, o3)]),
                 "vm_python_vs_O3": stats([x / y for x, y in zip(vm_py, o3)]), "load": [min(loads), max(loads)]}
            if not a.no_callgrind:
                d["ir"] = {v: callgrind_ir(exe, xs[(kind, v)], 2000, tmp) for v in ("-O2", "-O3")}
            rep["dostep"][kind] = d
            print(f"{kind} ({n} doSteps per run, load {min(loads):.2f}..{max(loads):.2f}):")
            for v in names:
                print(f"   {v:20} {fmt(d['ns'][v], '{:.0f}')} ns/doStep   / -O2 {fmt(d['ratio_vs_O2'][v])}")
            print(f"   CasADi VM mapaccum   {fmt(d['vm_mapaccum_ns'], '{:.0f}')} ns/step     / FMU -O3 {fmt(d['vm_mapaccum_vs_O3'], '{:.1f}')}")
            print(f"   CasADi VM py call    {fmt(d['vm_python_ns'], '{:.0f}')} ns/step     / FMU -O3 {fmt(d['vm_python_vs_O3'], '{:.1f}')}")
            if "ir" in d:
                print(f"   callgrind Ir/doStep  -O2 {d['ir']['-O2']:.0f}, -O3 {d['ir']['-O3']:.0f} "
                      f"(-O3 / -O2 = {d['ir']['-O3'] / d['ir']['-O2']:.3f})", flush=True)
        if a.json:
            def clean(o):
                if isinstance(o, dict):
                    return {str(k): clean(v) for k, v in o.items()}
                if isinstance(o, (list, tuple)):
                    return [clean(v) for v in o]
                return o.item() if isinstance(o, np.generic) else o

            with open(a.json, "w") as fh:
                json.dump(clean(rep), fh, indent=1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
