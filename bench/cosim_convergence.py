"""Convergence of the FMU co-simulation to the monolithic CVODES reference (paper scenario).

    /work/venv/bin/python bench/cosim_convergence.py [--t-end 40] [--out bench/out/cosim_convergence]

For each controller (proposed, comparison), ordering (gauss-seidel, jacobi) and communication step h
it runs plant FMU + controller FMU with the master (cosim/master.py) and compares, on the reference's
1 ms grid (steps > 1 ms: on their own grid), q and tau with CVODES (rtol 1e-10) on the same Blocks:
max error over [0, T] and over [1 s, T] (after the initial transient), the steady-state metric
max|z1| over [30, 40] s, and the observed order log2(e(h)/e(h/2)).  Writes results.json + a
Markdown table.  Also prints the fastest velocity-feedback rate of the loop along the reference,
lambda = max eig(M(q)^-1 diag(K2 + L0)) + K1 + Ks, which explains the largest stable step.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from robofmu.codegen.config import BuildConfig
from robofmu.codegen.reference import closed_loop, closed_loop_signals, simulate_cvodes
from robofmu.cosim.fmucache import fmu_for
from robofmu.cosim.master import InstanceSpec, Master

CONNS = [("plant.q", "ctrl.q"), ("plant.qd", "ctrl.qd"), ("ctrl.tau", "plant.tau")]
STEPS = [2e-3, 1.6e-3, 1.25e-3, 1e-3, 8e-4, 6.25e-4, 5e-4, 2e-4, 1e-4]


def reference(kind, t_end, cache):
    path = os.path.join(cache, f"ref_{kind}_{t_end:g}.npz")
    if os.path.isfile(path):
        return dict(np.load(path))
    cfg = BuildConfig()
    cl = closed_loop(cfg.plant_block(), cfg.controller_block(kind))
    t = time.perf_counter()
    sig = closed_loop_signals(cl, simulate_cvodes(cl, t_end, 1e-3))
    print(f"reference {kind}: CVODES {time.perf_counter() - t:.1f} s", flush=True)
    np.savez(path, **sig)
    return sig


def loop_rate(sig, kind):
    """Fastest rate of the loop's velocity feedback along the reference (1/s)."""
    cfg = BuildConfig()
    blk = cfg.plant_block()
    fns = blk.arm_functions
    pa = blk.p0()[:9]
    c = cfg.controller_cfg(kind)
    L0 = np.asarray(c.observer_gain) if kind == "proposed" else np.zeros(2)
    kq = np.asarray(c.K1) + (np.asarray(c.Ks) if kind == "proposed" else 0.0)
    lam = 0.0
    for q in sig["q"][::50]:
        M = np.asarray(fns.mass_matrix(q, pa))
        ev = np.linalg.eigvals(np.linalg.solve(M, np.diag(np.asarray(c.K2) + L0)) + np.diag(kq))
        lam = max(lam, float(np.max(ev.real)))
    return lam


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=40.0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out", "cosim_convergence"))
    ap.add_argument("--kinds", default="proposed,comparison")
    ap.add_argument("--orderings", default="gauss-seidel,jacobi")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    P = fmu_for({}, "plant")
    rows = []
    for kind in a.kinds.split(","):
        ref = reference(kind, a.t_end, a.out)
        lam = loop_rate(ref, kind)
        print(f"{kind}: fastest loop rate lambda = {lam:.0f} 1/s -> 2/lambda = {2 / lam:.2e} s, 1/lambda = {1 / lam:.2e} s", flush=True)
        C = fmu_for({}, kind)
        for ordering in a.orderings.split(","):
            for h in STEPS:
                m = Master([InstanceSpec("plant", P), InstanceSpec("ctrl", C)], CONNS, h, a.t_end, ordering=ordering,
                           record=["plant.q", "ctrl.tau", "ctrl.z1"], record_every=max(1, int(round(1e-3 / h))))
                r = m.run()
                row = {"kind": kind, "ordering": ordering, "h": h, "complete": r.complete, "wall_s": r.wall_seconds,
                       "message": r.message, "lambda": lam}
                if r.complete:
                    # compare only at times on the reference's 1 ms grid
                    on = np.abs(r.time / 1e-3 - np.rint(r.time / 1e-3)) < 1e-6
                    idx = np.rint(r.time[on] / 1e-3).astype(int)
                    dq = np.abs(r.get("plant", "q")[on] - ref["q"][idx])
                    dt = np.abs(r.get("ctrl", "tau")[on] - ref["tau"][idx])
                    late = r.time[on] >= 1.0 - 1e-12
                    row.update(err_q=float(dq.max()), err_tau=float(dt.max()), err_q_late=float(dq[late].max()),
                               err_tau_late=float(dt[late].max()))
                    if a.t_end >= 40 - 1e-9:
                        w = (r.time >= 30 - 1e-9)
                        wr = (ref["time"] >= 30 - 1e-9)
                        ss = np.abs(r.get("ctrl", "z1")[w]).max(axis=0)
                        ssr = np.abs(ref["z1"][wr]).max(axis=0)
                        row.update(ss_z1=ss.tolist(), ss_z1_ref=ssr.tolist(), ss_rel=(np.abs(ss - ssr) / ssr).tolist())
                rows.append(row)
                print(json.dumps(row), flush=True)
    # orders
    for r in rows:
        half = [s for s in rows if s["kind"] == r["kind"] and s["ordering"] == r["ordering"] and s.get("err_q")
                and math.isclose(s["h"], r["h"] / 2)]
        if r.get("err_q") and half:
            r["order_q"] = math.log2(r["err_q"] / half[0]["err_q"])
            r["order_tau_late"] = math.log2(r["err_tau_late"] / half[0]["err_tau_late"])
    with open(os.path.join(a.out, "results.json"), "w") as fh:
        json.dump(rows, fh, indent=1)
    lines = ["| controller | ordering | h [s] | max err q [rad] | max err tau [N.m] | err q, t>=1 s | err tau, t>=1 s | max abs z1 [30,40] (ref) | wall [s] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["complete"]:
            lines.append(f"| {r['kind']} | {r['ordering']} | {r['h']:g} | unstable: {r['message'].split(' (state')[0]} | | | | | {r['wall_s']:.1f} |")
            continue
        ss = ", ".join(f"{v:.3g}" for v in r.get("ss_z1", [])) + (" (" + ", ".join(f"{v:.3g}" for v in r["ss_z1_ref"]) + ")" if "ss_z1_ref" in r else "")
        lines.append(f"| {r['kind']} | {r['ordering']} | {r['h']:g} | {r['err_q']:.3e} | {r['err_tau']:.3e} | {r['err_q_late']:.3e} | {r['err_tau_late']:.3e} | {ss} | {r['wall_s']:.1f} |")
    with open(os.path.join(a.out, "table.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
