"""A PID speed controller with output saturation and back-calculation anti-windup, declared Modelica-style.

    e  = w_ref - w
    dw = (w - w_f) / T_f                    filtered derivative of the measurement (no set-point kick)
    u  = Kp e + Ki x_i - Kd dw              unsaturated command
    V  = min(max(u, V_min), V_max)          the actuator's limits
    x_i' = e + K_aw (V - u)                 integral with back-calculation: stops winding up when saturated
    w_f' = dw

Drives examples/dc_motor.py in examples/dc_motor_pid.toml.
"""
import casadi as ca

from robofmu.codegen.model import Model


def pid() -> Model:
    m = Model("pid", "PID speed controller with saturation and back-calculation anti-windup")
    Kp = m.parameter("Kp", 100.0, unit="V.s/rad", min=0.0, tunable=True, description="proportional gain")
    Ki = m.parameter("Ki", 500.0, unit="V/rad", min=0.0, tunable=True, description="integral gain")
    Kd = m.parameter("Kd", 2.0, unit="V.s2/rad", min=0.0, tunable=True, description="derivative gain")
    Tf = m.parameter("T_f", 0.01, unit="s", min=1e-6, tunable=True, description="derivative filter time constant")
    Kaw = m.parameter("K_aw", 5.0, unit="rad/(V.s)", min=0.0, tunable=True,
                      description="anti-windup back-calculation gain")
    vmin = m.parameter("V_min", -24.0, unit="V", tunable=True, description="lower actuator limit")
    vmax = m.parameter("V_max", 24.0, unit="V", tunable=True, description="upper actuator limit")
    w_ref = m.input("w_ref", 1.0, unit="rad/s", description="speed set point")
    w = m.input("w", 0.0, unit="rad/s", description="measured speed")
    xi = m.state("x_i", 0.0, unit="rad", description="integral of the speed error")
    wf = m.state("w_f", w, unit="rad/s", description="low-pass filtered speed (starts at the measurement)")
    e = w_ref - w
    dw = (w - wf) / Tf
    u = Kp * e + Ki * xi - Kd * dw
    V = ca.fmin(ca.fmax(u, vmin), vmax)
    m.der(xi, e + Kaw * (V - u))
    m.der(wf, dw)
    m.output("V", V, unit="V", description="armature voltage command (saturated)")
    m.output("e", e, unit="rad/s", description="speed error")
    m.output("saturated", ca.if_else(ca.fabs(V - u) > 0, 1.0, 0.0), description="1 while the command is limited")
    return m
