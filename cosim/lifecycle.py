"""robofmu.cosim.lifecycle: how a run ends when a signal comes.

A run (cosim/run.py `run`, `robofmu run`) passes through phases:

    loading    the scenario file, --set, the output folder
    building   FMUs built (worker pool) or taken from the cache, the graph checked against them, the
               step and stability checks (a forked child)
    stepping   the co-simulation, in the isolated child process (cosim/isolate.py)
    writing    the results table(s) and the metrics
    figures    waiting for the drawing processes (cosim/plots.py)

and ends when the final summary.json is written (the *commit*).  SIGINT (a terminal's Ctrl-C reaches
the whole foreground process group, `kill -INT` one process), SIGTERM (kill, systemd, Kubernetes,
Slurm: usually the one process they started) and SIGHUP (the terminal went away) all end a run the
same way (Guard):

* the first signal is passed on to every descendant process (of a run inside a Python program: those
  started since the run began), so that one sent to this process alone reaches the simulation child,
  the drawing and pool workers and their compilers as a terminal's does;
* in loading, building and figures the work stops at once (Stopped, a KeyboardInterrupt, is raised in
  the main thread); in stepping the child stops after its current chunk of steps, or is killed after
  GRACE seconds, and every row it recorded is kept; in writing the tables being written are finished;
* summary.json then says status "interrupted", complete false, the phase and the signal, and the
  process exits with 128 + the signal number (130 SIGINT, 143 SIGTERM, 129 SIGHUP);
* further signals while that happens are ignored (a second Ctrl-C loses nothing); after the commit a
  signal ends the process at once with the exit code summary.json states (`robofmu run`), or goes to
  the handlers the caller had (a run inside a Python program, whose handlers are restored then).

A signal that is ignored when the guard is installed (SIGINT of a job started with `&` from a script,
SIGHUP under nohup) stays ignored, in this process and in its children.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
GRACE = 0.5  # s a simulation child has to stop after a signal before it is killed (its rows are kept)

PHASES = {"loading": "loading the scenario", "building": "building and checking the FMUs",
          "stepping": "simulating", "writing": "writing the results", "figures": "drawing the figures"}


class Stopped(KeyboardInterrupt):
    """The run was stopped by a signal (a KeyboardInterrupt, so that every `except KeyboardInterrupt` treats
    SIGTERM and SIGHUP as it treats Ctrl-C)."""

    def __init__(self, signum: int):
        super().__init__(signal_name(signum))
        self.signum = int(signum)


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def signal_number(name: str) -> int:
    return int(signal.Signals[name])


def exit_code(signum: int) -> int:
    """The shell's convention for a process ended by a signal: 128 + its number."""
    return 128 + int(signum)


_active: "Guard | None" = None


def current() -> "Guard | None":
    """The guard of this process (None in a forked child that inherited its parent's)."""
    g = _active
    return g if g is not None and g.pid == os.getpid() else None


class Guard:
    """The signal handlers of one run (module docstring).  Use `guard()`."""

    def __init__(self, exits: bool = False):
        self.pid = os.getpid()
        self.exits = exits  # after the commit a signal ends the process (os._exit with the committed code)
        self.phase, self.raising = "loading", True
        self.signum: int | None = None
        self.phase_at_signal: str | None = None
        self.at: float | None = None  # time.monotonic() of the signal
        self.committed, self.code = False, 0
        self.on_phase = None  # callback(phase) when a phase starts (summary.json "running" with the phase)
        self._old: dict = {}
        self._prev = None
        self._foreign: set = set()

    # -- installing ----------------------------------------------------------------------------

    def install(self) -> "Guard":
        global _active
        if threading.current_thread() is not threading.main_thread():
            return self  # signal handlers are the main thread's: nothing to install
        for s in SIGNALS:
            old = signal.getsignal(s)
            if old == signal.SIG_IGN:  # ignored on purpose (a background job, nohup): stays so
                continue
            self._old[s] = old
            signal.signal(s, _handler)
        if self.exits:  # the whole process is the run's (the command line)
            quiet_unraisable()
        else:  # a run inside a program: its processes from before the run are not the run's to signal
            self._foreign = set(descendants())
        self._prev, _active = _active, self
        return self

    def uninstall(self) -> None:
        global _active
        for s, old in self._old.items():
            signal.signal(s, old if old is not None else signal.SIG_DFL)
        self._old = {}
        if _active is self:
            _active = self._prev

    @property
    def handled(self) -> tuple:
        """The signals this guard handles (the others are ignored or were never ours)."""
        return tuple(self._old)

    # -- phases ---------------------------------------------------------------------------------

    def enter(self, phase: str, raising: bool = True) -> None:
        """Start a phase.  raising: a signal raises Stopped at once (else it is only recorded, and the code
        of the phase looks at `signum` where it can stop).  A signal that came before raises now."""
        self.phase, self.raising = phase, raising
        if raising:
            self.check()
        if self.on_phase is not None and self.signum is None:
            self.on_phase(phase)

    def check(self) -> None:
        """Raise Stopped if a signal has come (for the points where a deferred phase can stop)."""
        if self.signum is not None and not self.committed:
            raise Stopped(self.signum)

    def commit(self, code: int) -> None:
        """The final summary.json is written; `code` is the exit status it stands for."""
        self.committed, self.code = True, int(code)
        if not self.exits:
            self.uninstall()  # a run inside a program: its own handlers again

    def adopt(self, signum: int | None, phase: str) -> None:
        """Take a signal that reached one of the run's processes but not this one (the simulation child, a
        drawing process) as the run's own, unless one came here first."""
        if signum is not None and self.signum is None and not self.committed:
            self.signum, self.phase_at_signal, self.at = int(signum), phase, time.monotonic()

    @property
    def stopping(self) -> bool:
        return self.signum is not None

    def since(self) -> float | None:
        """Seconds since the signal."""
        return None if self.at is None else time.monotonic() - self.at


def _handler(signum, frame):
    g = _active
    if g is None or g.pid != os.getpid():
        # a forked process that kept the parent's handler (a pool worker): end, as the default action would
        os._exit(exit_code(signum))
    if g.committed:
        if g.exits:
            os._exit(g.code)
        return
    if g.signum is not None:  # a second signal: the first one is being handled
        return
    g.signum, g.phase_at_signal, g.at = int(signum), g.phase, time.monotonic()
    forward(signum, g._foreign)
    if g.raising:
        raise Stopped(signum)


@contextlib.contextmanager
def guard(exits: bool = False):
    """The process's guard if one is installed (the command line's), else a new one for the block."""
    g = current()
    if g is not None:
        yield g
        return
    g = Guard(exits=exits).install()
    try:
        yield g
    finally:
        g.uninstall()


@contextlib.contextmanager
def stops_like_ctrl_c():
    """For a command whose Ctrl-C handling is its KeyboardInterrupt path (robofmu sweep: the finished runs are
    written, the workers stopped; robofmu build: whole FMUs only): SIGTERM or SIGHUP to this process alone (a
    batch scheduler, a closed terminal) does what a terminal's Ctrl-C to the whole group does.  Every
    descendant process gets SIGINT (pool workers and their compilers stop; processes that ignore SIGINT, as
    the sweep's local workers do, go on until the command stops them), and Stopped (a KeyboardInterrupt
    naming the signal, which sets the exit code) is raised in the main thread; a later signal is ignored
    while that path runs.  A signal ignored on entry stays ignored; a forked process that inherits the
    handler ends as the default action would."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pid, seen, old = os.getpid(), [], {}

    def handler(signum, frame):
        if os.getpid() != pid:
            os._exit(exit_code(signum))
        if seen:
            return
        seen.append(signum)
        forward(signal.SIGINT)
        raise Stopped(signum)

    for s in SIGNALS:
        if s == signal.SIGINT or signal.getsignal(s) == signal.SIG_IGN:
            continue
        old[s] = signal.getsignal(s)
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


# ---------------------------------------------------------------------------------------------
# child processes


def descendants(pid: int | None = None) -> list[int]:
    """Every process below `pid` (default: this one), children before their children (Linux: /proc;
    elsewhere the multiprocessing children)."""
    pid = os.getpid() if pid is None else pid
    if not os.path.isdir("/proc/self"):  # pragma: no cover
        import multiprocessing

        return [p.pid for p in multiprocessing.active_children()] if pid == os.getpid() else []
    kids: dict = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as fh:
                stat = fh.read()
        except OSError:
            continue
        try:
            ppid = int(stat.rsplit(b")", 1)[1].split()[1])
        except (IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(0), []):
            out.append(c)
            todo.append(c)
    return out


def forward(signum: int, spare=()) -> None:
    """Send the signal to every descendant process but those in `spare` (as a terminal sends it to the whole
    group)."""
    for pid in descendants():
        if pid in spare:
            continue
        try:
            os.kill(pid, signum)
        except OSError:
            pass


@contextlib.contextmanager
def held():
    """SIGINT, SIGTERM and SIGHUP held (blocked) in this thread for the block: around a fork, so that the
    child starts with them held and takes them once its own handlers are in place (worker_signals)."""
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class WorkerSignals:
    """In a forked worker of a run: SIGINT, SIGTERM and SIGHUP raise Stopped in its main thread while it works
    (between release() and hold()); the first one is `signum`.  Make it first thing in the worker, call
    release() inside the `try` that handles Stopped (a signal that came meanwhile is raised there) and hold()
    first thing in its `finally`: the cleanup and the message to the parent are not interrupted.  A later
    signal raises again unless it comes within `again` s of the last one (the terminal's and the parent's
    copies of one signal arrive together): Python drops an exception raised inside a weakref callback or a
    __del__ ("Exception ignored in ..."), so the one the parent sends when it stops the worker must still
    stop it."""

    def __init__(self, handled=None, again: float = 0.1):
        self.signum: int | None = None
        self.working, self.again, self._last = False, again, None
        g = _active
        # the signals the parent's guard handles; the others keep what the parent had (ignored)
        self.handled = tuple(g.handled) if g is not None and g.handled else tuple(
            s for s in SIGNALS if signal.getsignal(s) != signal.SIG_IGN)
        if handled is not None:
            self.handled = tuple(handled)
        for s in self.handled:
            signal.signal(s, self._on_signal)
        quiet_unraisable()

    def release(self) -> None:
        """Take the signals the parent held across the fork (held())."""
        self.working = True
        if hasattr(signal, "pthread_sigmask"):
            signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)

    def _on_signal(self, signum, frame):
        if self.signum is None:
            self.signum = int(signum)
        now = time.monotonic()
        if self.working and (self._last is None or now - self._last > self.again):
            self._last = now
            raise Stopped(signum)

    def hold(self) -> None:
        """No more signals in this process (before it reports to its parent)."""
        self.working = False
        if hasattr(signal, "pthread_sigmask"):
            signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)


def quiet_unraisable() -> None:
    """A signal's Stopped that Python drops (it was raised in a weakref callback or a __del__) prints no
    "Exception ignored in ..." traceback; any other exception still does."""
    default = sys.unraisablehook
    if getattr(default, "_robofmu", False):
        return

    def hook(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            return
        default(unraisable)

    hook._robofmu = True
    sys.unraisablehook = hook


def die_with_parent(parent_pid: int, signum: int = signal.SIGKILL) -> None:
    """Linux: this process gets `signum` when its parent ends, even by SIGKILL (prctl PR_SET_PDEATHSIG), so
    that a killed run leaves no orphan; it ends now if the parent is already gone."""
    if not sys.platform.startswith("linux"):  # pragma: no cover
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signum), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # pragma: no cover
        return
    if os.getppid() != parent_pid:
        os._exit(exit_code(signum))


__all__ = ["Guard", "guard", "current", "Stopped", "SIGNALS", "GRACE", "PHASES", "signal_name", "signal_number",
           "exit_code", "descendants", "forward", "held", "WorkerSignals", "die_with_parent"]
