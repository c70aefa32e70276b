"""robofmu.fmu: Blocks -> FMI 2.0 Co-Simulation FMUs (spec, build, verify). See docs/fmu.md."""
from .build import BuildResult, FmuBuildError, build_fmu
from .spec import FmuSpec, FmuVariable, make_spec
from .verify import VerifyReport, format_report, verify_fmu

__all__ = ["BuildResult", "FmuBuildError", "build_fmu", "FmuSpec", "FmuVariable", "make_spec", "VerifyReport",
           "format_report", "verify_fmu"]
