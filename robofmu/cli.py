"""robofmu.cli: the one `robofmu` command, above the co-simulation layer and the robot application;
each subcommand is a thin call into the stages.

Exit codes (every command): 0 success; 1 the run stopped early (partial results written and marked
incomplete) or a verification failed; 2 bad input (a file, key or value; nothing long was started);
3 internal error (a bug: the message says where the details are); 128 + the signal's number when a
signal stopped it: 130 SIGINT (Ctrl-C), 143 SIGTERM, 129 SIGHUP (what was finished is kept and marked;
cosim/lifecycle.py).  A reader of the output that goes away (`robofmu run ... | head -1`) is not an
error: the command finishes its work and exits with its own code.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

EXIT_OK, EXIT_INCOMPLETE, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_SIGHUP, EXIT_SIGTERM = 129, 143
CONTROLLERS = ("proposed", "comparison", "model-based")


class _Out:
    """--quiet: errors only; default: results and short progress; --verbose: details."""

    level = 1

    @classmethod
    def info(cls, *a, **kw):
        if cls.level >= 1:
            print(*a, **kw)

    @classmethod
    def detail(cls, *a, **kw):
        if cls.level >= 2:
            print(*a, **kw)

    @classmethod
    def log(cls, s):
        if cls.level >= 1:
            print(s, file=sys.stderr)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("robofmu")
    except Exception:  # pragma: no cover
        return "unknown"


def _parse_sets(items) -> dict:
    """--set instance.name=value (value: a number, true/false, or a list [1, 2]) -> {inst: {name: value}}."""
    import json

    from .cosim.graph import ScenarioError

    out: dict = {}
    for it in items or []:
        key, sep, val = it.partition("=")
        if not sep or "." not in key:
            raise ScenarioError("--set", it, it, "must be INSTANCE.NAME=VALUE, e.g. proposed.K2=[20,20]")
        inst, name = key.split(".", 1)
        try:
            v = json.loads(val)
        except ValueError:
            raise ScenarioError("--set", key, val, "the value must be a number, true/false or a list like [1, 2]") from None
        out.setdefault(inst, {})[name] = v
    return out


# ---------------------------------------------------------------------------------------------
# commands


def _cmd_reference(args) -> int:
    """The reference stops at a signal like a run does: SIGINT, SIGTERM or SIGHUP during CVODES ends the running
    10 s piece, writes what was computed marked interrupted (summary "signal") and exits 128 + the signal
    (after Ctrl-C the figures of the partial results are still drawn); before or after the integration
    SIGTERM and SIGHUP stop it as Ctrl-C does."""
    from .cosim.lifecycle import stops_like_ctrl_c

    with stops_like_ctrl_c():
        return _reference(args)


def _reference(args) -> int:
    import signal

    from .cosim.lifecycle import exit_code, signal_name
    from .robots.config import load_config
    from .robots.reference import (closed_loop_signals, metric_windows, paper_loop, simulate_cvodes, simulate_rk4,
                                    summary_metrics, write_results)
    from .robots.report import paper_figures
    from .cosim.results import check_out_dir

    if args.rk4 is not None and not (args.rk4 > 0 and args.rk4 < float("inf")):
        from .codegen.errors import ModelError

        raise ModelError("--rk4", args.rk4, "the RK4 step must be a finite number of seconds > 0")
    cfg = load_config(args.config)
    check_out_dir(args.out)
    kinds = args.controller or ["proposed", "comparison"]
    runs, summaries, stopped = {}, {}, None
    for kind in kinds:
        cl = paper_loop(cfg, kind)
        t0 = time.perf_counter()
        if args.rk4 is None:
            traj = simulate_cvodes(cl, args.t_end, args.dt_out, rtol=args.rtol, atol=args.atol)
        else:
            traj = simulate_rk4(cl, args.rk4, args.t_end, args.dt_out)
        wall = time.perf_counter() - t0
        sig = closed_loop_signals(cl, traj)
        summ = summary_metrics(sig, windows=metric_windows(0.0, args.t_end))
        summ.update({"controller": kind, "method": traj.method, "wall_seconds": wall, "stats": traj.stats,
                     "complete": traj.complete, "message": traj.message})
        if traj.signal is not None:
            summ["signal"] = signal_name(traj.signal)
        out = args.out if len(kinds) == 1 else os.path.join(args.out, kind)
        write_results(out, sig, summ)
        runs[kind], summaries[kind] = sig, summ
        _Out.info(f"{kind:12s} {traj.method:32s} {wall:7.1f} s  max|z1| {_win(summ['windows']['steady_state'])} = "
                  f"{_fmt(summ['max_abs_z1_ss'])}  peak|tau| {_win(summ['windows']['peak'])} = {_fmt(summ['peak_abs_tau'])}")
        if not traj.complete:
            print(f"robofmu reference: {kind}: {traj.message} (partial results written, marked incomplete)",
                  file=sys.stderr)
        if traj.message.startswith("interrupted"):
            stopped = traj.signal
            break
    if stopped is not None and stopped != signal.SIGINT:
        return exit_code(stopped)  # SIGTERM, SIGHUP: the partial results are written; no figures, end now
    if not args.no_plots and runs:
        paths = paper_figures(runs, args.out)
        _Out.info(f"figures: {len(paths)} PNG in {args.out}")
    if stopped is not None:
        return EXIT_INTERRUPTED
    return EXIT_OK if all(s["complete"] for s in summaries.values()) else EXIT_INCOMPLETE


def _fmt(v):
    if v is None:
        return "n/a"
    return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"


def _win(w):
    return f"[{w[0]:g}, {w[1]:g}] s"


def _cmd_build(args) -> int:
    from .robots.project import build_all, format_build
    from .cosim.results import check_out_dir

    check_out_dir(args.out)
    t0 = time.perf_counter()
    kw = {"fmi_version": args.fmi} if args.fmi != 2 else {}
    robot = ({"urdf": args.urdf, "joints": args.joints.split(",") if args.joints else None, "tip": args.tip,
              "base": args.base, "strict_inertia": True if args.strict_inertia else None}
             if (args.urdf or args.joints or args.tip or args.base or args.strict_inertia) else None)
    from .cosim.lifecycle import stops_like_ctrl_c

    with stops_like_ctrl_c():  # SIGTERM, SIGHUP: stop as at Ctrl-C (whole FMUs only), exit 143, 129
        results = build_all(args.out, config_path=args.config, step_size=args.step, robot=robot,
                            log=lambda m: _Out.info(f"robofmu build: {m}"), platforms=args.platforms, **kw)
    _Out.info(format_build(results, time.perf_counter() - t0))
    import json

    with open(os.path.join(args.out, "build.json"), encoding="utf-8") as fh:
        data = json.load(fh)
    st = data.get("stability") or {}
    for kind, rep in (st.get("kinds") or {}).items():
        pts = ", ".join(f"{p} {v * 1e3:.4g} ms" for p, v in (rep.get("points") or {}).items() if v is not None)
        _Out.info(f"stability: the {kind} loop's Jacobi limit {rep['limits_s']['jacobi'] * 1e3:.4g} ms ({pts})")
    if st.get("suggested_step_s"):
        _Out.info(f"suggested step {st['suggested_step_s']:g} s (0.6 x the smaller Jacobi limit, rounded down); "
                  f"DefaultExperiment stepSize {data['step_size']:g} s")
    _Out.info(f"wrote {', '.join(os.path.basename(r.path) for r in results.values())} and build.json in "
              f"{os.path.abspath(args.out)}")
    return EXIT_OK


def _cmd_verify(args) -> int:
    from .fmu.verify import format_report
    from .robots.project import verify_folder

    reports = verify_folder(args.dir)
    _Out.info(format_report(reports))
    ok = all(r.ok for r in reports)
    _Out.info(f"{sum(r.ok for r in reports)}/{len(reports)} FMUs pass" + ("" if ok else " -- VERIFICATION FAILED"))
    return EXIT_OK if ok else EXIT_INCOMPLETE


def _cmd_export(args) -> int:
    from .cosim.export import export_model

    report = export_model(args.model, args.out, fmi=args.fmi, log=_Out.log, step=args.step, platforms=args.platforms)
    _Out.info(report)
    return EXIT_OK if "FAIL" not in report else EXIT_INCOMPLETE


def _cmd_run(args) -> int:
    from .cosim import lifecycle
    from .cosim.graph import ScenarioError
    from .cosim.results import mark_interrupted
    from .cosim.run import run

    try:
        sc = _load_with_sets(args)
    except lifecycle.Stopped as e:  # summary.json says so, as for every later phase (cosim/run.py run)
        mark_interrupted(args.out, args.scenario, "loading", lifecycle.signal_name(e.signum), claimed=False)
        raise
    overrides = {k: v for k, v in (("stop_time", args.stop_time), ("step", args.step)) if v is not None}
    formats = ("parquet", "csv") if args.csv else ("parquet",)
    try:
        result = run(sc, args.out, progress=_Out.level >= 1 and not args.no_progress, overrides=overrides,
                     quiet=_Out.level < 1, formats=formats, plots=not args.no_plots, strict=args.strict)
    except ScenarioError as e:
        raise _set_error(e, _parse_sets(args.set)) from None
    if result.summary.get("figures"):
        _Out.info(f"figures: {len(result.summary['figures'])} PNG in {args.out}")
    _Out.info(f"results: {os.path.join(args.out, 'results.parquet')}" + (" and results.csv" if args.csv else ""))
    sig = result.summary.get("signal")
    if sig:
        phase = result.summary.get("phase")
        print(f"robofmu run: interrupted by {sig} while {lifecycle.PHASES.get(phase, phase)}; what was finished is "
              f"in {args.out}, marked so", file=sys.stderr)
        return lifecycle.exit_code(lifecycle.signal_number(sig))
    return EXIT_OK if result.complete else EXIT_INCOMPLETE


def _set_error(e, sets: dict):
    """A scenario error about a start value that --set gave, worded as the --set item's."""
    from .cosim.graph import ScenarioError

    for inst, vals in sets.items():
        for name in vals:
            if e.key == f"instances.{inst}.start.{name}":
                return ScenarioError("--set", f"{inst}.{name}", e.value, e.reason)
    return e


def _load_with_sets(args):
    """The scenario of args.scenario (TOML or SSP, with --step/--stop-time for an SSP that gives none) with the
    --set start values applied."""
    from .cosim.graph import ScenarioError
    from .cosim.run import parse_scenario

    if args.scenario.lower().endswith(".ssp"):
        from .cosim.ssp import import_ssp

        sc = import_ssp(args.scenario, step=args.step, stop_time=args.stop_time)
    else:
        sc = parse_scenario(args.scenario)
    for inst, vals in _parse_sets(args.set).items():
        if inst not in sc.instances:
            raise ScenarioError("--set", f"{inst}.*", vals, f"no instance {inst!r} (instances: {list(sc.instances)})")
        sc.instances[inst].start.update(vals)
    return sc


def _cmd_analyze(args) -> int:
    import json

    from .cosim.analysis import analyze_cached, format_report
    from .cosim.graph import ScenarioError
    from .cosim.run import prepare

    sc = _load_with_sets(args)
    at = []
    for item in (args.at or "").split(",") if args.at else []:
        try:
            at.append(float(item))
        except ValueError:
            raise ScenarioError("--at", "--at", args.at, f"{item!r} is not a number; give times in s, e.g. --at 1,5") from None
    overrides = {k: v for k, v in (("stop_time", args.stop_time), ("step", args.step)) if v is not None}
    sc, fmus, _ = prepare(sc, None, (lambda m: print(m, file=sys.stderr)) if _Out.level >= 2 else None, overrides)
    for T in at:
        if not (sc.start_time < T <= sc.stop_time):
            raise ScenarioError("--at", "--at", T, f"must lie in (start_time, stop_time] = ({sc.start_time:g}, "
                                f"{sc.stop_time:g}] s")
    rep = analyze_cached(sc, fmus, at=at)
    if args.json:
        print(json.dumps(rep, indent=1, default=float))
    else:
        _Out.info(format_report(rep))
    return EXIT_OK


def _cmd_export_ssp(args) -> int:
    from .cosim.run import export_ssp

    path = export_ssp(args.scenario, args.out, quiet=_Out.level < 1, step=args.step)
    _Out.info(f"wrote {path}")
    return EXIT_OK


def _cmd_sweep(args) -> int:
    from .cosim.lifecycle import stops_like_ctrl_c
    from .cosim.sweep import run_sweep

    with stops_like_ctrl_c():  # SIGTERM, SIGHUP: the finished runs kept as after Ctrl-C, exit 143, 129
        rows = run_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                         progress=_Out.level >= 1)
    counts = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    _Out.info(f"sweep: {len(rows)} runs in {os.path.join(args.out, 'sweep.csv')}: "
              + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    return EXIT_OK if all(r["status"] in ("ok", "diverged") for r in rows) else EXIT_INCOMPLETE


def _cmd_mcu(args) -> int:
    from .robots.mcu import cli_mcu

    return cli_mcu(args.controller, args.real, args.target, args.out, config=args.config, dt=args.dt,
                   discretization=args.discretization, f_cpu=args.f_cpu, measure=False if args.no_measure else None)


# ---------------------------------------------------------------------------------------------
# parser


EPILOG = ("exit codes: 0 ok, 1 run incomplete (partial results written and marked) or verification failed, "
          "2 bad input, 3 internal error, 128 + the signal that stopped it (130 SIGINT/Ctrl-C, 143 SIGTERM, "
          "129 SIGHUP).  Documentation: docs/ (README lists every page).")


def _common() -> argparse.ArgumentParser:
    """-q/-v accepted after the subcommand too (robofmu run X -q); SUPPRESS keeps the global ones."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="print errors only")
    g.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="print more detail")
    return p


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    ap = argparse.ArgumentParser(prog="robofmu", formatter_class=fmt, epilog=EPILOG,
                                 description="Models declared once as CasADi expressions -> verified C -> FMI 2.0/3.0 "
                                             "FMUs -> co-simulation of FMU graphs, results and reports")
    ap.add_argument("--version", action="version", version=f"robofmu {_version()}")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="print errors only")
    g.add_argument("-v", "--verbose", action="store_true", help="print more detail")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    r = sub.add_parser("reference", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                       help="monolithic closed-loop reference (CVODES or RK4) of the paper's loop, with its figures",
                       description="The paper's loop (trajectory -> controller <-> plant <- disturbance) as one ODE, "
                                   "integrated by CVODES (or fixed-step RK4): results.csv, summary.json, Figures 3-10. "
                                   "Example: robofmu reference --controller proposed --out out/ref")
    r.add_argument("--controller", action="append", choices=CONTROLLERS,
                   help="repeat for several (default: proposed and comparison); one: files in OUT, several: OUT/<controller>/")
    r.add_argument("--config", help="build configuration TOML (robots/config.py keys; default: the paper preset)")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--t-end", type=float, default=40.0, help="horizon [s]")
    r.add_argument("--dt-out", type=float, default=1e-3, help="output interval [s]")
    r.add_argument("--rtol", type=float, default=1e-10, help="CVODES relative tolerance")
    r.add_argument("--atol", type=float, default=1e-12, help="CVODES absolute tolerance")
    r.add_argument("--rk4", type=float, metavar="H", help="fixed-step RK4 with step H [s] instead of CVODES")
    r.add_argument("--no-plots", action="store_true", help="skip the figures")
    r.set_defaults(func=_cmd_reference)

    b = sub.add_parser("build", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                       help="build the paper's FMUs (plant, controllers, trajectory, disturbance)",
                       description="Build plant.fmu, controller_proposed.fmu, controller_comparison.fmu, trajectory.fmu "
                                   "and disturbance.fmu from a build configuration (or a URDF arm), plus build.json. "
                                   "Examples: robofmu build --out out/fmus; "
                                   "robofmu build --urdf ur5_like --out out/ur5")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--config", help="build configuration TOML (default: the paper preset)")
    b.add_argument("--step", type=float, default=None, help="DefaultExperiment step size [s] (default: computed "
                                                            "from the loop's stability limit)")
    b.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version")
    b.add_argument("--urdf", help="a URDF file or a shipped example (ur5_like, panda_like, planar_2link, planar_3link)")
    b.add_argument("--joints", help="comma-separated joint names, in this order; the other joints are locked at 0")
    b.add_argument("--tip", help="end-effector link (default: the last link of the chain)")
    b.add_argument("--base", metavar="LINK", help="the link the arm is fixed at (a sub-chain of a floating-base robot, "
                   "e.g. a humanoid's torso; default: the URDF's root)")
    b.add_argument("--strict-inertia", action="store_true", help="refuse a non-physical or degenerate inertia on the "
                   "chain instead of warning and using it as given")
    b.add_argument("--platforms", metavar="LIST", help="binaries for these platforms too, comma-separated FMI 3.0 names "
                   "(x86_64-linux, x86_64-windows, aarch64-linux, x86_64-darwin, aarch64-darwin) or 'all' (every "
                   "platform whose cross compiler is installed); default: the host")
    b.set_defaults(func=_cmd_build)

    v = sub.add_parser("verify", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                       help="compare every FMU in DIR with the symbolic model; exit 1 on any mismatch",
                       description="Verify every .fmu in DIR (written by robofmu build or robofmu export) against the "
                                   "CasADi Functions it was generated from, including its own default values; an FMU "
                                   "that neither build.json nor export.json lists fails. "
                                   "Examples: robofmu verify out/fmus; robofmu verify out/dc")
    v.add_argument("dir", help="folder with the FMUs and the build.json or export.json that robofmu wrote beside them")
    v.set_defaults(func=_cmd_verify)

    e = sub.add_parser("export", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                       help="build the FMU of a model file (MODEL.py[:NAME]) and verify it",
                       description="Export a Modelica-style model declaration (robofmu.codegen.model.Model) as an FMU: "
                                   "DIR/NAME.fmu, verified against the declaration. "
                                   "Example: robofmu export examples/dc_motor.py --out out/dc")
    e.add_argument("model", help="MODEL.py[:NAME]: a Model, or a function returning one, in a Python file")
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version")
    e.add_argument("--step", type=float, default=None, help="DefaultExperiment step size [s] (default: 1e-3)")
    e.add_argument("--platforms", metavar="LIST", help="binaries for these platforms, comma-separated FMI 3.0 names "
                   "or 'all' (as for build); default: the host")
    e.set_defaults(func=_cmd_export)

    ru = sub.add_parser("run", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                        help="co-simulate a scenario (TOML or SSP): results, summary and figures",
                        description="Co-simulate an FMU graph: scenarios/*.toml or an SSP 1.0 archive. Writes "
                                    "results.parquet (and results.csv with --csv), summary.json and figures. "
                                    "Examples: robofmu run scenarios/paper.toml --out out/paper; "
                                    "robofmu run scenarios/paper.toml --out out/p --stop-time 5 --set proposed.K2=[20,20]")
    ru.add_argument("scenario", help="scenario file (.toml) or SSP archive (.ssp)")
    ru.add_argument("--out", required=True, help="output folder")
    ru.add_argument("--set", action="append", metavar="INSTANCE.NAME=VALUE",
                    help="start value of a parameter or input (repeatable), e.g. proposed.K2=[20,20]")
    ru.add_argument("--stop-time", type=float, help="override the scenario's stop_time [s]")
    ru.add_argument("--step", type=float, help="override the scenario's communication step [s]")
    ru.add_argument("--csv", action="store_true", help="also write results.csv")
    ru.add_argument("--no-plots", action="store_true", help="skip the figures")
    ru.add_argument("--no-progress", action="store_true", help="no progress bar")
    ru.add_argument("--strict", action="store_true", help="a step above the stability limit of the scenario's ordering "
                                                          "is an error (exit 2) instead of a warning")
    ru.set_defaults(func=_cmd_run)

    an = sub.add_parser("analyze", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                        help="the largest stable communication step of a scenario graph, per ordering",
                        description="Linearize every FMU's communication-step map (FMU state or impulse responses), "
                                    "compose the master's iteration matrix for each ordering and report its spectral "
                                    "radius at the scenario's step, the largest stable step and the slowest-decaying "
                                    "modes. Examples: robofmu analyze scenarios/paper.toml; "
                                    "robofmu analyze examples/dc_motor_pid.toml --json --at 1,3")
    an.add_argument("scenario", help="scenario file (.toml) or SSP archive (.ssp)")
    an.add_argument("--json", action="store_true", help="print the analysis as JSON (orderings.<ordering>.limit_s, ...)")
    an.add_argument("--at", metavar="T1,T2,...", help="also linearize at the states a run reaches at these times [s]")
    an.add_argument("--set", action="append", metavar="INSTANCE.NAME=VALUE", help="start value (repeatable)")
    an.add_argument("--stop-time", type=float, help="override the scenario's stop_time [s]")
    an.add_argument("--step", type=float, help="override the scenario's communication step [s]")
    an.set_defaults(func=_cmd_analyze)

    x = sub.add_parser("export-ssp", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                       help="write a scenario as an SSP 1.0 archive for other FMI tools",
                       description="The scenario's FMUs, connections, start values and experiment as an SSP 1.0 archive "
                                   "(SystemStructure.ssd validated against the schema). "
                                   "Example: robofmu export-ssp scenarios/paper.toml --out out/paper.ssp")
    x.add_argument("scenario", help="scenario file (.toml)")
    x.add_argument("--out", required=True, help="FILE.ssp")
    x.add_argument("--step", choices=("scenario", "fmu", "none"), default="scenario",
                   help="the communication step written into the SSP: the scenario's, the FMUs' DefaultExperiment "
                        "step, or none (each tool's own default)")
    x.set_defaults(func=_cmd_export_ssp)

    sw = sub.add_parser("sweep", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                        help="many co-simulations of a scenario in parallel on Dask (local, or --scheduler)",
                        description="Grid, list and Monte Carlo sweeps of a scenario (scenarios/sweeps/*.toml): "
                                    "DIR/sweep.csv and plots; a rerun resumes. "
                                    "Example: robofmu sweep scenarios/sweeps/gains_grid.toml --out out/gains")
    sw.add_argument("sweep", help="sweep file (TOML)")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    sw.add_argument("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler")
    sw.set_defaults(func=_cmd_sweep)

    mc = sub.add_parser("mcu", formatter_class=fmt, epilog=EPILOG, parents=[_common()],
                        help="standalone microcontroller C library of a controller, cross-compiled and checked",
                        description="Static-memory C library of the proposed or comparison controller for Cortex-M "
                                    "(float or double), checked with arm-none-eabi-gcc. "
                                    "Example: robofmu mcu --controller proposed --out out/mcu")
    mc.add_argument("--controller", required=True, choices=("proposed", "comparison"))
    mc.add_argument("--real", default="float", choices=("float", "double"), help="floating-point type")
    mc.add_argument("--target", default="cortex-m4f", choices=("cortex-m4f", "cortex-m3", "cortex-m7"))
    mc.add_argument("--out", required=True, help="output folder")
    mc.add_argument("--config", help="build configuration TOML (default: the paper preset)")
    mc.add_argument("--dt", type=float, default=1e-3, help="sample period [s]")
    mc.add_argument("--discretization", choices=("exponential-euler", "rk4"),
                    help="controller state update (default: the config's, else exponential-euler)")
    mc.add_argument("--f-cpu", type=float, default=None,
                    help="core clock [Hz] for the real-time budget (default: the target's: 168 MHz cortex-m4f and "
                         "cortex-m3, 216 MHz cortex-m7)")
    mc.add_argument("--no-measure", action="store_true", help="skip measuring instructions per step in QEMU")
    mc.set_defaults(func=_cmd_mcu)
    return ap


def main(argv=None) -> int:
    """argv None: the process's own command line (the `robofmu` script, python -m robofmu.cli); a
    `run` then ends the process itself once everything is written (_end_process).  A `run` handles
    SIGINT, SIGTERM and SIGHUP from the start to its exit (cosim/lifecycle.py)."""
    ap = _parser()
    args = ap.parse_args(argv)
    if argv is None:
        _tolerant_streams()
    if args.cmd != "run":
        return _main(args)
    from .cosim.lifecycle import guard

    with guard(exits=argv is None) as g:
        code = _main(args)
        g.commit(code)  # from here a signal ends the process with this code, which summary.json states
        if argv is None:
            _end_process(code)
    return code


class _Tolerant:
    """sys.stdout / sys.stderr of the command: a reader that went away (`| head -1`, a closed terminal) is not
    an error of the command.  What it would still print is dropped (the descriptor then writes to
    /dev/null), and the command finishes its work and exits with its own code."""

    def __init__(self, stream):
        self._stream, self._gone = stream, False

    def write(self, s):
        if not self._gone:
            try:
                return self._stream.write(s)
            except BrokenPipeError:
                self._drop()
        return len(s)

    def flush(self):
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._drop()
            try:
                self._stream.flush()
            except OSError:
                pass

    def _drop(self):
        self._gone = True
        try:
            fd = os.open(os.devnull, os.O_WRONLY)
            os.dup2(fd, self._stream.fileno())
            os.close(fd)
        except (OSError, ValueError):
            pass

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _tolerant_streams() -> None:
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if stream is not None and not isinstance(stream, _Tolerant):
            setattr(sys, name, _Tolerant(stream))


def _end_process(code: int) -> None:
    """Exit without the interpreter's teardown: freeing the modules, arrays and matplotlib objects of a
    paper run took about 0.2 s after everything was written.  Nothing is lost by skipping it: every output
    file has been closed and renamed (results.atomic_write, plots.save_figure), the simulation and drawing
    processes have been reaped (isolate.py, plots.Drawing), and the atexit handlers (logging, weakref
    finalizers such as the extracted FMU folders of a Master, multiprocessing, matplotlib, PIL, pyarrow)
    still run, here, in the order Python would run them.  Python joins non-daemon threads before its atexit
    handlers; a run leaves none, and if one is alive the normal exit is taken instead.  What is skipped
    (objects' __del__ at shutdown) does no work for `run`: FMUs are instantiated in the child process
    only.  A failed flush of stdout exits 120, as Python does."""
    import atexit
    import threading

    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)  # CPython's; elsewhere: the normal exit
    if run_exitfuncs is None or threading.active_count() > 1:
        return
    run_exitfuncs()
    try:
        sys.stdout.flush()
    except Exception:
        code = 120
    try:
        sys.stderr.flush()
    except Exception:
        pass
    os._exit(code)


def _main(args) -> int:
    from .codegen.errors import RobofmuError

    _Out.level = 0 if args.quiet else (2 if args.verbose else 1)
    try:
        return args.func(args)
    except KeyboardInterrupt as e:
        from .cosim import lifecycle

        g = lifecycle.current()
        signum = getattr(e, "signum", None) or (g.signum if g is not None else None)
        if signum is None:
            print(f"robofmu {args.cmd}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        phase = g.phase_at_signal if g is not None and g.signum == signum else None
        print(f"robofmu {args.cmd}: interrupted by {lifecycle.signal_name(signum)}"
              + (f" while {lifecycle.PHASES.get(phase, phase)}" if phase else ""), file=sys.stderr)
        return lifecycle.exit_code(signum)
    except BrokenPipeError:  # an output pipe closed outside the tolerant streams: not a bug of ours; the
        return 141  # status of a process that SIGPIPE ended (the command stopped where it printed)
    except RobofmuError as e:
        print(f"robofmu {args.cmd}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as e:  # a bug of ours: keep the details, say where they are
        import tempfile
        import traceback

        from .cosim import lifecycle

        g = lifecycle.current()
        if g is not None and g.signum is not None and not g.committed:
            # after a signal: its KeyboardInterrupt, wrapped on its way (e.g. a RuntimeError from an import's
            # __set_name__): an interruption, not a bug
            print(f"robofmu {args.cmd}: interrupted by {lifecycle.signal_name(g.signum)} while "
                  f"{lifecycle.PHASES.get(g.phase_at_signal, g.phase_at_signal)}", file=sys.stderr)
            return lifecycle.exit_code(g.signum)

        fd, path = tempfile.mkstemp(prefix="robofmu-crash-", suffix=".txt")
        with os.fdopen(fd, "w") as fh:
            traceback.print_exc(file=fh)
        print(f"robofmu {args.cmd}: internal error: {type(e).__name__}: {e}\n"
              f"(a bug in robofmu; the traceback is in {path} -- please report it)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
