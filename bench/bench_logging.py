"""What loggingOn costs per fmi2DoStep (libcosim instantiates every FMU with loggingOn = true).

    .venv/bin/python bench/bench_logging.py [--fmu FILE.fmu] [--steps N] [--rounds R]

Three instances of one robofmu FMU (default: examples/dc_motor.py, built into a temporary
directory) run side by side through fmpy's raw fmi2DoStep pointer:
    off    loggingOn = false
    on     loggingOn = true (what libcosim does): must cost nothing more
    calls  loggingOn = true and fmi2SetDebugLogging(true, ["logCalls"]): the per-call log, for scale
Each round times N steps of every instance, in an order that rotates from round to round (paired,
interleaved rounds, so load changes hit all three alike); the report gives the median ratio to "off"
with its min and max over the rounds, the median us per doStep, the messages each logger received
and the load average.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from ctypes import c_double, c_int, c_void_p

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def build_default(tmp: str) -> str:
    sys.path.insert(0, os.path.join(ROOT, "examples"))
    from dc_motor import dc_motor

    from robofmu.fmu.build import build_fmu

    return build_fmu(dc_motor().compile(), os.path.join(tmp, "dc_motor.fmu")).path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmu", help="a robofmu FMI 2.0 FMU (default: build examples/dc_motor.py)")
    ap.add_argument("--steps", type=int, default=20000, help="doSteps per instance and round")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--h", type=float, default=1e-4, help="communication step size")
    args = ap.parse_args(argv)

    from fmpy import extract

    from robofmu.fmu.verify import LogCapture, load_slave

    tmp = tempfile.mkdtemp(prefix="bench_logging_")
    path = args.fmu or build_default(tmp)
    unzip = extract(path, unzipdir=os.path.join(tmp, "unzipped"))
    modes = ("off", "on", "calls")
    inst = {}
    for m in modes:
        md, s = load_slave(unzip, m)
        cap = LogCapture()
        s.instantiate(callbacks=cap.callbacks, loggingOn=(m != "off"))
        if m == "calls":
            s.setDebugLogging(True, ["logCalls"])
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        cap.clear()
        f = s.dll.fmi2DoStep
        f.argtypes, f.restype = [c_void_p, c_double, c_double, c_int], c_int
        inst[m] = {"s": s, "cap": cap, "f": f, "k": 0, "us": []}
        if m == "calls":
            cap.messages.clear()

    def run(m):
        d = inst[m]
        f, c, h, k0 = d["f"], d["s"].component, args.h, d["k"]
        t0 = time.perf_counter()
        for k in range(k0, k0 + args.steps):
            if f(c, k * h, h, 1) != 0:
                raise RuntimeError(f"fmi2DoStep failed in instance {m} at step {k}")
        dt = time.perf_counter() - t0
        d["k"] = k0 + args.steps
        n = len(d["cap"].messages)
        d["cap"].messages.clear()
        return dt, n

    for m in modes:  # warm-up
        run(m)
    ratios = {m: [] for m in modes}
    msgs = {m: 0 for m in modes}
    for r in range(args.rounds):
        order = modes[r % 3:] + modes[:r % 3]
        times = {}
        for m in order:
            times[m], n = run(m)
            msgs[m] += n
            inst[m]["us"].append(times[m] / args.steps * 1e6)
        for m in modes:
            ratios[m].append(times[m] / times["off"])
    load = os.getloadavg()
    print(f"FMU {os.path.basename(path)}: {args.rounds} paired rounds x {args.steps} fmi2DoStep per instance, "
          f"h = {args.h:g}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} ({os.cpu_count()} cores)")
    print(f"{'instance':<8} {'us/doStep':>10} {'ratio to off: median':>21} {'min':>7} {'max':>7} {'messages':>9}")
    for m in modes:
        print(f"{m:<8} {statistics.median(inst[m]['us']):>10.3f} {statistics.median(ratios[m]):>21.3f} "
              f"{min(ratios[m]):>7.3f} {max(ratios[m]):>7.3f} {msgs[m]:>9d}")
    for m in modes:
        inst[m]["s"].terminate()
        inst[m]["s"].freeInstance()
    return 0


if __name__ == "__main__":
    sys.exit(main())
