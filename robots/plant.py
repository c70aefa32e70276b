"""robofmu.robots.plant: the manipulator M(q) qdd + C(q, qd) qd + G(q) = tau - J(q)^T f as a Model (eq. 4).

The disturbance force f at the end effector is an input, wired from a disturbance source (or any
other FMU) in a scenario; the arm's numbers are tunable parameters for planar chains (URDF arms
keep them in the file and get a `mass_scale` factor instead).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..codegen.errors import ModelError
from ..codegen.model import Model
from .arm import Arm, declare_arm
from .dynamics import ArmFunctions, build_arm_functions

DEFAULT_Q0 = (0.1, 0.2)  # eq. (39)


def arm_dynamics(arm) -> ArmFunctions:
    """The ArmFunctions of a planar Arm, or of a URDF arm (anything with `.functions()`)."""
    if isinstance(arm, Arm):
        return build_arm_functions(arm.n)
    return arm.functions()


def declare_arm_numbers(m: Model, arm, what: str, tunable: bool = True):
    """Declare the arm's parameters in `m`; returns (pa, scale): pa feeds the ArmFunctions, scale the mass factor."""
    if isinstance(arm, Arm):
        return declare_arm(m, arm, what, tunable), None
    scale = m.parameter("mass_scale", 1.0, min=0.0, tunable=tunable,
                        description=f"{what}factor on every link mass and inertia of the URDF (model mismatch)")
    return ca.MX(0, 1), scale


def plant_model(arm, q0=None, qd0=None, substeps: int = 1, name: str = "plant") -> Model:
    """The arm as a Model: states q, qd; inputs tau, f; outputs q, qd, tau_f = J^T f, tau_bias = C qd + G, p_ee.

    tau_f and tau_bias let a master reconstruct the paper's lumped disturbance omega (eq. 19) and the
    network's approximation error from recorded signals.  Only tau_f depends on an input (f).
    """
    fns = arm_dynamics(arm)
    n, nf = fns.n, fns.force_dim
    q0 = np.asarray(DEFAULT_Q0 if (q0 is None and n == 2) else (q0 if q0 is not None else np.zeros(n)), dtype=float)
    qd0 = np.asarray(qd0 if qd0 is not None else np.zeros(n), dtype=float)
    for fname, v in (("q0", q0), ("qd0", qd0)):
        if v.size != n or not np.all(np.isfinite(v)):
            raise ModelError(f"plant.{fname}", v.tolist(), f"needs {n} finite values")
    kind = "planar" if isinstance(arm, Arm) else "urdf"
    m = Model(name, f"{n}-joint manipulator M(q) qdd + C(q, qd) qd + G(q) = tau - J(q)^T f, RK4 with {substeps} "
                    f"substep(s) per communication step", symbolics="MX", integrator="rk4", substeps=substeps)
    pa, scale = declare_arm_numbers(m, arm, "plant: ")
    lim = getattr(arm, "limits", None)
    q0s = m.parameter("q0", q0, unit="rad", description="initial joint angles q(0)")
    qd0s = m.parameter("qd0", qd0, unit="rad/s", description="initial joint velocities qdot(0)")
    tau = m.input("tau", 0.0, size=n, unit="N.m", description="joint torques",
                  **(_bounds(lim, "effort") if lim else {}))
    f = m.input("f", 0.0, size=nf, unit="N", description="external force at the end effector in the base frame "
                                                        "(enters as -J^T f)")
    q = m.state("q", q0s, unit="rad", description="joint angles", **(_bounds(lim, "position") if lim else {}))
    qd = m.state("qd", qd0s, unit="rad/s", description="joint velocities", **(_bounds(lim, "velocity") if lim else {}))
    J = fns.jacobian(q, pa)
    if scale is None:
        qdd = fns.forward_dynamics(q, qd, tau, f, pa)
        bias = fns.coriolis(q, qd, pa) @ qd + fns.gravity(q, pa)
    else:  # M, C and G are linear in the masses and inertias
        bias = scale * (fns.coriolis(q, qd, pa) @ qd + fns.gravity(q, pa))
        qdd = fns.mass_solve(q, tau - J.T @ f - bias, pa) / scale
    m.der(q, qd)
    m.der(qd, qdd)
    m.output("q", q, unit="rad", description="joint angles")
    m.output("qd", qd, unit="rad/s", description="joint velocities")
    m.output("tau_f", J.T @ f, unit="N.m", description="joint torque of the end-effector force, J(q)^T f (enters as -J^T f)")
    m.output("tau_bias", bias, unit="N.m", description="Coriolis, centripetal and gravity torque C(q, qd) qd + G(q)")
    m.output("p_ee", fns.ee_position(q, pa), unit="m", description="end-effector position")
    m.options.update({"kind": "plant", "n": n, "arm": getattr(arm, "name", kind), "dynamics": kind})
    m.data["arm_functions"] = fns
    return m


def _bounds(lim, what: str) -> dict:
    """min/max keywords from a URDF arm's limits (lower/upper per joint; None where absent)."""
    lo, hi = lim.get(f"{what}_min"), lim.get(f"{what}_max")
    out = {}
    if lo is not None and all(v is not None for v in lo):
        out["min"] = list(lo)
    if hi is not None and all(v is not None for v in hi):
        out["max"] = list(hi)
    return out


def plant_block(arm, q0=None, qd0=None, substeps: int = 1, name: str = "plant"):
    """plant_model(...).compile(), with the ArmFunctions attached for post-processing."""
    m = plant_model(arm, q0, qd0, substeps, name)
    blk = m.compile()
    blk.arm_functions = m.data["arm_functions"]
    return blk
