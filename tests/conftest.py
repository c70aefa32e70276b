"""Fixtures shared by the test files."""
import pytest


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
