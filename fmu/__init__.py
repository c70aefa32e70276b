"""robofmu.fmu: Blocks -> FMUs, FMI 2.0 or 3.0, Co-Simulation and Model Exchange (spec, build, verify). See docs/fmu.md."""
from .build import BuildResult, FmuBuildError, build_fmu
from .spec import FmuSpec, FmuVariable, make_spec
from .verify import FmuDriver, LogCapture, VerifyReport, format_report, load_slave, verify_fmu

__all__ = ["BuildResult", "FmuBuildError", "build_fmu", "FmuSpec", "FmuVariable", "make_spec", "VerifyReport",
           "format_report", "verify_fmu", "FmuDriver", "LogCapture", "load_slave"]
