"""robofmu.codegen.pool: what every worker-process pool of robofmu shares."""
from __future__ import annotations


import contextlib
import os

_TEMPS: set = set()  # temporary files this process is writing (removed when a quiet worker is stopped)


@contextlib.contextmanager
def temporary(path: str):
    """Mark `path` as a temporary file being written for the block: a quiet worker stopped by SIGINT removes
    it before it exits (its `finally` clauses do not run: it ends with os._exit)."""
    _TEMPS.add(path)
    try:
        yield path
    finally:
        _TEMPS.discard(path)


def _exit_now():
    for p in list(_TEMPS):
        try:
            os.unlink(p)
        except OSError:
            pass
    os._exit(130)


def _stop(signum, frame):
    """SIGINT in a quiet worker: exit at once, unless it is writing a result to the parent.  A message cut short
    would leave the parent's reader (concurrent.futures' manager thread) waiting for its rest for ever, since
    the parent holds the pipe's other end too: then the worker ignores further signals and exits 0.2 s later,
    when the message is out."""
    import signal
    import threading

    f = frame
    while f is not None:
        if f.f_code.co_name == "_sendback_result":
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            t = threading.Timer(0.2, _exit_now)
            t.daemon = True
            t.start()
            return
        f = f.f_back
    _exit_now()


def quiet_worker() -> None:
    """ProcessPoolExecutor initializer: a worker that gets SIGINT exits at once with status 130.

    Ctrl-C in a terminal reaches the whole process group: without this, each idle or busy pool worker
    prints the traceback of its own KeyboardInterrupt beside the parent's one-line "interrupted".  The
    parent, which got the same signal, reports the interruption; what the workers were writing
    (FMUs, analyses, objects) goes to temporary names first (`temporary`), which the worker removes, so
    nothing half-written and no temporary file is left behind."""
    import signal

    signal.signal(signal.SIGINT, _stop)
