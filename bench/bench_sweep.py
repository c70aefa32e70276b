"""Sweep throughput: runs per minute with 1 and 2 local Dask workers, and the per-run overhead
against the same co-simulation called directly (no Dask).  Prints numbers; asserts nothing.

    python bench/bench_sweep.py [--runs 8] [--stop-time 10] [--step 2e-4] [--ordering gauss-seidel-pc]
"""
import argparse
import os
import shutil
import sys
import tempfile
import time

from robofmu.cosim.scenario import run_scenario
from robofmu.cosim.sweep import run_sweep

HERE = os.path.dirname(os.path.abspath(__file__))
PAPER = os.path.join(os.path.dirname(HERE), "scenarios", "paper.toml")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--stop-time", type=float, default=10.0)
    ap.add_argument("--step", type=float, default=2e-4)
    ap.add_argument("--ordering", default="gauss-seidel-pc")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="bench-sweep-")
    cache = os.path.join(tmp, "fmus")
    try:
        gains = ", ".join(f"{20.0 + i:.1f}" for i in range(a.runs))
        sw = os.path.join(tmp, "sw.toml")
        with open(sw, "w") as fh:
            fh.write(f'[sweep]\nbase = "{PAPER}"\ncontrollers = ["proposed"]\nstop_time = {a.stop_time}\n'
                     f'step = {a.step}\nordering = "{a.ordering}"\n[grid]\n"controller.K2" = [{gains}]\n')
        # one direct run (FMUs built here, so the sweeps below find them in the cache)
        one = os.path.join(tmp, "one.toml")
        with open(one, "w") as fh:
            fh.write(f'[scenario]\nstop_time = {a.stop_time}\nstep = {a.step}\nordering = "{a.ordering}"\n'
                     '[controllers.proposed]\n')
        run_scenario(one, os.path.join(tmp, "warm"), fmu_cache_dir=cache, progress=False, quiet=True)
        t0 = time.perf_counter()
        run_scenario(one, os.path.join(tmp, "direct"), fmu_cache_dir=cache, progress=False, quiet=True)
        direct = time.perf_counter() - t0
        print(f"direct run ({a.stop_time:g} s, h={a.step:g}, {a.ordering}): {direct:.2f} s")
        res = {}
        for w in (1, 2):
            out = os.path.join(tmp, f"w{w}")
            t0 = time.perf_counter()
            rows = run_sweep(sw, out, workers=w, progress=False, cache_dir=cache, plots=False)
            dt = time.perf_counter() - t0
            assert all(r["status"] == "ok" for r in rows), rows
            res[w] = dt
            per = dt * w / len(rows)
            print(f"{w} worker(s): {len(rows)} runs in {dt:.1f} s = {60 * len(rows) / dt:.1f} runs/min; "
                  f"worker-seconds per run {per:.2f} s (direct {direct:.2f} s, overhead {per - direct:+.2f} s incl. cluster start)")
        print(f"speed-up 2 vs 1 workers: {res[1] / res[2]:.2f}x (machine has {os.cpu_count()} cores)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
