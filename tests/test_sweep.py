"""Sweeps of scenario graphs on Dask: keys checked against the FMUs before anything runs; a local cluster
and a real scheduler with two worker processes give the same table; runs survive every worker being
killed; a lost scheduler and Ctrl-C keep what finished; reruns resume.  Rows are compared with direct
runs of the same scenario (robofmu run's own metrics) and with closed-form signal values."""
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from robofmu.cosim.run import parse_scenario, run
from robofmu.cosim.sweep import (LOG_NAME, RunLog, SweepError, load_sweep, plan_sweep, read_log, read_table, run_sweep,
                                 subgraph)

SCEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenarios")
PAPER = os.path.join(SCEN, "paper.toml")
BIN = os.path.dirname(sys.executable)
METRICS = ("ss_err", "rms_z1", "peak_tau", "effort", "settling_time")
SUMMARY_KEY = {"ss_err": "max_abs_z1_ss", "rms_z1": "rms_z1", "peak_tau": "peak_abs_tau", "effort": "effort_tau2",
               "settling_time": "settling_time_1e-4"}


def _sweep_file(d, body, name="sw.toml", base=PAPER):
    p = os.path.join(str(d), name)
    with open(p, "w") as fh:
        fh.write(f'[sweep]\nbase = "{base}"\n' + body)
    return p


SMALL = ('stop_time = 1.0\nstep = 1e-3\nordering = "gauss-seidel"\n'
         '[grid]\n"proposed.K1" = [20.0, 30.0]\n"proposed.K2" = [20.0, 30.0]\n')  # 4 runs of the whole paper graph
# runs of about a second of the proposed loop (keep), for the tests that kill things mid-sweep
SLOW = ('keep = ["proposed"]\nstop_time = 4.0\nstep = 2e-4\nordering = "gauss-seidel-pc"\n'
        '[grid]\n"proposed.K2" = [20.0, 22.0, 24.0, 26.0, 28.0, 30.0, 32.0, 34.0]\n')


@pytest.fixture(scope="module")
def cache(fmu_cache):
    d = fmu_cache
    plan_sweep(_sweep_file(d, SMALL), d)  # builds the paper graph's FMUs once
    return d


@pytest.fixture(scope="module")
def local(tmp_path_factory, cache):
    d = tmp_path_factory.mktemp("local")
    sw = _sweep_file(d, SMALL)
    figs = []
    rows = run_sweep(sw, str(d / "out"), workers=2, progress=False, cache_dir=cache, figures=figs)
    return sw, str(d / "out"), rows, figs


def _env(cache):
    return {**os.environ, "ROBOFMU_CACHE": cache, "PYTHONWARNINGS": "ignore"}


def _cli(args, cache, **kw):
    return subprocess.Popen([os.path.join(BIN, "robofmu"), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env(cache), **kw)


def _wait_rows(out, n, p, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline and len(read_log(out)) < n and p.poll() is None:
        time.sleep(0.05)
    assert p.poll() is None, p.communicate()
    assert len(read_log(out)) >= n


def _direct(tmp_path, name, body, cache):
    """robofmu run of a variant of the paper scenario (in memory): its summary["controllers"]."""
    p = tmp_path / f"{name}.toml"
    p.write_text(f'[scenario]\nbase = "{PAPER}"\n' + body)
    return run(str(p), None, fmu_cache_dir=cache, progress=False, quiet=True, plots=False).summary["controllers"]


def _same_metrics(row, ctrl, summary, n=2):
    for m in METRICS:
        want = summary[ctrl]["metrics"][SUMMARY_KEY[m]]
        for j in range(n):
            got = row[f"{ctrl}.{m}[{j + 1}]"]
            if want[j] is None:
                assert got == "", (ctrl, m, j, got)
            else:
                assert float(got) == want[j], (ctrl, m, j, float(got), want[j])


# ---------------------------------------------------------------------------------------------
# the sweep file and its checks


def test_subgraph_keeps_a_loop_with_its_sources():
    sc = parse_scenario(PAPER)
    assert subgraph(sc.instances, sc.connections, ["proposed"]) == ["trajectory", "disturbance", "plant_proposed", "proposed"]
    assert subgraph(sc.instances, sc.connections, ["plant_comparison"]) == \
        ["trajectory", "disturbance", "plant_comparison", "comparison"]
    # a named source pulls in everything it feeds
    assert subgraph(sc.instances, sc.connections, ["disturbance"]) == list(sc.instances)
    # a chain: src -> a -> b, src -> c; keeping b keeps a and src but not c
    conns = [("src.y", "a.u"), ("a.y", "b.u"), ("src.y", "c.u"), ("c.y", "d.u")]
    assert subgraph(dict.fromkeys(["src", "a", "b", "c", "d"]), conns, ["b"]) == ["src", "a", "b"]
    assert subgraph(dict.fromkeys(["src", "a", "b", "c", "d"]), conns, ["d"]) == ["src", "c", "d"]


def test_shipped_example_sweeps_parse():
    g = load_sweep(os.path.join(SCEN, "sweeps", "gains_grid.toml"))
    assert len(g.points) == 16 and g.kept == ["trajectory", "disturbance", "plant_proposed", "proposed"]
    assert {p["proposed.Ks"] for p in g.points} == {1.0, 2.5, 5.0, 10.0}
    mc = load_sweep(os.path.join(SCEN, "sweeps", "monte_carlo.toml"))
    assert len(mc.points) == 20 and len(mc.kept) == 6
    for key, (lo, hi) in (("plant_proposed.mass_scale", (0.7, 1.3)), ("plant_comparison.mass_scale", (0.7, 1.3)),
                          ("disturbance.scale", (0.0, 2.0))):
        vals = [p[key] for p in mc.points]
        assert all(lo <= v <= hi for v in vals) and len(set(vals)) == 20


BAD = [
    ('[grid]\n"proposed.Kss" = [1.0]\n', "grid.proposed.Kss", "did you mean Ks"),
    ('[grid]\n"plant_proposed.foo" = [1.0]\n', "grid.plant_proposed.foo", "no parameter or input 'foo'"),
    ('[grid]\n"comparison.Ks" = [1.0, 2.0]\n', "grid.comparison.Ks", "comparison has no parameter or input 'Ks'"),
    ('[grid]\n"plant.q0" = [[0.1, 0.2]]\n', "grid.plant.q0", "no instance 'plant'"),
    ('[grid]\n"proposed.K2" = ["a"]\n', "grid.proposed.K2", "finite number"),
    ('[list]\n"proposed.K2" = [[1.0, 2.0, 3.0]]\n', "list.proposed.K2", "has 2 elements"),
    ('[grid]\n"proposed.K2" = [20, 20.0, 30]\n', "grid.proposed.K2", "appears twice"),
    ('[grid]\n"proposed.K2" = [20]\n[list]\n"proposed.K2" = [30]\n', "list.proposed.K2", "also given in [grid]"),
    ('[list]\n"proposed.K1" = [1.0, 1.0]\n"proposed.K2" = [2.0, 2.0]\n', "list", "the same point"),
    ('[grid]\n"proposed.K2" = [-1.0]\n', "grid.proposed.K2", "below the minimum"),
    ('[grid]\n"proposed.q" = [0.1]\n', "grid.proposed.q", "is connected"),
    ('[grid]\n"trajectory.mass_scale" = [1.1]\n', "grid.trajectory.mass_scale", "has no parameter or input 'mass_scale'"),
    ('[grid]\n"proposed.K2" = [1.0]\n"proposed.K2[1]" = [2.0]\n', "grid.proposed.K2[1]", "same variable"),
    ('keep = ["proposed"]\n[grid]\n"comparison.K2" = [3.0]\n', "grid.comparison.K2", "not in the sub-graph"),
    ('keep = ["pid"]\n', "sweep.keep", "no instance 'pid'"),
    ('controllers = ["proposed"]\n', "sweep.controllers", "keep = [instances"),
    ('stop_time = 1.5\nstep = 1e-3\norder = 2\n', "sweep.order", "unknown key"),
    ('step = 3e-4\nstop_time = 1.0\n', "sweep.step", "must divide"),
    ('metrics = ["plant_proposed.qq"]\n', "sweep.metrics", "did you mean q"),
    ('[random]\nsamples = 3\n"plant_proposed.mass_scale" = { triangle = [0, 1] }\n', "random.plant_proposed.mass_scale",
     "uniform"),
    ('[random]\nsamples = 4\nseed = 3\n"plant_proposed.mass_scale" = { normal = [0.0, 1.0] }\n',
     "random.plant_proposed.mass_scale", "must be a number > 0 (the draw of point"),
    ('[grid]\n"build.network.levelz" = [3]\n', "grid.build.network.levelz", "levelz"),
    ('[grid]\n"proposed.build.controller.components.observr" = [false]\n',
     "grid.proposed.build.controller.components.observr", "has no part 'observr'"),
]


@pytest.mark.parametrize("body, key, reason", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_bad_key_names_the_sweep_file_before_anything_runs(tmp_path, cache, body, key, reason):
    with pytest.raises(SweepError) as e:
        plan_sweep(_sweep_file(tmp_path, body, "bad.toml"), cache)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "bad.toml") + ": " + key), msg
    assert reason in msg, msg


def test_cli_exits_2_with_one_line_and_writes_nothing(tmp_path, cache):
    sw = _sweep_file(tmp_path, '[grid]\n"comparison.Ks" = [1.0, 2.0]\n', "bad.toml")
    p = _cli(["sweep", sw, "--out", str(tmp_path / "out")], cache)
    so, se = p.communicate(timeout=120)
    assert p.returncode == 2, (so, se)
    lines = [ln for ln in se.splitlines() if ln.strip() and not ln.startswith(("building ", "using "))]  # progress
    assert len(lines) == 1 and lines[0].startswith("robofmu sweep: error: " + sw + ": grid.comparison.Ks"), se
    assert "Traceback" not in se
    assert not os.path.exists(tmp_path / "out" / "sweep.csv") and not os.path.exists(tmp_path / "out" / LOG_NAME)


# ---------------------------------------------------------------------------------------------
# local runs, metrics, storage


def test_local_sweep_records_every_run(local):
    _, out, rows, _ = local
    assert [r["status"] for r in rows] == ["ok"] * 4
    assert [(r["proposed.K1"], r["proposed.K2"]) for r in rows] == [("20.0", "20.0"), ("20.0", "30.0"), ("30.0", "20.0"),
                                                                   ("30.0", "30.0")]
    # the keys reach the proposed controller only: four different errors there, one in the comparison loop
    assert len({r["proposed.ss_err[1]"] for r in rows}) == 4
    assert len({r["comparison.ss_err[1]"] for r in rows}) == 1
    assert read_table(os.path.join(out, "sweep.csv")) == rows
    assert len(read_log(out)) == 4


def test_sweep_row_equals_a_direct_run(local, tmp_path, cache):
    _, _, rows, _ = local
    row = next(r for r in rows if r["proposed.K1"] == "20.0" and r["proposed.K2"] == "30.0")
    ref = _direct(tmp_path, "one", 'stop_time = 1.0\nstep = 1e-3\nordering = "gauss-seidel"\n'
                  '[instances.proposed.start]\nK1 = 20.0\nK2 = 30.0\n', cache)
    _same_metrics(row, "proposed", ref)
    _same_metrics(row, "comparison", ref)


def test_plots_show_each_key_and_the_grid(local):
    _, out, rows, figs = local
    names = sorted(f for f in os.listdir(out) if f.endswith(".png"))
    assert names == sorted(["sweep_proposed_K1.png", "sweep_proposed_K2.png", "heatmap_ss_err.png", "heatmap_rms_z1.png",
                            "heatmap_peak_tau.png", "heatmap_effort.png", "heatmap_settling_time.png"])
    line = figs[0]  # sweep_proposed_K1.png
    ax = line.axes[0]
    assert line.axes[-1].get_xlabel() == "proposed.K1 [1/s]" and "vs proposed.K1" in line.get_suptitle()
    assert "steady-state error max |z1| over [0.75, 1] s" in ax.get_title() and ax.get_ylabel() == "ss_err [rad]"
    # one line per controller and joint; with K2 varying too, the median over its two values
    assert ax.get_legend_handles_labels()[1] == ["proposed joint 1", "proposed joint 2", "comparison joint 1",
                                                 "comparison joint 2"]
    by_k1 = {}
    for r in rows:
        by_k1.setdefault(float(r["proposed.K1"]), []).append(float(r["proposed.ss_err[1]"]))
    x, y = ax.containers[0][0].get_data()  # the proposed joint 1 line (its bars: the smallest and largest)
    assert list(x) == [20.0, 30.0] and list(y) == [sum(by_k1[v]) / 2 for v in (20.0, 30.0)]
    heat = next(f for f in figs if "over proposed.K1 x proposed.K2" in f.get_suptitle()
                and "steady-state" in f.get_suptitle())
    ax = next(a for a in heat.axes if a.get_title() == "proposed joint 1")
    z = ax.images[0].robofmu_values  # (K2, K1) cells, the values the heat map shows
    for r in rows:
        i, j = [20.0, 30.0].index(float(r["proposed.K2"])), [20.0, 30.0].index(float(r["proposed.K1"]))
        assert z[i, j] == float(r["proposed.ss_err[1]"])
    assert ax.get_xlabel() == "proposed.K1 [1/s]" and ax.get_ylabel() == "proposed.K2 [N.m.s/rad]"


def test_failures_are_recorded_and_reruns_resume(tmp_path, cache, monkeypatch):
    body = ('keep = ["proposed"]\nstop_time = 0.5\nstep = 1e-3\nordering = "gauss-seidel"\n'
            '[list]\n"proposed.K2" = [30.0, 1e7, 20.0]\n"plant_proposed.q0" = [[0.1, 0.2], [0.1, 0.2], [0.3, 0.1]]\n')
    sw = _sweep_file(tmp_path, body)
    out = str(tmp_path / "out")
    rows = run_sweep(sw, out, workers=1, progress=False, cache_dir=cache, plots=False)
    st = {r["proposed.K2"]: r for r in rows}
    assert st["30.0"]["status"] == "ok" and st["20.0"]["status"] == "ok"
    assert st["10000000.0"]["status"] == "diverged" and "proposed" in st["10000000.0"]["message"]
    bad = st["10000000.0"]
    assert (bad["t_last"] == "" or float(bad["t_last"]) < 0.5) and "at t = " in bad["message"]
    assert bad["proposed.ss_err[1]"] == ""  # no metrics from a run that stopped
    # drop a finished run from the log: the rerun computes only that one, with the same numbers
    log = os.path.join(out, LOG_NAME)
    lines = open(log).read().splitlines(keepends=True)
    keep = [ln for ln in lines if json.loads(ln)["id"] != st["20.0"]["id"]]
    open(log, "w").write("".join(keep))
    again = {r["id"]: r for r in run_sweep(sw, out, workers=1, progress=False, cache_dir=cache, plots=False)}
    for r in rows:
        assert again[r["id"]]["proposed.ss_err[1]"] == r["proposed.ss_err[1]"]
        assert (again[r["id"]]["wall_s"] == r["wall_s"]) == (r["proposed.K2"] != "20.0")  # only that one ran again
    # a crash mid-write leaves half a line, a stale table: both are repaired, and nothing to do starts no cluster
    with open(log, "a") as fh:
        fh.write('{"id": "0123456789abcdef", "sta')
    os.unlink(os.path.join(out, "sweep.csv"))
    import distributed

    def no_cluster(*a, **k):
        raise AssertionError("a cluster was started with nothing to run")

    monkeypatch.setattr(distributed, "LocalCluster", no_cluster)
    third = run_sweep(sw, out, workers=1, progress=False, cache_dir=cache, plots=False)
    assert third == list(again.values()) == read_table(os.path.join(out, "sweep.csv"))
    assert open(log).read().endswith("\n") and len(open(log).read().splitlines()) == 3


def test_run_log_ignores_a_partial_last_line(tmp_path):
    lg = RunLog(str(tmp_path)).open()
    for i in range(3):
        lg.add({"id": f"r{i}", "status": "ok", "metrics": {"x": float(i)}})
    lg.add({"id": "r1", "status": "error", "metrics": {}})  # the latest line of an id wins
    lg.close()
    with open(tmp_path / LOG_NAME, "ab") as fh:
        fh.write(b'{"id": "r9", "status": "o')
    rows = RunLog(str(tmp_path)).rows
    assert sorted(rows) == ["r0", "r1", "r2"] and rows["r1"]["status"] == "error" and rows["r2"]["metrics"]["x"] == 2.0


def test_mass_scale_and_an_ablation_equal_runs_set_by_hand(tmp_path, cache):
    body = ('keep = ["proposed"]\nstop_time = 0.5\nstep = 1e-3\nordering = "gauss-seidel"\n'
            '[grid]\n"plant_proposed.mass_scale" = [1.0, 1.3]\n"proposed.build.controller.components.observer" = [true, false]\n')
    rows = run_sweep(_sweep_file(tmp_path, body), str(tmp_path / "out"), workers=2, progress=False, cache_dir=cache,
                     plots=False)
    assert len(rows) == 4 and {r["status"] for r in rows} == {"ok"}
    head = 'stop_time = 0.5\nstep = 1e-3\nordering = "gauss-seidel"\n'

    def row(scale, obs):
        return next(r for r in rows if r["plant_proposed.mass_scale"] == scale and
                    r["proposed.build.controller.components.observer"] == obs)

    # mass_scale = m and I of the paper's arm times 1.3 (eqs. 35-39: I_i = 0.25 m_i l_i^2), controller nominal
    m, inertia = [2.0 * 1.3, 0.85 * 1.3], [0.25 * 2.0 * 0.35**2 * 1.3, 0.25 * 0.85 * 0.31**2 * 1.3]
    ref = _direct(tmp_path, "mass", head + f'[instances.plant_proposed.start]\nm = {m}\nI = {inertia}\n', cache)
    r = row("1.3", "true")
    for j in (1, 2):
        assert float(r[f"proposed.ss_err[{j}]"]) == pytest.approx(ref["proposed"]["metrics"]["max_abs_z1_ss"][j - 1],
                                                                    rel=1e-12, abs=0)
    assert float(row("1.0", "true")["proposed.ss_err[1]"]) != float(r["proposed.ss_err[1]"])
    # the instance build key leaves the observer out of that controller's code (an ablation): the same as
    # the scenario's own build override for that instance (robots/config.py: controller.proposed.components)
    ref = _direct(tmp_path, "abl", head + '[instances.proposed.build.controller.proposed.components]\nobserver = false\n', cache)
    _same_metrics(row("1.0", "false"), "proposed", ref)
    assert row("1.0", "false")["proposed.ss_err[1]"] != row("1.0", "true")["proposed.ss_err[1]"]


def test_graph_without_loops_records_final_values(tmp_path, cache):
    scen = tmp_path / "sources.toml"
    scen.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[instances.trajectory]\nmodel = "trajectory"\n'
                    '[instances.disturbance]\nmodel = "disturbance"\n')
    sw = _sweep_file(tmp_path, 'metrics = ["disturbance.f", "trajectory.xd"]\n[grid]\n"disturbance.scale" = [0.5, 2.0]\n'
                     '[list]\n"build.disturbance.bias" = [[0.25, 0.75]]\n', base=str(scen))
    rows = run_sweep(sw, str(tmp_path / "out"), workers=1, progress=False, cache_dir=cache, plots=False)
    names = ["disturbance.f[1]", "disturbance.f[2]", "trajectory.xd[1]", "trajectory.xd[2]"]
    assert list(rows[0]) == ["id", "point", "disturbance.scale", "build.disturbance.bias", "status", "message", "t_last",
                             "wall_s", "stable", "rho", *[f"final:{n}" for n in names],
                             *[f"{st}:{n}" for st in ("min", "max", "mean", "rms") for n in names]]
    for r in rows:
        s = float(r["disturbance.scale"])
        assert r["status"] == "ok" and float(r["wall_s"]) > 0 and r["build.disturbance.bias"] == "[0.25, 0.75]"
        assert r["stable"] == "true" and float(r["rho"]) == 0.0  # no loop: nothing the coupling can destabilize
        # robots/config.py: a [disturbance] table gives the whole signal (absent terms are zero): f = scale * bias
        assert [float(r["final:disturbance.f[1]"]), float(r["final:disturbance.f[2]"])] == [s * 0.25, s * 0.75]
        # the trajectory keeps the paper's x_d = 0.14 (sin 0.5t, cos 0.5t), here at t = 1
        assert float(r["final:trajectory.xd[1]"]) == pytest.approx(0.14 * math.sin(0.5), rel=1e-14)
        assert float(r["final:trajectory.xd[2]"]) == pytest.approx(0.14 * math.cos(0.5), rel=1e-14)
        # the other statistics of each run (cosim/metrics.py: over the recorded 1 ms grid, trapezoidal means)
        for j, b in ((1, 0.25), (2, 0.75)):
            for st in ("min", "max", "mean", "rms"):
                assert float(r[f"{st}:disturbance.f[{j}]"]) == pytest.approx(s * b, rel=1e-14)
        assert float(r["min:trajectory.xd[1]"]) == 0.0
        assert float(r["max:trajectory.xd[1]"]) == pytest.approx(0.14 * math.sin(0.5), rel=1e-14)
        assert float(r["mean:trajectory.xd[1]"]) == pytest.approx(0.14 * (1 - math.cos(0.5)) / 0.5, rel=1e-6)
        assert float(r["rms:trajectory.xd[1]"]) == pytest.approx(0.14 * math.sqrt(0.5 - math.sin(1.0) / 2), rel=1e-6)


# ---------------------------------------------------------------------------------------------
# a real cluster: scheduler and two workers (with nannies) as processes on 127.0.0.1


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Cluster:
    def __init__(self):
        self.port = _free_port()
        self.addr = f"tcp://127.0.0.1:{self.port}"
        env = {**os.environ, "PYTHONWARNINGS": "ignore"}
        dev = subprocess.DEVNULL
        self.sched = subprocess.Popen([os.path.join(BIN, "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                                       str(self.port), "--no-dashboard"], stdout=dev, stderr=dev, env=env)
        self.nannies = [subprocess.Popen([os.path.join(BIN, "dask"), "worker", self.addr, "--nthreads", "1",
                                          "--no-dashboard", "--host", "127.0.0.1"], stdout=dev, stderr=dev, env=env)
                        for _ in range(2)]
        self.wait(2)

    def wait(self, n):
        from distributed import Client

        with Client(self.addr, timeout="60s") as c:
            c.wait_for_workers(n, timeout=60)
            return c.run(os.getpid)

    def worker_pids(self):
        from distributed import Client

        with Client(self.addr, timeout="30s") as c:
            return sorted(c.run(os.getpid).values())

    def stop(self):
        for p in self.nannies + [self.sched]:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
        for p in self.nannies + [self.sched]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture(scope="module")
def cluster():
    cl = _Cluster()
    yield cl
    cl.stop()


def test_distributed_sweep_gives_the_identical_table(local, cluster, tmp_path, cache):
    _, _, rows, _ = local
    sw = _sweep_file(tmp_path, SMALL)
    got = run_sweep(sw, str(tmp_path / "out"), scheduler=cluster.addr, progress=False, cache_dir=cache, plots=False)
    cols = [c for c in rows[0] if c not in ("wall_s",)]
    assert [{c: r[c] for c in cols} for r in got] == [{c: r[c] for c in cols} for r in rows]
    hosts = {e["host"] for e in read_log(str(tmp_path / "out")).values()}
    assert len(hosts) == 2  # both workers ran runs (from the FMU bytes shipped to them)


def test_losing_every_worker_at_once_loses_no_run(cluster, tmp_path, cache):
    out = str(tmp_path / "out")
    p = _cli(["sweep", _sweep_file(tmp_path, SLOW), "--out", out, "--scheduler", cluster.addr], cache)
    _wait_rows(out, 1, p)
    pids = cluster.worker_pids()
    assert len(pids) == 2
    for pid in pids:  # both at once, with runs in flight on both; the nannies start new ones
        os.kill(pid, signal.SIGKILL)
    so, se = p.communicate(timeout=300)
    assert p.returncode == 0, se
    assert "Traceback" not in se and "CancelledError" not in se, se
    rows = read_table(os.path.join(out, "sweep.csv"))
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}, rows
    assert not set(cluster.worker_pids()) & set(pids)


def test_local_cluster_survives_its_workers_and_ctrl_c_keeps_finished_runs(tmp_path, cache):
    import psutil

    sw = _sweep_file(tmp_path, SLOW)
    out = str(tmp_path / "out")
    p = _cli(["sweep", sw, "--out", out, "--workers", "2"], cache, start_new_session=True)
    _wait_rows(out, 1, p)
    workers = [c for c in psutil.Process(p.pid).children() if "spawn_main" in " ".join(c.cmdline())]
    assert len(workers) == 2
    for w in workers:  # both local workers at once; their nannies (in the client) start new ones
        os.kill(w.pid, signal.SIGKILL)
    _wait_rows(out, 3, p)
    os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    so, se = p.communicate(timeout=120)
    assert p.returncode == 130, se
    assert "Traceback" not in se and "KeyboardInterrupt" not in se and "Error" not in se, se
    assert se.strip().splitlines()[-1] == "robofmu sweep: interrupted", se
    rows = read_table(os.path.join(out, "sweep.csv"))
    done = {r["id"]: r for r in rows if r["status"] == "ok"}
    assert 3 <= len(done) < 8 and {r["status"] for r in rows} == {"ok", "pending"}, rows
    again = run_sweep(sw, out, workers=2, progress=False, cache_dir=cache, plots=False)
    assert {r["status"] for r in again} == {"ok"}
    for r in again:
        if r["id"] in done:
            assert r["wall_s"] == done[r["id"]]["wall_s"]


def test_sigterm_to_the_client_keeps_finished_runs(tmp_path, cache):
    """SIGTERM as a scheduler sends it (the client process alone): the sweep ends as after Ctrl-C, the finished
    runs in the table and the rest pending, the workers stopped, exit 143 and one line naming the signal."""
    import psutil

    sw = _sweep_file(tmp_path, SLOW)
    out = str(tmp_path / "out")
    p = _cli(["sweep", sw, "--out", out, "--workers", "2"], cache, start_new_session=True)
    _wait_rows(out, 1, p)
    kids = psutil.Process(p.pid).children(recursive=True)
    os.kill(p.pid, signal.SIGTERM)
    so, se = p.communicate(timeout=120)
    assert p.returncode == 143, se
    assert "Traceback" not in se and "Error" not in se, se
    assert se.strip().splitlines()[-1] == "robofmu sweep: interrupted by SIGTERM", se
    rows = read_table(os.path.join(out, "sweep.csv"))
    assert 1 <= sum(r["status"] == "ok" for r in rows) < 8 and {r["status"] for r in rows} == {"ok", "pending"}, rows
    _, alive = psutil.wait_procs(kids, timeout=10)
    assert not alive, alive


def test_lost_scheduler_keeps_the_table_and_a_rerun_resumes(cluster, tmp_path, cache):
    sw = _sweep_file(tmp_path, SLOW)
    out = str(tmp_path / "out")
    cluster.wait(2)
    p = _cli(["sweep", sw, "--out", out, "--scheduler", cluster.addr], cache)
    _wait_rows(out, 1, p)
    os.kill(cluster.sched.pid, signal.SIGKILL)
    so, se = p.communicate(timeout=120)
    assert p.returncode == 1, se
    assert "Traceback" not in se, se
    lost = [ln for ln in se.splitlines() if "lost the scheduler" in ln]
    assert len(lost) == 1 and cluster.addr in lost[0], se
    rows = read_table(os.path.join(out, "sweep.csv"))
    done = {r["id"]: r for r in rows if r["status"] == "ok"}
    assert len(rows) == 8 and 1 <= len(done) < 8 and {r["status"] for r in rows} == {"ok", "pending"}
    again = run_sweep(sw, out, workers=2, progress=False, cache_dir=cache, plots=False)
    assert {r["status"] for r in again} == {"ok"}
    assert all(r["wall_s"] == done[r["id"]]["wall_s"] for r in again if r["id"] in done)


def test_each_point_records_its_stability(tmp_path, cache):
    """The paper loop at 1 kHz with K2 swept (the issue's example): every point gets the spectral radius of its
    step map and a verdict; a gain the 1 ms exchange cannot carry is status "unstable", not "ok", whatever the
    simulation's numbers; the stable points agree with `robofmu analyze` of the same graph."""
    from robofmu.cosim.analysis import quick_check
    from robofmu.cosim.run import prepare

    sw = _sweep_file(tmp_path, 'keep = ["proposed"]\nstop_time = 0.5\n[grid]\n"proposed.K2" = [[20, 20], [50, 50]]\n')
    rows = run_sweep(sw, str(tmp_path / "out"), workers=1, progress=False, cache_dir=cache, plots=False)
    by = {r["proposed.K2"]: r for r in rows}
    ok, bad = by["[20, 20]"], by["[50, 50]"]
    assert ok["stable"] == "true" and float(ok["rho"]) <= 1.0 + 1e-6 and ok["status"] == "ok"
    assert bad["stable"] == "false" and float(bad["rho"]) > 1.0 and bad["status"] == "unstable", bad
    assert "stability limit" in bad["message"]
    # the same verdict as the scenario check on that graph
    sc, fmus, _ = prepare(PAPER, cache)
    sc.instances["proposed"].start["K2"] = [50, 50]
    assert quick_check(sc, fmus)["stable"] is False
