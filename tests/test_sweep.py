"""Sweeps: local Dask and a real scheduler with two workers give the same table; runs survive
failures and a killed worker; reruns skip finished runs."""
import csv
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from robofmu.cosim.scenario import run_scenario
from robofmu.cosim.sweep import SweepError, load_sweep, read_table, run_sweep, sweep_metrics

SCEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenarios")
BIN = os.path.dirname(sys.executable)
METRIC_COLS = ("ss_err[1]", "ss_err[2]", "rms_z1[1]", "rms_z1[2]", "peak_tau[1]", "peak_tau[2]")


def _sweep_file(tmp_path, body, name="sw.toml"):
    p = tmp_path / name
    p.write_text(f'[sweep]\nbase = "{os.path.join(SCEN, "paper.toml")}"\n' + body)
    return str(p)


SMALL = ('stop_time = 1.0\nstep = 1e-3\nordering = "gauss-seidel"\n'
         '[grid]\n"controller.K1" = [20.0, 30.0]\n"controller.K2" = [20.0, 30.0]\n')  # 4 points x 2 controllers


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory, cache):
    d = tmp_path_factory.mktemp("local")
    rows = run_sweep(_sweep_file(d, SMALL), str(d / "out"), workers=2, progress=False, cache_dir=cache)
    return d, rows


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Cluster:
    """A Dask scheduler and two single-threaded workers, separate processes on 127.0.0.1."""

    def __init__(self):
        self.port = _free_port()
        self.addr = f"tcp://127.0.0.1:{self.port}"
        env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
        self.sched = subprocess.Popen([os.path.join(BIN, "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        self.workers = [subprocess.Popen([os.path.join(BIN, "dask"), "worker", self.addr, "--nthreads", "1", "--no-nanny",
                                          "--no-dashboard", "--host", "127.0.0.1"], stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL, env=env) for _ in range(2)]
        from dask.distributed import Client

        with Client(self.addr, timeout="60s") as c:
            c.wait_for_workers(2, timeout=60)

    def stop(self):
        for p in self.workers + [self.sched]:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
        for p in self.workers + [self.sched]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)


def _by_id(rows):
    return {r["id"]: r for r in rows}


def test_local_sweep_records_every_run(local_rows):
    _, rows = local_rows
    assert len(rows) == 8
    assert {r["status"] for r in rows} == {"ok"}
    assert {(r["controller"], r["controller.K1"], r["controller.K2"]) for r in rows} == \
        {(c, k1, k2) for c in ("proposed", "comparison") for k1 in ("20.0", "30.0") for k2 in ("20.0", "30.0")}
    # the varied gains matter: four distinct steady-state errors per controller
    for c in ("proposed", "comparison"):
        assert len({r["ss_err[1]"] for r in rows if r["controller"] == c}) == 4


def test_sweep_row_equals_a_direct_run(local_rows, tmp_path, cache):
    _, rows = local_rows
    row = next(r for r in rows if r["controller"] == "proposed" and r["controller.K1"] == "20.0" and r["controller.K2"] == "30.0")
    scen = tmp_path / "one.toml"
    scen.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-3\nordering = "gauss-seidel"\n'
                    '[controllers.proposed]\nstart = { K1 = 20.0, K2 = 30.0 }\n')
    res = run_scenario(str(scen), str(tmp_path / "o"), fmu_cache_dir=cache, progress=False, quiet=True)
    m = sweep_metrics(res.signals["proposed"], 1.0)
    for k in ("ss_err", "rms_z1", "peak_tau"):
        for j in (1, 2):
            assert float(row[f"{k}[{j}]"]) == m[k][j - 1]


def test_distributed_sweep_gives_the_identical_table(local_rows, tmp_path, cache):
    _, local = local_rows
    cl = _Cluster()
    try:
        rows = run_sweep(_sweep_file(tmp_path, SMALL), str(tmp_path / "out"), scheduler=cl.addr, progress=False, cache_dir=cache)
    finally:
        cl.stop()
    a, b = _by_id(local), _by_id(rows)
    assert set(a) == set(b)
    for k in a:
        for col in METRIC_COLS + ("status",):
            assert a[k][col] == b[k][col], (k, col)


def test_killed_worker_does_not_lose_runs(tmp_path, cache):
    body = ('controllers = ["proposed"]\nstop_time = 3.0\nstep = 2e-4\n'
            '[grid]\n"controller.K2" = [20.0, 25.0, 30.0, 35.0, 40.0, 45.0]\n')
    sw = _sweep_file(tmp_path, body)
    out = tmp_path / "out"
    cl = _Cluster()
    try:
        env = {**os.environ, "ROBOFMU_CACHE": cache}
        p = subprocess.Popen([os.path.join(BIN, "robofmu"), "sweep", sw, "--out", str(out), "--scheduler", cl.addr, "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        deadline = time.time() + 240
        while time.time() < deadline and len(read_table(str(out / "sweep.csv"))) < 1 and p.poll() is None:
            time.sleep(0.2)
        assert p.poll() is None, p.communicate()
        os.kill(cl.workers[0].pid, signal.SIGKILL)  # mid-sweep: runs are in flight on both workers
        so, se = p.communicate(timeout=300)
        assert p.returncode == 0, se
    finally:
        cl.stop()
    rows = read_table(str(out / "sweep.csv"))
    assert len(rows) == 6 and {r["status"] for r in rows} == {"ok"}, rows


def test_failures_are_recorded_and_reruns_skip_done_runs(tmp_path, cache):
    body = ('controllers = ["proposed"]\nstop_time = 0.5\nstep = 1e-3\nordering = "gauss-seidel"\n'
            '[list]\n"controller.K2" = [30.0, 1e7, 20.0]\n"plant.q0" = [[0.1, 0.2], [0.1, 0.2], [0.3, 0.1]]\n')
    sw = _sweep_file(tmp_path, body)
    out = str(tmp_path / "out")
    rows = run_sweep(sw, out, workers=1, progress=False, cache_dir=cache)
    st = {r["controller.K2"]: r for r in rows}
    assert st["30.0"]["status"] == "ok" and st["20.0"]["status"] == "ok"
    assert st["10000000.0"]["status"] in ("diverged", "error") and st["10000000.0"]["message"]
    # drop one finished run; a rerun computes only that one and keeps the others untouched
    path = os.path.join(out, "sweep.csv")
    with open(path, newline="") as fh:
        kept = [r for r in csv.DictReader(fh) if r["controller.K2"] != "20.0"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(kept)
    again = _by_id(run_sweep(sw, out, workers=1, progress=False, cache_dir=cache))
    first = _by_id(rows)
    assert set(again) == set(first)
    for k, r in again.items():
        if r["controller.K2"] == "30.0":
            assert r["wall_s"] == first[k]["wall_s"]  # not rerun
        if r["controller.K2"] == "20.0":
            assert r["ss_err[1]"] == first[k]["ss_err[1]"]  # rerun, same numbers


@pytest.mark.parametrize("body, key", [
    ('[grid]\n"controller.K2" = []\n', "grid.controller.K2"),
    ('[grid]\n"wheel.K2" = [1.0]\n', "grid.wheel.K2"),
    ('colour = "red"\n', "sweep.colour"),
    ('controllers = ["pid"]\n', "sweep.controllers"),
    ('[random]\nsamples = 3\n"plant.mass_scale" = { triangle = [0, 1] }\n', "random.plant.mass_scale"),
])
def test_bad_sweep_file_names_file_and_key(tmp_path, body, key):
    with pytest.raises(SweepError) as e:
        load_sweep(_sweep_file(tmp_path, body, "bad.toml"))
    assert key in str(e.value) and "bad.toml" in str(e.value)


def test_shipped_example_sweeps_parse():
    g = load_sweep(os.path.join(SCEN, "sweeps", "gains_grid.toml"))
    assert len(g["points"]) == 16 and g["labels"] == ["proposed"]
    mc = load_sweep(os.path.join(SCEN, "sweeps", "monte_carlo.toml"))
    assert len(mc["points"]) == 20
    assert all(0.7 <= p["plant.mass_scale"] <= 1.3 for p in mc["points"])


def test_mass_scale_scales_plant_masses_and_inertias(tmp_path, cache):
    body = ('controllers = ["proposed"]\nstop_time = 0.5\nstep = 1e-3\nordering = "gauss-seidel"\n'
            '[list]\n"plant.mass_scale" = [1.3]\n')
    row = run_sweep(_sweep_file(tmp_path, body), str(tmp_path / "out"), workers=1, progress=False, cache_dir=cache)[0]
    m, inertia = [2.0 * 1.3, 0.85 * 1.3], [0.25 * 2.0 * 0.35**2 * 1.3, 0.25 * 0.85 * 0.31**2 * 1.3]
    scen = tmp_path / "one.toml"
    scen.write_text('[scenario]\nstop_time = 0.5\nstep = 1e-3\nordering = "gauss-seidel"\n'
                    f'[plant.start]\nm = {m}\nI = {inertia}\n[controllers.proposed]\n')
    res = run_scenario(str(scen), str(tmp_path / "o"), fmu_cache_dir=cache, progress=False, quiet=True)
    mm = sweep_metrics(res.signals["proposed"], 0.5)
    assert [float(row["ss_err[1]"]), float(row["ss_err[2]"])] == pytest.approx(mm["ss_err"], rel=1e-12)
    nominal = run_sweep(_sweep_file(tmp_path, body.replace("[1.3]", "[1.0]"), "nom.toml"), str(tmp_path / "nom"),
                        workers=1, progress=False, cache_dir=cache)[0]
    assert abs(float(nominal["ss_err[1]"]) - float(row["ss_err[1]"])) > 1e-6
