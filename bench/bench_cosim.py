"""Co-simulation master benchmark (issue 6): robofmu's fmpy master vs a C master (the limit) vs libcosim.

    /work/venv/bin/python bench/bench_cosim.py [--fmu-dir DIR] [--repeats N] [--t-end 40] [--jacobi-step 2e-4]
                                               [--no-libcosim] [--no-scenario] [--no-profile] [--json FILE]

The paper scenario's proposed run: plant.fmu + controller_proposed.fmu (fmu/project.py build_all, -O3),
h = 1e-3 s, 40 s = 40 000 steps, started and initialized as cosim/master.py does (docs/cosim.md).

Methods (all on the same extracted FMU binaries):
  C limit          bench/c_master/cmaster.c, compiled here with gcc into a temp dir; dlopen()s both
                   binaries/linux64/*.so and calls the fmi2 functions directly (Gauss-Seidel:
                   get plant q,qd -> set controller q,qd -> get controller tau -> set plant tau ->
                   doStep plant, doStep controller). The exchanged values are copied to memory each
                   step (no extra fmi2 call). A ":timed" run also times every call class.
  raw-ctypes loop  reference only, not a master: the same Gauss-Seidel loop written in Python on fmpy's raw
                   ctypes function pointers, without fmpy's wrapper, bound checks or recording (the floor
                   of any pure-Python loop over these FMUs).
  fmpy master      robofmu.cosim.master.Master, Gauss-Seidel, three recording set-ups:
                     no-rec       record_every = K (only t0 and t_end recorded): the pure stepping loop
                     exch-rec     records plant q, qd and controller tau every step (2 extra fmi2GetReal)
                     run_scenario the whole robofmu.cosim.scenario.run_scenario call on a scenario file
                                  written here: paper.toml's 40 s, h = 1e-3, ordering = "gauss-seidel"
                                  (the issue's set-up; scenarios/paper.toml itself now defaults to
                                  gauss-seidel-pc at 2e-4), the proposed controller only, the prebuilt
                                  FMUs (scenario recording: plant q, qd, tau, tau_f, tau_bias + every
                                  controller output, every 1 ms; metrics; results.csv/summary.json)
                   "loop" = after the initialization (fmi2ExitInitializationMode) to fmi2Terminate.
  libcosim         libcosimpy (pip), in a subprocess with a timeout: an SSP directory
                   (SystemStructure.ssd + resources/*.fmu) with
                   <osp:FixedStepAlgorithm baseStepSize="0.001" numWorkerThreads="0"/>, loaded with
                   CosimExecution.from_ssp_file(dir) (no step size argument), log level WARNING.
                   libcosim is a Jacobi master, and Jacobi is unstable at h = 1e-3 here (docs/cosim.md:
                   stable up to ~5e-4), so it is run (A) at h = 1e-3 as asked, where it stops at 0.02 s,
                   and (B) at --jacobi-step (2e-4), where it completes: timed without observers, and once
                   over the whole run with a time-series observer on the exchanged variables.
  Part B also runs the C master and the fmpy master with ordering = "jacobi" at the same step; its
  ratios are against the C master in Jacobi mode. B's timing runs use as many steps as A
  (t_end * 1e-3 / jacobi_step simulated seconds); its trajectory runs cover t_end.

Agreement: C vs fmpy master, both Gauss-Seidel (max |difference| of q, qd, tau over the run; bit-identical
expected); libcosim vs the fmpy master with ordering = "jacobi" (and the C master in Jacobi mode), max
relative difference (|diff| / max|value| of the column) against 1e-9.

Profile: cProfile of the fmpy master (exch-rec, --profile-seconds of simulated time) + a cost model of
the pieces of the Python loop measured one by one (fmpy call wrapper, raw ctypes call, bound checks,
recording).  Timings: --repeats interleaved rounds (every method once per round), best round per
method (the machine is shared; load drifts).
"""
from __future__ import annotations

import argparse
import cProfile
import ctypes
import json
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
C_SRC = os.path.join(HERE, "c_master", "cmaster.c")
H = 1e-3
P, C = "plant_proposed", "proposed"  # instance names, as run_scenario names them
CONNS = [(f"{P}.q", f"{C}.q"), (f"{P}.qd", f"{C}.qd"), (f"{C}.tau", f"{P}.tau")]
BOUND = 1e6  # the scenario default


# --------------------------------------------------------------------------------------------
# FMUs


def build_fmus(fmu_dir: str | None, tmp: str) -> dict:
    from robofmu.fmu.project import build_all

    d = fmu_dir or os.path.join(tmp, "fmus")
    paths = {"plant": os.path.join(d, "plant.fmu"), "controller": os.path.join(d, "controller_proposed.fmu")}
    if not all(os.path.isfile(p) for p in paths.values()):
        t = time.perf_counter()
        build_all(d)
        print(f"built the paper FMUs in {d} ({time.perf_counter() - t:.1f} s)", flush=True)
    return paths


def fmu_info(path: str, tmp: str, role: str) -> dict:
    """Extract once; model identifier, guid, .so path, resources URI and value references by name."""
    import pathlib

    from fmpy import extract, read_model_description

    d = os.path.join(tmp, "x_" + role)
    extract(path, unzipdir=d)
    md = read_model_description(d)
    mid = md.coSimulation.modelIdentifier
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return {"fmu": path, "dir": d, "guid": md.guid, "mid": mid,
            "so": os.path.join(d, "binaries", "linux64", mid + ".so"),
            "resources": pathlib.Path(d, "resources").as_uri(), "vr": vr}


def vrs(info: dict, names: list[str]) -> list[int]:
    return [info["vr"][n] for n in names]


PLANT_OUT = ["q[1]", "q[2]", "qd[1]", "qd[2]"]
PLANT_IN = ["tau[1]", "tau[2]"]
CTRL_IN = ["q[1]", "q[2]", "qd[1]", "qd[2]"]
CTRL_OUT = ["tau[1]", "tau[2]"]
TRAJ = ["q[1]", "q[2]", "qd[1]", "qd[2]", "tau[1]", "tau[2]"]  # columns compared (plant q, qd; controller tau)


# --------------------------------------------------------------------------------------------
# C master


def compile_c(tmp: str) -> str:
    exe = os.path.join(tmp, "cmaster")
    cmd = ["gcc", "-O2", "-std=c99", "-Wall", "-Wextra", "-o", exe, C_SRC, "-ldl", "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"gcc failed ({' '.join(cmd)}):\n{r.stderr}")
    return exe


def run_c(exe: str, pl: dict, ct: dict, t_end: float, ordering: str, out: str | None, h: float = H) -> dict:
    j = lambda xs: ",".join(str(x) for x in xs)  # noqa: E731
    cmd = [exe, pl["so"], pl["guid"], pl["resources"], ct["so"], ct["guid"], ct["resources"], "0", repr(t_end),
           repr(h), ordering, out or "-", j(vrs(pl, PLANT_OUT)), j(vrs(pl, PLANT_IN)), j(vrs(ct, CTRL_IN)),
           j(vrs(ct, CTRL_OUT))]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t
    if r.returncode:
        raise SystemExit(f"cmaster failed: {r.stderr}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    res["process_s"] = wall
    if out:
        res["traj"] = np.fromfile(out, dtype=np.float64).reshape(-1, res["ncol"])  # t, q, qd, tau
    return res


# --------------------------------------------------------------------------------------------
# fmpy master


def timed_master_class():
    from robofmu.cosim.master import Master

    class TimedMaster(Master):
        """Master with two timestamps: end of initialization, start of termination (the loop between)."""

        def _instantiate(self):
            super()._instantiate()
            self.t_loop0 = time.perf_counter()

        def _terminate(self):
            self.t_loop1 = time.perf_counter()
            super()._terminate()

    return TimedMaster


def run_master(pl: dict, ct: dict, t_end: float, ordering: str, record_mode: str, profile: bool = False,
               h: float = H, compiled: bool = True) -> dict:
    from robofmu.cosim.master import InstanceSpec

    TM = timed_master_class()
    K = int(round(t_end / h))
    record = [f"{P}.q", f"{P}.qd", f"{C}.tau"]
    every = K if record_mode == "no-rec" else 1
    tic = time.perf_counter()
    # the extracted directories: Master(.fmu) would fmpy.extract into a new temp dir per run and never remove it
    m = TM([InstanceSpec(P, pl["dir"]), InstanceSpec(C, ct["dir"])], CONNS, h, t_end, 0.0, ordering, record, every,
           BOUND, where="bench", compiled=compiled)
    t_setup = time.perf_counter() - tic
    prof = cProfile.Profile() if profile else None
    t1 = time.perf_counter()
    if prof:
        prof.enable()
    res = m.run(progress=False)
    if prof:
        prof.disable()
    t2 = time.perf_counter()
    out = {"complete": res.complete, "message": res.message, "steps": res.steps, "setup_s": t_setup, "init_s": m.t_loop0 - t1, "loop_s": m.t_loop1 - m.t_loop0,
           "run_s": t2 - t1, "total_s": t2 - tic}
    if record_mode != "no-rec":
        out["traj"] = np.column_stack([res.time, res.get(P, "q"), res.get(P, "qd"), res.get(C, "tau")])
    if prof:
        out["profile"] = prof
    return out


def run_raw_python(pl: dict, ct: dict, t_end: float, h: float = H) -> dict:
    """Reference only (not a master): the same GS loop in Python on the raw ctypes function pointers
    (FMU2Slave._functions), no fmpy wrapper, no bound checks, no recording: the floor of any
    pure-Python loop over these FMUs."""
    from fmpy.fmi2 import FMU2Slave

    from robofmu.cosim.master import _arr, _vrarr

    K = int(round(t_end / h))
    tic = time.perf_counter()
    sl = []
    for info, name in ((pl, P), (ct, C)):
        s = FMU2Slave(guid=info["guid"], unzipDirectory=info["dir"], modelIdentifier=info["mid"], instanceName=name)
        s.instantiate(loggingOn=False)
        sl.append(s)
    (sp, sc), (cp, cc) = sl, [s.component for s in sl]
    fp, fc = sp._functions, sc._functions
    y, u = _arr(4), _arr(2)
    vpo, vpi, vci, vco = (_vrarr(vrs(pl, PLANT_OUT)), _vrarr(vrs(pl, PLANT_IN)), _vrarr(vrs(ct, CTRL_IN)),
                          _vrarr(vrs(ct, CTRL_OUT)))
    for s, c in ((sp, cp), (sc, cc)):
        s.fmi2SetupExperiment(c, 0, 0.0, 0.0, 1, t_end)
        s.fmi2EnterInitializationMode(c)
    for _ in range(2):
        sp.fmi2GetReal(cp, vpo, 4, y)
        sc.fmi2SetReal(cc, vci, 4, y)
        sc.fmi2GetReal(cc, vco, 2, u)
        sp.fmi2SetReal(cp, vpi, 2, u)
    sp.fmi2ExitInitializationMode(cp)
    sc.fmi2ExitInitializationMode(cc)
    pget, pset, pstep = fp["fmi2GetReal"], fp["fmi2SetReal"], fp["fmi2DoStep"]
    cget, cset, cstep = fc["fmi2GetReal"], fc["fmi2SetReal"], fc["fmi2DoStep"]
    t0 = time.perf_counter()
    for k in range(K):
        t = k * h
        if pget(cp, vpo, 4, y) | cset(cc, vci, 4, y) | cget(cc, vco, 2, u) | pset(cp, vpi, 2, u) > 1:
            raise SystemExit(f"raw loop: get/set failed at t = {t}")
        if pstep(cp, t, h, 1) > 1 or cstep(cc, t, h, 1) > 1:
            raise SystemExit(f"raw loop: doStep failed at t = {t}")
    pget(cp, vpo, 4, y)
    t1 = time.perf_counter()
    for s, c in ((sp, cp), (sc, cc)):
        s.fmi2Terminate(c)
        s.freeInstance()
    return {"complete": True, "message": "", "steps": K, "loop_s": t1 - t0, "total_s": time.perf_counter() - tic}


def run_scenario_whole(pl: dict, ct: dict, t_end: float, tmp: str) -> dict:
    """The whole run_scenario call: paper.toml's scenario at h = 1e-3, Gauss-Seidel (proposed only, prebuilt FMUs)."""
    from robofmu.cosim.scenario import run_scenario

    path = os.path.join(tmp, "paper_proposed.toml")
    with open(path, "w") as fh:
        fh.write(f"""# bench/bench_cosim.py: the paper scenario at h = 1e-3, Gauss-Seidel, proposed controller only, prebuilt FMUs
[scenario]
stop_time = {t_end!r}
step = 1e-3
ordering = "gauss-seidel"
output_interval = 1e-3

[plant]
fmu = {json.dumps(pl['fmu'])}

[controllers.proposed]
kind = "proposed"
fmu = {json.dumps(ct['fmu'])}
""")
    out_dir = os.path.join(tmp, "scenario_out")
    t = time.perf_counter()
    rr = run_scenario(path, out_dir, progress=False, quiet=True)
    wall = time.perf_counter() - t
    r = rr.runs["proposed"]
    if not r.complete:
        raise SystemExit(f"run_scenario did not complete: {r.message}")
    return {"steps": r.steps, "total_s": wall, "run_s": r.wall_seconds}


# --------------------------------------------------------------------------------------------
# libcosim (subprocess)

SSD = """<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription name="robofmu_paper_proposed" version="1.0"
    xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
    xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
    xmlns:osp="http://opensimulationplatform.com/SSP/OSPAnnotations">
  <ssd:System name="paper_proposed" description="plant + proposed controller, bench/bench_cosim.py">
    <ssd:Elements>
      <ssd:Component name="plant" source="resources/plant.fmu">
        <ssd:Connectors>
{plant_conns}
        </ssd:Connectors>
      </ssd:Component>
      <ssd:Component name="controller" source="resources/controller_proposed.fmu">
        <ssd:Connectors>
{ctrl_conns}
        </ssd:Connectors>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
{connections}
    </ssd:Connections>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0.0" stopTime="{t_end!r}">
    <ssd:Annotations>
      <ssc:Annotation type="com.opensimulationplatform">
        <osp:Algorithm>
          <osp:FixedStepAlgorithm baseStepSize="{h!r}" numWorkerThreads="0"/>
        </osp:Algorithm>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:DefaultExperiment>
</ssd:SystemStructureDescription>
"""


def write_ssp(pl: dict, ct: dict, t_end: float, d: str, h: float = H) -> str:
    os.makedirs(os.path.join(d, "resources"), exist_ok=True)
    shutil.copy(pl["fmu"], os.path.join(d, "resources", "plant.fmu"))
    shutil.copy(ct["fmu"], os.path.join(d, "resources", "controller_proposed.fmu"))
    conn = lambda n, kind: f'          <ssd:Connector name="{n}" kind="{kind}"><ssc:Real/></ssd:Connector>'  # noqa: E731
    plant_conns = "\n".join([conn(n, "output") for n in PLANT_OUT] + [conn(n, "input") for n in PLANT_IN])
    ctrl_conns = "\n".join([conn(n, "input") for n in CTRL_IN] + [conn(n, "output") for n in CTRL_OUT])
    links = [("plant", a, "controller", b) for a, b in zip(PLANT_OUT, CTRL_IN)]
    links += [("controller", a, "plant", b) for a, b in zip(CTRL_OUT, PLANT_IN)]
    connections = "\n".join(f'      <ssd:Connection startElement="{a}" startConnector="{x}" endElement="{b}" '
                            f'endConnector="{y}"/>' for a, x, b, y in links)
    with open(os.path.join(d, "SystemStructure.ssd"), "w") as fh:
        fh.write(SSD.format(plant_conns=plant_conns, ctrl_conns=ctrl_conns, connections=connections, t_end=t_end, h=h))
    return d


def libcosim_worker(ssp_dir: str, t_end: float, h: float, vr_json: str, out_npz: str, modes: str) -> None:
    """Runs in a subprocess. modes: "timed" (no observer) and/or "observed" (time-series observer on the
    exchanged variables, trajectory saved to out_npz), comma-separated."""
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy._internal import libcosimc, wrap_function

    last_error = wrap_function(lib=libcosimc(), funcname="cosim_last_error_message", argtypes=[],
                               restype=ctypes.c_char_p)
    n_max = int(round(t_end / h)) + 10
    get_samples = wrap_function(  # called directly: libcosimpy's wrapper trims one sample too many when step 0 is in
        lib=libcosimc(), funcname="cosim_observer_slave_get_real_samples",
        argtypes=[ctypes.POINTER(CosimObserver), ctypes.c_int, ctypes.c_uint32, ctypes.c_int64, ctypes.c_size_t,
                  ctypes.c_double * n_max, ctypes.c_int64 * n_max, ctypes.c_int64 * n_max], restype=ctypes.c_int64)
    log_output_level(CosimLogLevel.WARNING)
    vr = json.loads(vr_json)
    stop_ns = int(round(t_end * 1e9))
    res = {}
    for rep in modes.split(","):
        t = time.perf_counter()
        ex = CosimExecution.from_ssp_file(ssp_dir)
        t_load = time.perf_counter() - t
        obs = None
        if rep == "observed":
            obs = CosimObserver.create_time_series(n_max)
            ex.add_observer(obs)
            ip, ic = ex.slave_index_from_instance_name("plant"), ex.slave_index_from_instance_name("controller")
            for v in vr["plant"]:
                obs.start_time_series(ip, v, CosimVariableType.REAL)
            for v in vr["controller"]:
                obs.start_time_series(ic, v, CosimVariableType.REAL)
        t = time.perf_counter()
        ok = ex.simulate_until(stop_ns)
        t_sim = time.perf_counter() - t
        st = ex.status()
        res[rep] = {"load_s": t_load, "sim_s": t_sim, "ok": bool(ok), "current_time_ns": int(st.current_time),
                    "state": int(st.state), "message": "" if ok else (last_error() or b"").decode(errors="replace").strip()}
        if rep == "observed":
            cols, times = [], None
            for idx, vlist in ((ip, vr["plant"]), (ic, vr["controller"])):
                for v in vlist:
                    val, sn, tp = (ctypes.c_double * n_max)(), (ctypes.c_int64 * n_max)(), (ctypes.c_int64 * n_max)()
                    got = get_samples(obs.ptr(), idx, v, 0, n_max, val, sn, tp)
                    if got < 0:
                        raise RuntimeError("cosim_observer_slave_get_real_samples failed")
                    cols.append(np.array(val[:got], dtype=float))
                    if times is None:
                        times = np.array(tp[:got], dtype=np.int64)
                        steps = np.array(sn[:got], dtype=np.int64)
            n = min(len(c) for c in cols)
            np.savez(out_npz, t_ns=times[:n], step=steps[:n], data=np.column_stack([c[:n] for c in cols]))
        del ex
    print("LIBCOSIM_RESULT " + json.dumps(res), flush=True)


def run_libcosim(pl: dict, ct: dict, t_end: float, tmp: str, timeout: float, h: float = H,
                 modes: str = "timed,observed") -> dict:
    import importlib.util

    if importlib.util.find_spec("libcosimpy") is None:
        return {"error": "libcosimpy is not installed (pip install libcosimpy)"}
    ssp = write_ssp(pl, ct, t_end, os.path.join(tmp, f"ssp_paper_proposed_h{h:g}_T{t_end:g}"), h)
    out = os.path.join(tmp, f"libcosim_traj_h{h:g}_T{t_end:g}.npz")
    if os.path.isfile(out):
        os.unlink(out)
    vr = json.dumps({"plant": vrs(pl, PLANT_OUT), "controller": vrs(ct, CTRL_OUT)})
    cmd = [sys.executable, os.path.abspath(__file__), "--libcosim-worker", ssp, repr(t_end), repr(h), vr, out, modes]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        return {"error": f"timed out after {timeout:g} s", "stderr": (e.stderr or b"")[-2000:].decode(errors="replace")
                if isinstance(e.stderr, bytes) else (e.stderr or "")[-2000:]}
    line = [s for s in r.stdout.splitlines() if s.startswith("LIBCOSIM_RESULT ")]
    if r.returncode or not line:
        sig = f" (signal {-r.returncode})" if r.returncode < 0 else ""
        return {"error": f"libcosim subprocess exited with {r.returncode}{sig}", "stderr": r.stderr[-3000:],
                "stdout": r.stdout[-1000:]}
    res = json.loads(line[0].split(" ", 1)[1])
    res["stderr"] = r.stderr[-2000:]
    if os.path.isfile(out):
        z = np.load(out)
        res["traj"] = np.column_stack([z["t_ns"] * 1e-9, z["data"]])
        res["traj_steps"] = z["step"]
    res["ssp"] = os.path.join(ssp, "SystemStructure.ssd")
    return res


# --------------------------------------------------------------------------------------------
# comparisons, cost model


def compare(a: np.ndarray, b: np.ndarray, h: float = H) -> dict:
    """a, b: (n, 1 + 6) arrays [t, q, qd, tau] on the same time grid (matched on t)."""
    ta, tb = np.round(a[:, 0] / h).astype(np.int64), np.round(b[:, 0] / h).astype(np.int64)
    common, ia, ib = np.intersect1d(ta, tb, return_indices=True)
    x, y = a[ia, 1:], b[ib, 1:]
    d = np.abs(x - y)
    scale = np.maximum(np.max(np.abs(x), axis=0), 1e-300)  # per column: |diff| / max|value| over the run
    rel = d / scale
    col_abs = d.max(axis=0)
    first_bad = None
    bad = np.where(rel.max(axis=1) > 1e-9)[0]
    if bad.size:
        first_bad = float(common[bad[0]] * h)
    return {"n": int(common.size), "identical": bool(np.array_equal(x, y)), "max_abs": float(d.max()),
            "max_rel": float(rel.max()), "max_abs_per_col": [float(v) for v in col_abs],
            "t_first_rel_gt_1e-9": first_bad, "t_range": [float(common[0] * h), float(common[-1] * h)]}


def cost_model(pl: dict, ct: dict, n: int = 20000) -> dict:
    """us per piece of the Python loop, measured in isolation on instantiated FMUs (no profiler)."""
    from fmpy.fmi2 import FMU2Slave

    from robofmu.cosim.master import _arr, _vrarr

    out = {}
    s = FMU2Slave(guid=pl["guid"], unzipDirectory=pl["dir"], modelIdentifier=pl["mid"], instanceName="cm")
    s.instantiate(loggingOn=False)
    c = s.component
    s.fmi2SetupExperiment(c, 0, 0.0, 0.0, 1, 40.0)
    s.fmi2EnterInitializationMode(c)
    s.fmi2ExitInitializationMode(c)
    vr, buf = _vrarr(vrs(pl, PLANT_OUT)), _arr(4)
    view = np.frombuffer(buf, np.float64, 4)
    raw = s._functions["fmi2GetReal"]
    data = np.zeros((n, 4))

    def best(fn):
        b = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            fn()
            b = min(b, time.perf_counter() - t)
        return b / n * 1e6

    get = s.fmi2GetReal

    def f_wrapped():
        for _ in range(n):
            get(c, vr, 4, buf)

    def f_raw():
        for _ in range(n):
            raw(c, vr, 4, buf)

    def f_loop():
        for _ in range(n):
            pass

    def f_bound():
        for _ in range(n):
            if not (np.max(np.abs(view)) <= BOUND):
                raise RuntimeError

    def f_record():
        sl = slice(0, 4)
        for i in range(n):
            data[i, sl] = view

    out["empty loop iteration"] = best(f_loop)
    out["fmpy call: FMU2Slave.fmi2GetReal(c, vr, 4, buf) (method + _call + ctypes + status check)"] = best(f_wrapped)
    out["raw ctypes call: the same fmi2GetReal function pointer"] = best(f_raw)
    out["bound check: np.max(np.abs(view)) <= bound, 4 values"] = best(f_bound)
    out["record copy: data[row, slice] = view"] = best(f_record)
    s.fmi2Terminate(c)
    s.freeInstance()
    return out


def profile_summary(prof: cProfile.Profile, steps: int, top: int = 14) -> tuple[str, list]:
    st = pstats.Stats(prof)
    rows = []
    for (fn, line, name), (cc, nc, tt, ct, callers) in st.stats.items():
        rows.append((tt, ct, nc, f"{os.path.basename(fn)}:{line}({name})"))
    rows.sort(reverse=True)
    total = sum(r[0] for r in rows)
    lines = [f"{'tottime/step [us]':>18} {'share':>6} {'cumtime/step':>12} {'calls/step':>10}  function"]
    summ = []
    for tt, ct, nc, name in rows[:top]:
        lines.append(f"{tt / steps * 1e6:18.2f} {100 * tt / total:5.1f}% {ct / steps * 1e6:12.2f} {nc / steps:10.2f}  {name}")
        summ.append({"function": name, "tottime_us_per_step": tt / steps * 1e6, "share": tt / total,
                     "calls_per_step": nc / steps})
    lines.append(f"{total / steps * 1e6:18.2f} total profiled time per step (profiler overhead included)")
    return "\n".join(lines), summ


# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fmu-dir", help="directory with plant.fmu and controller_proposed.fmu (default: build_all into a temp dir)")
    ap.add_argument("--t-end", type=float, default=40.0)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing rounds; the best round per method is reported")
    ap.add_argument("--no-libcosim", action="store_true")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--no-scenario", action="store_true", help="skip the whole run_scenario call")
    ap.add_argument("--profile-seconds", type=float, default=10.0, help="simulated seconds for the cProfile run")
    ap.add_argument("--libcosim-timeout", type=float, default=300.0)
    ap.add_argument("--json", help="write the numbers to this JSON file")
    ap.add_argument("--jacobi-step", type=float, default=2e-4,
                    help="a step at which Jacobi (so libcosim) is stable, for the libcosim comparison (docs/cosim.md: 2e-4)")
    ap.add_argument("--libcosim-worker", nargs=6, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.libcosim_worker:
        ssp, t_end, h, vr, out, modes = a.libcosim_worker
        libcosim_worker(ssp, float(t_end), float(h), vr, out, modes)
        return 0

    T, R, HJ = a.t_end, max(1, a.repeats), a.jacobi_step
    K = int(round(T / H))
    tmp = tempfile.mkdtemp(prefix="bench_cosim_")
    report: dict = {"t_end": T, "h": H, "jacobi_step": HJ, "repeats": R, "runs": {}, "agreement": {}}
    runs = report["runs"]

    def rounds(methods: dict) -> dict:
        """Run every method once per round, R rounds interleaved (the machine is shared, so load drifts
        between methods less than between rounds); keep each method's best round (and round 0's trajectory)."""
        allr: dict = {k: [] for k in methods}
        for i in range(R):
            for k, (fn, key) in methods.items():
                allr[k].append(fn(i))
        out = {}
        for k, rs in allr.items():
            key = methods[k][1]
            b = dict(min(rs, key=lambda r: r[key]))
            if "traj" in rs[0]:
                b["traj"] = rs[0]["traj"]
            b["all_" + key] = [r[key] for r in rs]
            out[k] = b
        return out

    def add(name, h, r, limit=None):
        r["h"], r["limit"] = h, limit
        runs[name] = r
        return r

    try:
        fm = build_fmus(a.fmu_dir, tmp)
        pl, ct = fmu_info(fm["plant"], tmp, "plant"), fmu_info(fm["controller"], tmp, "controller")
        exe = compile_c(tmp)
        tr = lambda name: os.path.join(tmp, name + ".bin")  # noqa: E731

        # ---------------------------------------------------------------- A: the paper scenario, GS, h = 1e-3
        print(f"A: paper scenario, Gauss-Seidel, h = {H:g} s, {T:g} s = {K} steps, {R} interleaved round(s)", flush=True)
        cA = "C limit GS"
        mA = {
            cA: (lambda i: run_c(exe, pl, ct, T, "gauss-seidel", tr("c_gs") if i == 0 else None), "loop_s"),
            "fmpy master GS, no-rec": (lambda i: run_master(pl, ct, T, "gauss-seidel", "no-rec"), "loop_s"),
            "fmpy master GS, exch-rec": (lambda i: run_master(pl, ct, T, "gauss-seidel", "exch-rec"), "loop_s"),
            "fmpy master GS, Python loop, no-rec": (lambda i: run_master(pl, ct, T, "gauss-seidel", "no-rec", compiled=False), "loop_s"),
            "fmpy master GS, Python loop, exch-rec": (lambda i: run_master(pl, ct, T, "gauss-seidel", "exch-rec", compiled=False), "loop_s"),
            "raw-ctypes Python loop (reference)": (lambda i: run_raw_python(pl, ct, T), "loop_s"),
        }
        if not a.no_scenario:
            mA["fmpy master GS, run_scenario"] = (lambda i: run_scenario_whole(pl, ct, T, tmp), "total_s")
        for k, r in rounds(mA).items():
            add(k, H, r, cA)
        c_gs, m_gs = runs[cA], runs["fmpy master GS, exch-rec"]
        c_timed = run_c(exe, pl, ct, T, "gauss-seidel:timed", None)
        print("A: C and fmpy master done", flush=True)
        # libcosim at the scenario's step: Jacobi, unstable at h = 1e-3 (docs/cosim.md); run as asked
        lc1 = m_j1 = c_j1 = None
        if not a.no_libcosim:
            lc1 = run_libcosim(pl, ct, T, tmp, a.libcosim_timeout, H)
            report["libcosim_h1e-3"] = {k: v for k, v in lc1.items() if k not in ("traj", "traj_steps")}
            c_j1 = run_c(exe, pl, ct, T, "jacobi", tr("c_j1"))
            m_j1 = run_master(pl, ct, T, "jacobi", "exch-rec")
            print("A: libcosim at h = 1e-3 done", flush=True)

        # ---------------------------------------------------------------- B: Jacobi at a stable step
        lcB = None
        if not a.no_libcosim and HJ > 0:
            TB = K * HJ  # as many steps as A, for the timing rounds
            print(f"B: Jacobi, h = {HJ:g} s: timing over {TB:g} s = {K} steps ({R} interleaved rounds), "
                  f"trajectories over {T:g} s = {int(round(T / HJ))} steps", flush=True)
            cB = "C Jacobi (limit)"

            def lc_timed(i):
                x = run_libcosim(pl, ct, TB, tmp, a.libcosim_timeout, HJ, "timed")
                if "error" in x:
                    raise SystemExit(f"libcosim failed: {x['error']}\n{x.get('stderr', '')}")
                x = x["timed"]
                return {"loop_s": x["sim_s"], "total_s": x["load_s"] + x["sim_s"], "complete": x["ok"],
                        "message": x["message"], "steps": x["current_time_ns"] // int(round(HJ * 1e9))}

            mB = {
                cB: (lambda i: run_c(exe, pl, ct, TB, "jacobi", None, HJ), "loop_s"),
                "fmpy master Jacobi, no-rec": (lambda i: run_master(pl, ct, TB, "jacobi", "no-rec", h=HJ), "loop_s"),
                "fmpy master Jacobi, exch-rec": (lambda i: run_master(pl, ct, TB, "jacobi", "exch-rec", h=HJ), "loop_s"),
                "libcosim (Jacobi, numWorkerThreads=0)": (lc_timed, "loop_s"),
            }
            for k, r in rounds(mB).items():
                r.pop("traj", None)
                add(k, HJ, r, cB)
            # trajectories over the whole run (one run each)
            c_jB = run_c(exe, pl, ct, T, "jacobi", tr("c_jB"), HJ)
            m_jB = run_master(pl, ct, T, "jacobi", "exch-rec", h=HJ)
            lcB = run_libcosim(pl, ct, T, tmp, a.libcosim_timeout, HJ, "observed")
            report["libcosim_jacobi_step_40s"] = {k: v for k, v in lcB.items() if k not in ("traj", "traj_steps")}
            report["jacobi_step_40s_loop_s"] = {"C": c_jB["loop_s"], "fmpy master exch-rec": m_jB["loop_s"],
                                                "libcosim + time-series observer": lcB.get("observed", {}).get("sim_s")}
            print("B done", flush=True)

        # ---------------------------------------------------------------- table
        print()
        hdr = (f"{'method':36} {'h [s]':>7} {'steps':>6} {'loop [s]':>9} {'us/step':>8} {'/C limit':>8} "
               f"{'RTF':>6} {'whole [s]':>9}  note")
        print(hdr)
        print("-" * len(hdr))
        table = []
        for name, r in runs.items():
            loop = r["loop_s"] if "loop_s" in r else r["run_s"]  # run_scenario: Master.run (incl. instantiation)
            lim = runs[r["limit"]]
            ratio = (loop / r["steps"]) / (lim["loop_s"] / lim["steps"])
            note = "" if r.get("complete", True) else "STOPPED: " + r.get("message", "")
            if name.endswith("run_scenario"):
                note = "loop column = Master.run; whole = the run_scenario call"
            row = {"method": name, "h": r["h"], "steps": r["steps"], "loop_s": loop,
                   "us_per_step": loop / max(r["steps"], 1) * 1e6, "ratio": ratio, "rtf": r["steps"] * r["h"] / loop,
                   "total_s": r.get("total_s", r.get("process_s")), "note": note}
            table.append(row)
            print(f"{name:36} {r['h']:7.0e} {r['steps']:6d} {loop:9.3f} {row['us_per_step']:8.2f} {ratio:8.3f} "
                  f"{row['rtf']:6.1f} {row['total_s']:9.3f}  {note}")
        report["table"] = table
        print("us/step and ratio are per communication step; ratio is against the C master with the same ordering and h.\n"
              "RTF = simulated time / loop wall time. loop = from the end of initialization to termination (C, fmpy master),\n"
              "simulate_until (libcosim). whole = the whole call/process (fmpy master: Master() + run(); libcosim:\n"
              "from_ssp_file + simulate_until).")
        if lc1 is not None:
            if "error" in lc1:
                print(f"\nlibcosim at h = {H:g}: FAILED to run: {lc1['error']}\n{lc1.get('stderr', '')}")
            else:
                x = lc1["timed"]
                print(f"\nlibcosim at h = {H:g} (as the issue asks): simulate_until returned {x['ok']}, stopped at "
                      f"t = {x['current_time_ns'] * 1e-9:g} s: {x['message']!r} ({x['sim_s'] * 1e3:.1f} ms, load "
                      f"{x['load_s'] * 1e3:.1f} ms)")
                print(f"  fmpy master, Jacobi, h = {H:g}: {m_j1['message']}")
                print(f"  C master, Jacobi, h = {H:g}: {c_j1['message'] or 'completed'}")
        names = ["plant get q,qd", "ctrl set q,qd", "ctrl get tau", "plant set tau", "plant doStep", "ctrl doStep"]
        cs = c_timed["calls_s"]
        report["c_breakdown_us"] = {n: v / K * 1e6 for n, v in zip(names, cs)}
        print(f"\nC limit GS per call class (':timed' run, clock_gettime around each call; loop "
              f"{c_timed['loop_s'] / K * 1e6:.2f} us/step):\n  "
              + ", ".join(f"{n} {v / K * 1e6:.2f}" for n, v in zip(names, cs)) + " us/step")

        # ---------------------------------------------------------------- agreement
        print("\nAgreement (q[1], q[2], qd[1], qd[2], tau[1], tau[2]; rel = |diff| / max|value| of the column over the run):")
        ag = report["agreement"]
        ag[f"C GS vs fmpy master GS (h = {H:g})"] = compare(c_gs["traj"], m_gs["traj"], H)
        if lc1 is not None and "traj" in lc1:
            ag[f"C Jacobi vs fmpy master Jacobi (h = {H:g}, until the blow-up)"] = compare(c_j1["traj"], m_j1["traj"], H)
            ag[f"libcosim vs fmpy master Jacobi (h = {H:g}, until the blow-up)"] = compare(lc1["traj"], m_j1["traj"], H)
        if lcB is not None:
            ag[f"C Jacobi vs fmpy master Jacobi (h = {HJ:g})"] = compare(c_jB["traj"], m_jB["traj"], HJ)
            if "traj" in lcB:
                ag[f"libcosim vs fmpy master Jacobi (h = {HJ:g})"] = compare(lcB["traj"], m_jB["traj"], HJ)
                ag[f"libcosim vs C Jacobi (h = {HJ:g})"] = compare(lcB["traj"], c_jB["traj"], HJ)
        for k, v in ag.items():
            print(f"  {k}: n = {v['n']} (t = {v['t_range'][0]:g}..{v['t_range'][1]:g} s), bit-identical: {v['identical']}, "
                  f"max abs {v['max_abs']:.3g}, max rel {v['max_rel']:.3g}, first t with rel > 1e-9: {v['t_first_rel_gt_1e-9']}")
            print(f"      max abs per column: {', '.join(f'{x:.2g}' for x in v['max_abs_per_col'])}")

        # ---------------------------------------------------------------- profile
        if not a.no_profile:
            cm = cost_model(pl, ct)
            report["cost_model_us"] = cm
            print("\nCost of the pieces of the Python loop, in isolation (us per call, best of 3 x 20000):")
            for k, v in cm.items():
                print(f"  {v:6.3f}  {k}")
            Tp = min(a.profile_seconds, T)
            pr = run_master(pl, ct, Tp, "gauss-seidel", "exch-rec", profile=True, compiled=False)
            text, summ = profile_summary(pr["profile"], pr["steps"])
            report["profile"] = {"t_end": Tp, "top": summ}
            print(f"\ncProfile, fmpy master GS exch-rec, {Tp:g} s ({pr['steps']} steps), by own time:")
            print(text)
        if a.json:
            def clean(o):
                if isinstance(o, dict):
                    return {k: clean(v) for k, v in o.items() if k not in ("traj", "traj_steps", "profile")}
                if isinstance(o, (list, tuple)):
                    return [clean(v) for v in o]
                if isinstance(o, (np.floating, np.integer)):
                    return o.item()
                return o

            with open(a.json, "w") as fh:
                json.dump(clean(report), fh, indent=1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
