"""Toy Blocks for the FMU-layer tests: small, fast, but shaped like the real ones.

toy_plant(): 2-DOF coupled damped oscillator, x = [q, qdot], u = tau, y = [q, qdot, energy],
             p = [m, k, c, kc, dist_amp, dist_freq, q0, qd0]; `step` is RK4 with 2 substeps.
             Outputs have no direct feedthrough of tau.
toy_controller(): PD + integral + a tiny adaptive "network" W (4x2 matrix state, W0 a matrix
             parameter), plus a first-order velocity observer; u = [q, qdot], y = [tau, diag];
             tau depends directly on q and qdot (feedthrough), diag[1] depends only on states.
             `step` is explicit Euler (options name it, so input interpolation is exact per stage).
toy_source(): no inputs; y = a sin(w t) + b (time only) and z = x with der(x) = y: a source whose
             output derivatives are known exactly (a w cos(w t), and y).
toy_filter(): a Model (codegen.model) with its own update equations (exponential Euler of a
             first-order lag, 3 substeps), tunable gain, a display unit and author/version metadata.
dc_motor(): examples/dc_motor.py compiled.
"""
from __future__ import annotations

import casadi as ca

from robofmu.codegen.block import Block, Signal

N = 2


def toy_plant(name: str = "toy_plant", m=(1.0, 0.5), k=(4.0, 9.0), c=(0.3, 0.2), kc=1.5,
              dist_amp=0.05, dist_freq=2.0, q0=(0.3, -0.2), qd0=(0.0, 0.1), substeps: int = 2) -> Block:
    states = [Signal("q", N, "rad", "joint angle", nominal=(1.0, 1.0)),
              Signal("qdot", N, "rad/s", "joint velocity", nominal=(2.0, 4.0))]
    inputs = [Signal("tau", N, "N.m", "joint torque", start=(0.0, 0.0), min=(-50.0, -50.0), max=(50.0, 50.0))]
    outputs = [Signal("q", N, "rad", "joint angle", display_unit="deg"),
               Signal("qdot", N, "rad/s", "joint velocity", display_unit="rpm"),
               Signal("energy", 1, "J", "mechanical energy", min=(0.0,))]
    pos = (0.0,) * N
    parameters = [
        Signal("m", N, "kg.m2", "link inertia", start=tuple(m), min=pos, nominal=(1.0, 1.0)),
        Signal("k", N, "N.m/rad", "joint stiffness", start=tuple(k), min=pos, variability="tunable"),
        Signal("c", N, "N.m.s/rad", "joint damping", start=tuple(c), min=pos, variability="tunable"),
        Signal("kc", 1, "N.m/rad", "coupling stiffness", start=(kc,), variability="tunable"),
        Signal("dist_amp", 1, "N.m", "disturbance amplitude", start=(dist_amp,), variability="tunable"),
        Signal("dist_freq", 1, "rad/s", "disturbance frequency", start=(dist_freq,), variability="tunable"),
        Signal("q0", N, "rad", "initial joint angle", start=tuple(q0), display_unit="deg"),
        Signal("qd0", N, "rad/s", "initial joint velocity", start=tuple(qd0)),
    ]
    t, h = ca.SX.sym("t"), ca.SX.sym("h")
    x, u = ca.SX.sym("x", 2 * N), ca.SX.sym("u", N)
    nP = 3 * N + 3 + 2 * N
    p = ca.SX.sym("p", nP)
    mm, kk, cc = p[0:2], p[2:4], p[4:6]
    kcc, da, df = p[6], p[7], p[8]
    q0s, qd0s = p[9:11], p[11:13]

    def f(tt, xx):
        q, qd = xx[0:2], xx[2:4]
        coup = kcc * (q[0] - q[1])
        spring = ca.vertcat(kk[0] * q[0] + coup, kk[1] * q[1] - coup)
        dist = da * ca.sin(df * tt) * ca.vertcat(1.0, -0.5)
        qdd = (u - spring - cc * qd + dist) / mm
        return ca.vertcat(qd, qdd)

    xdot = f(t, x)
    xn, tt = x, t
    hs = h / substeps
    for _ in range(substeps):
        k1 = f(tt, xn)
        k2 = f(tt + hs / 2, xn + hs / 2 * k1)
        k3 = f(tt + hs / 2, xn + hs / 2 * k2)
        k4 = f(tt + hs, xn + hs * k3)
        xn = xn + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        tt = tt + hs
    q, qd = x[0:2], x[2:4]
    energy = 0.5 * ca.sum1(mm * qd**2) + 0.5 * ca.sum1(kk * q**2) + 0.5 * kcc * (q[0] - q[1])**2
    y = ca.vertcat(q, qd, energy)
    return Block(
        name=name, description="toy 2-DOF damped oscillator plant",
        states=states, inputs=inputs, outputs=outputs, parameters=parameters,
        init=ca.Function("init", [p, u], [ca.vertcat(q0s, qd0s)], ["p", "u"], ["x0"]),
        output=ca.Function("output", [t, x, u, p], [y], ["t", "x", "u", "p"], ["y"]),
        deriv=ca.Function("deriv", [t, x, u, p], [xdot], ["t", "x", "u", "p"], ["xdot"]),
        step=ca.Function("step", [t, h, x, u, p], [xn], ["t", "h", "x", "u", "p"], ["x_next"]),
        options={"substeps": substeps, "integrator": "rk4"},
    )


def toy_controller(name: str = "toy_ctrl", Kp=(20.0, 15.0), Kd=(4.0, 3.0), Ki=(2.0, 1.0),
                   gamma=0.5, L=30.0, qref_amp=(0.5, 0.25), qref_freq=1.0) -> Block:
    nh = 4
    W0 = tuple(0.01 * (i + 1) * (-1) ** i for i in range(nh * N))
    states = [Signal("z1i", N, "rad.s", "integral of tracking error"),
              Signal("W", nh * N, "N.m", "network weights", shape=(nh, N)),
              Signal("vhat", N, "rad/s", "observed joint velocity")]
    inputs = [Signal("q", N, "rad", "measured joint angle", start=(0.0, 0.0)),
              Signal("qdot", N, "rad/s", "measured joint velocity", start=(0.0, 0.0))]
    outputs = [Signal("tau", N, "N.m", "commanded torque"), Signal("diag", 2, "", "norm of W, observer error")]
    parameters = [
        Signal("Kp", N, "N.m/rad", "proportional gain", start=tuple(Kp), variability="tunable"),
        Signal("Kd", N, "N.m.s/rad", "derivative gain", start=tuple(Kd), variability="tunable"),
        Signal("Ki", N, "N.m/(rad.s)", "integral gain", start=tuple(Ki), variability="tunable"),
        Signal("gamma", 1, "", "adaptation rate", start=(gamma,)),
        Signal("L", 1, "1/s", "observer gain", start=(L,)),
        Signal("qref_amp", N, "rad", "reference amplitude", start=tuple(qref_amp)),
        Signal("qref_freq", 1, "rad/s", "reference frequency", start=(qref_freq,)),
        Signal("W0", nh * N, "N.m", "initial network weights", start=W0, shape=(nh, N)),
    ]
    nx = N + nh * N + N
    npar = 3 * N + 2 + N + 1 + nh * N
    t, h = ca.SX.sym("t"), ca.SX.sym("h")
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", 2 * N), ca.SX.sym("p", npar)
    Kp_, Kd_, Ki_ = p[0:2], p[2:4], p[4:6]
    gam, Lo = p[6], p[7]
    amp, fr = p[8:10], p[10]
    W0s = p[11:11 + nh * N]
    z1i, Wv, vhat = x[0:2], x[2:2 + nh * N], x[2 + nh * N:]
    W = ca.reshape(Wv, nh, N)
    q, qd = u[0:2], u[2:4]

    def terms(tt):
        qref = amp * ca.sin(fr * tt)
        qdref = amp * fr * ca.cos(fr * tt)
        e = q - qref
        ed = qd - qdref
        phi = ca.tanh(ca.vertcat(q, qd))  # nh = 4 features
        return e, ed, phi

    e, ed, phi = terms(t)
    tau = -Kp_ * e - Kd_ * ed - Ki_ * z1i + ca.mtimes(W.T, phi)
    diag = ca.vertcat(ca.sqrt(ca.sumsqr(Wv) + 1e-12), ca.sum1((vhat - qd) ** 2))
    y = ca.vertcat(tau, diag)
    Wdot = -gam * ca.mtimes(phi, (ed + e).T)
    xdot = ca.vertcat(e, ca.vec(Wdot), Lo * (qd - vhat))
    x_next = x + h * xdot  # explicit Euler, inputs held over the step
    return Block(
        name=name, description="toy adaptive PD controller",
        states=states, inputs=inputs, outputs=outputs, parameters=parameters,
        init=ca.Function("init", [p, u], [ca.vertcat(ca.DM.zeros(N), W0s, u[2:4])], ["p", "u"], ["x0"]),
        output=ca.Function("output", [t, x, u, p], [y], ["t", "x", "u", "p"], ["y"]),
        deriv=ca.Function("deriv", [t, x, u, p], [xdot], ["t", "x", "u", "p"], ["xdot"]),
        step=ca.Function("step", [t, h, x, u, p], [x_next], ["t", "h", "x", "u", "p"], ["x_next"]),
        options={"nh": nh, "integrator": "euler", "substeps": 1},
    )


def toy_source(name: str = "toy_source", a=0.7, w=3.0, b=0.2) -> Block:
    """y = a sin(w t) + b (no inputs), z = x with der(x) = y, x(0) = 0; RK4, 1 substep."""
    from robofmu.codegen.integrators import rk4_step

    t, h = ca.SX.sym("t"), ca.SX.sym("h")
    x, u, p = ca.SX.sym("x", 1), ca.SX.sym("u", 0), ca.SX.sym("p", 3)
    y = p[0] * ca.sin(p[1] * t) + p[2]
    deriv = ca.Function("deriv", [t, x, u, p], [y], ["t", "x", "u", "p"], ["xdot"])
    return Block(
        name=name, description="time-only source and its integral",
        states=[Signal("x", 1, "m", "integral of y")], inputs=[],
        outputs=[Signal("y", 1, "m/s", "a sin(w t) + b"), Signal("z", 1, "m", "integral of y (the state)")],
        parameters=[Signal("a", 1, "m/s", "amplitude", start=(a,), variability="tunable"),
                    Signal("w", 1, "rad/s", "frequency", start=(w,)),
                    Signal("b", 1, "m/s", "offset", start=(b,), variability="tunable")],
        init=ca.Function("init", [p, u], [ca.DM.zeros(1)], ["p", "u"], ["x0"]),
        output=ca.Function("output", [t, x, u, p], [ca.vertcat(y, x)], ["t", "x", "u", "p"], ["y"]),
        deriv=deriv, step=rk4_step(deriv, 1, "step"), options={"integrator": "rk4", "substeps": 1},
    )


def toy_filter(name: str = "toy_filter", substeps: int = 3):
    """A Model with update equations: y' = (K u - y)/T by exponential Euler per substep."""
    from robofmu.codegen.model import Model

    m = Model(name, "first-order lag, exponential Euler", integrator="rk4", substeps=1, author="robofmu tests",
              version="2.1", license="MIT", copyright="(c) robofmu tests")
    K = m.parameter("K", 2.0, unit="1", description="gain", tunable=True, min=0.0)
    T = m.parameter("T", 0.05, unit="s", description="time constant", min=0.0)
    u = m.input("u", 0.0, unit="rad", description="input angle", display_unit="deg")
    y = m.state("y", 0.0, unit="rad", description="filtered angle")
    m.der(y, (K * u - y) / T)
    e = ca.exp(-m.step_size / T)
    m.update(y, e * y + (1 - e) * K * u)
    m.set_integrator("update", substeps, label="exponential Euler")
    m.output("y", y, unit="rad", description="filtered angle", display_unit="deg")
    m.output("dy", (K * u - y) / T, unit="rad/s", description="rate (direct feedthrough of u)")
    return m.compile()


def toy_sampled(name: str = "toy_sampled", symbolics: str = "SX"):
    """A sampled-data Model whose one-step update depends on t, with a direct-feedthrough output:
    x+ = exp(-a h) x + h sin(t) u, y = x + u, s = sin(t) x[1]; its Block has an output_step."""
    from robofmu.codegen.model import Model

    m = Model(name, "time-varying sampled system", symbolics=symbolics, integrator="rk4")
    a = m.parameter("a", 0.5, unit="1/s", description="decay rate", tunable=True, min=0.0)
    u = m.input("u", 0.0, size=2, unit="1", description="input")
    x = m.state("x", [0.1, -0.2], unit="1", description="state")
    t, h = m.time, m.step_size
    m.der(x, -a * x + ca.sin(t) * u)
    m.update(x, ca.exp(-a * h) * x + h * ca.sin(t) * u)
    m.set_integrator("update", 1, label="exponential Euler")
    m.output("y", x + u, unit="1", description="state plus input (direct feedthrough)")
    m.output("s", ca.sin(t) * x[0], unit="1", description="time-varying output")
    return m.compile()


def dc_motor() -> Block:
    import os
    import sys

    ex = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")
    if ex not in sys.path:
        sys.path.insert(0, ex)
    from dc_motor import dc_motor as decl

    return decl().compile()


BLOCKS = {"plant": toy_plant, "ctrl": toy_controller, "source": toy_source, "filter": toy_filter, "dc": dc_motor,
          "sampled": toy_sampled}


def perturbed(block: Block, kind: str = "step", rel: float = 1e-9) -> Block:
    """A deliberately wrong copy of `block`: Function `kind` has its first output scaled by (1 + rel)."""
    import dataclasses

    f = getattr(block, kind)
    ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    outs = f.call(ins)
    outs[0] = outs[0] * (1 + rel)
    g = ca.Function(f.name(), ins, outs, f.name_in(), f.name_out())
    return dataclasses.replace(block, **{kind: g})


# ------------------------------------------------------------------------------------------
# build cache shared by the FMU tests (one build per block per test session / process)
# ------------------------------------------------------------------------------------------

_BUILT: dict = {}


def built_toys(root: str) -> dict:
    """Build the toy plant and controller FMUs (warnings as errors) into `root` once; extract them.

    Returns {"plant": {"fmu", "dir", "result"}, "ctrl": {...}}.
    """
    import os

    from fmpy import extract

    from robofmu.fmu.build import build_fmu

    key = os.path.abspath(root)
    if key in _BUILT:
        return _BUILT[key]
    out = {}
    for tag, block in (("plant", toy_plant()), ("ctrl", toy_controller())):
        fmu = os.path.join(root, f"{block.name}.fmu")
        res = build_fmu(block, fmu, extra_cflags=["-Werror"])
        out[tag] = {"fmu": fmu, "dir": str(extract(fmu, unzipdir=os.path.join(root, f"{block.name}_unzipped"))),
                    "result": res, "block": block}
    _BUILT[key] = out
    return out


def built(root: str, tag: str, fmi_version: int = 2) -> dict:
    """Build (once per process) the FMU of BLOCKS[tag] with -Werror into root; {"fmu", "dir", "result", "block"}."""
    import os

    from fmpy import extract

    from robofmu.fmu.build import build_fmu

    key = (os.path.abspath(root), tag, fmi_version)
    if tag in ("plant", "ctrl") and fmi_version == 2:
        return built_toys(root)[tag]
    if key not in _BUILT:
        block = BLOCKS[tag]()
        stem = f"{block.name}_fmi{fmi_version}"
        fmu = os.path.join(root, stem + ".fmu")
        res = build_fmu(block, fmu, extra_cflags=["-Werror"], fmi_version=fmi_version)
        _BUILT[key] = {"fmu": fmu, "dir": str(extract(fmu, unzipdir=os.path.join(root, stem + "_unzipped"))),
                       "result": res, "block": block}
    return _BUILT[key]
