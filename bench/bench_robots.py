"""Benchmark of URDF arms as FMUs: build time, generated C size and doStep time against the number of joints.

    .venv/bin/python bench/bench_robots.py [--rounds R] [--calls K] [--arms planar_2link,planar_3link,ur5_like,panda_like]

For the example arms with 2, 3, 6 and 7 joints (robots/urdfs/), with the default (derived) controller
settings of each arm (robots/config.py, docs/model.md "n joints"):
  * per FMU (plant, controller_proposed, controller_comparison): the time to build the Block, to
    generate the C (CasADi + glue) and to compile it (gcc -O2 -O3, one job), and the generated C size;
  * the build's step analysis (robots/stability.py: the Jacobi stability limit of both loops) and its time;
  * doStep time of each FMU through fmpy's FMI 2.0 interface at the suggested step, against
    pinocchio.aba on the same URDF called from Python: paired interleaved rounds, each round times K
    plant doSteps, then K aba calls, then K controller doSteps at a fixed state; the median of the
    per-round ratios with min and max, and the load average before and after (os.getloadavg(); the
    machine is shared).  A plant doStep is one RK4 step: 4 forward-dynamics evaluations.
Two more measurements (each alone, so that they can be run on a quieter machine):

    .venv/bin/python bench/bench_robots.py --plant-cost [--baseline PLANT.fmu] [--rounds R] [--steps N]
        The paper's plant at 1 kHz: doStep of plant.fmu as the FMU cache builds it (-O3, its default
        integrator rk43 to rtol 1e-6; also dopri5 for comparison) against a baseline plant.fmu (--baseline: e.g.
        one built from an older checkout; default: the same plant with fixed-step RK4, one substep).
        bench/c_master/dostep.c (no Python) makes N doSteps at h = 1 ms with the inputs at their start values, R
        paired rounds with the order rotating; the median ratio with min and max; callgrind's instructions per
        doStep (repeatable under load); the same through fmpy (Python calls).
    .venv/bin/python bench/bench_robots.py --cold-build [--rounds R] [--arms panda_like]
        A cold build (a fresh FMU and object cache) of each arm's five FMUs, as build_all builds them (2
        worker processes), against the paper's 2-link build in the same round, with [experiment] step = 1 ms
        given, so that no step analysis runs (robots/project.py build_set with analyse=False; build_all itself
        also analyses to report the limits in build.json), R paired rounds in rotating order; the median
        ratio with min and max of the wall and the CPU time, and each FMU's generate and compile seconds of
        the last round.
    .venv/bin/python bench/bench_robots.py --cold-build --with-analysis [--rounds R] [--arms panda_like]
        The same without [experiment] step: each build analyses both loops through its FMUs (robots/stability.py,
        cosim/analysis.py) and writes the suggested step into them, as a first `robofmu build` of an arm does;
        the FMU, object and analysis caches fresh in every round.
    .venv/bin/python bench/bench_robots.py --accuracy
        0.5 s of motion of each arm of tests/test_robots.py (free, and under a constant torque: gravity held
        plus ~2 rad/s^2 per joint, from the tests' random start state) and of the paper's table arm: plant.fmu
        at h = 1 ms with its default integrator and with fixed-step RK4 (one substep, what every plant did
        before), against pinocchio.aba integrated by RK4 at 0.05 ms (tests/test_urdf.py PinArm); the error in q
        at 0.5 s and the adaptive step's attempts per communication step (mean and max, from the Block's own
        loop, AdaptiveStep.trace, along the same run).
Nothing here is asserted: timings belong in reports, not tests.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

ARMS = ["planar_2link", "planar_3link", "ur5_like", "panda_like"]
STEMS = {"plant": "plant", "controller_proposed": "proposed", "controller_comparison": "comparison"}


def _fmu(path):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(path)
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="bench")
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    return f


def _pin(arm):
    import pinocchio as pin

    full = pin.buildModelFromUrdf(arm.path)
    model = pin.buildReducedModel(full, [full.getJointId(j) for j in arm.locked], pin.neutral(full)) if arm.locked else full
    model.gravity.linear = np.array(arm.gravity)
    data = model.createData()
    x = pin.neutral(model)
    return lambda v, t: pin.aba(model, data, x, v, t), model.nv


def bench_arm(name, rounds, calls, work):
    from robofmu.fmu.build import build_fmu
    from robofmu.robots.config import config_from_dict
    from robofmu.robots.stability import build_report

    build = {"robot": {"urdf": name}}
    cfg = config_from_dict(build, where=name)
    out = {"name": name, "n": cfg.arm.n, "fmus": {}}
    de = {"step_size": 1e-3, "start_time": 0.0, "stop_time": 40.0, "tolerance": 1e-6}
    paths = {}
    for stem, kind in STEMS.items():
        t = time.perf_counter()
        blk = cfg.make_block(kind, stem)
        t_block = time.perf_counter() - t
        path = os.path.join(work, f"{name}_{stem}.fmu")
        r = build_fmu(blk, path, model_identifier=stem, jobs=1, extra_cflags=["-O3"], **de)
        out["fmus"][stem] = {"block_s": t_block, "gen_s": r.generation_seconds, "cc_s": r.compile_seconds,
                             "c_bytes": r.c_bytes, "nx": blk.nx, "path": path}
        paths[kind] = path
    for kind in ("trajectory", "disturbance"):  # the loops' sources (built, not timed)
        paths[kind] = os.path.join(work, f"{name}_{kind}.fmu")
        build_fmu(cfg.make_block(kind, kind), paths[kind], model_identifier=kind, jobs=1, extra_cflags=["-O3"], **de)
    t = time.perf_counter()
    rep = build_report(build, paths, where=name)  # the loops analysed through these FMUs (cosim/analysis.py)
    out["stability_s"] = time.perf_counter() - t
    out["stability_per_loop_s"] = {k: r["seconds"] for k, r in rep["kinds"].items()}
    out["jacobi_limit_s"], out["step"] = rep["jacobi_limit_s"], rep["suggested_step_s"]
    aba, nv = _pin(cfg.arm)
    plant = _fmu(out["fmus"]["plant"]["path"])
    ctrl = _fmu(out["fmus"]["controller_proposed"]["path"])
    comp = _fmu(out["fmus"]["controller_comparison"]["path"])
    h = out["step"]
    v, tau = np.full(nv, 0.1), np.full(nv, 0.5)
    times = {"plant": [], "aba": [], "proposed": [], "comparison": []}
    for r in range(rounds):
        k0 = r * calls  # communication points t_k = k h, continuing across rounds
        for key, fn in (("plant", lambda k: plant.doStep(k * h, h)), ("aba", lambda k: aba(v, tau)),
                        ("proposed", lambda k: ctrl.doStep(k * h, h)), ("comparison", lambda k: comp.doStep(k * h, h))):
            t = time.perf_counter()
            for k in range(k0, k0 + calls):
                fn(k)
            times[key].append((time.perf_counter() - t) / calls)
    for f in (plant, ctrl, comp):
        f.terminate()
        f.freeInstance()
    out["us"] = {k: float(np.median(v_) * 1e6) for k, v_ in times.items()}
    ratio = np.array(times["plant"]) / np.array(times["aba"])
    out["plant_over_aba"] = (float(np.median(ratio)), float(ratio.min()), float(ratio.max()))
    return out


HERE = os.path.dirname(os.path.abspath(__file__))


def _harness(work):
    import subprocess

    exe = os.path.join(work, "dostep")
    subprocess.run(["gcc", "-O2", "-std=c99", "-o", exe, os.path.join(HERE, "c_master", "dostep.c"), "-ldl"], check=True)
    return exe


def _extracted(path, work, inputs=None):
    """The harness's view of an FMU; inputs: {variable name: value} set before initialization and held."""
    import pathlib

    from fmpy import extract, read_model_description

    d = str(extract(path, unzipdir=os.path.join(work, "x_" + os.path.basename(path)[:-4])))
    md = read_model_description(d)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return {"so": os.path.join(d, "binaries", "linux64", md.coSimulation.modelIdentifier + ".so"), "guid": md.guid,
            "res": pathlib.Path(d, "resources").as_uri(), "inputs": {vr[k]: v for k, v in (inputs or {}).items()}}


def _dostep_ns(exe, x, n, prefix=()):
    import json
    import subprocess

    ins = x.get("inputs", {})
    r = subprocess.run([*prefix, exe, x["so"], x["guid"], x["res"], "0.001", str(n), str(len(ins)),
                        *[str(v) for v in ins], *[repr(float(v)) for v in ins.values()]], capture_output=True,
                       text=True, check=True)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["status"] <= 1, res
    return res["ns_per_dostep"]


def _ir_per_dostep(exe, x, n, work):
    ir = []
    for k in (n, 2 * n):
        f = os.path.join(work, f"cg_{os.path.basename(os.path.dirname(os.path.dirname(os.path.dirname(x['so']))))}_{k}")
        _dostep_ns(exe, x, k, ("valgrind", "--tool=callgrind", f"--callgrind-out-file={f}"))
        with open(f) as fh:
            ir.append(next(int(line.split()[1]) for line in fh if line.startswith(("summary:", "totals:"))))
    return (ir[1] - ir[0]) / (1.1 * n)  # the harness warms up with n/10 + 1 doSteps


def plant_cost(rounds, steps, baseline, work):
    """The paper plant's doStep: the current default against a baseline (see the module docstring)."""
    import shutil

    from robofmu.fmu.build import build_fmu
    from robofmu.robots.arm import paper_arm
    from robofmu.robots.plant import plant_block

    arm = paper_arm()
    fmus = {}
    for label, integ in (("rk43 (default)", None), ("dopri5", "dopri5")):
        path = os.path.join(work, f"plant_{integ or 'default'}.fmu")
        build_fmu(plant_block(arm, integrator=integ), path, model_identifier="plant", jobs=1, extra_cflags=["-O3"],
                  step_size=1e-3)
        fmus[label] = path
    if baseline:
        base = os.path.join(work, "plant_baseline.fmu")
        shutil.copyfile(baseline, base)
        fmus["baseline"] = base
    else:
        path = os.path.join(work, "plant_rk4.fmu")
        build_fmu(plant_block(arm, integrator="rk4"), path, model_identifier="plant", jobs=1, extra_cflags=["-O3"],
                  step_size=1e-3)
        fmus["baseline"] = path
    # the torque held: gravity at the start pose q0 = (0.1, 0.2) (eq. 39), where the arm starts at rest: it
    # stays near that pose for the 2.2 s of a run (the upright equilibrium is unstable; in free fall the
    # double pendulum swings fast and every adaptive step takes more substeps, as it should)
    fns = plant_block(arm).arm_functions
    g0 = np.array(fns.gravity([0.1, 0.2], arm.parameter_vector())).ravel()
    inputs = {"tau[1]": g0[0], "tau[2]": g0[1]}
    exe = _harness(work)
    xs = {k: _extracted(p, work, inputs) for k, p in fmus.items()}
    labels = list(fmus)
    c_times = {k: [] for k in labels}
    py_times = {k: [] for k in labels}
    loads = []
    slaves = {k: _fmu(p) for k, p in fmus.items()}
    n_run = 2000
    for r in range(rounds):
        order = labels[r % len(labels):] + labels[:r % len(labels)]
        loads.append(os.getloadavg()[0])
        for k in order:
            c_times[k].append(float(np.mean([_dostep_ns(exe, xs[k], n_run) for _ in range(max(1, steps // n_run))])))
        for k in order:
            f = slaves[k]
            f.reset()
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            f.setReal(list(xs[k]["inputs"]), list(xs[k]["inputs"].values()))
            f.exitInitializationMode()
            t = time.perf_counter()
            for i in range(n_run):
                f.doStep(i * 1e-3, 1e-3)
            py_times[k].append((time.perf_counter() - t) / n_run * 1e9)
    ir = {k: _ir_per_dostep(exe, xs[k], 1000, work) for k in labels}
    print(f"paper plant doStep at h = 1 ms, tau held at G(q0): {rounds} paired rounds (C harness: {steps // n_run} runs "
          f"of {n_run} doSteps; fmpy: {n_run}), load average {min(loads):.1f} .. {max(loads):.1f}; "
          f"baseline = {baseline or 'the same plant with fixed-step RK4'}")
    print(f"{'plant.fmu':<16}{'C ns/doStep':>12}{'C / baseline (median, min..max)':>36}{'Ir/doStep':>11}{'Ir / baseline':>14}"
          f"{'fmpy ns':>9}{'fmpy / baseline':>30}")
    for k in labels:
        rc = np.array(c_times[k]) / np.array(c_times["baseline"])
        rp = np.array(py_times[k]) / np.array(py_times["baseline"])
        print(f"{k:<16}{np.median(c_times[k]):>12.0f}{np.median(rc):>16.3f} ({rc.min():.3f} .. {rc.max():.3f})"
              f"{ir[k]:>16.0f}{ir[k] / ir['baseline']:>14.3f}{np.median(py_times[k]):>9.0f}"
              f"{np.median(rp):>16.3f} ({rp.min():.3f} .. {rp.max():.3f})")


def _cpu_seconds() -> float:
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _build_without_analysis():
    """(out_dir, config path) -> {stem: BuildResult}: what build_all builds, with no step analysis.

    robots/project.py build_set with [experiment] step given skips the analysis (build_all asks for it to
    report the limits in build.json); an older robofmu without build_set runs build_all with its symbolic
    analysis replaced by the given step."""
    from robofmu.robots import project

    if hasattr(project, "build_set"):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from robofmu.codegen.pool import quiet_worker

        def build(out_dir, cfg):
            raw, _ = project.read_config(cfg)
            targets = {kind: os.path.join(out_dir, stem + ".fmu") for stem, kind in project.FMUS.items()}
            os.makedirs(out_dir, exist_ok=True)
            with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("fork"), initializer=quiet_worker) as ex:
                by_kind, report = project.build_set(raw, targets, executor=ex, analyse=False)
            assert report is None  # no analysis ran
            return {project.KINDS_OF[k]: r for k, r in by_kind.items()}
        return build
    import robofmu.robots.stability as stability

    def given_step(build, where="build", base_dir=None, kinds=None):  # the analysis left out: the step is given
        e = build["experiment"]
        return {"kinds": {}, "jacobi_limit_s": float("inf"), "suggested_step_s": e["step"], "warnings": [],
                "default_experiment": {"start_time": 0.0, "stop_time": 40.0, "tolerance": 1e-6, "step_size": e["step"]}}

    stability.build_report = given_step
    return lambda out_dir, cfg: project.build_all(out_dir, config_path=cfg, warn=lambda s: None)


def cold_build(rounds, arms, work, analysis=False):
    """Cold build of each arm's five FMUs against the paper's 2-link build, [experiment] step given, no analysis;
    analysis: as `robofmu build` makes them without [experiment] step (build_all: the FMUs with a provisional
    step, both loops analysed through them, the suggested step written in), the analysis cache fresh too."""
    from robofmu.robots import project

    build = (lambda out_dir, cfg: project.build_all(out_dir, config_path=cfg, warn=lambda s: None)) if analysis \
        else _build_without_analysis()
    cases = {"paper_2link (table)": None, **{a: a for a in arms}}
    times = {k: [] for k in cases}
    cpu = {k: [] for k in cases}
    last = {}
    loads = []
    for r in range(rounds):
        names = list(cases)
        order = names[r % len(names):] + names[:r % len(names)]
        loads.append(os.getloadavg()[0])
        for k in order:
            d = os.path.join(work, f"round{r}_{k.split()[0]}")
            cfg = os.path.join(d, "build.toml")
            os.makedirs(d)
            with open(cfg, "w") as fh:
                fh.write(("" if cases[k] is None else f'[robot]\nurdf = "{cases[k]}"\n')
                         + ("" if analysis else "[experiment]\nstep = 1e-3\n"))
            os.environ["ROBOFMU_CACHE"] = os.path.join(d, "cache", "fmus")  # cold: no FMU or object cache
            t, c = time.perf_counter(), _cpu_seconds()
            res = build(os.path.join(d, "out"), cfg)
            times[k].append(time.perf_counter() - t)
            cpu[k].append(_cpu_seconds() - c)
            last[k] = res
    base = "paper_2link (table)"
    how = "the step analysed, as robofmu build does" if analysis else "[experiment] step = 1 ms, no step analysis"
    print(f"cold build (5 FMUs, 2 workers, {how}): {rounds} paired rounds, "
          f"load average {min(loads):.1f} .. {max(loads):.1f}")
    print(f"{'arm':<22}{'wall s':>8}{'/ paper (median, min..max)':>30}{'CPU s':>8}{'/ paper':>22}"
          f"   per FMU (last round): generate + compile s")
    for k in cases:
        ratio = np.array(times[k]) / np.array(times[base])
        rc = np.array(cpu[k]) / np.array(cpu[base])
        per = ", ".join(f"{stem} {r.generation_seconds:.1f} + {r.compile_seconds:.1f}" for stem, r in last[k].items())
        print(f"{k:<22}{np.median(times[k]):>8.1f}{np.median(ratio):>14.2f} ({ratio.min():.2f} .. {ratio.max():.2f})"
              f"{np.median(cpu[k]):>12.1f}{np.median(rc):>10.2f} ({rc.min():.2f} .. {rc.max():.2f})   {per}")
    print("(wall: what a user waits, 2 workers on 2 shared cores; CPU: user + system seconds of this process and "
          "its children, gcc included, which the load of other users moves less)")


def accuracy(work):
    """Error after 0.5 s at h = 1 ms against Pinocchio, default integrator against fixed-step RK4."""
    sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))
    from test_robots import ARMS, _fine_pinocchio, _random_states, _rng  # the tests' arms and start states
    from test_urdf import PinArm

    from robofmu.fmu.build import build_fmu
    from robofmu.robots.config import config_from_dict
    from robofmu.robots.urdf import example_urdf, load_urdf

    cases = {k: v for k, v in ARMS.items() if v[0] is not None}
    cases["paper table"] = (str(example_urdf("planar_2link")), None)  # Pinocchio of the same arm's URDF
    print("0.5 s at h = 1 ms: max |q - q_pinocchio| [rad] at 0.5 s; attempts per step of the default integrator")
    print(f"{'arm':<14}{'n':>2}  {'motion':<16}{'moved rad':>10}{'RK4 1 substep':>15}{'default':>12}{'integrator':>11}"
          f"{'attempts mean, max':>20}")
    for name, (path, kw) in cases.items():
        build = {} if kw is None else {"robot": {"urdf": path, **kw}}
        cfg = config_from_dict(build)
        arm = load_urdf(path) if kw is None else cfg.arm
        ref = PinArm(arm, path)
        blocks = {"default": cfg.plant_block(), "rk4": config_from_dict({**build, "plant": {"integrator": "rk4"}}).plant_block()}
        fmus = {}
        for k, blk in blocks.items():
            fmus[k] = os.path.join(work, f"acc_{name.replace(' ', '_')}_{k}.fmu")
            build_fmu(blk, fmus[k], model_identifier="plant", jobs=2, step_size=1e-3)
        rng = _rng("motion", name)
        (q0, qd0), = _random_states(arm, 1, rng, speed=0.5)
        push = rng.uniform(-2.0, 2.0, arm.n)
        if kw is None:
            q0, qd0 = np.array([0.1, 0.2]), np.array([0.3, -0.5])
        for mode in ("constant torque", "free"):
            tau = ref.gravity(q0) + ref.mass_matrix(q0) @ push if mode == "constant torque" else np.zeros(arm.n)
            x_ref = _fine_pinocchio(ref, np.concatenate([q0, qd0]), tau)
            err, attempts = {}, []
            for k, path_fmu in fmus.items():
                from fmpy import extract, read_model_description
                from fmpy.fmi2 import FMU2Slave

                md = read_model_description(path_fmu)
                vr = {v.name: v.valueReference for v in md.modelVariables}
                f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path_fmu), modelIdentifier="plant", instanceName="p")
                f.instantiate()
                f.setupExperiment(startTime=0.0)
                f.setReal([vr[f"q0[{i + 1}]"] for i in range(arm.n)], list(q0))
                f.setReal([vr[f"qd0[{i + 1}]"] for i in range(arm.n)], list(qd0))
                f.setReal([vr[f"tau[{i + 1}]"] for i in range(arm.n)], list(tau))
                f.enterInitializationMode()
                f.exitInitializationMode()
                blk = blocks[k]
                p = blk.params_with(q0=q0, qd0=qd0)
                u = np.concatenate([tau, np.zeros(blk.nu - arm.n)])
                for i in range(500):
                    if k == "default":
                        x = np.array(f.getReal([vr[f"x.q[{j + 1}]"] for j in range(arm.n)] +
                                               [vr[f"x.qd[{j + 1}]"] for j in range(arm.n)]))
                        attempts.append(blk.adaptive.trace(i * 1e-3, 1e-3, x, u, p)[1])
                    f.doStep(currentCommunicationPoint=i * 1e-3, communicationStepSize=1e-3)
                q = np.array(f.getReal([vr[f"q[{j + 1}]"] for j in range(arm.n)]))
                err[k] = float(np.max(np.abs(q - x_ref[:arm.n])))
                f.terminate()
                f.freeInstance()
            moved = float(np.max(np.abs(x_ref[:arm.n] - q0)))
            print(f"{name:<14}{arm.n:>2}  {mode:<16}{moved:>10.2f}{err['rk4']:>15.1e}{err['default']:>12.1e}"
                  f"{blocks['default'].options['integrator']:>11}{np.mean(attempts):>14.2f}, {max(attempts)}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--cached", action="store_true", help="reuse cached step analyses (default: a fresh cache, so "
                                                           "that their time is measured)")
    ap.add_argument("--plant-cost", action="store_true", help="the paper plant's doStep against a baseline")
    ap.add_argument("--baseline", help="--plant-cost: the baseline plant.fmu (default: fixed-step RK4 of today's code)")
    ap.add_argument("--steps", type=int, default=200000, help="--plant-cost: doSteps per C harness run")
    ap.add_argument("--cold-build", action="store_true", help="cold builds of --arms against the paper's 2-link build")
    ap.add_argument("--with-analysis", action="store_true", help="--cold-build: without [experiment] step, so that "
                    "each build analyses its loops (what a first robofmu build costs)")
    ap.add_argument("--accuracy", action="store_true", help="0.5 s of motion per arm against Pinocchio")
    args = ap.parse_args(argv)
    if args.accuracy:
        with tempfile.TemporaryDirectory(prefix="bench_robots_") as work:
            os.environ.setdefault("ROBOFMU_CACHE", os.path.join(work, "cache", "fmus"))
            accuracy(work)
        return
    if args.plant_cost or args.cold_build:
        with tempfile.TemporaryDirectory(prefix="bench_robots_") as work:
            if args.plant_cost:
                os.environ["ROBOFMU_CACHE"] = os.path.join(work, "cache", "fmus")
                plant_cost(args.rounds, args.steps, args.baseline, work)
            if args.cold_build:
                cold_build(args.rounds, [a for a in args.arms.split(",") if a], work, args.with_analysis)
        return
    load0 = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_robots_") as work:
        if not args.cached:
            os.environ["ROBOFMU_CACHE"] = os.path.join(work, "cache", "fmus")
        for name in args.arms.split(","):
            print(f"{name} ...", file=sys.stderr, flush=True)
            rows.append(bench_arm(name, args.rounds, args.calls, work))
    load1 = os.getloadavg()
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f}; {args.rounds} rounds x {args.calls} calls")
    print(f"{'arm':<14}{'n':>2} {'FMU':<22}{'nx':>6} {'block s':>8} {'gen s':>7} {'cc s':>7} {'C kB':>8} {'doStep us':>10}")
    for r in rows:
        for stem, f in r["fmus"].items():
            us = r["us"]["plant" if stem == "plant" else stem.split("_", 1)[1]]
            print(f"{r['name']:<14}{r['n']:>2} {stem:<22}{f['nx']:>6} {f['block_s']:>8.2f} {f['gen_s']:>7.2f} "
                  f"{f['cc_s']:>7.2f} {f['c_bytes'] / 1e3:>8.1f} {us:>10.2f}")
    print()
    print(f"{'arm':<14}{'n':>2} {'step ms':>8} {'Jacobi limit ms':>16} {'stability s':>12} {'aba us':>8} "
          f"{'plant doStep / aba (median, min..max)':>40}")
    for r in rows:
        m, lo, hi = r["plant_over_aba"]
        print(f"{r['name']:<14}{r['n']:>2} {r['step'] * 1e3:>8.3g} {r['jacobi_limit_s'] * 1e3:>16.3g} "
              f"{r['stability_s']:>12.1f} {r['us']['aba']:>8.2f} {m:>22.2f} ({lo:.2f} .. {hi:.2f})")
    if args.cached:
        print("(--cached: stability s is ~0 where an earlier build cached the analysis)")


if __name__ == "__main__":
    main()
