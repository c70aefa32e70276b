"""The command line under misuse: Ctrl-C keeps what finished (every signal in every phase of a run:
tests/test_signals.py), bad FMU files and a corrupt cache entry, exit codes, the output folder checked before
simulating, no traceback for a user mistake, the model-file, --set, start-value, verify and --urdf messages."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "scenarios", "paper.toml")
PID = os.path.join(ROOT, "examples", "dc_motor_pid.toml")


def cli(*args, env=None, timeout=600, **kw):
    e = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "robofmu.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=e, **kw)


@pytest.fixture(scope="module")
def cache(fmu_cache):
    """The session's cache with the paper's and the PID example's FMUs."""
    d = fmu_cache
    from robofmu.cosim.run import parse_scenario, resolve_fmus
    resolve_fmus(parse_scenario(PAPER), d)
    resolve_fmus(parse_scenario(PID), d)
    return d


POOL_SCRIPT = """
import os, signal, sys, time
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from robofmu.codegen.pool import quiet_worker
init = quiet_worker if sys.argv[1] == "quiet" else None
with ProcessPoolExecutor(2, mp_context=mp.get_context("fork"), initializer=init) as ex:
    busy = ex.submit(time.sleep, 30)  # one worker busy, the other idle in the pool's queue
    time.sleep(1.0)
    pids = list(ex._processes)
    for pid in pids:
        os.kill(pid, signal.SIGINT)
    try:
        busy.result(timeout=20)
    except BaseException as e:
        print(type(e).__name__)
"""


@pytest.mark.parametrize("mode", ["quiet", "default"])
def test_pool_workers_end_silently_on_ctrl_c(mode):
    """What quiet_worker is for: a terminal's Ctrl-C reaches every worker of a pool; without it the idle worker
    prints the traceback of its KeyboardInterrupt (the run's one-line message then drowns in it)."""
    r = subprocess.run([sys.executable, "-c", POOL_SCRIPT, mode], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    if mode == "quiet":
        assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr, r.stderr
        assert r.stdout.strip() == "BrokenProcessPool"  # the busy worker is gone, not finishing its job
    else:  # the behaviour it prevents, so that this test notices if Python changes it
        assert "Traceback" in r.stderr and "KeyboardInterrupt" in r.stderr


def test_ctrl_c_during_a_cold_build_is_one_line_and_leaves_only_whole_files(tmp_path):
    """Ctrl-C while the step analyses and FMU builds run in their two worker processes (an empty cache):
    exit 130 at once, the parent's one line and no traceback from it or from a worker (codegen/pool.py
    quiet_worker); every FMU in the cache is a whole archive and no temporary file passes for a result."""
    cache = tmp_path / "fmus"
    p = subprocess.Popen([sys.executable, "-m", "robofmu.cli", "run", PAPER, "--out", str(tmp_path / "out"),
                          "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, env={**os.environ, "ROBOFMU_CACHE": str(cache)})
    deadline = time.time() + 120
    while time.time() < deadline and not (tmp_path / "objects").exists():  # the pool has started working
        time.sleep(0.05)
    time.sleep(1.0)
    os.killpg(p.pid, signal.SIGINT)
    t = time.time()
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 130, (p.returncode, stderr[-2000:])
    assert time.time() - t < 10  # nobody waits for the builds and analyses to finish
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-3000:]
    assert stderr.strip().splitlines()[-1] == "robofmu run: interrupted by SIGINT while building and checking the FMUs", \
        stderr[-2000:]
    fmus = [os.path.join(d, f) for d, _, fs in os.walk(cache) for f in fs]
    assert all(zipfile.is_zipfile(f) for f in fmus if f.endswith(".fmu"))
    assert not [f for f in fmus if f.endswith(".part")]
    assert not (tmp_path / "out" / "results.parquet").exists()


def test_a_stopped_quiet_worker_removes_its_temporaries_and_never_cuts_a_result_short(tmp_path):
    """codegen/pool.py: SIGINT in a pool worker ends it at once (status 130) and removes the temporary files it
    was writing; while it writes a result to the parent (concurrent.futures' _sendback_result) it finishes
    that first (a message cut short would leave the parent's reader waiting for ever) and ends 0.2 s later."""
    part = tmp_path / "x.fmu.part"
    busy = ("import sys\nfrom robofmu.codegen import pool\n"
            f"open({str(part)!r}, 'w').close()\n"
            f"with pool.temporary({str(part)!r}):\n"
            "    pool._stop(2, sys._getframe())\n"
            "    print('not stopped')\n")
    r = subprocess.run([sys.executable, "-c", busy], capture_output=True, text=True, timeout=60)
    assert r.returncode == 130 and r.stdout == "" and not part.exists(), (r.returncode, r.stdout, r.stderr)
    sending = ("import sys, time\nfrom robofmu.codegen import pool\n"
               "def _sendback_result():\n"
               "    pool._stop(2, sys._getframe())\n"
               "    print('sent', flush=True)\n"
               "    time.sleep(30)\n"
               "_sendback_result()\n")
    t = time.time()
    r = subprocess.run([sys.executable, "-c", sending], capture_output=True, text=True, timeout=60)
    assert r.returncode == 130 and r.stdout == "sent\n", (r.returncode, r.stdout, r.stderr)
    assert time.time() - t < 20


def test_sigterm_to_robofmu_build_stops_it_as_ctrl_c_does(tmp_path):
    """SIGTERM to the `robofmu build` process alone (a batch scheduler) while its two workers build: its pool
    workers and compilers get what a terminal's Ctrl-C gives them, so it ends within seconds, exit 143, one
    line, no traceback, whole FMUs only, no process left."""
    import psutil

    out, cache = tmp_path / "out", tmp_path / "fmus"
    p = subprocess.Popen([sys.executable, "-m", "robofmu.cli", "build", "--out", str(out)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         env={**os.environ, "ROBOFMU_CACHE": str(cache)})
    deadline = time.time() + 120
    while time.time() < deadline and not (tmp_path / "objects").exists():  # the pool has started working
        time.sleep(0.05)
    time.sleep(1.0)
    kids = psutil.Process(p.pid).children(recursive=True)
    assert kids, "the build has no worker processes yet"
    os.kill(p.pid, signal.SIGTERM)
    t = time.time()
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 143, (p.returncode, stderr[-2000:])
    assert time.time() - t < 10
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-3000:]
    assert stderr.strip().splitlines()[-1] == "robofmu build: interrupted by SIGTERM", stderr[-2000:]
    files = [os.path.join(d, f) for root in (out, cache) for d, _, fs in os.walk(root) for f in fs]
    assert all(zipfile.is_zipfile(f) for f in files if f.endswith(".fmu"))
    assert not [f for f in files if f.endswith(".part")] and not (out / "build.json").exists()
    _, alive = psutil.wait_procs(kids, timeout=10)
    assert not alive, alive


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_ctrl_c_during_reference_keeps_what_was_computed(tmp_path, how):
    """Ctrl-C as a terminal sends it (the process group) and SIGTERM as a scheduler does (the process alone):
    the reference stops at the end of its running CVODES piece, writes what it computed marked interrupted
    with the signal, and exits 130 or 143."""
    out = tmp_path / "ref"
    p = subprocess.Popen([sys.executable, "-m", "robofmu.cli", "reference", "--controller", "proposed",
                          "--out", str(out), "--no-plots", "--t-end", "400"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    # building the loop takes a few seconds, then CVODES works through 10 s pieces (about 1.5 s each):
    # 400 s last a minute, so the interrupt lands inside the integration (at about t = 20-40 s)
    time.sleep(8.0)
    if how == "ctrl-c":
        os.killpg(p.pid, signal.SIGINT)
    else:
        os.kill(p.pid, signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=120)
    want = 130 if how == "ctrl-c" else 143
    assert p.returncode == want, (p.returncode, stdout, stderr[-2000:])
    assert "Traceback" not in stderr
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0].startswith("# status: interrupted")
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and not s["complete"]
    assert len(lines) > 1000  # the pieces integrated before the signal (10 s each, 1 ms rows)
    if how == "sigterm":
        assert s["signal"] == "SIGTERM" and "interrupted (SIGTERM)" in s["message"]


def _corrupt(src, dst, how):
    with zipfile.ZipFile(src) as z:
        items = [(i, z.read(i.filename)) for i in z.infolist()]
    if how == "truncated":
        data = open(src, "rb").read()
        open(dst, "wb").write(data[: len(data) // 2])
        return
    if how == "not-a-zip":
        open(dst, "w").write("this is not an FMU\n")
        return
    with zipfile.ZipFile(dst, "w") as z:
        for info, data in items:
            name = info.filename
            if how == "no-md" and name == "modelDescription.xml":
                continue
            if how == "no-binary" and name.startswith("binaries/"):
                continue
            if how == "bad-xml" and name == "modelDescription.xml":
                data = data[: len(data) // 2]
            if how == "wrong-guid" and name == "modelDescription.xml":
                txt = data.decode()
                i = txt.index('guid="{') + 7
                data = (txt[:i] + "0" + txt[i + 1:]).encode()
            z.writestr(info, data)


@pytest.mark.parametrize("how, reason", [
    ("truncated", "not a zip archive"),
    ("not-a-zip", "not a zip archive"),
    ("no-md", "no modelDescription.xml"),
    ("bad-xml", "modelDescription.xml is not valid"),
    ("no-binary", "no binary for this platform"),
    ("wrong-guid", "cannot be instantiated"),
])
def test_a_bad_prebuilt_fmu_is_a_one_line_error(tmp_path, cache, how, reason):
    from robofmu.cosim.run import parse_scenario, resolve_fmus
    good = resolve_fmus(parse_scenario(PID), cache)["motor"]
    bad = tmp_path / "motor.fmu"
    _corrupt(good, str(bad), how)
    scen = tmp_path / "s.toml"
    scen.write_text(open(PID).read().replace('model = "dc_motor.py"', f'fmu = "{bad}"')
                    .replace('model = "pid.py"', f'model = "{os.path.join(ROOT, "examples", "pid.py")}"')
                    .replace('model = "setpoint.py"', f'model = "{os.path.join(ROOT, "examples", "setpoint.py")}"'))
    r = cli("run", str(scen), "--out", str(tmp_path / "out"), env={"ROBOFMU_CACHE": cache})
    assert r.returncode == 2, (r.returncode, r.stderr)
    err = r.stderr.strip().splitlines()
    assert "Traceback" not in r.stderr and len(err) <= 2, r.stderr
    assert str(scen) in r.stderr and "instances.motor" in r.stderr and reason in r.stderr, r.stderr


def test_a_corrupt_cache_entry_is_rebuilt(tmp_path):
    cache = str(tmp_path / "cache")
    from robofmu.cosim.run import parse_scenario, resolve_fmus
    first = resolve_fmus(parse_scenario(PID), cache)
    path = first["pid"]
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 3])  # a truncated entry, as a full disk leaves it
    r = cli("run", PID, "--out", str(tmp_path / "out"), "--no-plots", env={"ROBOFMU_CACHE": cache})
    assert r.returncode == 0, r.stderr
    assert "building pid FMU" in r.stderr
    assert open(path, "rb").read() != data[: len(data) // 3] and zipfile.is_zipfile(path)


def test_exit_codes(tmp_path, cache, monkeypatch):
    env = {"ROBOFMU_CACHE": cache}
    assert cli("run", PID, "--out", str(tmp_path / "ok"), "--no-plots", env=env).returncode == 0
    bad = cli("run", PID, "--out", str(tmp_path / "x"), "--set", "pid.Kp=[1,", env=env)
    assert bad.returncode == 2 and "--set" in bad.stderr and "Traceback" not in bad.stderr
    diverge = cli("run", PID, "--out", str(tmp_path / "d"), "--no-plots", "--set", "motor.J=1e-9", env=env)
    assert diverge.returncode == 1 and json.loads((tmp_path / "d" / "summary.json").read_text())["status"] == "incomplete"
    # an internal error (a bug) is exit 3 with the traceback in a file, not on the screen
    from robofmu import cli as C

    def boom(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(C, "_cmd_run", boom)
    monkeypatch.setattr(C, "_parser", C._parser)
    p = C._parser()
    for action in p._subparsers._group_actions[0].choices.values():
        if action.prog.endswith(" run"):
            action.set_defaults(func=boom)
    monkeypatch.setattr(C, "_parser", lambda: p)
    assert C.main(["run", PID, "--out", str(tmp_path / "b")]) == 3


@pytest.mark.parametrize("target", ["file", "unwritable"])
def test_a_bad_out_fails_before_simulating(tmp_path, cache, target):
    if target == "file":
        out = tmp_path / "afile"
        out.write_text("x")
    else:
        if os.geteuid() == 0:
            pytest.skip("root can write anywhere; the folder check cannot fail")
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o500)
        out = d / "out"
    t0 = time.time()
    r = cli("run", PAPER, "--out", str(out), env={"ROBOFMU_CACHE": cache})
    assert r.returncode == 2 and str(out) in r.stderr and "Traceback" not in r.stderr
    assert time.time() - t0 < 30  # it did not simulate 40 s first
    for cmd in (["reference", "--out", str(out)], ["build", "--out", str(out)],
                ["export", os.path.join(ROOT, "examples", "dc_motor.py"), "--out", str(out)]):
        r = cli(*cmd, timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (cmd, r.stderr)


# ---------------------------------------------------------------------------------------------
# the messages of the command line's small gaps


def test_a_python_error_in_a_model_file_names_its_file_line_and_exception(tmp_path):
    src = open(os.path.join(ROOT, "examples", "dc_motor.py")).read()
    anchor = '    V = m.input("V", 0.0, unit="V", description="armature voltage")\n'
    line = src[:src.index(anchor) + len(anchor)].count("\n") + 1  # the line inserted after the anchor
    cases = {"inside.py": (src.replace(anchor, anchor + "    V = len(3)\n"), f":{line} = 'V = len(3)'",
                           "TypeError: object of type 'int' has no len()"),
             "top.py": ("x = 1\nraise ValueError('the table is missing')\n",
                        ":2 = \"raise ValueError('the table is missing')\"", "ValueError: the table is missing"),
             "args.py": ("from robofmu.codegen.model import Model\ndef args(gain):\n    return Model('a', 'b')\n",
                         ":args = 'call'", "a model function must take no arguments (it needs gain)")}
    for name, (text, where, what) in cases.items():
        f = tmp_path / name
        f.write_text(text)
        r = cli("export", f"{f}:dc_motor" if name == "inside.py" else str(f), "--out", str(tmp_path / "o"), timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (name, r.stderr)
        assert f"{f}{where}" in r.stderr and what in r.stderr, (name, r.stderr)
        if name != "args.py":
            assert "must take no arguments" not in r.stderr


def test_set_on_a_connected_input_is_refused_naming_its_source(tmp_path, cache):
    r = cli("run", PID, "--out", str(tmp_path / "o"), "--set", "pid.w=1.5", env={"ROBOFMU_CACHE": cache})
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "--set: pid.w = 1.5" in r.stderr and "motor.w -> pid.w" in r.stderr, r.stderr
    assert not (tmp_path / "o" / "results.parquet").exists()
    scen = tmp_path / "s.toml"  # the same start value in a scenario file: the same refusal, with its key
    scen.write_text(open(PID).read().replace('model = "pid.py"', f'model = "{os.path.join(ROOT, "examples", "pid.py")}"\n'
                                             "start = {w = 1.5}")
                    .replace('model = "dc_motor.py"', f'model = "{os.path.join(ROOT, "examples", "dc_motor.py")}"')
                    .replace('model = "setpoint.py"', f'model = "{os.path.join(ROOT, "examples", "setpoint.py")}"'))
    r = cli("run", str(scen), "--out", str(tmp_path / "o2"), env={"ROBOFMU_CACHE": cache})
    assert r.returncode == 2 and f"{scen}: instances.pid.start.w = 1.5" in r.stderr and "motor.w -> pid.w" in r.stderr


TYPES = """
from pythonfmu import Fmi2Causality, Fmi2Variability, Fmi2Slave, Real, Integer, Boolean, String
class Types(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.n = 3; self.on = True; self.gain = 2.0; self.y = 0.0; self.label = "idle"
        self.register_variable(Integer("n", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Boolean("on", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Real("gain", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Real("y", causality=Fmi2Causality.output))
        self.register_variable(String("label", causality=Fmi2Causality.output, variability=Fmi2Variability.discrete))
    def do_step(self, t, h):
        self.y = self.gain * self.n if self.on else 0.0
        self.label = "on" if self.on else "off"
        return True
"""


@pytest.fixture(scope="module")
def types_fmu(tmp_path_factory):
    """A PythonFMU with an Integer, a Boolean and a Real parameter and a String output."""
    d = tmp_path_factory.mktemp("types")
    (d / "Types.py").write_text(TYPES)
    r = subprocess.run([os.path.join(os.path.dirname(sys.executable), "pythonfmu"), "build", "-f", "Types.py", "-d", "."],
                       cwd=str(d), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return str(d / "Types.fmu")


def test_start_values_of_the_wrong_type_are_refused_naming_the_variable(tmp_path, types_fmu):
    from robofmu.cosim.results import read_results

    scen = tmp_path / "t.toml"
    scen.write_text(f'[scenario]\nstop_time = 0.05\nstep = 0.01\nrecord = ["t.y"]\n[instances.t]\nfmu = "{types_fmu}"\n')
    for item, why in (("t.n=true", "n is Integer: give a whole number, not true"), ("t.n=2.5", "n is Integer: whole numbers"),
                      ("t.on=1", "on is Boolean: give true or false, not 1"), ("t.gain=false", "gain is Real")):
        r = cli("run", str(scen), "--out", str(tmp_path / "o"), "--no-plots", "--set", item)
        assert r.returncode == 2 and f"--set: {item.split('=')[0]} = " in r.stderr and why in r.stderr, (item, r.stderr)
    # the right types reach the FMU: y = gain * n when on, else 0
    for sets, y in ((["t.n=4"], 8.0), (["t.on=false"], 0.0), (["t.n=5", "t.gain=0.5"], 2.5)):
        args = [a for s in sets for a in ("--set", s)]
        r = cli("run", str(scen), "--out", str(tmp_path / "o"), "--no-plots", *args)
        assert r.returncode == 0, r.stderr
        assert np.array_equal(read_results(str(tmp_path / "o" / "results.parquet"))["t.y"][1:], [y] * 5)
    # a String output asked for in record: one line naming it (the master records numbers)
    scen.write_text(scen.read_text().replace('record = ["t.y"]', 'record = ["t.y", "t.label"]'))
    r = cli("run", str(scen), "--out", str(tmp_path / "o"), "--no-plots")
    assert r.returncode == 2 and "scenario.record = 't.label'" in r.stderr and "String" in r.stderr, r.stderr


def test_verify_works_on_a_folder_of_exported_fmus(tmp_path, types_fmu):
    import shutil

    model = tmp_path / "motor.py"
    shutil.copy(os.path.join(ROOT, "examples", "dc_motor.py"), model)
    out = tmp_path / "dc"
    assert cli("export", f"{model}:dc_motor", "--out", str(out), timeout=300).returncode == 0
    man = json.loads((out / "export.json").read_text())["fmus"]["dc_motor"]
    assert man["model"] == str(model) and man["name"] == "dc_motor" and man["file"] == "dc_motor.fmu"
    r = cli("verify", str(out), timeout=300)
    assert r.returncode == 0 and "1/1 FMUs pass" in r.stdout and "dc_motor" in r.stdout, r.stdout + r.stderr
    # an FMU nobody recorded fails, saying why; a model changed since the export fails, saying so
    shutil.copy(types_fmu, out / "Types.fmu")
    model.write_text(model.read_text().replace("m.der(w, (K * i - b * w) / J)", "m.der(w, (K * i - 2 * b * w) / J)"))
    r = cli("verify", str(out), timeout=300)
    assert r.returncode == 1 and "0/2 FMUs pass" in r.stdout, r.stdout + r.stderr
    assert "Types.fmu is listed in no export.json or build.json" in r.stdout
    assert "changed since the export" in r.stdout
    r = cli("verify", str(tmp_path / "nothing-here"))
    assert r.returncode == 2 and "no such folder" in r.stderr


def test_build_urdf_of_a_folder_says_it_is_a_folder(tmp_path):
    d = tmp_path / "arm"
    d.mkdir()
    (d / "arm.urdf").write_text("<robot name='a'/>")
    r = cli("build", "--urdf", str(d), "--out", str(tmp_path / "o"), timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "is a folder" in r.stderr and str(d / "arm.urdf") in r.stderr and "ur5_like" in r.stderr, r.stderr
