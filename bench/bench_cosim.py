"""Co-simulation benchmark: the paper scenario's cost per exchange against its floor, and robofmu's
compiled master against its pure-Python loop, a C master and libcosim.  Prints numbers; asserts nothing.

    .venv/bin/python bench/bench_cosim.py [--rounds 5] [--exchanges 20000] [--configs gs-1ms-ee,jacobi-2e-4,gs-pc-2e-4]
                                          [--callgrind | --callgrind-only] [--cg-exchanges 1000] [--no-libcosim]
                                          [--no-python] [--json FILE]

The graph is scenarios/paper.toml (trajectory, disturbance, plant_proposed <-> proposed,
plant_comparison <-> comparison) at these settings ("configs"; each sets the controllers' build, whatever
the file says):
  gs-1ms-ee           gauss-seidel, h = 1 ms, exponential-Euler controllers, the comparison controller's
                      implicit velocity feedback (scenarios/paper.toml as written)
  gs-1ms-ee-explicit  the same with the explicit velocity feedback (not run by default)
  jacobi-2e-4         jacobi, h = 2e-4 s, RK4 controllers
  gs-pc-2e-4          gauss-seidel-pc, h = 2e-4 s, RK4 controllers (scenarios/paper_continuous.toml)
Every run makes --exchanges communication steps (stop_time = exchanges * h) and records what the
scenario records (every output of every instance, every 1 ms).

Methods (all on the same extracted FMU binaries, the cached FMUs `robofmu run` uses):
  floor            one plant doStep + one controller doStep per exchange, for both loops: the summed
                   fmi2DoStep time of the plant and controller instances in the C master's floor run
                   (cmaster.c TIMED = 2: clock_gettime around every doStep, and before it, untimed, one
                   connected input re-set to its own value, so that the FMU computes its step inside
                   fmi2DoStep instead of taking the one it computed with its outputs) divided by their
                   doStep calls per exchange (1; 2 for gauss-seidel-pc).  Everything above it is the
                   price of the graph: exchanges, the two source FMUs, recording, the master.
  C master         bench/c_master/cmaster.c (gcc -O2): the master's calls in the master's order, from a
                   graph file written from robofmu's resolved Master; dlopen + direct fmi2 calls.
  compiled master  robofmu.cosim.master.Master (compiled=True: the inner loop in cosim/c/stepper.c), in
                   process (simulate(isolate=False)); "loop" = end of initialization to fmi2Terminate.
  Python master    the same Master with compiled=False (the pure-Python reference loop).
  libcosim         (jacobi only: libcosim's fixed-step algorithm is Jacobi) libcosimpy on the SSP archive
                   cosim/ssp.py exports (osp:FixedStepAlgorithm numWorkerThreads="0"), in a subprocess,
                   simulate_until timed, no observer (it records nothing).

Timing is paired: --rounds rounds, each runs every method once (the order rotates by one every round),
and every ratio is taken within a round; the table gives the median of the per-round ratios with their
min and max, and the 1-min load average over the rounds.  --callgrind adds instruction counts
(valgrind --tool=callgrind, repeatable under load): per exchange = (Ir at 2n - Ir at n exchanges) / n,
which cancels start-up, imports and initialization; the floor's Ir is the inclusive Ir of fmi2DoStep in
the plant and controller binaries (callgrind_annotate --inclusive=yes) of the C master's 2n floor run per
exchange; the same counts are split by call class from callgrind's call edges (the inclusive cost of
every call into an FMU's fmi2* function; "master" is the rest), and --callgrind-only adds the compiled
master without recording.  Agreement: the C master's and the Python master's recorded tables against
the compiled master's (bit-identical expected).  docs/cosim.md, "Benchmarks", has the tables.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PAPER = os.path.join(ROOT, "scenarios", "paper.toml")
C_SRC = os.path.join(HERE, "c_master", "cmaster.c")
CONFIGS = {  # ordering, step, controller discretization, the comparison controller's velocity feedback
    "gs-1ms-ee": ("gauss-seidel", 1e-3, "exponential-euler", "implicit"),  # = scenarios/paper.toml
    "gs-1ms-ee-explicit": ("gauss-seidel", 1e-3, "exponential-euler", "explicit"),
    "jacobi-2e-4": ("jacobi", 2e-4, "rk4", "explicit"),
    "gs-pc-2e-4": ("gauss-seidel-pc", 2e-4, "rk4", "explicit"),  # = scenarios/paper_continuous.toml
}
DEFAULT_CONFIGS = "gs-1ms-ee,jacobi-2e-4,gs-pc-2e-4"
FLOOR_MODELS = ("plant", "proposed", "comparison", "model-based")  # built-in models counted in the floor


def load() -> float:
    return os.getloadavg()[0]


# --------------------------------------------------------------------------------------------
# set-up: the scenario at a config, its FMUs extracted once, the resolved graph


def setup(config: str, exchanges: int, tmp: str) -> dict:
    from fmpy import extract

    from robofmu.cosim.run import make_master, parse_scenario, prepare

    from robofmu.cosim.graph import merge
    ordering, h, disc, vf = CONFIGS[config]
    sc = parse_scenario(PAPER)
    table = {"discretization": disc, "comparison": {"velocity_feedback": vf}}
    for inst in sc.instances.values():
        if inst.kind == "builtin" and inst.model in ("proposed", "comparison", "model-based"):
            inst.build = merge(inst.build, {"controller": table})
    sc, fmus, mds = prepare(sc, overrides={"step": h, "ordering": ordering, "stop_time": exchanges * h})
    dirs, by_path = {}, {}
    for name, p in fmus.items():
        if p not in by_path:
            by_path[p] = str(extract(p, unzipdir=os.path.join(tmp, f"{config}_{len(by_path)}_{os.path.basename(p)[:-4]}")))
        dirs[name] = by_path[p]
    floor = [n for n, i in sc.instances.items() if i.kind == "builtin" and i.model in FLOOR_MODELS]
    m = make_master(sc, dirs)
    return {"config": config, "sc": sc, "fmus": fmus, "dirs": dirs, "mds": mds, "floor": floor, "master": m,
            "ordering": ordering, "h": h, "K": exchanges, "disc": disc + ("" if vf == "explicit" else f", comparison {vf}")}


def master_args(s: dict, K: int) -> dict:
    """What a worker needs to build the same Master (no scenario parsing, no CasADi import)."""
    sc = s["sc"]
    return {"instances": [[n, s["dirs"][n], dict(i.start)] for n, i in sc.instances.items()],
            "connections": [list(c) for c in sc.connections], "h": sc.step, "t0": sc.start_time,
            "t_stop": sc.start_time + K * sc.step, "ordering": sc.ordering, "record": sc.record,
            "record_every": sc.record_every, "bound": sc.bound,
            "input_derivatives": bool(getattr(sc, "input_derivatives", False))}


def build_master(args: dict, compiled: bool):
    from robofmu.cosim.master import InstanceSpec, Master

    kw = {"input_derivatives": True} if args.get("input_derivatives") else {}
    return Master([InstanceSpec(n, d, st) for n, d, st in args["instances"]], [tuple(c) for c in args["connections"]],
                  args["h"], args["t_stop"], args["t0"], args["ordering"], args["record"], args["record_every"],
                  args["bound"], where="bench", compiled=compiled, **kw)


# --------------------------------------------------------------------------------------------
# C master


def compile_c(tmp: str) -> str:
    exe = os.path.join(tmp, "cmaster")
    cmd = ["gcc", "-O2", "-std=c99", "-Wall", "-Wextra", "-o", exe, C_SRC, "-ldl", "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"gcc failed ({' '.join(cmd)}):\n{r.stderr}")
    return exe


def write_graph(s: dict, K: int, path: str) -> dict:
    """The resolved Master as cmaster.c's graph file; returns the column names of the record table."""
    import pathlib

    m = s["master"]
    names = list(m.inst)
    idx = {n: i for i, n in enumerate(names)}
    tok = [repr(m.t0), repr(m.t0 + K * m.h), repr(m.h), str(K), str(m.record_every), m.ordering,
           str(len(names)), str(len(m.gs_links)), str(len(m.rec))]
    for n in names:
        inst = m.inst[n]
        md = inst.md
        so = os.path.join(inst.unzipdir, "binaries", "linux64", md.coSimulation.modelIdentifier + ".so")
        vrs, vals = [], []
        for side in inst.start_groups:
            if side.kind != "real":
                raise SystemExit(f"cmaster handles Real start values only ({n})")
            vrs += side.vrs
            vals += [repr(float(v)) for v in side.view]
        tok += [n, so, md.guid, pathlib.Path(inst.unzipdir, "resources").as_uri(), str(len(vrs)), *map(str, vrs), *vals]
    for L in m.gs_links:
        if not L.real:
            raise SystemExit("cmaster handles Real links only")
        tok += [str(idx[L.src.inst.name]), str(idx[L.dst.inst.name]), str(L.src.n), *map(str, L.src.vrs),
                *map(str, L.dst.vrs)]
    cols = []
    for side, sl in m.rec:
        if side.kind != "real":
            raise SystemExit("cmaster records Real variables only")
        tok += [str(idx[side.inst.name]), str(side.n), *map(str, side.vrs)]
        cols += m.columns[sl]
    with open(path, "w") as fh:
        fh.write(" ".join(tok) + "\n")
    return {"columns": cols, "instances": names}


def run_c(exe: str, graph: str, timed: int, out: str | None = None) -> dict:
    """timed: 0 plain, 1 doSteps timed, 2 floor (doSteps timed, each after a re-set input: see cmaster.c)."""
    t = time.perf_counter()
    r = subprocess.run([exe, graph, out or "-", str(int(timed))], capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t
    if r.returncode:
        raise SystemExit(f"cmaster failed: {r.stderr}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    res["process_s"] = wall
    if out:
        res["table"] = np.fromfile(out, dtype=np.float64).reshape(-1, res["ncol"])
    return res


# --------------------------------------------------------------------------------------------
# robofmu's master, in process


def run_master(args: dict, compiled: bool, keep: bool = False) -> dict:
    m = build_master(args, compiled)
    stamps = {}
    inst0, term0 = m._instantiate, m._terminate

    def _instantiate():
        inst0()
        stamps["loop0"] = time.perf_counter()

    def _terminate():
        stamps["loop1"] = time.perf_counter()
        term0()

    m._instantiate, m._terminate = _instantiate, _terminate
    t = time.perf_counter()
    res = m.run(progress=False)
    out = {"complete": res.complete, "message": res.message, "steps": res.steps, "run_s": time.perf_counter() - t,
           "loop_s": stamps["loop1"] - stamps["loop0"]}
    if keep:
        out["table"] = np.column_stack([res.time, res.data])
        out["columns"] = list(res.columns)
    return out


# --------------------------------------------------------------------------------------------
# libcosim (subprocess)


def export_ssp_dir(s: dict, K: int, tmp: str) -> str:
    import zipfile

    from robofmu.cosim.run import export_ssp
    f = os.path.join(tmp, f"{s['config']}_{K}.ssp")
    sc = s["sc"]
    export_ssp(sc, f, overrides={"stop_time": sc.start_time + K * sc.step})
    d = f[:-4]
    shutil.rmtree(d, ignore_errors=True)
    with zipfile.ZipFile(f) as z:
        z.extractall(d)
    return d


def libcosim_worker(ssp_dir: str, t_end: float) -> None:
    import ctypes

    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy._internal import libcosimc, wrap_function

    last_error = wrap_function(lib=libcosimc(), funcname="cosim_last_error_message", argtypes=[],
                               restype=ctypes.c_char_p)
    log_output_level(CosimLogLevel.WARNING)
    t = time.perf_counter()
    ex = CosimExecution.from_ssp_file(ssp_dir)
    t_load = time.perf_counter() - t
    t = time.perf_counter()
    ok = ex.simulate_until(int(round(t_end * 1e9)))
    t_sim = time.perf_counter() - t
    st = ex.status()
    print("LIBCOSIM_RESULT " + json.dumps({"load_s": t_load, "loop_s": t_sim, "complete": bool(ok),
                                           "t_ns": int(st.current_time),
                                           "message": "" if ok else (last_error() or b"").decode(errors="replace")}),
          flush=True)


def run_libcosim(ssp_dir: str, t_end: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--libcosim-worker", ssp_dir, repr(t_end)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    line = [x for x in r.stdout.splitlines() if x.startswith("LIBCOSIM_RESULT ")]
    if r.returncode or not line:
        return {"error": f"libcosim worker exited with {r.returncode}: {r.stderr[-1500:]}"}
    return json.loads(line[0].split(" ", 1)[1])


# --------------------------------------------------------------------------------------------
# callgrind


def callgrind(cmd: list, out: str) -> int:
    # a fixed hash seed: Python's start-up otherwise varies by millions of instructions from run to run
    # and one thread: an idle BLAS worker thread spins, and its instructions would depend on wall time
    env = dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               ROBOFMU_CHUNK_SECONDS="0")  # chunks by step count: counts independent of timing
    r = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", *cmd], capture_output=True,
                       text=True, timeout=7200, env=env)
    if r.returncode:
        raise SystemExit(f"callgrind failed ({' '.join(cmd)}):\n{r.stderr[-2000:]}")
    with open(out) as fh:
        for line in fh:
            if line.startswith("summary:") or line.startswith("totals:"):
                return int(line.split()[1])
    raise SystemExit(f"no summary in {out}")


def fmi_costs(out: str) -> dict:
    """{(fmi2 function, binary path): inclusive Ir of the calls into it} from a callgrind output file.

    callgrind_annotate merges functions of one name across objects (every FMU exports fmi2DoStep), so
    the call edges are read directly: the cost line after each `calls=` is that call's inclusive cost,
    and cob= (default: the caller's ob=) / cfn= name its target (names compressed as "(id) name")."""
    names = {"ob": {}, "fn": {}}

    def nm(space, text):
        text = text.strip()
        m = re.match(r"\((\d+)\)\s*(.*)", text)
        if not m:
            return text
        if m.group(2):
            names[space][m.group(1)] = m.group(2)
        return names[space].get(m.group(1), text)

    ob = cob = cfn = None
    pending = False
    costs: dict = {}
    with open(out) as fh:
        for line in fh:
            if pending:
                parts = line.split()
                if cfn and cfn.startswith("fmi2"):
                    key = (cfn, os.path.realpath(cob or ob))
                    costs[key] = costs.get(key, 0) + (int(parts[1]) if len(parts) > 1 else 0)
                pending = False
            elif line.startswith("ob="):
                ob, cob = nm("ob", line[3:]), None
            elif line.startswith("fn="):
                nm("fn", line[3:])
                cob = None
            elif line.startswith("cob="):
                cob = nm("ob", line[4:])
            elif line.startswith("cfn="):
                cfn = nm("fn", line[4:])
            elif line.startswith("calls="):
                pending = True
    return costs


def dostep_ir(out: str, binaries: list) -> int:
    """Inclusive Ir of fmi2DoStep in the given binaries."""
    real = {os.path.realpath(b) for b in binaries}
    return sum(v for (fn, obj), v in fmi_costs(out).items() if fn == "fmi2DoStep" and obj in real)


def breakdown(c1: dict, c2: dict, total: float, n: int, floor_bins: list, names: dict) -> dict:
    """Ir per exchange by call class, from the fmi2 costs of the n and 2n runs; 'master' = the rest."""
    real_floor = {os.path.realpath(b) for b in floor_bins}
    out = {}
    for key in set(c1) | set(c2):
        fn, obj = key
        d = (c2.get(key, 0) - c1.get(key, 0)) / n
        if fn == "fmi2DoStep":
            cls = "doStep, plant and controller" if obj in real_floor else "doStep, sources"
        elif fn == "fmi2GetReal":
            cls = f"GetReal, {names.get(obj, os.path.basename(obj))}"
        else:
            cls = {"fmi2SetReal": "SetReal", "fmi2GetFMUstate": "Get/SetFMUstate",
                   "fmi2SetFMUstate": "Get/SetFMUstate"}.get(fn, fn)
        out[cls] = out.get(cls, 0.0) + d
    out = {k: v for k, v in out.items() if abs(v) >= 1}
    out["master (everything else)"] = total - sum(out.values())
    return out


def run_callgrind(s: dict, exe: str, n: int, tmp: str, methods: list) -> dict:
    out = {}
    per = 2 if s["ordering"] == "gauss-seidel-pc" else 1
    floor_bins = sorted({os.path.join(s["dirs"][x], "binaries", "linux64",
                                      s["mds"][x].coSimulation.modelIdentifier + ".so") for x in s["floor"]})
    names = {}
    for x in s["dirs"]:
        b = os.path.realpath(os.path.join(s["dirs"][x], "binaries", "linux64", s["mds"][x].coSimulation.modelIdentifier + ".so"))
        names[b] = s["mds"][x].coSimulation.modelIdentifier
    ir, costs = {}, {}
    for K in (n, 2 * n):
        g = os.path.join(tmp, f"cg_{s['config']}_{K}.graph")
        write_graph(s, K, g)
        f = os.path.join(tmp, f"cg_{s['config']}_C_{K}.out")
        ir[("C master", K)] = callgrind([exe, g, "-", "0"], f)
        costs[("C master", K)] = fmi_costs(f)
        if K == 2 * n:
            f2 = os.path.join(tmp, f"cg_{s['config']}_C_floor_{K}.out")
            callgrind([exe, g, "-", "2"], f2)
            out["floor"] = dostep_ir(f2, floor_bins) / (per * K)
        a = os.path.join(tmp, f"cg_{s['config']}_{K}.json")
        with open(a, "w") as fh:
            json.dump(master_args(s, K), fh)
        for meth in methods:
            f = os.path.join(tmp, f"cg_{s['config']}_{meth.replace(' ', '_').replace(',', '')}_{K}.out")
            mode = {"compiled master": "1", "Python master": "0", "compiled master, no recording": "1-norec"}[meth]
            ir[(meth, K)] = callgrind([sys.executable, os.path.abspath(__file__), "--master-worker", a, mode], f)
            costs[(meth, K)] = fmi_costs(f)
    out["breakdown"] = {}
    for meth in ["C master"] + methods:
        out[meth] = (ir[(meth, 2 * n)] - ir[(meth, n)]) / n
        if meth != "Python master":  # its fmi2 calls go through libffi, whose call edges callgrind does not name
            out["breakdown"][meth] = breakdown(costs[(meth, n)], costs[(meth, 2 * n)], out[meth], n, floor_bins, names)
    return out


# --------------------------------------------------------------------------------------------


def compare_tables(a: np.ndarray, b: np.ndarray) -> dict:
    n = min(len(a), len(b))
    d = np.abs(a[:n] - b[:n])
    return {"rows": n, "same_rows": len(a) == len(b), "identical": bool(np.array_equal(a[:n], b[:n])),
            "max_abs": float(np.nanmax(d)) if d.size else 0.0}


def stats(v: list) -> tuple:
    return statistics.median(v), min(v), max(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--exchanges", type=int, default=20000, help="communication steps per timed run")
    ap.add_argument("--configs", default=DEFAULT_CONFIGS, help=f"of {list(CONFIGS)}")
    ap.add_argument("--no-libcosim", action="store_true")
    ap.add_argument("--no-python", action="store_true", help="leave out the pure-Python loop (the slowest method)")
    ap.add_argument("--callgrind", action="store_true")
    ap.add_argument("--callgrind-only", action="store_true", help="only the instruction counts (no timed rounds)")
    ap.add_argument("--cg-exchanges", type=int, default=1000,
                    help="n of the callgrind difference (n and 2n exchanges; a multiple of 200, so that the master's 200 progress chunks cancel)")
    ap.add_argument("--json")
    ap.add_argument("--libcosim-worker", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--master-worker", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.libcosim_worker:
        libcosim_worker(a.libcosim_worker[0], float(a.libcosim_worker[1]))
        return 0
    if a.master_worker:
        with open(a.master_worker[0]) as fh:
            margs = json.load(fh)
        if a.master_worker[1].endswith("-norec"):
            margs["record"] = []
        r = run_master(margs, a.master_worker[1].startswith("1"))
        print(json.dumps(r))
        return 0

    import importlib.util

    have_libcosim = not a.no_libcosim and importlib.util.find_spec("libcosimpy") is not None
    tmp = tempfile.mkdtemp(prefix="bench_cosim_")
    report = {"rounds": a.rounds, "exchanges": a.exchanges, "cores": os.cpu_count(), "configs": {}}
    try:
        exe = compile_c(tmp)
        for config in a.configs.split(","):
            s = setup(config, a.exchanges, tmp)
            K = s["K"]
            graph = os.path.join(tmp, f"{config}.graph")
            gi = write_graph(s, K, graph)
            args = master_args(s, K)
            floor_idx = [gi["instances"].index(x) for x in s["floor"]]
            print(f"\n{config}: {s['ordering']}, h = {s['h']:g} s, controllers {s['disc']}, {K} exchanges "
                  f"({K * s['h']:g} s simulated), floor instances {s['floor']}, load {load():.2f}", flush=True)
            # agreement (one run each, outside the timing)
            c_rec = run_c(exe, graph, 0, os.path.join(tmp, f"{config}.bin"))
            m_rec = run_master(args, True, keep=True)
            agree = {"C master": compare_tables(c_rec["table"], m_rec["table"][:, [0] + [1 + m_rec["columns"].index(c) for c in gi["columns"]]])}
            if not a.no_python:
                p_rec = run_master(args, False, keep=True)
                agree["Python master"] = compare_tables(p_rec["table"], m_rec["table"])
            ssp = export_ssp_dir(s, K, tmp) if have_libcosim and s["ordering"] == "jacobi" else None
            methods = {"C master": lambda: run_c(exe, graph, 0),
                       "C master, floor run": lambda: run_c(exe, graph, 2),
                       "compiled master": lambda: run_master(args, True)}
            if not a.no_python:
                methods["Python master"] = lambda: run_master(args, False)
            if ssp:
                methods["libcosim"] = lambda: run_libcosim(ssp, K * s["h"])
            names = list(methods)
            if a.callgrind_only:
                meths = ["compiled master", "compiled master, no recording"] + ([] if a.no_python else ["Python master"])
                cg = run_callgrind(s, exe, a.cg_exchanges, tmp, meths)
                report["configs"][config] = {"callgrind_ir_per_exchange": cg, "agreement": agree}
                print(f"callgrind, Ir per exchange ((Ir(2n) - Ir(n)) / n, n = {a.cg_exchanges}): floor {cg['floor']:.0f}; "
                      + ", ".join(f"{k} {cg[k]:.0f} ({cg[k] / cg['floor']:.3f} x floor, {cg[k] / cg['C master']:.3f} x C)"
                                  for k in ["C master"] + meths))
                for k, b in cg["breakdown"].items():
                    print(f"  {k}: " + ", ".join(f"{c} {v:.0f}" for c, v in sorted(b.items(), key=lambda kv: -kv[1])))
                continue
            per_round = {k: [] for k in names}
            floor_r, loads = [], []
            for r in range(a.rounds):
                loads.append(load())
                order = names[r % len(names):] + names[:r % len(names)]
                got = {}
                for k in order:
                    got[k] = methods[k]()
                    if "error" in got[k]:
                        raise SystemExit(f"{k}: {got[k]['error']}")
                    if not got[k].get("complete", True):
                        print(f"  {k}: did not complete: {got[k].get('message')}", flush=True)
                for k in names:
                    per_round[k].append(got[k]["loop_s"] / K)
                ct = got["C master, floor run"]
                calls = [ct["dostep_calls"][i] for i in floor_idx]
                per = max(1, round(calls[0] / K))
                floor_r.append(sum(ct["dostep_s"][i] for i in floor_idx) / (per * K))
                loads.append(load())
                print(f"  round {r + 1}: " + ", ".join(f"{k} {per_round[k][-1] * 1e6:.1f}" for k in names)
                      + f", floor {floor_r[-1] * 1e6:.1f} us/exchange (load {loads[-2]:.2f} -> {loads[-1]:.2f})",
                      flush=True)
            rows = []
            fm = stats(floor_r)
            rows.append({"method": "floor (plant + controller doSteps)", "us": [x * 1e6 for x in fm]})
            for k in names:
                us = stats(per_round[k])
                rf = stats([x / f for x, f in zip(per_round[k], floor_r)])
                rc = stats([x / c for x, c in zip(per_round[k], per_round["C master"])])
                rows.append({"method": k, "us": [x * 1e6 for x in us], "vs_floor": list(rf), "vs_C": list(rc)})
            lo, hi = min(loads), max(loads)
            print(f"\n{config}: {a.rounds} paired rounds, {K} exchanges, 1-min load average {lo:.2f}..{hi:.2f} "
                  f"({os.cpu_count()} cores)")
            print(f"{'method':38} {'us/exchange median [min, max]':>32} {'/ floor median [min, max]':>28} "
                  f"{'/ C master median [min, max]':>30}")
            for row in rows:
                u = row["us"]
                line = f"{row['method']:38} {u[0]:10.2f} [{u[1]:7.2f}, {u[2]:7.2f}]"
                if "vs_floor" in row:
                    f_, c_ = row["vs_floor"], row["vs_C"]
                    line += f"      {f_[0]:6.3f} [{f_[1]:.3f}, {f_[2]:.3f}]      {c_[0]:6.3f} [{c_[1]:.3f}, {c_[2]:.3f}]"
                print(line)
            print("agreement with the compiled master's recorded table: " + "; ".join(
                f"{k}: {v['rows']} rows, bit-identical {v['identical']} (max |diff| {v['max_abs']:.3g})"
                for k, v in agree.items()))
            rep = {"ordering": s["ordering"], "h": s["h"], "discretization": s["disc"], "exchanges": K,
                   "load": [lo, hi], "rows": rows, "per_round_us": {k: [x * 1e6 for x in v] for k, v in per_round.items()},
                   "floor_per_round_us": [x * 1e6 for x in floor_r], "agreement": agree}
            if a.callgrind:
                meths = ["compiled master"] + ([] if a.no_python else ["Python master"])
                cg = run_callgrind(s, exe, a.cg_exchanges, tmp, meths)
                rep["callgrind_ir_per_exchange"] = cg
                print(f"callgrind, Ir per exchange ((Ir(2n) - Ir(n)) / n, n = {a.cg_exchanges}): floor {cg['floor']:.0f}; "
                      + ", ".join(f"{k} {cg[k]:.0f} ({cg[k] / cg['floor']:.3f} x floor, {cg[k] / cg['C master']:.3f} x C)"
                                  for k in ["C master"] + meths))
                for k, b in cg["breakdown"].items():
                    print(f"  {k}: " + ", ".join(f"{c} {v:.0f}" for c, v in sorted(b.items(), key=lambda kv: -kv[1])))
            report["configs"][config] = rep
        if a.json:
            with open(a.json, "w") as fh:
                json.dump(report, fh, indent=1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
