"""Fixtures shared by the test files."""
import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def fmu_cache(tmp_path_factory):
    """One FMU cache for the session ($ROBOFMU_CACHE; the stability analyses and the compiled master go
    beside it): the paper's FMUs are built once, not once per test file, and nothing lands in ~/.cache.
    Entries are keyed by robofmu's sources and the build table, so sharing them is what a user's cache
    does; a test that damages an entry uses its own cache directory."""
    d = tmp_path_factory.getbasetemp() / "fmucache"
    d.mkdir(exist_ok=True)
    old = os.environ.get("ROBOFMU_CACHE")
    os.environ["ROBOFMU_CACHE"] = str(d)
    yield str(d)
    if old is None:
        os.environ.pop("ROBOFMU_CACHE", None)
    else:
        os.environ["ROBOFMU_CACHE"] = old


@pytest.fixture(scope="session")
def toys(tmp_path_factory):
    """The toy plant and controller FMUs, built once per test session."""
    import toy_blocks as tb

    root = tmp_path_factory.getbasetemp() / "toys"
    root.mkdir(exist_ok=True)
    return tb.built_toys(str(root))


@pytest.fixture(scope="session")
def paper_runs():
    """The 40 s paper loop for both controllers, monolithic (CVODES, rtol 1e-10): ~40 s of CPU, once per
    session. {kind: (ClosedLoop, Trajectory, signals)}."""
    from robofmu.robots.config import BuildConfig
    from robofmu.robots.reference import closed_loop_signals, paper_loop, simulate_cvodes

    cfg = BuildConfig()
    out = {}
    for kind in ("proposed", "comparison"):
        cl = paper_loop(cfg, kind)
        tr = simulate_cvodes(cl, 40.0, 1e-3)
        out[kind] = (cl, tr, closed_loop_signals(cl, tr))
    return out
