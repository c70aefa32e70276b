"""robofmu.cosim.isolate: run a Master in a child process, so an FMU that crashes cannot take the host down.

The child is forked after the Master has resolved everything (FMUs extracted, value references,
buffers), so it starts at once.  It records into arrays in shared memory (an anonymous shared mmap
made before the fork), with the number of finished rows beside them, and sends the run's outcome
back through a pipe.  If the child dies (a segmentation fault or abort in an FMU's own code, or a
kill), the parent still has every row recorded up to then and reports them as an incomplete run
whose message names the signal and the last time reached.  Ctrl-C reaches both processes; the child
stops at the next chunk of steps and reports its partial result, the parent waits for it.
"""
from __future__ import annotations

import mmap
import multiprocessing as mp
import os
import signal
import sys
import threading

import numpy as np

from .master import CosimResult, Master


class _Sink:
    def __init__(self, nrec: int, ncols: int):
        n_data = nrec * max(ncols, 1)
        size = 8 * (n_data + nrec + 1)
        self.mem = mmap.mmap(-1, size)  # MAP_SHARED | MAP_ANONYMOUS: shared with a forked child
        buf = np.frombuffer(self.mem, dtype=np.float64)
        self.data = buf[:n_data].reshape(nrec, max(ncols, 1))[:, :ncols]
        self.data[:] = np.nan
        self.times = buf[n_data:n_data + nrec]
        self.times[:] = np.nan
        self.rows = np.frombuffer(self.mem, dtype=np.int64, count=1, offset=8 * (n_data + nrec))
        self.rows[0] = 0


def _child(master: Master, sink: _Sink, conn, progress: bool):
    import faulthandler

    faulthandler.disable()  # a crash in an FMU is reported by the parent, without a C-level dump
    signal.signal(signal.SIGINT, signal.default_int_handler)  # the parent's handler is inherited by fork
    try:
        res = master.run(progress=progress, desc=os.path.basename(master.where), sink=sink)
        conn.send(("ok", res.complete, res.message, res.steps, res.wall_seconds, res.interrupted,
                   {k: v.tolist() for k, v in res.final.items()}, res.setup_failed))
    except BaseException as e:  # a bug of ours: report it rather than die silently
        conn.send(("error", False, f"{type(e).__name__}: {e}", 0, 0.0, False, {}, None))
    finally:
        conn.close()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)  # no atexit handlers, no second teardown of inherited state


def run_isolated(master: Master, progress: bool = False, while_running=None) -> CosimResult:
    """master.run() in a forked child; the same CosimResult, also when the child crashes.

    while_running(): called in this process once the child has started, for work of the parent's that
    does not depend on the result (scenario.run imports and warms up matplotlib for the figures).  It
    runs in the main thread, so nothing it starts is running when the parent forks again later; Ctrl-C
    is held for the child meanwhile (on_sigint), and an exception it raises is ignored (whatever it
    prepares is done again where it is needed, and fails there with a report)."""
    if not sys.platform.startswith("linux"):  # pragma: no cover - fork is the mechanism
        return master.run(progress=progress)
    nrec = master.K // master.record_every + 1 + (1 if master.K % master.record_every else 0)
    sink = _Sink(nrec, len(master.columns))
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(master, sink, child, progress), daemon=True)
    interrupted = False
    main = threading.current_thread() is threading.main_thread()  # signal handlers: main thread only
    old = signal.getsignal(signal.SIGINT) if main else None

    def on_sigint(signum, frame):  # the child gets the same signal and stops at its next chunk
        nonlocal interrupted
        interrupted = True

    if main:
        signal.signal(signal.SIGINT, on_sigint)
    try:
        proc.start()
        child.close()
        if while_running is not None:
            try:
                while_running()
            except Exception:
                pass
        msg = None
        while msg is None:
            try:
                if parent.poll(0.2):
                    msg = parent.recv()
                elif not proc.is_alive():
                    break
            except EOFError:
                break
        proc.join()
    finally:
        if main:
            signal.signal(signal.SIGINT, old)
        for c in master._cleanups:
            c()
    rows = int(sink.rows[0])
    times, data = sink.times[:rows].copy(), sink.data[:rows].copy()
    if msg is not None and msg[0] == "ok":
        _, complete, message, steps, wall, child_int, final, setup_failed = msg
        res = CosimResult(times, data, list(master.columns), complete, message, steps, wall, master.h,
                          master.ordering, dict(master.units), child_int or interrupted,
                          {k: np.asarray(v) for k, v in final.items()}, setup_failed)
        if interrupted and complete:
            res.interrupted = True
        return res
    if msg is not None:
        raise RuntimeError(f"co-simulation process failed: {msg[2]}")
    code = proc.exitcode
    how = f"signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
    t_last = f"{times[-1]:.10g} s" if rows else "the start"
    message = (f"the co-simulation process died ({how}) after t = {t_last}: an FMU crashed in its own code "
               f"(partial results kept)")
    if interrupted:
        message = f"interrupted (Ctrl-C) after t = {t_last}"
    steps = int(round((times[-1] - master.t0) / master.h)) if rows else 0
    return CosimResult(times, data, list(master.columns), False, message, steps, 0.0, master.h, master.ordering,
                       dict(master.units), interrupted)
