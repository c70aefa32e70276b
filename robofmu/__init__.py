"""robofmu: models declared once as CasADi expressions -> verified C -> FMI 2.0/3.0 FMUs -> co-simulation.

The Python API for notebooks and scripts (docs/api.md); every function is a thin call into the stages:

    import robofmu
    res = robofmu.run("scenarios/paper.toml", stop_time=5.0)        # in memory unless out= is given
    res.summary["controllers"]["proposed"]["metrics"]["max_abs_z1_ss"]
    res.table["plant_proposed.q[1]"]                                   # numpy arrays by column
    figs = res.plot()                                                  # matplotlib Figures (no backend forced)
    robofmu.export("examples/dc_motor.py", out="out/dc")              # a Model file -> verified FMU
    ref = robofmu.reference("proposed", t_end=5.0)                    # the monolithic CVODES loop
    robofmu.build("out/fmus")                                          # the paper's FMUs
    robofmu.sweep("scenarios/sweeps/gains_grid.toml", out="out/gains")
    robofmu.analyze("scenarios/paper.toml")["orderings"]["jacobi"]["limit_s"]  # the stable step

Packages: robofmu.codegen (declarations -> Blocks -> C), robofmu.fmu (Blocks -> FMUs), robofmu.cosim
(FMU graphs -> master -> results), robofmu.robots (the robot application: arms, the paper's
controllers, the reference, the paper report).
"""
from __future__ import annotations

from ._api import Result, analyze, build, export, reference, run, sweep

try:
    from importlib.metadata import version as _version

    __version__ = _version("robofmu")
except Exception:  # pragma: no cover
    __version__ = "unknown"

__all__ = ["run", "analyze", "build", "export", "reference", "sweep", "Result", "__version__"]
