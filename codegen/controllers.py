"""robofmu.codegen.controllers: the paper's controllers as Blocks (state, derivative, torque).

Three controllers share one trajectory, one error definition and one RBF network:

proposed    eqs. (6)-(27): integral sliding surface S1 = z1 + K1 int z1 (8), alpha = -K1 z1 - Ks S1 + xd'
            (9), z2 = x2 - alpha (7), adaptive law (18), disturbance observer (21)-(24) and
            tau = -S1 - K2 z2 + W^T S(Z) + M(x1) alpha' - omega_hat (27).
comparison  the controller of the paper's ref. [6] as given in Section 4:
            alpha = -K1 z1 + xd' (no integral term), tau = -z1 - K2 z2 - sgn(z2) . J^T f_bar + W^T S(Z),
            same network and adaptive law; sgn optionally smoothed by a boundary layer.
model-based tau_0 of eq. (13): -S1 - K2 z2 + J^T f + C alpha + G + M alpha' with the nominal model and
            the true disturbance (an ideal baseline; not implementable on a real robot).

alpha' is derived exactly: alpha depends on (x1, int z1, t), so alpha' = d alpha/dx1 x2 +
d alpha/d(int z1) z1 + d alpha/dt, with no acceleration and no numerical differentiation.

Disturbance observer without acceleration (docs/model.md): with l(x) = diag(L0) M(x1)^-1, condition
(22) l M x2' = dh/dt holds for h(x) = diag(L0) x2, so the observer state gamma = omega_hat - h(x)
obeys gamma' = l(x) (W^T S + eps_bar - tau - gamma - h(x)) (23)-(24).  Paper: L0 = diag(0.01, 0.1)^-1.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .block import Block, Signal
from .integrators import rk4_step
from .dynamics import build_arm_functions
from .errors import ModelError
from .params import ParamLayout
from .rbf import make_centres, rbf_basis
from .robot import Arm, arm_parameters, paper_arm
from .signals import SinusoidStep, paper_disturbance, paper_trajectory, signal_parameters, signal_with_derivatives, signal_expression

KINDS = ("proposed", "comparison", "model-based")
DISCRETIZATIONS = ("rk4", "exponential-euler")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything that defines one controller.  Vectors hold the diagonals of diagonal gain matrices."""

    kind: str = "proposed"
    arm: Arm = field(default_factory=paper_arm)  # the controller's nominal model
    trajectory: SinusoidStep = field(default_factory=paper_trajectory)
    disturbance: SinusoidStep = field(default_factory=paper_disturbance)  # model-based only: the true f(t)
    K1: tuple = (30.0, 30.0)
    K2: tuple = (30.0, 30.0)
    Ks: tuple = (5.0, 5.0)
    gamma: tuple = (0.1, 0.1)  # Gamma_i = gamma_i I
    sigma: tuple = (0.2, 0.2)
    eta: float = 10.0
    observer_gain: tuple = (100.0, 10.0)  # L0 in l(x) = diag(L0) M^-1, paper: diag(0.01, 0.1)^-1
    eps_bar: tuple = (0.0, 0.0)
    f_bar: tuple = (2.0, 2.5)  # comparison: bound on |f| per channel (paper's f: |f1| <= 2, |f2| <= 2.5)
    boundary_layer: float = 0.01  # comparison: 0 = sgn(z2); > 0: sat(z2 / boundary_layer) (docs/model.md)
    network: dict | None = None  # centre layout, see rbf.make_centres; None = 2-level lattice on [-1, 1]
    substeps: int = 1  # substeps per communication step in `step`
    discretization: str = "rk4"  # `step`: "rk4" (classic RK4, inputs held) or "exponential-euler" (one network
    # evaluation per substep: the weights' linear law solved exactly with S(Z), z2 frozen, Euler for the rest)

    def validated(self) -> "ControllerConfig":
        validate_controller(self)
        return self

    def with_(self, **kw) -> "ControllerConfig":
        return replace(self, **kw)


def _vector(field_name: str, value, n: int, positive: bool = True, allow_zero: bool = False) -> tuple:
    """A diagonal gain: n values (or a scalar, or an n x n diagonal matrix), checked positive (definite)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 2:
        if arr.shape != (n, n):
            raise ModelError(field_name, value, f"a gain matrix must be {n} x {n}")
        if not np.allclose(arr, np.diag(np.diag(arr))):
            raise ModelError(field_name, value, "gain matrices must be diagonal")
        arr = np.diag(arr)
    arr = np.atleast_1d(arr)
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.ndim != 1 or arr.size != n:
        raise ModelError(field_name, value, f"needs {n} values (one per joint), got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(field_name, value, "must be finite")
    if positive and not allow_zero and np.any(arr <= 0):
        raise ModelError(field_name, value, "must be positive definite (every diagonal entry > 0)")
    if positive and allow_zero and np.any(arr < 0):
        raise ModelError(field_name, value, "must be >= 0")
    return tuple(float(a) for a in arr)


def validate_controller(c: ControllerConfig) -> None:
    if c.kind not in KINDS:
        raise ModelError("controller", c.kind, f"unknown controller; known: {list(KINDS)}")
    n = c.arm.n
    for name in ("K1", "K2", "Ks", "gamma", "observer_gain"):
        _vector(name, getattr(c, name), n)
    for name in ("sigma", "eps_bar"):
        _vector(name, getattr(c, name), n, allow_zero=True)
    _vector("f_bar", c.f_bar, 2, allow_zero=True)
    if not (np.isfinite(c.eta) and c.eta > 0):
        raise ModelError("eta", c.eta, "RBF width must be > 0")
    if not (np.isfinite(c.boundary_layer) and c.boundary_layer >= 0):
        raise ModelError("boundary_layer", c.boundary_layer, "must be >= 0 (0 = sign function)")
    if int(c.substeps) != c.substeps or c.substeps < 1:
        raise ModelError("substeps", c.substeps, "must be a positive integer")
    if c.discretization not in DISCRETIZATIONS:
        raise ModelError("discretization", c.discretization, f"unknown; known: {list(DISCRETIZATIONS)}")
    if c.trajectory.channels != n:
        raise ModelError("trajectory", c.trajectory.channels, f"needs {n} channels, one per joint")
    if c.disturbance.channels != 2:
        raise ModelError("disturbance", c.disturbance.channels, "needs 2 channels (end-effector force x, y)")


def controller_config(kind: str, **overrides) -> ControllerConfig:
    """The paper's settings for `kind`, with overrides; scalars broadcast, bad values raise ModelError."""
    if kind not in KINDS:
        raise ModelError("controller", kind, f"unknown controller; known: {list(KINDS)}")
    known = set(ControllerConfig.__dataclass_fields__) - {"kind"}
    for key in overrides:
        if key not in known:
            raise ModelError(f"controller.{key}", overrides[key], f"unknown setting; known: {sorted(known)}")
    c = ControllerConfig(kind=kind)
    arm = overrides.get("arm", c.arm)
    n = arm.n
    if n != 2:  # the paper defaults are for 2 joints: broadcast per-joint defaults
        base = {k: (getattr(c, k)[0],) * n for k in ("K1", "K2", "Ks", "gamma", "sigma", "observer_gain", "eps_bar")}
        base["trajectory"] = SinusoidStep.zero(n)
        base["network"] = {"layout": "random", "nodes": 256, "seed": 0}
        c = replace(c, **base)
    c = replace(c, **overrides)
    vec = {}
    for name in ("K1", "K2", "Ks", "gamma", "observer_gain"):
        vec[name] = _vector(name, getattr(c, name), n)
    for name in ("sigma", "eps_bar"):
        vec[name] = _vector(name, getattr(c, name), n, allow_zero=True)
    vec["f_bar"] = _vector("f_bar", c.f_bar, 2, allow_zero=True)
    return replace(c, **vec).validated()


def controller_block(cfg: ControllerConfig, name: str | None = None) -> Block:
    """Build the controller `cfg.kind` as a Block over x = [int z1?, W?, gamma?], u = [q, qd]."""
    cfg = cfg.validated()
    n = cfg.arm.n
    kind = cfg.kind
    name = name or "controller_" + kind.replace("-", "_")
    fns = build_arm_functions(n)
    centres = make_centres(4 * n, cfg.network)
    N = centres.shape[1]
    uses_nn = kind in ("proposed", "comparison")
    uses_integral = kind in ("proposed", "model-based")
    uses_observer = kind == "proposed"

    lay = ParamLayout()
    lay.add("K1", cfg.K1, "1/s", "K1 (diagonal): error gain in alpha and in the integral sliding surface S1 = z1 + K1 int z1")
    lay.add("K2", cfg.K2, "N.m.s/rad", "K2 (diagonal): velocity-error gain on z2")
    if kind != "comparison":
        lay.add("Ks", cfg.Ks, "1/s", "Ks (diagonal): sliding-surface gain in alpha = -K1 z1 - Ks S1 + xd'")
    if uses_nn:
        lay.add("gamma", cfg.gamma, "", "adaptation gains, Gamma_i = gamma_i I (eq. 18)")
        lay.add("sigma", cfg.sigma, "", "sigma-modification leakage sigma_i (eq. 18)")
        lay.add("eta", [cfg.eta], "", "width of the Gaussian RBF nodes (eq. 3)")
    if uses_observer:
        lay.add("L0", cfg.observer_gain, "", "observer gain l(x) = diag(L0) M(x1)^-1 (paper: diag(0.01, 0.1)^-1)")
        lay.add("eps_bar", cfg.eps_bar, "N.m", "approximation-error bound added in the observer (eqs. 20, 23)")
    if kind == "comparison":
        lay.add("f_bar", cfg.f_bar, "N", "disturbance bound f_bar in the robust term sgn(z2) . J^T f_bar")
        lay.add("boundary_layer", [cfg.boundary_layer], "rad/s", "0: sgn(z2); > 0: sat(z2 / boundary_layer)")
    lay.extend(arm_parameters(cfg.arm, what="controller's nominal model: "))
    lay.extend(signal_parameters(cfg.trajectory, "xd", "rad", "desired joint trajectory x_d(t)"))
    if kind == "model-based":
        lay.extend(signal_parameters(cfg.disturbance, "f", "N", "disturbance force f(t) known to the model-based controller"))
    if uses_integral:
        lay.add("xi0", np.zeros(n), "rad.s", "initial value of the integral of z1")
    if uses_nn:
        lay.add("W0", np.zeros((N, n)), "N.m", "initial network weights W_hat(0), node x joint (load learned weights here)", shape=(N, n))
    if uses_observer:
        lay.add("omega_hat0", np.zeros(n), "N.m", "initial disturbance estimate omega_hat(0)")

    # state layout
    states = []
    if uses_integral:
        states.append(Signal("xi", n, "rad.s", "integral of the tracking error z1 (eq. 8)"))
    if uses_nn:
        states.append(Signal("W", N * n, "N.m", "network weights W_hat, node x joint", shape=(N, n)))
    if uses_observer:
        states.append(Signal("gamma_obs", n, "N.m", "observer internal state gamma = omega_hat - h(x) (eq. 21)"))
    nx = sum(s.size for s in states)

    t = ca.MX.sym("t")
    x = ca.MX.sym("x", nx)
    u = ca.MX.sym("u", 2 * n)
    p, v = lay.symbols(ca.MX)
    q, qd = u[:n], u[n:]
    pa = ca.vertcat(v["m"], v["l"], v["lc"], v["I"], v["g"])
    k = 0
    xi = W = gam = None
    if uses_integral:
        xi = x[k : k + n]
        k += n
    if uses_nn:
        # one column (N weights) per joint, straight from the state vector (column-major W)
        W = [x[k + i * N : k + (i + 1) * N] for i in range(n)]
        k += N * n
    if uses_observer:
        gam = x[k : k + n]
        k += n

    xd, xd_d, xd_dd = signal_with_derivatives(t, v, "xd")
    K1, K2 = v["K1"], v["K2"]
    z1 = q - xd
    if uses_integral:
        Ks = v["Ks"]
        S1 = z1 + K1 * xi
        # alpha = -K1 z1 - Ks S1 + xd';  d/dt with z1' = qd - xd', xi' = z1:
        alpha = -K1 * z1 - Ks * S1 + xd_d
        alpha_d = -K1 * (qd - xd_d) - Ks * ((qd - xd_d) + K1 * z1) + xd_dd
    else:
        S1 = None
        alpha = -K1 * z1 + xd_d
        alpha_d = -K1 * (qd - xd_d) + xd_dd
    z2 = qd - alpha
    M = fns.mass_matrix(q, pa)

    ys = [("tau", None), ("xd", xd), ("xd_dot", xd_d), ("z1", z1), ("z2", z2)]
    derivs = []
    if uses_integral:
        derivs.append(z1)
    if uses_nn:
        Z = ca.vertcat(q, qd, alpha, alpha_d)
        S = rbf_basis(centres)(Z, v["eta"])
        nn = ca.vertcat(*[ca.dot(W[i], S) for i in range(n)])  # W^T S
        # (18): W_i' = -Gamma_i (S z2_i + sigma_i W_i), column i = joint i
        # Written per column as vector-scalar operations, which CasADi turns into plain loops
        # (generic matrix products over 256 x 2 cost ~10x more instructions on a microcontroller).
        g, sg = v["gamma"], v["sigma"]
        derivs.append(ca.vertcat(*[-g[i] * (S * z2[i] + sg[i] * W[i]) for i in range(n)]))
    if kind == "proposed":
        h = v["L0"] * qd
        omega_hat = gam + h
        tau = -S1 - K2 * z2 + nn + M @ alpha_d - omega_hat
        # (24): gamma' = l(x) (W^T S + eps_bar - tau - gamma - h),  l(x) = diag(L0) M^-1
        derivs.append(v["L0"] * fns.mass_solve(q, nn + v["eps_bar"] - tau - omega_hat, pa))
    elif kind == "comparison":
        J = fns.jacobian(q, pa)
        bl = v["boundary_layer"]
        sgn = ca.if_else(bl > 0, ca.fmin(ca.fmax(z2 / ca.fmax(bl, 1e-300), -1), 1), ca.sign(z2))
        tau = -z1 - K2 * z2 - sgn * (J.T @ v["f_bar"]) + nn
    else:
        J = fns.jacobian(q, pa)
        f = signal_expression(t, v, "f")
        C = fns.coriolis(q, qd, pa)
        G = fns.gravity(q, pa)
        tau = -S1 - K2 * z2 + J.T @ f + C @ alpha + G + M @ alpha_d
    ys[0] = ("tau", tau)
    ys += [("alpha", alpha), ("alpha_dot", alpha_d)]
    if uses_integral:
        ys.append(("S1", S1))
    if uses_nn:
        ys.append(("nn", nn))
        ys.append(("W_norm", ca.vertcat(*[ca.sqrt(ca.dot(W[i], W[i])) for i in range(n)])))
    if uses_observer:
        ys.append(("omega_hat", omega_hat))

    out_meta = {
        "tau": ("N.m", "joint torque command"),
        "xd": ("rad", "desired joint angles x_d(t)"),
        "xd_dot": ("rad/s", "desired joint velocities"),
        "z1": ("rad", "tracking error z1 = q - x_d (eq. 6)"),
        "z2": ("rad/s", "velocity error z2 = qd - alpha (eq. 7)"),
        "alpha": ("rad/s", "virtual control alpha (eq. 9)"),
        "alpha_dot": ("rad/s2", "time derivative of alpha, exact"),
        "S1": ("rad", "integral sliding surface S1 (eq. 8)"),
        "nn": ("N.m", "network output W_hat^T S(Z)"),
        "W_norm": ("N.m", "norm of each joint's weight vector ||W_hat_i||"),
        "omega_hat": ("N.m", "disturbance estimate omega_hat (eq. 24)"),
    }
    outputs = [Signal(nm, n, *out_meta[nm]) for nm, _ in ys]
    y = ca.vertcat(*[e for _, e in ys])
    xdot = ca.vertcat(*derivs)

    x0 = []
    if uses_integral:
        x0.append(v["xi0"])
    if uses_nn:
        x0.append(ca.vec(v["W0"]))
    if uses_observer:
        x0.append(v["omega_hat0"] - v["L0"] * qd)
    pre = name
    init = ca.Function(f"{pre}_init", [p, u], [ca.vertcat(*x0)], ["p", "u"], ["x0"])
    output = ca.Function(f"{pre}_output", [t, x, u, p], [y], ["t", "x", "u", "p"], ["y"])
    deriv = ca.Function(f"{pre}_deriv", [t, x, u, p], [xdot], ["t", "x", "u", "p"], ["xdot"])
    inputs = [Signal("q", n, "rad", "measured joint angles", tuple([0.0] * n)),
              Signal("qd", n, "rad/s", "measured joint velocities", tuple([0.0] * n))]
    descr = {
        "proposed": "adaptive RBF-network backstepping controller with integral sliding surface and disturbance observer (eq. 27)",
        "comparison": "adaptive RBF-network controller of the paper's ref. [6] (Section 4)",
        "model-based": "model-based controller tau_0 (eq. 13) with nominal model and known disturbance",
    }[kind]
    if cfg.discretization == "rk4":
        step = rk4_step(deriv, cfg.substeps, f"{pre}_step")
    else:
        # Exponential Euler: over one (sub)step with S(Z) and z2 frozen at its start, the adaptive
        # law (18) W_i' = -gamma_i sigma_i W_i - gamma_i S z2_i is linear with constant input, so
        #   W_i(t + h) = a_i W_i - (1 - a_i) / sigma_i S z2_i,  a_i = exp(-gamma_i sigma_i h)
        # (-gamma_i h S z2_i for sigma_i = 0).  The integral and the observer state take an Euler
        # step; neither feeds back on itself with the measurement held (gamma_obs' does not depend
        # on gamma_obs), so the update is stable for any h on its own.  One network evaluation per
        # substep instead of RK4's four.
        h = ca.MX.sym("h")
        parts, k = [], 0
        if uses_integral:
            parts.append(xi + h * z1)
        if uses_nn:
            gs = v["gamma"] * v["sigma"]
            a = ca.exp(-gs * h)
            c = ca.if_else(v["sigma"] > 0, -ca.expm1(-gs * h) / ca.fmax(v["sigma"], 1e-300), v["gamma"] * h)
            parts.append(ca.vertcat(*[a[i] * W[i] - S * (c[i] * z2[i]) for i in range(n)]))
        if uses_observer:
            parts.append(gam + h * derivs[-1])
        one = ca.Function(f"{pre}_step" if cfg.substeps == 1 else f"{pre}_ee", [t, h, x, u, p], [ca.vertcat(*parts)],
                          ["t", "h", "x", "u", "p"], ["x_next"])
        if cfg.substeps == 1:
            step = one  # no wrapper: saves a state-sized work buffer on a microcontroller
        else:
            T, H, X, U, P = ca.MX.sym("t"), ca.MX.sym("h"), ca.MX.sym("x", nx), ca.MX.sym("u", 2 * n), ca.MX.sym("p", lay.size)
            dt = H / cfg.substeps
            xk = X
            for j in range(int(cfg.substeps)):
                xk = one(T + j * dt, dt, xk, U, P)
            step = ca.Function(f"{pre}_step", [T, H, X, U, P], [xk], ["t", "h", "x", "u", "p"], ["x_next"])
    blk = Block(name, descr, states, inputs, outputs, lay.signals(), init, output, deriv,
                step,
                options={"kind": kind, "n": n, "nodes": N, "substeps": int(cfg.substeps),
                         "discretization": cfg.discretization})
    blk.check()
    blk.layout = lay
    blk.centres = centres
    blk.config = cfg
    return blk
