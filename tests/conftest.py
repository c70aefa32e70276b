"""Fixtures shared by the FMU test files."""
import pytest


@pytest.fixture(scope="session")
def toys(tmp_path_factory):
    """The toy plant and controller FMUs, built once per test session."""
    import toy_blocks as tb

    root = tmp_path_factory.getbasetemp() / "toys"
    root.mkdir(exist_ok=True)
    return tb.built_toys(str(root))
