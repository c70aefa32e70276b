"""robofmu.codegen.pool: what every worker-process pool of robofmu shares."""
from __future__ import annotations


def quiet_worker() -> None:
    """ProcessPoolExecutor initializer: a worker that gets SIGINT exits at once with status 130.

    Ctrl-C in a terminal reaches the whole process group: without this, each idle or busy pool worker
    prints the traceback of its own KeyboardInterrupt beside the parent's one-line "interrupted".  The
    parent, which got the same signal, reports the interruption; what the workers were writing
    (FMUs, analyses, objects) goes to temporary names first, so nothing half-written is left behind."""
    import os
    import signal

    signal.signal(signal.SIGINT, lambda *_: os._exit(130))
