"""Embedded controller library: flash, RAM, stack, instructions per step on Cortex-M4F / M3 (QEMU).

    python bench/bench_mcu.py [--controller proposed] [--samples 200] [--out DIR] [--stability]

Method (docs/mcu.md):
* flash = .text + .rodata + .data of the library's two objects (arm-none-eabi-gcc -O2, sections summed
  with arm-none-eabi-size -A); the recorded input data and the PIL main are not counted.
* RAM = .data + .bss of the library (0: everything is in the caller's instance struct) + sizeof(<name>_t).
* stack: -fstack-usage frames (largest frame, and the sum over every library function = an upper bound
  of any call chain), and the measured high-water mark of the PIL firmware (stack painted with a
  pattern at reset, scanned after the run; includes main's own frame).
* instructions per step: QEMU with `-icount shift=0` advances virtual time 1 ns per guest instruction;
  SysTick (processor clock) is read around every <name>_step; a 2-instruction loop of 50 000
  iterations calibrates instructions per tick (40 on mps2: 25 MHz).  These are instructions, not
  cycles: a Cortex-M4 needs more cycles than instructions (loads, divides, FPU latencies).
* --stability: bisection of the largest stable sample period with the FMU co-simulation (plain
  Gauss-Seidel, 40 s paper scenario, plant RK4 with 4 substeps): bounded and max|z1| on [30, 40] s below
  1e-2 rad (and the stricter 1e-3 rad "still accurate" limit).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from robofmu.codegen import mcu


def bench_one(controller, real, target, work, samples, recording):
    exp = mcu.export_mcu(controller, real, target, os.path.join(work, "lib"))
    lib = mcu.compile_library(exp, cross=True, werror=True)
    sz = mcu.section_sizes(lib["objects"])
    su = lib["stack_usage"]
    pil = mcu.run_pil(controller, real, target, work, recording=recording, icount=True, samples=samples)
    return {
        "controller": controller, "real": real, "target": target,
        "flash_bytes": sz["text"] + sz["data"], "lib_data_bss_bytes": sz["data"] + sz["bss"],
        "instance_bytes": exp.state_bytes(), "ram_bytes": sz["data"] + sz["bss"] + exp.state_bytes(),
        "sz_w": exp.sizes["sz_w"], "stack_max_frame": max(su.values()), "stack_sum_frames": sum(su.values()),
        "stack_measured": pil.stack_used, "instructions_per_step": pil.instructions_per_step,
        "pil_passed": pil.passed, "pil_samples": pil.samples, "pil_max_err_over_tol": pil.max_err_over_tol,
    }


def stability(controllers, lo=1e-3, hi=2e-3, tol=0.01, T=40.0, bound=1e-2, discretization="exponential-euler"):
    from robofmu.cosim.scenario import run_scenario

    out = {}
    for kind in controllers:
        def trial(h):
            k = round(T / h)
            h = T / k
            d = tempfile.mkdtemp()
            p = os.path.join(d, "s.toml")
            with open(p, "w") as fh:
                fh.write(f'[scenario]\nstop_time = {T}\nstep = {h!r}\nordering = "gauss-seidel"\n'
                         f'output_interval = {h!r}\nplots = []\n[build.plant]\nsubsteps = 4\n'
                         f'[build.controller]\ndiscretization = "{discretization}"\n'
                         f'[controllers.{kind}]\nkind = "{kind}"\n')
            r = run_scenario(p, d, progress=False, quiet=True)
            s = r.summary["controllers"][kind]
            z = (s.get("metrics") or {}).get("max_abs_z1_30_40")
            ok = bool(s["complete"]) and z is not None and max(z) < bound
            print(f"  {kind} h = {h:.6g}: complete {s['complete']}, max|z1|[30,40] = {z}, ok {ok}", flush=True)
            return ok, h

        a, b = lo, hi
        ok, a = trial(a)
        while (b - a) / a > tol:
            ok, h = trial(0.5 * (a + b))
            if ok:
                a = h
            else:
                b = h
        out[kind] = {"discretization": discretization, "stable": a, "unstable": b,
                     "exported_limit": mcu.DT_MAX[(kind, discretization)]}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="proposed", choices=mcu.CONTROLLERS)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--out", default=None)
    ap.add_argument("--stability", action="store_true")
    a = ap.parse_args(argv)
    work = a.out or tempfile.mkdtemp(prefix="bench_mcu_")
    rec = mcu.record_closed_loop(a.controller, t_end=a.samples * 1e-3)
    rows = []
    for real in ("float", "double"):
        for target in ("cortex-m4f", "cortex-m3"):
            t0 = time.time()
            row = bench_one(a.controller, real, target, os.path.join(work, f"{real}_{target}"), a.samples, rec)
            row["wall_s"] = round(time.time() - t0, 1)
            rows.append(row)
            ips = row["instructions_per_step"]
            print(f"{a.controller:10s} {real:6s} {target:10s} flash {row['flash_bytes']:6d} B  RAM {row['ram_bytes']:6d} B "
                  f"(instance {row['instance_bytes']} B)  stack frame max {row['stack_max_frame']} B, sum {row['stack_sum_frames']} B, "
                  f"measured {row['stack_measured']} B  instr/step mean {ips['mean']:.0f} (min {ips['min']:.0f}, max {ips['max']:.0f})  "
                  f"PIL ok {row['pil_passed']}", flush=True)
    result = {"rows": rows}
    if a.stability:
        result["stability"] = stability(mcu.CONTROLLERS)
        print(json.dumps(result["stability"], indent=2))
    with open(os.path.join(work, "bench_mcu.json"), "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"wrote {os.path.join(work, 'bench_mcu.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
