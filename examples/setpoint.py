"""A step set point: w_ref(t) = w0 + dw H(t - t_step), a source model with no states."""
import casadi as ca

from robofmu.codegen.model import Model


def setpoint() -> Model:
    m = Model("setpoint", "step set point w_ref(t) = w0 + dw H(t - t_step)")
    w0 = m.parameter("w0", 1.0, unit="rad/s", tunable=True, description="initial set point")
    dw = m.parameter("dw", 1.0, unit="rad/s", tunable=True, description="size of the step")
    ts = m.parameter("t_step", 2.0, unit="s", tunable=True, description="time of the step")
    m.output("w_ref", w0 + dw * ca.if_else(m.time >= ts, 1.0, 0.0), unit="rad/s", description="speed set point")
    return m
