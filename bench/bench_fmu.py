"""Benchmark of the paper's FMUs: build time, C size, compile time, doStep speed, speed-up vs the CasADi VM.

    /work/venv/bin/python bench/bench_fmu.py [--out DIR] [--config FILE] [--steps N] [--expanded]

Per FMU:
  * generation time (spec + CasADi codegen + glue + hashing), size of all generated C, CasADi .c alone,
    compile + link time (one gcc job per FMU, the three FMUs built by two worker processes);
  * microseconds per fmi2DoStep at h = 1e-3 (best of 5 chunks of steps/5), through fmpy's raw ctypes call
    `fmu.fmi2DoStep(fmu.component, t, h, fmi2True)` on an FMU2Slave (includes ~1 us of ctypes overhead);
  * the Block's `step` Function evaluated by the CasADi VM: (a) as a Python call per step (what a
    Python master would do), (b) inside the VM, `step.mapaccum(K)` evaluated once for K steps (no
    Python in the loop); speed-up = VM time / FMU time.
and the wall time of the whole build of the three FMUs (robofmu.fmu.project.build_all, jobs=2).

--expanded additionally builds the proposed controller with `Function.expand()` applied to every
Function (form (b) of docs/fmu.md, "Generated C size and compile time"): ~1.8 MB of C, ~25 s of gcc.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time

import casadi as ca
import numpy as np

from robofmu.fmu.build import build_fmu
from robofmu.fmu.project import FMUS, PAPER_CFLAGS, blocks_from_config, build_all, read_config


REPEATS = 5  # every timing is the best of REPEATS chunks (the machine is shared)


def _inputs(block, k: int) -> np.ndarray:
    u0 = block.u0()
    t = 1e-3 * k
    i = np.arange(u0.size)
    return u0 + 0.1 * np.sin((1.0 + 0.37 * i) * t + 0.5 * i)


def us_per_dostep(fmu_path: str, block, nsteps: int, h: float = 1e-3) -> tuple[float, float, float]:
    """(us per raw fmi2DoStep with constant inputs, us per fmi2SetReal of the inputs + fmi2DoStep,
    us per raw no-op call fmi2SetReal(c, NULL, 0, NULL): the ctypes overhead included in both)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2True

    from robofmu.fmu.verify import LogCapture

    d = tempfile.mkdtemp(prefix="bench_fmu_")
    try:
        extract(fmu_path, unzipdir=d)
        md = read_model_description(d)
        s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="bench")
        cap = LogCapture()
        s.instantiate(callbacks=cap.callbacks)
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        vr_u = [v.valueReference for v in md.modelVariables if v.causality == "input"]
        s.setReal(vr_u, list(_inputs(block, 0)))
        step, comp = s.fmi2DoStep, s.component
        t = 0.0
        for _ in range(min(200, nsteps)):  # warm-up
            step(comp, t, h, fmi2True)
            t += h
        chunk = max(1, nsteps // REPEATS)
        best = float("inf")
        for _ in range(REPEATS):  # best of REPEATS chunks: the machine is shared
            t0 = time.perf_counter()
            for _ in range(chunk):
                step(comp, t, h, fmi2True)
                t += h
            best = min(best, time.perf_counter() - t0)
        raw = best / chunk * 1e6
        us = [list(_inputs(block, k)) for k in range(chunk)]
        best = float("inf")
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            for k in range(chunk):
                s.setReal(vr_u, us[k])
                step(comp, t, h, fmi2True)
                t += h
            best = min(best, time.perf_counter() - t0)
        with_inputs = best / chunk * 1e6
        setr = s.fmi2SetReal
        best = float("inf")
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            for _ in range(chunk):
                setr(comp, None, 0, None)
            best = min(best, time.perf_counter() - t0)
        noop = best / chunk * 1e6
        s.terminate()
        s.freeInstance()
        return raw, with_inputs, noop
    finally:
        shutil.rmtree(d, ignore_errors=True)


def us_vm(block, nsteps: int, h: float = 1e-3) -> tuple[float, float]:
    """(us per step as a Python call of block.step, us per step inside one mapaccum evaluation)."""
    f = block.step
    p = block.p0()
    u = _inputs(block, 0)
    x = np.array(block.init(p, u)).ravel()
    n_py = max(20, nsteps // 20)
    t = 0.0
    best = float("inf")
    xk = ca.DM(x)
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(n_py):
            xk = f(t, h, xk, u, p)
            t += h
        best = min(best, time.perf_counter() - t0)
    py = best / n_py * 1e6
    # inside the VM: x accumulated, (t, h, u, p) mapped over K columns
    xs = ca.MX.sym("x", block.nx)
    ts, hs = ca.MX.sym("t"), ca.MX.sym("h")
    us, ps = ca.MX.sym("u", block.nu), ca.MX.sym("p", block.np)
    g = ca.Function("g", [xs, ts, hs, us, ps], [f(ts, hs, xs, us, ps)])
    K = max(1, nsteps // REPEATS)
    acc = g.mapaccum("acc", K)
    T = h * np.arange(K).reshape(1, K)
    H = np.full((1, K), h)
    U = np.tile(u.reshape(-1, 1), (1, K))
    P = np.tile(p.reshape(-1, 1), (1, K))
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        acc(x, T, H, U, P)
        best = min(best, time.perf_counter() - t0)
    vm = best / K * 1e6
    return py, vm


def expanded(block):
    return dataclasses.replace(block, init=block.init.expand(), output=block.output.expand(),
                               deriv=block.deriv.expand(), step=block.step.expand())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="output directory (default: a temporary directory, removed afterwards)")
    ap.add_argument("--config", help="TOML build configuration (default: the paper preset)")
    ap.add_argument("--steps", type=int, default=10000, help="doSteps timed per FMU, in 5 chunks (default 10000)")
    ap.add_argument("--expanded", action="store_true", help="also build and time the fully expanded SX controller")
    a = ap.parse_args(argv)
    out = a.out or tempfile.mkdtemp(prefix="bench_fmu_out_")
    try:
        t0 = time.perf_counter()
        results = build_all(out, a.config, jobs=2)
        total = time.perf_counter() - t0
        raw, _ = read_config(a.config)
        blocks = blocks_from_config(raw)
        print(f"casadi {ca.__version__}, {os.cpu_count()} cores; {a.steps} doSteps per FMU at h = 1e-3")
        print(f"whole build of the three FMUs (build_all, jobs=2): {total:.2f} s  (goal < 30 s)")
        hdr = (f"{'FMU':<24} {'nx':>4} {'np':>4} {'gen s':>6} {'C kB':>7} {'casadi kB':>9} {'cc s':>6} "
               f"{'us/doStep':>9} {'+setReal':>9} {'no-op us':>8} {'VM py us':>9} {'VM us':>8} {'x VM':>6} {'x py':>6}")
        print(hdr)
        rows = [(stem, results[stem], blocks[stem]) for stem in FMUS]
        if a.expanded:
            b = expanded(blocks["controller_proposed"])
            path = os.path.join(out, "controller_proposed_expanded.fmu")
            rows.append(("proposed, expanded SX", build_fmu(b, path, model_identifier="controller_proposed_sx", jobs=1, extra_cflags=PAPER_CFLAGS), b))
        for stem, r, b in rows:
            fmu_us, fmu_set_us, noop_us = us_per_dostep(r.path, b, a.steps)
            vm_py, vm = us_vm(b, min(a.steps, 5000))
            print(f"{stem:<24} {b.nx:>4} {b.np:>4} {r.generation_seconds:>6.2f} {r.c_bytes / 1e3:>7.1f} "
                  f"{r.casadi_c_bytes / 1e3:>9.1f} {r.compile_seconds:>6.2f} {fmu_us:>9.2f} {fmu_set_us:>9.2f} {noop_us:>8.2f} "
                  f"{vm_py:>9.1f} {vm:>8.1f} {vm / fmu_us:>6.1f} {vm_py / fmu_us:>6.1f}")
        print("+setReal: fmi2SetReal of the inputs + fmi2DoStep; no-op us: a raw fmi2SetReal(c, NULL, 0, NULL) (ctypes overhead)")
        print("x VM = (CasADi VM, mapaccum) / (FMU doStep); x py = (CasADi VM, one Python call per step) / (FMU doStep)")
        print(f"FMUs in {out}")
    finally:
        if not a.out:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
