"""robofmu.robots.reference: the monolithic closed loop (trajectory -> controller <-> plant <- disturbance
as one ODE) and its metrics.

This is the yardstick for every later stage: CVODES (BDF, Newton, dense LU) at tight tolerances, or
fixed-step RK4 on the very same right-hand side, built by robofmu.codegen.compose from the same
Blocks the FMUs are made of.  Signals and metrics are computed from the state trajectory with the
Blocks' own output Functions.
"""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..codegen.block import Block
from ..codegen.compose import Composite, compose
from ..codegen.errors import ModelError
from ..codegen.integrators import rk4_step

JIT_OPTS = {"jit": True, "compiler": "shell", "jit_cleanup": True,
            "jit_options": {"compiler": "gcc", "flags": ["-O2"], "verbose": False}}


def loop_connections(kind: str, trajectory: str = "trajectory", disturbance: str = "disturbance",
                     plant: str = "plant", controller: str = "controller") -> list[tuple[str, str]]:
    """The paper's wiring: trajectory -> controller <-> plant <- disturbance."""
    conns = [(f"{trajectory}.xd", f"{controller}.xd"), (f"{trajectory}.xd_dot", f"{controller}.xd_dot"),
             (f"{trajectory}.xd_ddot", f"{controller}.xd_ddot"), (f"{plant}.q", f"{controller}.q"),
             (f"{plant}.qd", f"{controller}.qd"), (f"{controller}.tau", f"{plant}.tau"),
             (f"{disturbance}.f", f"{plant}.f")]
    if kind == "model-based":
        conns.append((f"{disturbance}.f", f"{controller}.f"))
    return conns


@dataclass
class ClosedLoop:
    """Plant, controller, trajectory and disturbance wired as in the paper, flattened into one ODE."""

    plant: Block
    controller: Block
    trajectory: Block
    disturbance: Block
    comp: Composite
    P: np.ndarray  # every instance's parameters, stacked (comp.p_slices)

    @property
    def n(self) -> int:
        return self.plant.options["n"]

    @property
    def rhs(self) -> ca.Function:
        return self.comp.rhs

    @property
    def p_plant(self) -> np.ndarray:
        return self.P[self.comp.p_slices["plant"]]

    @property
    def p_ctrl(self) -> np.ndarray:
        return self.P[self.comp.p_slices["controller"]]

    def x0(self) -> np.ndarray:
        return self.comp.x0(self.P)


def closed_loop(plant: Block, controller: Block, p_plant=None, p_ctrl=None, trajectory: Block | None = None,
                disturbance: Block | None = None, p_trajectory=None, p_disturbance=None) -> ClosedLoop:
    """The paper's loop from its Blocks; sources default to the paper's trajectory and disturbance."""
    from .signals import disturbance_model, trajectory_model

    n = plant.options["n"]
    if controller.options["n"] != n:
        raise ModelError("controller.n", controller.options["n"], f"plant has {n} joints")
    nf = plant.nu - n
    trajectory = trajectory or trajectory_model(channels=n).compile()
    disturbance = disturbance or disturbance_model(channels=nf).compile()
    blocks = {"trajectory": trajectory, "disturbance": disturbance, "plant": plant, "controller": controller}
    comp = compose(blocks, loop_connections(controller.options["kind"]), where="closed loop")
    P = comp.p0()
    for name, p in (("plant", p_plant), ("controller", p_ctrl), ("trajectory", p_trajectory),
                    ("disturbance", p_disturbance)):
        if p is not None:
            P[comp.p_slices[name]] = np.asarray(p, dtype=float)
    return ClosedLoop(plant, controller, trajectory, disturbance, comp, P)


def paper_loop(cfg, kind: str, starts: dict | None = None) -> ClosedLoop:
    """closed_loop for a BuildConfig and a controller kind; starts = {"plant": {...}, "controller": {...}, ...}."""
    blocks = {"plant": cfg.make_block("plant"), "controller": cfg.make_block(kind, "controller"),
              "trajectory": cfg.make_block("trajectory"), "disturbance": cfg.make_block("disturbance")}
    ps = {k: (blocks[k].params_with(**v) if v else None) for k, v in (starts or {}).items()}
    return closed_loop(blocks["plant"], blocks["controller"], ps.get("plant"), ps.get("controller"),
                       blocks["trajectory"], blocks["disturbance"], ps.get("trajectory"), ps.get("disturbance"))


@dataclass
class Trajectory:
    t: np.ndarray  # (K,)
    X: np.ndarray  # (K, nx)
    method: str
    stats: dict = field(default_factory=dict)
    complete: bool = True
    message: str = ""
    signal: int | None = None  # the signal that stopped the run (message "interrupted ..."), if one did
    effort: np.ndarray | None = None  # (K, n): int_t0^t tau^2 dt at every output time (CVODES quadrature)
    peak: dict | None = None  # the torque's peak over a window, from a fine pass (simulate_cvodes)


def output_grid(t_end: float, dt_out: float) -> np.ndarray:
    if not (t_end > 0 and math.isfinite(t_end)):
        raise ModelError("t_end", t_end, "must be a finite time > 0")
    if not (dt_out > 0 and math.isfinite(dt_out)):
        raise ModelError("dt_out", dt_out, "must be > 0")
    if not t_end / dt_out <= 1e8:
        raise ModelError("dt_out", dt_out, f"gives {t_end / dt_out:.3g} output points over {t_end:g} s; the limit is 1e8")
    k = int(round(t_end / dt_out))
    if abs(k * dt_out - t_end) > 1e-9 * max(1.0, t_end):
        raise ModelError("dt_out", dt_out, f"must divide t_end = {t_end}")
    return np.arange(k + 1) * dt_out


class _SigintSeen:
    """A stop signal during CVODES: Ctrl-C (SIGINT), SIGTERM (a scheduler) or SIGHUP (the terminal went away).
    The first one is recorded (`signum`) and honoured at the end of the running piece (about 1.5 s of CPU for
    10 s of the paper loop); raising it inside CasADi would surface as a solver failure (CV_RHSFUNC_FAIL) or a
    SystemError from CasADi's C++ layer.  A second signal raises at once.  A signal ignored when this is entered
    (SIGINT of a job started with `&`, SIGHUP under nohup) stays ignored.  Main thread only (elsewhere Python
    allows no handler, and the signals keep their handlers)."""

    NAMES = ("SIGINT", "SIGTERM", "SIGHUP")

    def __enter__(self):
        import signal
        import threading

        self.seen, self.signum, self.old = False, None, {}
        if threading.current_thread() is threading.main_thread():
            def on_signal(signum, frame):
                if self.seen:
                    signal.default_int_handler(signum, frame)
                self.seen, self.signum = True, signum

            for name in self.NAMES:
                sig = getattr(signal, name, None)
                if sig is None or signal.getsignal(sig) is signal.SIG_IGN:
                    continue
                self.old[sig] = signal.getsignal(sig)
                signal.signal(sig, on_signal)
        return self

    def __exit__(self, *exc):
        import signal

        for sig, old in self.old.items():
            signal.signal(sig, old)
        return False

    def what(self) -> str:
        """How the message names the signal: "Ctrl-C" for SIGINT (or a KeyboardInterrupt), else its name."""
        import signal

        return "Ctrl-C" if self.signum in (None, signal.SIGINT) else signal.Signals(self.signum).name


def _tau_rows(cl: ClosedLoop) -> list[int]:
    """Rows of cl.comp.signals_fn that are the controller's torque (one per joint)."""
    return [k for k, c in enumerate(cl.comp.columns) if c == "controller.tau" or c.startswith("controller.tau[")]


def simulate_cvodes(cl: ClosedLoop, t_end: float = 40.0, dt_out: float = 1e-3, rtol: float = 1e-10,
                    atol: float = 1e-12, max_steps: int = 10**8, chunk: float = 10.0, effort: bool = True,
                    peak_window="auto") -> Trajectory:
    """CVODES (BDF + Newton with dense LU) on the expanded (SX) right-hand side.

    The horizon is integrated in pieces of `chunk` seconds (CVODES restarts at each boundary, which
    moves the result by ~1e-10 relative), so that Ctrl-C or a solver failure keeps what was computed:
    the Trajectory is then marked incomplete.

    effort: also integrate the control effort int tau^2 dt as a CVODES quadrature (Trajectory.effort, the
    integral from the start at every output time; exact to the integrator's tolerance, where a
    trapezoidal rule on the output grid is not: the torque's start transient is faster than 1 ms).  The
    quadrature takes no part in the error test, so the states are those of a run without it, bit for bit.
    peak_window: [a, b] over which the torque's peak is located on a fine grid (Trajectory.peak, see
    peak_pass); "auto": the paper's peak window metric_windows(0, t_end)["peak"]; None: none."""
    grid = output_grid(t_end, dt_out)
    nX = cl.plant.nx + cl.controller.nx
    t = ca.SX.sym("t")
    X = ca.SX.sym("X", nX)
    P = ca.SX.sym("P", cl.P.size)
    rhs = cl.rhs.expand()(t, X, P)
    dae = {"x": X, "t": t, "p": P, "ode": rhs}
    rows_tau = _tau_rows(cl)
    if effort and rows_tau:
        Y = cl.comp.signals_fn.expand()(t, X, P)
        dae["quad"] = ca.vertcat(*[Y[k] ** 2 for k in rows_tau])
    opts = {"reltol": rtol, "abstol": atol, "max_num_steps": max_steps, "linear_solver": "lapacklu"}
    per = max(1, int(round(chunk / dt_out)))
    x0 = cl.x0()
    rows, stats, done, message, complete = [x0[None, :]], {}, 0, "", True
    qrows = [np.zeros((1, len(rows_tau)))]
    x = x0
    sigint = _SigintSeen()
    try:
        with sigint:
            while done < grid.size - 1:
                stop = min(grid.size - 1, done + per)
                integ = ca.integrator("reference", "cvodes", dae, float(grid[done]), grid[done + 1: stop + 1], opts)
                res = integ(x0=x, p=cl.P)
                xs = np.asarray(res["xf"]).T
                if "quad" in dae:  # the quadrature restarts at 0 with each piece
                    qrows.append(np.asarray(res["qf"]).T.reshape(xs.shape[0], -1) + qrows[-1][-1])
                rows.append(xs)
                x = xs[-1]
                for k, v in integ.stats().items():
                    if k in ("nsteps", "nfevals", "netfails", "nniters"):
                        stats[k] = stats.get(k, 0) + v
                done = stop
                if sigint.seen:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        complete, message = False, f"interrupted ({sigint.what()}) at t = {grid[done]:g} s"
    except Exception as e:  # the solver gave up (too many steps, convergence failures), or a 2nd Ctrl-C in CasADi
        if sigint.seen:
            complete, message = False, f"interrupted ({sigint.what()}) at t = {grid[done]:g} s"
        elif isinstance(e, RuntimeError):
            complete, message = False, f"CVODES failed after t = {grid[done]:g} s: {str(e).splitlines()[-1][:200]}"
        else:
            raise
    Xs = np.vstack(rows)
    tr = Trajectory(grid[: Xs.shape[0]], Xs, f"cvodes(rtol={rtol:g}, atol={atol:g})", stats, complete, message)
    if message.startswith("interrupted"):
        import signal

        tr.signal = int(sigint.signum or signal.SIGINT)
    if "quad" in dae:
        tr.effort = np.vstack(qrows)[: Xs.shape[0]]
    if isinstance(peak_window, str) and peak_window == "auto":
        peak_window = metric_windows(0.0, t_end)["peak"]
    if peak_window is not None and rows_tau and not message.startswith("interrupted"):
        try:
            tr.peak = peak_pass(cl, tr, peak_window, dae, opts)
        except RuntimeError:  # CVODES failed on the fine pass: the trajectory itself is still good
            tr.peak = None
    return tr


def peak_pass(cl: ClosedLoop, tr: Trajectory, window, dae: dict, opts: dict, points: int = 1000,
              refine: int = 200) -> dict | None:
    """The peak of |tau| per joint over window [a, b] (a on the output grid of tr, b reached by it), located
    in two passes: CVODES again from tr's state at a with `points` intervals over the window (100 us for the
    paper's 0.1 s), then, around each joint's largest sample, classic RK4 from the CVODES state before it
    with `refine` steps over the two intervals beside it (1 us; RK4's error at that step is ~1e-12 relative
    on this loop) and the vertex of the parabola through the largest of those samples and its neighbours.
    The output grid alone misses a peak between its samples (the comparison controller's 89.7 N m at
    0.23 ms, which a 1 ms grid reports as its t = 0 value 89.4 N m).  None if tr does not reach b."""
    a, b = float(window[0]), float(window[1])
    if not (b > a) or tr.t[-1] < b - 1e-9 * max(1.0, b):
        return None
    k0 = int(np.argmin(np.abs(tr.t - a)))
    if abs(tr.t[k0] - a) > 1e-9 * max(1.0, abs(a)):
        return None
    rows = _tau_rows(cl)
    tf = np.linspace(a, b, points + 1)
    integ = ca.integrator("reference_peak", "cvodes", {k: v for k, v in dae.items() if k != "quad"}, a, tf[1:], opts)
    Xf = np.vstack([tr.X[k0][None, :], np.asarray(integ(x0=tr.X[k0], p=cl.P)["xf"]).T])
    tau = np.abs(_map_signals(cl, tf, Xf)[0][:, rows])
    d = tf[1] - tf[0]
    step = _rk4_sx(dae, 2 * d / refine)
    peaks, times = [], []
    for j in range(len(rows)):
        k = int(np.argmax(tau[:, j]))
        lo = max(k - 1, 0)
        tt = tf[lo] + np.arange(refine + 1) * (2 * d / refine)
        Xr = [Xf[lo]]
        for i in range(refine):
            Xr.append(np.asarray(step(tt[i], Xr[-1], cl.P)).ravel())
        Xr = np.array(Xr)
        keep = tt <= b + 1e-12
        tt, Xr = tt[keep], Xr[keep]
        y = np.abs(_map_signals(cl, tt, Xr)[0][:, rows[j]])
        i = int(np.argmax(y))
        v, at = float(y[i]), float(tt[i])
        if 0 < i < y.size - 1:  # the vertex of the parabola through the three samples (exact for a quadratic peak)
            den = y[i - 1] - 2 * y[i] + y[i + 1]
            if den < 0:
                u = 0.5 * (y[i - 1] - y[i + 1]) / den
                v, at = float(y[i] - 0.25 * (y[i - 1] - y[i + 1]) * u), float(tt[i] + u * (tt[1] - tt[0]))
        if tau[k, j] > v:  # not expected: the coarse sample itself
            v, at = float(tau[k, j]), float(tf[k])
        peaks.append(v)
        times.append(at)
    return {"window": [a, b], "abs_tau": peaks, "time": times, "grid_step": float(d), "refined_step": float(2 * d / refine)}


def _rk4_sx(dae: dict, h: float) -> ca.Function:
    """(t, X, P) -> X after one classic RK4 step of size h on the expanded (SX) right-hand side."""
    t, X, P = dae["t"], dae["x"], dae["p"]
    f = ca.Function("f", [t, X, P], [dae["ode"]])
    k1 = f(t, X, P)
    k2 = f(t + h / 2, X + h / 2 * k1, P)
    k3 = f(t + h / 2, X + h / 2 * k2, P)
    k4 = f(t + h, X + h * k3, P)
    return ca.Function("rk4_step", [t, X, P], [X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def _map_signals(cl: ClosedLoop, t, X):
    from ..codegen.compose import map_eval

    return map_eval(cl.comp.signals_fn, np.asarray(t, dtype=float)[:, None], X, cl.P)


def rk4_closed_loop(cl: ClosedLoop, h: float, steps_per_call: int, jit: bool = True) -> ca.Function:
    """(t, X, P) -> X after `steps_per_call` RK4 steps of size h, compiled if jit."""
    u = ca.MX.sym("u", 0)
    t = ca.MX.sym("t")
    X = ca.MX.sym("X", cl.rhs.size1_in(1))
    P = ca.MX.sym("P", cl.rhs.size1_in(2))
    deriv = ca.Function("cl_deriv", [t, X, u, P], [cl.rhs(t, X, P)])
    step = rk4_step(deriv, steps_per_call, "cl_rk4")
    return ca.Function("cl_rk4_chunk", [t, X, P], [step(t, h * steps_per_call, X, u, P)], JIT_OPTS if jit else {})


def simulate_rk4(cl: ClosedLoop, h: float, t_end: float = 40.0, dt_out: float = 1e-3, jit: bool = True,
                 bound: float = 1e8) -> Trajectory:
    """Fixed-step classic RK4 with step h (dt_out must be a multiple of h).  Stops at divergence."""
    grid = output_grid(t_end, dt_out)
    if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
        raise ModelError("h", h, "the RK4 step must be a finite number of seconds > 0")
    if not t_end / h <= 1e9:
        raise ModelError("h", h, f"gives {t_end / h:.3g} RK4 steps over {t_end:g} s; the limit is 1e9")
    m = int(round(dt_out / h))
    if m < 1 or abs(m * h - dt_out) > 1e-9 * dt_out:
        raise ModelError("h", h, f"RK4 step must divide the output step {dt_out}")
    chunk = rk4_closed_loop(cl, h, m, jit)
    X = np.empty((grid.size, cl.rhs.size1_in(1)))
    X[0] = cl.x0()
    P = cl.P
    for k in range(1, grid.size):
        X[k] = np.asarray(chunk(grid[k - 1], X[k - 1], P)).ravel()
        if not np.all(np.isfinite(X[k])) or np.max(np.abs(X[k])) > bound:
            return Trajectory(grid[: k + 1], X[: k + 1], f"rk4(h={h:g})", {"steps": k * m}, False,
                              f"diverged at t = {grid[k]:g} s")
    return Trajectory(grid, X, f"rk4(h={h:g})", {"steps": (grid.size - 1) * m})


# ---------------------------------------------------------------------------------------------
# signals and metrics


def closed_loop_signals(cl: ClosedLoop, traj: Trajectory) -> dict[str, np.ndarray]:
    """Named (K, n) arrays: q, qd, xd, xd_dot, z1, z2, tau, alpha, alpha_dot, S1, nn, W_norm,
    omega_hat, tau_f, tau_bias, omega, eps (where they exist)."""
    cols = cl.comp.signals(traj.t, traj.X, cl.P)
    sig: dict[str, np.ndarray] = {"time": traj.t}
    # what summary_metrics takes beyond the samples: the exact effort and the located peak (simulate_cvodes)
    if traj.effort is not None and traj.effort.shape[0] == traj.t.size:
        sig["effort_cum"] = traj.effort
    if traj.peak is not None:
        sig["peak_tau"] = traj.peak
    sig["_variant"] = f"monolithic closed loop, {traj.method}"

    def group(inst, var):
        keys = [c for c in cols if c == f"{inst}.{var}" or c.startswith(f"{inst}.{var}[")]
        return np.column_stack([cols[k] for k in keys]) if keys else None

    for key, inst in (("q", "plant"), ("qd", "plant"), ("tau_f", "plant"), ("tau_bias", "plant"),
                      ("xd", "trajectory"), ("xd_dot", "trajectory")):
        sig[key] = group(inst, key)
    for key in ("z1", "z2", "tau", "alpha", "alpha_dot", "S1", "nn", "W_norm", "omega_hat"):
        v = group("controller", key)
        if v is not None:
            sig[key] = v
    xs = cl.controller.xslices()
    if "W" in xs:  # the weights themselves (node x joint, column-major), for Fig. 7
        sig["W"] = traj.X[:, cl.plant.nx + xs["W"].start: cl.plant.nx + xs["W"].stop]
    if "nn" in sig:
        # eq. (19) made exact: M x2' = tau - W^T S + omega  =>  omega = W^T S - J^T f - (C qd + G)
        sig["omega"] = sig["nn"] - sig["tau_f"] - sig["tau_bias"]
        fns = cl.plant.arm_functions
        sig["nn_target"] = network_target(fns, cl.p_plant[: fns.n_params], cl.controller.options["kind"], sig)
        sig["eps"] = sig["nn_target"] - sig["nn"]
    return sig


def _expandable(f: ca.Function) -> bool:
    try:
        f.expand()
        return True
    except RuntimeError:
        return False


def approximation_error(cl, sig: dict) -> np.ndarray:
    """What the network should output minus what it does, with the plant's true model (see network_target)."""
    fns = cl.plant.arm_functions
    return network_target(fns, cl.p_plant[: fns.n_params], cl.controller.options["kind"], sig) - sig["nn"]


def network_target(fns, pa, kind: str, sig: dict, mass_scale: float = 1.0) -> np.ndarray:
    """The quantity the network is meant to approximate, from the plant's true model:
    proposed (eq. 17) C(x1, x2) alpha + G(x1);  comparison (ref. [6]) M alpha' + C alpha + G."""
    n = sig["q"].shape[1]
    q, qd, a, ad = sig["q"], sig["qd"], sig["alpha"], sig["alpha_dot"]
    qs, qds, als, ads = (ca.SX.sym(s, n) for s in ("q", "qd", "a", "ad"))
    target = fns.coriolis(qs, qds, pa) @ als + fns.gravity(qs, pa)
    if kind == "comparison":
        target = target + fns.mass_matrix(qs, pa) @ ads
    f = ca.Function("nn_target", [qs, qds, als, ads], [mass_scale * target])
    from ..codegen.compose import map_eval

    return map_eval(f, q, qd, a, ad)[0]


def metric_windows(t0: float, t1: float) -> dict:
    """The paper's metric windows scaled to a horizon [t0, t1]: steady state = the last quarter
    ([30, 40] s for the paper's 40 s), RMS = the second half ([20, 40] s), peak torque = the first
    0.1 s (the paper's Fig. 6 inset)."""
    T = t1 - t0
    return {"steady_state": [t0 + 0.75 * T, t1], "rms": [t0 + 0.5 * T, t1], "peak": [t0, t0 + min(0.1, T)]}


# How summary_metrics obtained the effort and the peak (summary "methods")
EFFORT_METHODS = {
    "quadrature": "integral of tau^2 integrated with the states (CVODES quadrature): exact to the tolerance",
    "meter": "integrated inside the run by an effort meter that receives the torque the plant receives: exact",
    "held": "the recorded torque is the value each exchange holds over its step: the sum of tau_k^2 h, exact",
    "trapezoid": "trapezoidal rule on the recorded samples: approximate",
}
PEAK_METHODS = {
    "fine grid": "located on a fine grid (10 us over the paper's 0.1 s window) and refined: the continuous torque's peak",
    "held": "the largest recorded held value: the exact peak of the torque the plant receives",
    "samples": "the largest recorded sample: what the output grid shows, the peak between samples is not known",
}


def effort_over(sig: dict, window=None):
    """int tau^2 dt per joint over window [a, b] (default: the whole span) and how it was obtained (a key of
    EFFORT_METHODS): an integral recorded at the output times (sig["effort_cum"]: the reference's quadrature, or
    an effort meter's, sig["effort_cum_method"] = "meter"; exact at the output times, interpolated between); a
    co-simulation's held torque (sig["tau_held"]: every exchange recorded, the plant receives each recorded
    value over its step; cosim.metrics.held_integral, exact); else the trapezoidal rule on the samples."""
    from ..cosim.metrics import held_integral, one_metric

    t, tau = sig["time"], sig["tau"]
    a, b = (float(t[0]), float(t[-1])) if window is None else (float(window[0]), float(window[1]))
    if t.size < 2 or t[-1] < b - 1e-9 * max(1.0, abs(b)):
        return None, None
    cum = sig.get("effort_cum")
    if cum is not None:
        return [float(np.interp(b, t, cum[:, j]) - np.interp(a, t, cum[:, j])) for j in range(cum.shape[1])], \
            sig.get("effort_cum_method", "quadrature")
    if sig.get("tau_held"):
        return held_integral(t, tau, [a, b], square=True), "held"
    spec = {"stat": "integral_square", "window": [a, b]}
    return [one_metric(spec, t, tau[:, j]) for j in range(tau.shape[1])], "trapezoid"


def peak_over(sig: dict, window):
    """max |tau| per joint over window, its time, and how it was obtained (a key of PEAK_METHODS): the
    reference's fine pass (sig["peak_tau"] over the same window); else the recorded samples, which for a
    held torque (sig["tau_held"]) are the exact values the plant receives."""
    from ..cosim.metrics import one_metric

    pk = sig.get("peak_tau")
    if pk and np.allclose(pk["window"], window, rtol=0, atol=1e-12):
        return list(pk["abs_tau"]), list(pk["time"]), "fine grid"
    t, tau = sig["time"], sig["tau"]
    spec = {"stat": "max_abs", "window": list(window)}
    vals = [one_metric(spec, t, tau[:, j]) for j in range(tau.shape[1])]
    if any(v is None for v in vals):
        return None, None, None
    sel = (t >= window[0] - 1e-12) & (t <= window[1] + 1e-12)
    times = [float(t[sel][int(np.argmax(np.abs(tau[sel, j])))]) for j in range(tau.shape[1])]
    return vals, times, ("held" if sig.get("tau_held") else "samples")


def summary_metrics(sig: dict, settle_tol: float = 1e-4, windows: dict | None = None) -> dict:
    """Steady-state error, RMS error, peak torque, control effort, observer error, settling time.

    windows: from metric_windows(t0, t_end) of the run's own horizon (default: of the signal's time
    span); a metric whose window the signal does not reach is None.  The windowed maxima and the settling
    time are cosim.metrics.one_metric's (the [metrics] table's max_abs and settling_time); rms_z1 is the
    RMS of the samples in its window.  The effort and the peak are effort_over and peak_over ("methods"
    says how each was obtained)."""
    from ..cosim.metrics import one_metric

    t = sig["time"]
    z1 = sig["z1"]
    n = z1.shape[1]
    end = float(t[-1])
    w = windows or metric_windows(float(t[0]), end)

    def per_joint(stat, key, a, **extra):
        vals = [one_metric({"stat": stat, "window": w[key] if key else None, **extra}, t, a[:, j]) for j in range(n)]
        return None if any(v is None for v in vals) and stat != "settling_time" else vals

    def rms(a, key):
        lo, hi = w[key]
        if end < hi - 1e-9 * max(1.0, abs(hi)):
            return None
        sel = (t >= lo - 1e-12) & (t <= hi + 1e-12)
        return np.sqrt(np.mean(a[sel] ** 2, axis=0)).tolist()

    peak, peak_t, peak_how = peak_over(sig, w["peak"])
    effort, effort_how = effort_over(sig)
    out = {
        "t_end": end,
        "windows": w,
        "max_abs_z1_ss": per_joint("max_abs", "steady_state", z1),
        "rms_z1": rms(z1, "rms"),
        "peak_abs_tau": peak,
        "effort_tau2": effort,
        "final_z1": z1[-1].tolist(),
        "peak_time_tau": peak_t,
        "methods": {"peak_abs_tau": peak_how, "effort_tau2": effort_how},
    }
    if "omega_hat" in sig and "omega" in sig:
        obs = {}
        for tt in (0.5, 1.0):
            if t[0] <= tt <= end:
                k = int(np.argmin(np.abs(t - tt)))
                obs[f"{tt:g}"] = np.abs(sig["omega"][k] - sig["omega_hat"][k]).tolist()
        out["observer_error_abs"] = obs
    out["settling_time_1e-4"] = per_joint("settling_time", None, z1, tolerance=settle_tol, target=0.0)
    return out


def write_results(out_dir: str, sig: dict, summary: dict) -> None:
    """results.csv and summary.json, each written to a temporary name and renamed (no half files)."""
    os.makedirs(out_dir, exist_ok=True)
    cols, data = ["time"], [sig["time"][:, None]]
    order = ("q", "qd", "xd", "xd_dot", "z1", "z2", "tau", "omega", "omega_hat", "W_norm", "nn", "eps")
    for key in order:
        if key in sig:
            a = sig[key]
            cols += [f"{key}[{j + 1}]" for j in range(a.shape[1])]
            data.append(a)
    table = np.hstack(data)
    complete = summary.get("complete", True)
    msg = summary.get("message", "")
    status = "complete" if complete else ("interrupted" if str(msg).startswith("interrupted") else "incomplete")
    summary = {"status": status, **summary}
    _atomic_write(os.path.join(out_dir, "results.csv"),
                  lambda fh: _write_csv(fh, cols, table, status + ("" if complete else f": {msg}")))
    _atomic_write(os.path.join(out_dir, "summary.json"), lambda fh: json.dump(summary, fh, indent=2))


def _write_csv(fh, cols, table, status="complete"):
    fh.write(f"# status: {status}\n")
    w = csv.writer(fh)
    w.writerow(cols)
    for row in table:
        w.writerow([repr(float(v)) for v in row])


def _atomic_write(path, writer):
    from ..cosim.results import atomic_write

    atomic_write(path, writer)


def read_results(path: str) -> dict[str, np.ndarray]:
    """results.csv -> {"time": (K,), "q": (K, n), ...} (vectors regrouped by name)."""
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    head, arr = rows[0], np.array(rows[1:], dtype=float)
    out: dict[str, list] = {}
    for j, name in enumerate(head):
        base = name.split("[")[0]
        out.setdefault(base, []).append(arr[:, j])
    return {k: (v[0] if k == "time" else np.column_stack(v)) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------
# stability of fixed-step RK4 on the closed loop


def stiffest_eigenvalue(cl: ClosedLoop, traj: Trajectory | None = None, samples: int = 20) -> complex:
    """The closed-loop Jacobian eigenvalue of largest modulus, at x0 or along `traj`."""
    t = ca.SX.sym("t")
    X = ca.SX.sym("X", cl.rhs.size1_in(1))
    P = ca.SX.sym("P", cl.P.size)
    jac = ca.Function("cl_jac", [t, X, P], [ca.jacobian(cl.rhs.expand()(t, X, P), X)])
    points = [(0.0, cl.x0())]
    if traj is not None:
        idx = np.linspace(0, traj.t.size - 1, samples).astype(int)
        points = [(float(traj.t[i]), traj.X[i]) for i in idx]
    worst = 0j
    for tt, xx in points:
        ev = np.linalg.eigvals(np.asarray(jac(tt, xx, cl.P)))
        e = ev[np.argmax(np.abs(ev))]
        if abs(e) > abs(worst):
            worst = complex(e)
    return worst


RK4_REAL_AXIS_LIMIT = 2.785293563405282  # |lambda h| where RK4's stability region meets the negative real axis


def rk4_stability_limit(cl: ClosedLoop, t_end: float = 10.0, h_lo: float = 1e-4, h_hi: float = 5e-3,
                        tol: float = 0.01, z1_bound: float = 1e-3) -> tuple[float, list]:
    """Largest RK4 step (bisection, relative resolution `tol`) for which the closed loop stays bounded
    and still tracks (max |z1| over the last quarter below `z1_bound`).  Returns (h, trials)."""
    trials = []

    def ok(h):
        k = max(1, int(round(t_end / h)))
        hh = t_end / k
        tr = simulate_rk4(cl, hh, t_end, dt_out=hh)
        good = tr.complete
        if good:
            z1 = closed_loop_signals(cl, tr)["z1"]
            good = bool(np.max(np.abs(z1[int(0.75 * z1.shape[0]) :])) < z1_bound)
        trials.append((hh, good))
        return good, hh

    good_lo, h_lo = ok(h_lo)
    if not good_lo:
        raise ModelError("h_lo", h_lo, "the closed loop is not stable even at the smallest step tried")
    while (h_hi - h_lo) / h_lo > tol:
        mid = 0.5 * (h_lo + h_hi)
        good, hh = ok(mid)
        if good:
            h_lo = hh
        else:
            h_hi = hh
    return h_lo, trials
