"""Every signal ends a `robofmu run` the same way (cosim/lifecycle.py): SIGINT, SIGTERM and SIGHUP, sent the way
a terminal sends them (to the whole process group) and the way a scheduler does (to the one process), in each
phase (loading, building, stepping, writing, figures): the exit code is 128 + the signal, summary.json says
"interrupted" with the phase and the signal, every completed step is in the table, no process of the run is
left and no temporary file.  SIGINT to the group is sent twice (Ctrl-C pressed again while the first one is
handled).  Also: a simulation child that does not stop, a signal to the child alone, SIGKILL while the figures
are saved, an ignored signal (nohup), a closed stdout.

The phases are found from the run's own output (its stderr lines and summary.json "phase"); where a phase is
too short to hit, the test makes it last by patching one function in the run's process (INJECT), which then
says on stderr that it has been reached.  Runs of one phase start together, so the 6 combinations of a phase
cost about the time of one."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from robofmu.cosim.lifecycle import descendants
from robofmu.cosim.results import read_results

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PID = os.path.join(ROOT, "examples", "dc_motor_pid.toml")
SIGS = [("SIGINT", 130), ("SIGTERM", 143), ("SIGHUP", 129)]
HOWS = ["group", "process"]

# patches applied in the run's process before the CLI starts (argv[1] says which); each announces "PHASE <x>" on
# stderr once the phase is reached, then holds it
INJECT = r'''
import os, signal, sys, time
# what a terminal's foreground job has (a script's `&` job would have SIGINT ignored), or the ignored ones asked for
for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
    signal.signal(s, signal.SIG_IGN if str(int(s)) in os.environ.get("IGNORE", "").split(",") else signal.SIG_DFL)
what = sys.argv[1]
def announce():
    sys.stderr.write(f"PHASE {what}\n"); sys.stderr.flush()
if what == "loading":
    from robofmu.cosim import run as R
    def slow_parse(p, orig=R.parse_scenario):
        announce(); time.sleep(60); return orig(p)
    R.parse_scenario = slow_parse
elif what == "building":  # the builds (in the pool's worker processes) hold until they are stopped
    from robofmu.cosim import fmucache
    def slow_build(*a, **k):
        announce(); time.sleep(60)
    fmucache.build_model_file = slow_build
    fmucache.prebuild_wrapper = lambda *a, **k: None
elif what == "checking":  # the stability check (in its forked child) holds until it is stopped
    from robofmu.cosim import analysis
    def slow_check(*a, **k):
        announce(); time.sleep(60)
    analysis.quick_check = slow_check
    analysis.cached_check = lambda *a, **k: None  # a verdict cached by an earlier run would skip the child
elif what in ("writing", "writing-1s"):  # the table is written once a signal has come (or after 1 s)
    from robofmu.cosim import lifecycle, results
    def slow_parquet(*a, orig=results.write_parquet, **k):
        announce()
        g, t = lifecycle.current(), time.time()
        while g.signum is None and time.time() - t < (1.0 if what == "writing-1s" else 60):
            time.sleep(0.01)
        time.sleep(0.3)  # room for a second signal while the table is written
        return orig(*a, **k)
    results.write_parquet = slow_parquet
elif what == "figures":  # every figure but the motor's is stuck while its temporary file is written
    from matplotlib.figure import Figure
    def slow_savefig(self, fname, *a, orig=Figure.savefig, **k):
        title = self._suptitle.get_text() if self._suptitle is not None else ""
        if isinstance(fname, str) and fname.endswith(".png") and "instance motor" not in title:
            open(fname, "w").write("partial")
            announce(); time.sleep(60)
        return orig(self, fname, *a, **k)
    Figure.savefig = slow_savefig
sys.argv = ["robofmu"] + sys.argv[2:]
from robofmu.cli import main
sys.exit(main())
'''


class Run:
    """A `robofmu run` in its own session (its pid is the process group's), stderr read as it comes."""

    def __init__(self, args, cache, inject="none", stdout=subprocess.PIPE, ignore=()):
        self.p = subprocess.Popen([sys.executable, "-c", INJECT, inject, "run", *args], stdout=stdout,
                                  stderr=subprocess.PIPE, text=True, start_new_session=True,
                                  env={**os.environ, "ROBOFMU_CACHE": cache,
                                       "IGNORE": ",".join(str(int(s)) for s in ignore)})
        self.lines, self.seen = [], threading.Condition()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.sent_at = None

    def _read(self):
        for line in self.p.stderr:
            with self.seen:
                self.lines.append(line)
                self.seen.notify_all()
        with self.seen:
            self.seen.notify_all()

    def wait_line(self, prefix, timeout=60):
        deadline = time.time() + timeout
        with self.seen:
            while not any(s.startswith(prefix) for s in self.lines):
                assert self.p.poll() is None or self.reader.is_alive(), "".join(self.lines)[-2000:]
                left = deadline - time.time()
                assert left > 0, f"no {prefix!r} on stderr: " + "".join(self.lines)[-2000:]
                self.seen.wait(min(left, 0.2))

    def send(self, sig, how, twice=False):
        self.sent_at = time.time()
        kill = os.killpg if how == "group" else os.kill
        kill(self.p.pid, getattr(signal, sig))
        if twice:  # the impatient user: Ctrl-C again while the first one is handled
            time.sleep(0.05)
            kill(self.p.pid, getattr(signal, sig))

    def finish(self, timeout=60):
        out = self.p.stdout.read() if self.p.stdout else ""
        self.p.wait(timeout)
        self.reader.join(10)
        self.stopped_after = time.time() - self.sent_at if self.sent_at else None
        self.stderr, self.stdout = "".join(self.lines), out
        return self.p.returncode


def wait_phase(out, phase, timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if json.loads((out / "summary.json").read_text()).get("phase") == phase:
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.01)
    raise AssertionError(f"summary.json never said phase {phase!r}")


def wait_stepping(run, cpu=0.15, timeout=60):
    """The simulation child exists and has stepped (has used `cpu` s of CPU time)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        for pid in descendants(run.p.pid):
            try:
                with open(f"/proc/{pid}/stat") as fh:
                    f = fh.read().rsplit(")", 1)[1].split()
                if (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK") >= cpu:
                    return pid
            except (OSError, IndexError, ValueError):
                pass
        time.sleep(0.02)
    raise AssertionError("the simulation child never ran")


def session_left(sid, timeout=5.0):
    """Processes of the run's session still alive (zombies, already ended, do not count)."""
    deadline = time.time() + timeout
    while True:
        left = []
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                with open(f"/proc/{d}/stat") as fh:
                    f = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(f[3]) == sid and f[0] != "Z":
                left.append((int(d), f[0]))
        if not left or time.time() > deadline:
            return left
        time.sleep(0.05)


def check_ended(run, out, phase, sig, code, stepped=None):
    """What every signal in every phase must leave: the code, summary.json, no process, no temporary file."""
    rc = run.finish()
    assert rc == code, (phase, sig, rc, run.stderr[-3000:])
    assert "Traceback" not in run.stderr and "internal error" not in run.stderr, run.stderr[-3000:]
    assert f"interrupted by {sig}" in run.stderr.strip().splitlines()[-1], run.stderr[-2000:]
    assert not session_left(run.p.pid), (phase, sig, session_left(run.p.pid, 0))
    s = json.loads((out / "summary.json").read_text())
    assert (s["status"], s["complete"], s["phase"], s["signal"]) == ("interrupted", False, phase, sig), s
    assert not [f for f in os.listdir(out) if f.startswith(".tmp-")], os.listdir(out)
    if phase in ("loading", "building"):
        assert not (out / "results.parquet").exists() and f"while {phase}" in s["message"], s
        return s, None
    t = read_results(str(out / "results.parquet"))
    assert t["_status"] == s["simulation"]
    # every recorded row is there, in order, up to the last time the summary names
    assert t["time"].size > 1 and t["time"][-1] == s["t_last"], (t["time"].size, s["t_last"])
    assert np.all(np.diff(t["time"]) > 0) and not any(np.isnan(t[c]).any() for c in t if not c.startswith("_"))
    pngs = sorted(f for f in os.listdir(out) if f.endswith(".png"))
    assert s["figures"] == pngs, (s["figures"], pngs)  # what summary.json lists is what the folder holds
    return s, t


@pytest.fixture(scope="module")
def cache(fmu_cache):
    from robofmu.cosim.run import parse_scenario, resolve_fmus

    resolve_fmus(parse_scenario(PID), fmu_cache)
    return fmu_cache


@pytest.fixture(scope="module")
def long_scenario(tmp_path_factory):
    """The PID loop for 1e5 s (1e8 steps, about a minute): long enough to be interrupted anywhere; one row per s."""
    d = tmp_path_factory.mktemp("long")
    text = open(PID).read().replace("stop_time = 5.0", "stop_time = 100000.0\noutput_interval = 1.0")
    for f in ("dc_motor.py", "pid.py", "setpoint.py"):
        text = text.replace(f'"{f}"', json.dumps(os.path.join(ROOT, "examples", f)))
    p = d / "long.toml"
    p.write_text(text)
    return str(p)


def _matrix(tmp_path, name):
    return [(sig, code, how, tmp_path / f"{name}-{sig}-{how}") for sig, code in SIGS for how in HOWS]


def _twice(sig, how):
    return sig == "SIGINT" and how == "group"  # a terminal's Ctrl-C pressed twice


@pytest.mark.parametrize("inject, phase", [("loading", "loading"), ("building", "building"),
                                           ("checking", "building"), ("writing", "writing"), ("figures", "figures")])
def test_every_signal_in_every_phase(tmp_path, cache, inject, phase):
    """building: the FMU builds in the pool's workers; checking: the stability check in its forked child."""
    cases = _matrix(tmp_path, inject)
    runs = []
    for i, (sig, code, how, out) in enumerate(cases):
        c = str(tmp_path / f"cold{i}") if inject == "building" else cache  # builds happen in an empty cache
        runs.append(Run([PID, "--out", str(out)], c, inject=inject))
    for r, (sig, code, how, out) in zip(runs, cases):
        r.wait_line(f"PHASE {inject}")
        if phase == "figures":  # the drawing processes are stuck; the run itself waits for them
            wait_phase(out, "figures")
        r.send(sig, how, twice=_twice(sig, how))
    for r, (sig, code, how, out) in zip(runs, cases):
        s, t = check_ended(r, out, phase, sig, code)
        if phase in ("writing", "figures"):  # the simulation had finished: the whole table is kept
            assert s["simulation"] == "complete" and t["time"].size == 5001 and t["time"][-1] == 5.0, s
            assert f"then interrupted by {sig}" in s["message"] and s["figures_error"], s
        if inject == "building":
            assert "building dc_motor FMU" in r.stderr


def test_every_signal_while_stepping(tmp_path, cache, long_scenario):
    cases = _matrix(tmp_path, "stepping")
    runs = [Run([long_scenario, "--out", str(out), "--no-plots", "--no-progress"], cache) for _, _, _, out in cases]
    for r, (sig, code, how, out) in zip(runs, cases):
        wait_phase(out, "stepping")
        wait_stepping(r)
        r.send(sig, how, twice=_twice(sig, how))
    for r, (sig, code, how, out) in zip(runs, cases):
        s, t = check_ended(r, out, "stepping", sig, code)
        assert s["simulation"] == "interrupted" and s["message"].startswith(f"interrupted ({sig}) at t = ")
        # the table ends where the steps the summary counts end (a row per output_interval = 1 s)
        assert 0 < s["t_last"] < 1e5 and abs(s["steps"] * s["step"] - s["t_last"]) <= 1.0 + 1e-9, s
        assert np.array_equal(t["time"], np.arange(t["time"].size, dtype=float))
        assert "was killed" not in s["message"]  # it stopped by itself, at the end of a chunk of steps
        assert r.stopped_after < 20  # the whole process, from the signal to its exit (typically 0.3 s)


def test_a_child_that_does_not_stop_is_killed_and_its_rows_kept(tmp_path, cache, long_scenario):
    """A simulation child that cannot react (here: stopped with SIGSTOP; in life an FMU stuck in its own code)
    is killed GRACE s after the run's signal; the rows it recorded are kept."""
    from robofmu.cosim.lifecycle import GRACE

    out = tmp_path / "stuck"
    r = Run([long_scenario, "--out", str(out), "--no-plots", "--no-progress"], cache)
    wait_phase(out, "stepping")
    child = wait_stepping(r)
    os.kill(child, signal.SIGSTOP)
    r.send("SIGTERM", "process")
    s, t = check_ended(r, out, "stepping", "SIGTERM", 143)
    assert "did not stop within" in s["message"] and "was killed" in s["message"], s
    assert t["time"].size > 1 and r.stopped_after >= GRACE


def test_a_signal_to_the_simulation_child_alone_stops_the_run(tmp_path, cache, long_scenario):
    out = tmp_path / "child"
    r = Run([long_scenario, "--out", str(out), "--no-plots", "--no-progress"], cache)
    wait_phase(out, "stepping")
    child = wait_stepping(r)
    r.sent_at = time.time()
    os.kill(child, signal.SIGTERM)
    check_ended(r, out, "stepping", "SIGTERM", 143)


def test_sigkill_while_saving_figures_leaves_no_process_and_the_next_run_no_temporary_file(tmp_path, cache):
    out = tmp_path / "k"
    r = Run([PID, "--out", str(out)], cache, inject="figures")
    r.wait_line("PHASE figures")
    r.send("SIGKILL", "process")
    assert r.finish() == -signal.SIGKILL
    assert not session_left(r.p.pid)  # the drawing processes end with their parent (PR_SET_PDEATHSIG)
    (out / ".tmp-abc.png").write_text("left by a run killed while saving")  # as a power cut would leave them
    (out / ".tmp-defresults.parquet").write_text("partial")
    ok = Run([PID, "--out", str(out), "--no-plots"], cache)
    assert ok.finish() == 0, ok.stderr
    assert sorted(os.listdir(out)) == ["results.parquet", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"


def test_an_ignored_signal_stays_ignored(tmp_path, cache):
    """A run under nohup (SIGHUP ignored) outlives its terminal; a background job's SIGINT is ignored too."""
    out = tmp_path / "nohup"
    r = Run([PID, "--out", str(out), "--no-plots"], cache, inject="writing-1s", ignore=(signal.SIGHUP, signal.SIGINT))
    r.wait_line("PHASE writing")
    r.send("SIGHUP", "group")
    r.send("SIGINT", "group")
    assert r.finish() == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "complete" and "signal" not in s


def test_a_closed_stdout_is_not_an_error(tmp_path, cache):
    """`robofmu run ... | head -1`: the reader is gone before the run prints; the run finishes and says so."""
    r = subprocess.Popen([sys.executable, "-m", "robofmu.cli", "run", PID, "--out", str(tmp_path / "o"), "--no-plots"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "ROBOFMU_CACHE": cache})
    r.stdout.close()
    err = r.stderr.read()
    assert r.wait(60) == 0, err
    assert "internal error" not in err and "Traceback" not in err, err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["status"] == "complete"
