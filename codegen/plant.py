"""robofmu.codegen.plant: the manipulator M qdd + C qd + G = tau - J^T f(t) as a Block (eq. 4)."""
from __future__ import annotations

import casadi as ca
import numpy as np

from .block import Block, Signal
from .integrators import rk4_step
from .dynamics import build_arm_functions
from .errors import ModelError
from .params import ParamLayout
from .robot import Arm, arm_parameters
from .signals import SinusoidStep, paper_disturbance, signal_expression, signal_parameters

DEFAULT_Q0 = (0.1, 0.2)  # eq. (39)


def plant_block(arm: Arm, disturbance: SinusoidStep | None = None, q0=None, qd0=None, substeps: int = 1,
                name: str = "plant") -> Block:
    """The arm as a Block: x = [q, qd], u = tau, y = [q, qd, J^T f, C qd + G, f, p_ee].

    The extra outputs let a master reconstruct the paper's lumped disturbance omega (eq. 19) and the
    network's approximation error from recorded signals.  None of them depends on tau (no feedthrough).
    """
    n = arm.n
    if disturbance is None:
        disturbance = paper_disturbance() if n == 2 else SinusoidStep.zero(2)
    if disturbance.channels != 2:
        raise ModelError("disturbance", disturbance.channels, "the end-effector force of a planar arm has 2 channels (x, y)")
    q0 = np.asarray(DEFAULT_Q0 if (q0 is None and n == 2) else (q0 if q0 is not None else np.zeros(n)), dtype=float)
    qd0 = np.asarray(qd0 if qd0 is not None else np.zeros(n), dtype=float)
    for fname, v in (("q0", q0), ("qd0", qd0)):
        if v.size != n or not np.all(np.isfinite(v)):
            raise ModelError(f"plant.{fname}", v.tolist(), f"needs {n} finite values")
    fns = build_arm_functions(n)

    lay = ParamLayout()
    lay.extend(arm_parameters(arm, what="plant: "))
    lay.extend(signal_parameters(disturbance, "f", "N", "disturbance force f(t) at the end effector [x, y]"))
    lay.add("q0", q0, "rad", "initial joint angles q(0)")
    lay.add("qd0", qd0, "rad/s", "initial joint velocities qdot(0)")

    t = ca.MX.sym("t")
    x = ca.MX.sym("x", 2 * n)
    u = ca.MX.sym("u", n)
    p, v = lay.symbols(ca.MX)
    pa = ca.vertcat(v["m"], v["l"], v["lc"], v["I"], v["g"])
    q, qd = x[:n], x[n:]
    f = signal_expression(t, v, "f")
    qdd = fns.forward_dynamics(q, qd, u, f, pa)
    deriv = ca.Function("plant_deriv", [t, x, u, p], [ca.vertcat(qd, qdd)], ["t", "x", "u", "p"], ["xdot"])
    J = fns.jacobian(q, pa)
    bias = fns.coriolis(q, qd, pa) @ qd + fns.gravity(q, pa)
    y = ca.vertcat(q, qd, J.T @ f, bias, f, fns.ee_position(q, pa))
    output = ca.Function("plant_output", [t, x, u, p], [y], ["t", "x", "u", "p"], ["y"])
    init = ca.Function("plant_init", [p, u], [ca.vertcat(v["q0"], v["qd0"])], ["p", "u"], ["x0"])

    states = [Signal("q", n, "rad", "joint angles"), Signal("qd", n, "rad/s", "joint velocities")]
    inputs = [Signal("tau", n, "N.m", "joint torques", tuple([0.0] * n))]
    outputs = [
        Signal("q", n, "rad", "joint angles"),
        Signal("qd", n, "rad/s", "joint velocities"),
        Signal("tau_f", n, "N.m", "joint torque of the disturbance force, J(q)^T f(t) (enters as -J^T f)"),
        Signal("tau_bias", n, "N.m", "Coriolis, centripetal and gravity torque C(q, qd) qd + G(q)"),
        Signal("f", 2, "N", "disturbance force f(t) at the end effector"),
        Signal("p_ee", 2, "m", "end-effector position"),
    ]
    blk = Block(name, f"{n}-link planar manipulator M(q) qdd + C(q, qd) qd + G(q) = tau - J(q)^T f(t), RK4 with {substeps} substep(s) per communication step",
                states, inputs, outputs, lay.signals(), init, output, deriv, rk4_step(deriv, substeps, "plant_step"),
                options={"kind": "plant", "n": n, "substeps": int(substeps), "arm": arm.name})
    blk.check()
    blk.arm_functions = fns  # the same Functions, for post-processing and tests
    blk.layout = lay
    return blk
