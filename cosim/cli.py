"""robofmu.cosim.cli: the one `robofmu` command; each subcommand is a thin call into the stages."""
from __future__ import annotations

import argparse
import os
import sys
import time

from ..codegen.errors import RobofmuError

CONTROLLERS = ("proposed", "comparison", "model-based")


def _cmd_reference(args) -> int:
    from ..robots.config import load_config
    from ..robots.reference import (closed_loop_signals, paper_loop, simulate_cvodes, simulate_rk4, summary_metrics,
                                    write_results)
    from ..robots.report import paper_figures

    cfg = load_config(args.config)
    kinds = args.controller or ["proposed", "comparison"]
    runs, summaries = {}, {}
    for kind in kinds:
        cl = paper_loop(cfg, kind)
        t0 = time.perf_counter()
        if args.rk4 is None:
            traj = simulate_cvodes(cl, args.t_end, args.dt_out, rtol=args.rtol, atol=args.atol)
        else:
            traj = simulate_rk4(cl, args.rk4, args.t_end, args.dt_out)
        wall = time.perf_counter() - t0
        sig = closed_loop_signals(cl, traj)
        summ = summary_metrics(sig)
        summ.update({"controller": kind, "method": traj.method, "wall_seconds": wall, "stats": traj.stats,
                     "complete": traj.complete, "message": traj.message})
        out = args.out if len(kinds) == 1 else os.path.join(args.out, kind)
        write_results(out, sig, summ)
        runs[kind], summaries[kind] = sig, summ
        print(f"{kind:12s} {traj.method:32s} {wall:7.1f} s  max|z1| [30,40] s = {_fmt(summ['max_abs_z1_30_40'])}"
              f"  peak|tau| [0,0.1] s = {_fmt(summ['peak_abs_tau_0_0.1'])}")
        if not traj.complete:
            print(f"{kind}: {traj.message}", file=sys.stderr)
    if not args.no_plots:
        paths = paper_figures(runs, args.out)
        print(f"figures: {len(paths)} PNG in {args.out}")
    return 0 if all(s["complete"] for s in summaries.values()) else 1


def _fmt(v):
    if v is None:
        return "n/a"
    return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"


def _cmd_build(args) -> int:
    from ..fmu.project import build_all

    results = build_all(args.out, config_path=args.config, step_size=args.step)
    for name, r in results.items():
        print(f"{name:24s} {r.path}  guid {r.guid}  C {r.c_bytes / 1024:.0f} kB  compile {r.compile_seconds:.1f} s")
    return 0


def _cmd_verify(args) -> int:
    from ..fmu.project import verify_all
    from ..fmu.verify import format_report

    reports = verify_all(args.dir)
    print(format_report(reports))
    return 0 if all(r.ok for r in reports) else 1


def _cmd_run(args) -> int:
    from .figures import paper_figures
    from .scenario import run_scenario, signals_for_figures

    result = run_scenario(args.scenario, args.out, progress=not args.quiet)
    if not args.no_plots and "paper" in result.scenario.plots:
        paths = paper_figures(signals_for_figures(result), args.out)
        print(f"figures: {len(paths)} PNG in {args.out}")
    return 0 if result.complete else 1


def _cmd_export_ssp(args) -> int:
    from .ssp import export_ssp

    path = export_ssp(args.scenario, args.out, quiet=False)
    print(f"wrote {path}")
    return 0


def _cmd_sweep(args) -> int:
    from .sweep import run_sweep

    rows = run_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet)
    counts = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    print(f"sweep: {len(rows)} runs in {os.path.join(args.out, 'sweep.csv')}: "
          + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    return 0


def _cmd_mcu(args) -> int:
    from ..codegen.mcu import cli_mcu

    return cli_mcu(args.controller, args.real, args.target, args.out, config=args.config, dt=args.dt,
                   discretization=args.discretization)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="robofmu", description="Robot models and controllers -> C -> FMI 2.0 CS FMUs -> co-simulation")
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("reference", help="monolithic closed-loop reference simulation (CVODES or RK4) with the paper's figures")
    r.add_argument("--controller", action="append", choices=CONTROLLERS,
                   help="repeat for several (default: proposed and comparison); one: files in OUT, several: OUT/<controller>/")
    r.add_argument("--config", help="build configuration TOML (default: the paper preset)")
    r.add_argument("--out", required=True)
    r.add_argument("--t-end", type=float, default=40.0)
    r.add_argument("--dt-out", type=float, default=1e-3)
    r.add_argument("--rtol", type=float, default=1e-10)
    r.add_argument("--atol", type=float, default=1e-12)
    r.add_argument("--rk4", type=float, metavar="H", help="fixed-step RK4 with step H instead of CVODES")
    r.add_argument("--no-plots", action="store_true")
    r.set_defaults(func=_cmd_reference)

    b = sub.add_parser("build", help="build plant.fmu, controller_proposed.fmu, controller_comparison.fmu")
    b.add_argument("--out", required=True)
    b.add_argument("--config", help="build configuration TOML (default: the paper preset)")
    b.add_argument("--step", type=float, default=1e-3, help="DefaultExperiment step size [s]")
    b.set_defaults(func=_cmd_build)

    v = sub.add_parser("verify", help="compare every FMU in DIR with the symbolic model; non-zero exit on any failure")
    v.add_argument("dir")
    v.set_defaults(func=_cmd_verify)

    ru = sub.add_parser("run", help="co-simulate a scenario file with fmpy, write results, summary and figures")
    ru.add_argument("scenario")
    ru.add_argument("--out", required=True)
    ru.add_argument("--no-plots", action="store_true")
    ru.add_argument("--quiet", action="store_true")
    ru.set_defaults(func=_cmd_run)

    e = sub.add_parser("export-ssp", help="write a scenario as an SSP 1.0 archive (SystemStructure.ssd + FMUs)")
    e.add_argument("scenario")
    e.add_argument("--out", required=True, help="FILE.ssp")
    e.set_defaults(func=_cmd_export_ssp)

    sw = sub.add_parser("sweep", help="many co-simulations of a scenario in parallel (Dask: local, or --scheduler)")
    sw.add_argument("sweep", help="sweep file (TOML)")
    sw.add_argument("--out", required=True)
    sw.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    sw.add_argument("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler")
    sw.add_argument("--quiet", action="store_true")
    sw.set_defaults(func=_cmd_sweep)

    mc = sub.add_parser("mcu", help="standalone microcontroller C library of a controller, cross-compiled and checked")
    mc.add_argument("--controller", required=True, choices=("proposed", "comparison"))
    mc.add_argument("--real", default="float", choices=("float", "double"))
    mc.add_argument("--target", default="cortex-m4f", choices=("cortex-m4f", "cortex-m3"))
    mc.add_argument("--out", required=True)
    mc.add_argument("--config", help="build configuration TOML (default: the paper preset)")
    mc.add_argument("--dt", type=float, default=1e-3, help="sample period [s]")
    mc.add_argument("--discretization", choices=("exponential-euler", "rk4"),
                    help="controller state update (default: the config's, else exponential-euler)")
    mc.set_defaults(func=_cmd_mcu)

    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except RobofmuError as e:
        print(f"robofmu {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
