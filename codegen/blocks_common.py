"""robofmu.codegen.blocks_common: fixed-step RK4 over one communication step, shared by every Block."""
from __future__ import annotations

import casadi as ca


def rk4_step(deriv: ca.Function, substeps: int, name: str = "step") -> ca.Function:
    """(t, h, x, u, p) -> x(t + h): `substeps` classic RK4 steps of h/substeps with u held.

    Written with MX calls of `deriv`, so generated C calls the derivative 4 * substeps times instead
    of inlining it.  Substep times are t + k*dt (never accumulated).
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps = {substeps!r}: must be a positive integer")
    nx = deriv.size1_in(1)
    t = ca.MX.sym("t")
    h = ca.MX.sym("h")
    x = ca.MX.sym("x", nx)
    u = ca.MX.sym("u", deriv.size1_in(2))
    p = ca.MX.sym("p", deriv.size1_in(3))
    dt = h / substeps
    xk = x
    for k in range(int(substeps)):
        tk = t + k * dt
        k1 = deriv(tk, xk, u, p)
        k2 = deriv(tk + dt / 2, xk + dt / 2 * k1, u, p)
        k3 = deriv(tk + dt / 2, xk + dt / 2 * k2, u, p)
        k4 = deriv(tk + dt, xk + dt * k3, u, p)
        xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(name, [t, h, x, u, p], [xk], ["t", "h", "x", "u", "p"], ["x_next"])
