"""robofmu.robots.claims: the paper's claims checked one by one by simulation (docs/claims.md).

    python -m robofmu.robots.claims --out DIR [--claim ID ...]

co-simulates the paper's Section 4 graph with continuous-time controllers (scenarios/paper_continuous.toml:
RK4 controllers, gauss-seidel-pc at 0.2 ms, which reproduces the monolithic CVODES reference to five
digits; scenarios/paper.toml runs the controllers at 1 kHz instead) and the variants the claims
need (conditions, parts of the proposed controller removed, the comparison controller with the bare
sign, a 200 s horizon, other lc; the 1 kHz graph itself and the monolithic reference's first 0.1 s for
the figures' start-up), prints every claim's numbers and verdict, and writes DIR/claims.json.

Effort and peaks are those of the torque the plants receive.  A co-simulation holds each exchanged
torque over the step (gauss-seidel-pc: the mean of the predictor's and the corrector's), so the nominal
run carries an effort meter per loop (`effort_meter`, a model of this file: an FMU beside the plant that
integrates the same held torque exactly) and keeps the torque of every exchange for the peaks; the
continuous torque between exchanges is the monolithic reference's (robots/reference.py, located on a
fine grid).

Each claim is a `Claim`: where the paper says it, what it says, what is measured, which runs it needs
and a function of those runs' signals that returns its numbers and a verdict computed from them by a
stated criterion.  The measurements are small pure functions of sampled signals (settling_time,
relative_variation, total_variation, ...) that tests/test_claims.py checks against closed forms.
The ablation and sensitivity studies are sweep files (scenarios/sweeps/ablation.toml,
sensitivity_*.toml) run with `robofmu sweep`; robots/ablation.py turns their tables into the figures.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PAPER_SCENARIO = REPO / "scenarios" / "paper_continuous.toml"
HOLDS, FAILS, CONDITIONAL = "holds", "does not hold", "holds only under a condition"

# The paper's numbers (Section 4)
PAPER_SS_ERROR = (9.0e-6, 1.2e-5)  # |z11|, |z12| "after the system reaches a stable state"
LOOP_KINDS = {"proposed": "proposed", "comparison": "comparison", "model_based": "model-based"}


# ---------------------------------------------------------------------------------------------
# measurements on sampled signals (t: (K,), a: (K,) or (K, n))


def window(t, a, t0, t1=math.inf):
    """The samples of a with t0 <= t <= t1."""
    t = np.asarray(t)
    sel = (t >= t0 - 1e-12) & (t <= t1 + 1e-12)
    return np.asarray(a)[sel]


def value_at(t, a, tt):
    """a at the sample nearest to time tt."""
    return np.asarray(a)[int(np.argmin(np.abs(np.asarray(t) - tt)))]


def settling_time(t, e, tol):
    """Per column: the first sample time after which |e| < tol for good (t[0] if always, None if |e| >= tol
    at the last sample); tol a number or one per column."""
    t = np.asarray(t)
    e = np.asarray(e)
    e2 = e if e.ndim == 2 else e[:, None]
    tols = np.broadcast_to(np.asarray(tol, dtype=float), (e2.shape[1],))
    out = []
    for j in range(e2.shape[1]):
        above = np.nonzero(np.abs(e2[:, j]) >= tols[j])[0]
        if above.size == 0:
            out.append(float(t[0]))
        elif above[-1] == t.size - 1:
            out.append(None)
        else:
            out.append(float(t[above[-1] + 1]))
    return out if e.ndim == 2 else out[0]


def relative_variation(a):
    """(max - min) / max |a| per column: 0 for a constant, ~2 for a sine about zero."""
    a = np.asarray(a, dtype=float)
    return (np.max(a, axis=0) - np.min(a, axis=0)) / np.max(np.abs(a), axis=0)


def total_variation(a):
    """sum |a[k+1] - a[k]| per column (a sine of amplitude A over one period: 4 A)."""
    return np.sum(np.abs(np.diff(np.asarray(a, dtype=float), axis=0)), axis=0)


def crossings(t, a, b):
    """Per column: the sample times at which |a| > |b| starts or stops holding."""
    t = np.asarray(t)
    a2, b2 = np.atleast_2d(np.asarray(a).T).T, np.atleast_2d(np.asarray(b).T).T
    out = []
    for j in range(a2.shape[1]):
        d = (np.abs(a2[:, j]) > np.abs(b2[:, j])).astype(int)
        out.append([float(x) for x in t[np.nonzero(np.diff(d))[0] + 1]])
    return out


def convergence_time(t, a, band=0.1, t_from=None):
    """Per column: the first time after which a stays within band x |its mean over the last quarter|
    of that mean (None if it leaves the band in the last sample)."""
    t = np.asarray(t)
    a = np.asarray(a, dtype=float)
    t_from = t[0] + 0.75 * (t[-1] - t[0]) if t_from is None else t_from
    ref = np.mean(window(t, a, t_from), axis=0)
    return settling_time(t, a - ref, band * np.abs(ref)) if np.ndim(ref) == 0 else \
        [settling_time(t, a[:, j] - ref[j], band * abs(ref[j])) for j in range(a.shape[1])]


def observer_lag_prediction(t, omega, M, L0):
    """The observer error eq. (26) predicts for a slowly varying omega with eps_bar = 0:
    omega_tilde' = omega' - l(x) omega_tilde, l(x) = diag(L0) M^-1, so in quasi-steady state
    omega_tilde = l(x)^-1 omega' = M diag(L0)^-1 omega'.  M: (K, n, n) mass matrices along the run."""
    wd = np.gradient(np.asarray(omega), np.asarray(t), axis=0)
    return np.einsum("kij,kj->ki", np.asarray(M), wd / np.asarray(L0, dtype=float)[None, :])


def rbf_features(sig, centres, eta):
    """S(Z) (K x N) of the paper's Gaussian network (eq. 3) on Z = [x1, x2, alpha, alpha'] of a run."""
    Z = np.hstack([sig["q"], sig["qd"], sig["alpha"], sig["alpha_dot"]])
    d2 = ((Z[:, None, :] - np.asarray(centres).T[None, :, :]) ** 2).sum(-1)
    return np.exp(-d2 / eta ** 2)


# ---------------------------------------------------------------------------------------------
# runs: variants of the paper graph, co-simulated in memory


def paper_graph(loops=("proposed", "comparison"), stop_time: float = 40.0, builds: dict | None = None,
                starts: dict | None = None, mass_scale: float = 1.0, scenario=None, build: dict | None = None,
                meters: bool = False):
    """The paper scenario (PAPER_SCENARIO, or `scenario`: scenarios/paper.toml for the 1 kHz digital
    controllers) as a Scenario with only the given loops ('proposed', 'comparison', 'model_based': the
    model-based tau_0 of eq. 13 with the true f, an ideal baseline), a horizon, per-instance build overrides
    {instance: table} (controller settings under controller.<kind>, so they are checked for that kind only),
    overrides of the shared [build] table (`build`, merged section by section: {"arm": {"lc": [...]}} changes
    the plant and the controllers' nominal model alike), start values {instance: {var: value}} and every
    plant's masses and inertias scaled by mass_scale (the controllers keep the nominal model).  meters: an
    effort meter (effort_meter) on every loop's torque, `effort_<loop>`."""
    from ..cosim.scenario import load_with_base, scenario_from_dict
    from .arm import paper_arm

    path = str(scenario or PAPER_SCENARIO)
    d = copy.deepcopy(load_with_base(path))
    conns = list(d["scenario"]["connections"])
    if "model_based" in loops:
        d["instances"]["plant_model_based"] = {"model": "plant"}
        d["instances"]["model_based"] = {"model": "model-based"}
        conns += [c.replace("plant_proposed", "plant_model_based").replace("proposed.", "model_based.")
                  for c in conns if "proposed" in c] + ["disturbance.f -> model_based.f"]
    for loop in ("proposed", "comparison"):
        if loop not in loops:
            del d["instances"][loop], d["instances"]["plant_" + loop]
            conns = [c for c in conns if loop not in c.replace("model_based", "")]
    if meters:
        for loop in loops:
            d["instances"][f"effort_{loop}"] = {"model": f"{os.path.abspath(__file__)}:effort_meter"}
            conns.append(f"{loop}.tau -> effort_{loop}.tau")
    d["scenario"]["connections"] = conns
    d["scenario"]["stop_time"] = float(stop_time)
    for section, table in (build or {}).items():
        d.setdefault("build", {}).setdefault(section, {}).update(copy.deepcopy(table))
    for inst, table in (builds or {}).items():
        d["instances"][inst]["build"] = copy.deepcopy(table)
    if mass_scale != 1.0:
        arm = paper_arm()
        for loop in loops:
            d["instances"]["plant_" + loop].setdefault("start", {}).update(
                {"m": [k.mass * mass_scale for k in arm.links], "I": [k.inertia * mass_scale for k in arm.links]})
    for inst, st in (starts or {}).items():
        d["instances"][inst].setdefault("start", {}).update(copy.deepcopy(st))
    return scenario_from_dict(d, path)


def components(**off) -> dict:
    """The per-instance build table of a proposed controller with parts removed (components(observer=False))."""
    return {"controller": {"proposed": {"components": {k: bool(v) for k, v in off.items()}}}}


def effort_meter():
    """The effort meter, a model file entry (`model = ".../robots/claims.py:effort_meter"`): its state
    integrates the square of its input, E' = tau^2, by Euler steps, which are exact for an input held over the
    step.  Connected to a controller's torque beside the plant, it receives exactly what the plant receives:
    under Gauss-Seidel and Jacobi the exchanged torque held over the step, under gauss-seidel-pc the mean of
    the predictor's and the corrector's torque (which no output records), so E(t) is the effort the plant
    received up to t, to rounding, whatever the output interval."""
    from robofmu.codegen.model import Model

    m = Model("effort_meter", "integral of the squared input as the master applies it (held over each step)",
              integrator="euler")
    tau = m.input("tau", 0.0, size=2, unit="N.m", description="the torque a plant receives")
    E = m.state("E", 0.0, size=2, unit="N2.m2.s", description="integral of tau^2 dt since the start")
    m.der(E, tau * tau)
    m.output("effort", E, unit="N2.m2.s", description="integral of tau^2 dt since the start")
    return m


def run_graph(sc, cache_dir: str | None = None, exchanges: bool = False) -> dict:
    """Co-simulate a Scenario in memory; {loop: signal dict} (robots/report.py) with its summary metrics.

    A loop with an effort meter (paper_graph(meters=True)) gets sig["effort_cum"], the meter's integral of the
    torque the plant received, and its metrics take the effort from it.  exchanges: record every exchange
    (output_interval = step) and keep the torque of each in sig["exchanges"] = {"time", "tau"}; the other
    signals are then taken at the scenario's own output interval, the same rows (bit for bit) as a run that
    records only those."""
    from .provider import paper_final_variables, paper_loops
    from ..cosim.run import prepare, simulate
    from .reference import metric_windows, summary_metrics

    every = sc.record_every
    if exchanges:
        sc.output_interval = sc.step
    # prepare + simulate + the paper loops: `robofmu run` without its output folder and its step advice
    sc, fmus, mds = prepare(sc, cache_dir)
    res = simulate(sc, fmus, progress=False, quiet=True, final=paper_final_variables(sc, mds))
    if not res.complete:
        raise RuntimeError(f"{sc.path}: the run did not complete: {res.message}")
    out = {}
    for c, sig in paper_loops(sc, res, mds).items():
        sig = dict(sig)
        if exchanges:
            sig["exchanges"] = {"time": sig["time"], "tau": sig["tau"]}
            rows = np.arange(0, sig["time"].size, every)
            if rows[-1] != sig["time"].size - 1:
                rows = np.append(rows, sig["time"].size - 1)
            sig = {k: (v[rows] if isinstance(v, np.ndarray) and v.shape[:1] == res.time.shape else v)
                   for k, v in sig.items()}
            if every > 1:
                sig["tau_held"] = False  # the rows kept are not every exchange
        if f"effort_{c}" in sc.instances and res.has(f"effort_{c}", "effort"):
            e = res.get(f"effort_{c}", "effort")
            sig["effort_cum"], sig["effort_cum_method"] = (e[rows] if exchanges else e), "meter"
        sig["metrics"] = summary_metrics(sig, windows=metric_windows(sc.start_time, sc.stop_time))
        out[c] = sig
    return out


DIGITAL_SCENARIO = REPO / "scenarios" / "paper.toml"


def _lengths() -> tuple:
    """The paper arm's link lengths l_i (robots/arm.py); lc_i = fraction x l_i.  An absolute import: the module
    is also run as a model file (effort_meter), outside its package, and RUNS calls this when it loads."""
    from robofmu.robots.arm import paper_arm

    return tuple(float(link.length) for link in paper_arm().links)


LC_FRACTIONS = (0.25, 0.5, 0.75, 1.0)


def _lc(fraction: float) -> dict:
    return {"arm": {"preset": "paper_2link", "lc": [fraction * x for x in _lengths()]}}


# The runs the claims need: name -> (what it is, keyword arguments of paper_graph; "exchanges": run_graph's
# option, "reference": instead the monolithic CVODES loops over that horizon)
RUNS = {
    "nominal": ("the paper's Section 4 graph, 40 s, with the model-based tau_0 loop added, every exchange's torque "
                "kept and an effort meter on every loop",
                dict(loops=("proposed", "comparison", "model_based"), meters=True, exchanges=True)),
    "mass": ("the same with every plant's m and I x 1.3 (controllers keep the nominal model)",
             dict(loops=("proposed", "comparison", "model_based"), mass_scale=1.3)),
    "disturbance": ("the same with the disturbance force doubled (disturbance.scale = 2)",
                    dict(loops=("proposed", "comparison", "model_based"), starts={"disturbance": {"scale": 2.0}})),
    "both": ("mass x 1.3 and the disturbance doubled",
             dict(loops=("proposed", "comparison", "model_based"), mass_scale=1.3,
                  starts={"disturbance": {"scale": 2.0}})),
    "no_observer": ("the proposed controller without the disturbance observer, 40 s",
                    dict(loops=("proposed",), builds={"proposed": components(observer=False)})),
    "no_network": ("the proposed controller without the network, 40 s",
                   dict(loops=("proposed",), builds={"proposed": components(network=False)})),
    "no_integral": ("the proposed controller without the integral term (S1 = z1), 40 s",
                    dict(loops=("proposed",), builds={"proposed": components(integral=False)})),
    "bare_sign": ("the comparison controller with the bare sgn(z2) of Section 4 (boundary_layer = 0), 10 s",
                  dict(loops=("comparison",), stop_time=10.0, starts={"comparison": {"boundary_layer": 0.0}})),
    "eps_bar": ("the proposed controller with eps_bar = 0.5 N m in the observer (eqs. 20, 23), 10 s",
                dict(loops=("proposed",), stop_time=10.0, starts={"proposed": {"eps_bar": [0.5, 0.5]}})),
    "long": ("the proposed and comparison controllers over 200 s", dict(stop_time=200.0)),
    "digital": ("the paper's graph as scenarios/paper.toml runs it: 1 kHz digital controllers (exponential Euler), "
                "Gauss-Seidel every 1 ms, 40 s", dict(scenario=DIGITAL_SCENARIO)),
    "reference_start": ("the monolithic loops of both controllers (CVODES, rtol 1e-10) over the first 0.1 s",
                        dict(reference=0.1)),
    **{f"lc_{f:g}": (f"lc = {f:g} l for the plant and the controllers' model, 40 s", dict(build=_lc(f)))
       for f in LC_FRACTIONS if f != 0.5},
}


def reference_runs(t_end: float) -> dict:
    """{kind: signal dict with its summary metrics} of the monolithic CVODES loops of both controllers."""
    from .config import BuildConfig
    from .reference import closed_loop_signals, metric_windows, paper_loop, simulate_cvodes, summary_metrics

    out = {}
    for kind in ("proposed", "comparison"):
        cl = paper_loop(BuildConfig(), kind)
        sig = closed_loop_signals(cl, simulate_cvodes(cl, t_end, 1e-3))
        sig["metrics"] = summary_metrics(sig, windows=metric_windows(0.0, t_end))
        out[kind] = sig
    return out


def run_all(names, cache_dir: str | None = None, log=None) -> dict:
    out = {}
    for name in names:
        t0 = time.perf_counter()
        kw = dict(RUNS[name][1])
        if "reference" in kw:
            out[name] = reference_runs(kw["reference"])
        else:
            exchanges = kw.pop("exchanges", False)
            out[name] = run_graph(paper_graph(**kw), cache_dir, exchanges=exchanges)
        if log:
            log(f"run {name}: {RUNS[name][0]} ({time.perf_counter() - t0:.1f} s)")
    return out


# ---------------------------------------------------------------------------------------------
# the claims


@dataclass
class Claim:
    id: str
    where: str  # section / equation / figure of the paper
    statement: str  # what the paper says (quoted or closely paraphrased)
    measure: str  # what robofmu measures
    runs: tuple  # names in RUNS
    check: object  # function(runs) -> (numbers: dict, verdict: str, reason: str)


def _r(x, digits=4):
    """Numbers for the report: floats rounded to `digits` significant digits, recursively."""
    if isinstance(x, dict):
        return {k: _r(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_r(v, digits) for v in np.asarray(x, dtype=object).tolist()] if np.ndim(x) else _r(float(x))
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if x == 0 or not math.isfinite(x) else float(f"{x:.{digits}g}")
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def _last_quarter(sig):
    t = sig["time"]
    return t[0] + 0.75 * (t[-1] - t[0])


def check_network_approximates(R):
    out = {}
    for c in ("proposed", "comparison"):
        s = R["nominal"][c]
        t0 = _last_quarter(s)
        tgt, nn = window(s["time"], s["nn_target"], t0), window(s["time"], s["nn"], t0)
        out[c] = {"max_abs_target": np.max(np.abs(tgt), 0), "max_abs_network": np.max(np.abs(nn), 0),
                  "max_abs_eps": np.max(np.abs(tgt - nn), 0),
                  "share_supplied": 1 - np.max(np.abs(tgt - nn), 0) / np.max(np.abs(tgt), 0)}
    s = R["no_observer"]["proposed"]
    t0 = _last_quarter(s)
    tgt, nn = window(s["time"], s["nn_target"], t0), window(s["time"], s["nn"], t0)
    out["proposed_without_observer"] = {"max_abs_network": np.max(np.abs(nn), 0),
                                        "share_supplied": 1 - np.max(np.abs(tgt - nn), 0) / np.max(np.abs(tgt), 0)}
    sp = R["nominal"]["proposed"]
    z2 = window(sp["time"], sp["z2"], _last_quarter(sp))
    out["proposed_z2_last_quarter"] = {"max_abs": np.max(np.abs(z2), 0), "mean": np.mean(z2, 0)}
    out["proposed_W_norm_at_end"] = sp["W_norm"][-1]
    share = out["proposed"]["share_supplied"]
    verdict = HOLDS if np.all(share >= 0.9) else FAILS
    reason = ("over the last quarter the proposed controller's network supplies "
              f"{100 * share[0]:.2g} % and {100 * share[1]:.2g} % of C alpha + G (criterion: >= 90 %); the observer's "
              "omega_hat carries it instead, and the adaptation (18), driven by z2, which the observer keeps below "
              f"{out['proposed_z2_last_quarter']['max_abs'][0]:.2g} rad/s and oscillating about zero (mean "
              f"{out['proposed_z2_last_quarter']['mean'][0]:.2g} rad/s), stays near W = 0 (without the observer it supplies "
              f"{100 * out['proposed_without_observer']['share_supplied'][0]:.2g} %, "
              f"{100 * out['proposed_without_observer']['share_supplied'][1]:.2g} %); the comparison controller's "
              f"network supplies {100 * out['comparison']['share_supplied'][0]:.3g} %, "
              f"{100 * out['comparison']['share_supplied'][1]:.3g} % of its target M alpha' + C alpha + G")
    return out, verdict, reason


def check_network_basis(R):
    """How different the 256 Gaussians are over the operating range (t >= 0.5 s of the nominal run)."""
    from .rbf import make_centres

    s = R["nominal"]["proposed"]
    t = s["time"]
    sel = t >= 0.5
    sub = {k: s[k][sel] for k in ("q", "qd", "alpha", "alpha_dot")}
    S = rbf_features(sub, make_centres(8, None), 10.0)
    Zs = np.hstack([sub["q"], sub["qd"], sub["alpha"], sub["alpha_dot"]])
    sv = np.linalg.svd(S[::10], compute_uv=False)
    tgt = s["nn_target"][sel]
    one = S[:, :1]
    c1 = np.linalg.lstsq(one, tgt, rcond=None)[0]
    Wc = np.asarray(R["nominal"]["comparison"]["W_final"]).reshape(-1, 2, order="F")  # node x joint at 40 s
    out = {"comparison_learned_weights_at_40s": {"mean": Wc.mean(0), "min": Wc.min(0), "max": Wc.max(0)},
           "Z_max_abs_after_0.5s": np.max(np.abs(Zs), 0), "S_min": S.min(), "S_max": S.max(),
           "largest_node_ratio_per_sample": float(np.max(S.max(1) / S.min(1))),
           "singular_value_ratio_2_to_1": sv[1] / sv[0],
           "one_node_fit_max_error": np.max(np.abs(one @ c1 - tgt), 0), "max_abs_target": np.max(np.abs(tgt), 0)}
    ratio = out["singular_value_ratio_2_to_1"]
    verdict = FAILS if ratio < 0.01 else HOLDS
    reason = (f"every one of the 256 Gaussians lies in [{out['S_min']:.3f}, {out['S_max']:.3f}] over the operating "
              f"range; the second singular value of S(Z) is {ratio:.2g} of the first, and a single node fits C alpha + G "
              f"within {out['one_node_fit_max_error'][0]:.2g}, {out['one_node_fit_max_error'][1]:.2g} N m: with eta = 10 and "
              "centres at +-1 the network is one adaptive bias per joint, not a function approximator "
              "(criterion for 'approximator': second singular value >= 1 % of the first); the comparison "
              f"controller's 256 learned weights per joint all lie in [{out['comparison_learned_weights_at_40s']['min'][0]:.4g}, "
              f"{out['comparison_learned_weights_at_40s']['max'][0]:.4g}] and [{out['comparison_learned_weights_at_40s']['min'][1]:.4g}, "
              f"{out['comparison_learned_weights_at_40s']['max'][1]:.4g}] N m")
    return out, verdict, reason


def check_weights(R):
    out = {}
    for c in ("proposed", "comparison"):
        s = R["nominal"][c]
        t, W = s["time"], s["W_norm"]
        t0 = _last_quarter(s)
        out[c] = {"max_W_norm": np.max(W, 0), "relative_variation_last_quarter": relative_variation(window(t, W, t0)),
                  "convergence_time_10pct": convergence_time(t, W, 0.1)}
        sl = R["long"][c]
        out[c]["max_W_norm_150_200s"] = np.max(window(sl["time"], sl["W_norm"], 150.0), 0)
        out[c]["max_W_norm_30_40s_of_200s_run"] = np.max(window(sl["time"], sl["W_norm"], 30.0, 40.0), 0)
    p, c = out["proposed"], out["comparison"]
    bounded = all(np.all(out[k]["max_W_norm_150_200s"] <= 1.5 * np.max(out[k]["max_W_norm"])) for k in out)
    out["digital_1kHz"] = weights_digital_against_continuous(R)
    converges = np.all(p["relative_variation_last_quarter"] <= 0.1)
    verdict = HOLDS if (bounded and converges) else CONDITIONAL if bounded else FAILS
    reason = (f"bounded: yes (max ||W_i|| {p['max_W_norm'][0]:.2g}, {p['max_W_norm'][1]:.2g} N m over 40 s and "
              f"{p['max_W_norm_150_200s'][0]:.2g}, {p['max_W_norm_150_200s'][1]:.2g} N m over [150, 200] s); "
              "converging to a constant: no, the proposed weight norms swing by "
              f"{100 * p['relative_variation_last_quarter'][0]:.0f} % and {100 * p['relative_variation_last_quarter'][1]:.0f} % "
              "of their maximum over the last quarter with the trajectory's period (criterion: <= 10 %), while the "
              f"comparison's vary by {100 * c['relative_variation_last_quarter'][0]:.0f} % and "
              f"{100 * c['relative_variation_last_quarter'][1]:.0f} % (joint 1 within 10 % of its final level from "
              f"{c['convergence_time_10pct'][0]:.2g} s): the comparison's weights settle, the proposed controller's do not, "
              "so 'faster than [6]' does not hold either. Condition: bounded, not convergent. The 1 kHz run "
              "(scenarios/paper.toml, Fig. 7 of `robofmu run`) ends with proposed ||W_i|| "
              f"{out['digital_1kHz']['proposed']['end_ratio'][0]:.2f}x, {out['digital_1kHz']['proposed']['end_ratio'][1]:.2f}x "
              "the continuous ones (the largest difference "
              f"{100 * out['digital_1kHz']['proposed']['max_abs_difference_over_continuous_max'][0]:.0f} %, "
              f"{100 * out['digital_1kHz']['proposed']['max_abs_difference_over_continuous_max'][1]:.0f} % of their maximum), "
              "a difference set by the start-up and forgotten at the leakage rate gamma sigma = 0.02 1/s; the comparison's "
              f"agree within {100 * np.max(out['digital_1kHz']['comparison']['max_abs_difference_over_continuous_max']):.1f} %")
    return out, verdict, reason


def weights_digital_against_continuous(R) -> dict:
    """The weight norms of the 1 kHz run (scenarios/paper.toml, what `robofmu run` draws in Fig. 7) against the
    continuous-time run of the claims: their extremes, their values at the end, their largest difference, and
    where the difference comes from: int z2 over the start (the adaptive law (18) integrates S z2), and the
    difference per 5 s window times exp(gamma sigma t) (constant if the law only forgets what the start set)."""
    out = {}
    for c in ("proposed", "comparison"):
        sd, sn = R["digital"][c], R["nominal"][c]
        if sd["time"].shape != sn["time"].shape or not np.allclose(sd["time"], sn["time"]):
            raise RuntimeError("the 1 kHz and the continuous runs do not share their output times")
        t, Wd, Wn = sn["time"], sd["W_norm"], sn["W_norm"]
        dW = np.abs(Wd - Wn)
        e = window(t, np.ones_like(t), 0.0, 0.1).size
        row = {"max_W_norm_1kHz": np.max(Wd, 0), "max_W_norm_continuous": np.max(Wn, 0),
               "W_norm_at_end_1kHz": Wd[-1], "W_norm_at_end_continuous": Wn[-1], "end_ratio": Wd[-1] / Wn[-1],
               "max_ratio": np.max(Wd, 0) / np.max(Wn, 0),
               "max_abs_difference_over_continuous_max": np.max(dW, 0) / np.max(Wn, 0),
               "int_z2_0_0.1s_1kHz": np.trapezoid(sd["z2"][:e], t[:e], axis=0),
               "int_z2_0_0.1s_continuous": np.trapezoid(sn["z2"][:e], t[:e], axis=0)}
        if c == "proposed":
            from .controllers import PAPER as LAW

            rate = LAW["gamma"] * LAW["sigma"]  # gamma sigma of the paper's adaptive law (18)
            scaled = [np.max(window(t, dW, a, a + 5.0), 0) * math.exp(rate * (a + 2.5)) for a in np.arange(5.0, 40.0, 5.0)]
            row["max_difference_per_5s_times_exp_gamma_sigma_t"] = {"min": np.min(scaled, 0), "max": np.max(scaled, 0)}
        out[c] = row
    return out


def check_approximation_error(R):
    out = {}
    for c in ("proposed", "comparison"):
        s = R["nominal"][c]
        t = s["time"]
        out[c] = {"abs_eps_at_0.3s": np.abs(value_at(t, s["eps"], 0.3)),
                  "max_abs_eps_after_0.3s": np.max(np.abs(window(t, s["eps"], 0.3)), 0),
                  "max_abs_eps_last_quarter": np.max(np.abs(window(t, s["eps"], _last_quarter(s))), 0),
                  "eps_range_after_10s": [np.min(window(t, s["eps"], 10.0), 0), np.max(window(t, s["eps"], 10.0), 0)],
                  "max_abs_target_after_0.3s": np.max(np.abs(window(t, s["nn_target"], 0.3)), 0)}
    s = R["nominal"]["proposed"]
    t = s["time"]
    # what the proposed controller is missing in total: tau_0 (13) compensates J^T f + C alpha + G; (27) has
    # W^T S - omega_hat instead.  With omega = W^T S - J^T f - (C qd + G): residual = -(omega - omega_hat) - C z2.
    resid = s["tau_f"] + s["nn_target"] - (s["nn"] - s["omega_hat"])
    out["proposed_total_compensation_residual_max_after_0.3s"] = np.max(np.abs(window(t, resid, 0.3)), 0)
    p = out["proposed"]
    rel = p["max_abs_eps_after_0.3s"] / p["max_abs_target_after_0.3s"]
    verdict = HOLDS if np.all(rel <= 0.05) else FAILS
    r = out["proposed_total_compensation_residual_max_after_0.3s"]
    reason = (f"the proposed network's error eps = C alpha + G - W^T S is {p['abs_eps_at_0.3s'][0]:.3g}, "
              f"{p['abs_eps_at_0.3s'][1]:.3g} N m at 0.3 s and never falls below ~{100 * rel.min():.0f} % of its target "
              f"(criterion for ~0: <= 5 %); the comparison's falls to {out['comparison']['max_abs_eps_last_quarter'][0]:.2g}, "
              f"{out['comparison']['max_abs_eps_last_quarter'][1]:.2g} N m, so the proposed error is the larger one. "
              "It holds only if 'approximation error' is read as what the network and the observer together leave "
              f"uncompensated (J^T f + C alpha + G - W^T S + omega_hat): {r[0]:.2g}, {r[1]:.2g} N m after 0.3 s, "
              "the observer's work")
    return out, verdict, reason


def check_observer(R):
    from .arm import paper_arm
    from .plant import arm_dynamics

    s = R["nominal"]["proposed"]
    t = s["time"]
    err = s["omega"] - s["omega_hat"]
    big = np.max(np.abs(window(t, s["omega"], 0.5)), 0)
    out = {"abs_error_at_0.5s": np.abs(value_at(t, err, 0.5)), "max_abs_error_after_0.5s": np.max(np.abs(window(t, err, 0.5)), 0),
           "max_abs_omega_after_0.5s": big, "time_to_1pct_of_max_omega": settling_time(t, err, 0.01 * big)}
    # eq. (26): the residual error is the lag l(x)^-1 omega' (omega' != 0 in this scenario)
    arm = paper_arm()
    fns = arm_dynamics(arm)
    t0 = _last_quarter(s)
    sel = t >= t0 - 1e-12
    M = np.array([np.asarray(fns.mass_matrix(q, arm.parameter_vector())) for q in s["q"][sel]])
    pred = observer_lag_prediction(t[sel], s["omega"][sel], M, (100.0, 10.0))
    meas = err[sel]
    out["lag_prediction_eq26"] = {"rms_measured": np.sqrt(np.mean(meas ** 2, 0)), "rms_predicted": np.sqrt(np.mean(pred ** 2, 0)),
                                  "rms_of_difference": np.sqrt(np.mean((meas - pred) ** 2, 0))}
    # what omega is made of: external disturbance vs the model terms the network was meant to learn
    out["rms_JTf_last_quarter"] = np.sqrt(np.mean(s["tau_f"][sel] ** 2, 0))
    out["rms_Cqd_plus_G_last_quarter"] = np.sqrt(np.mean(s["tau_bias"][sel] ** 2, 0))
    ok = np.all(out["max_abs_error_after_0.5s"] <= 0.01 * big)
    verdict = HOLDS if ok else FAILS
    lag = out["lag_prediction_eq26"]
    reason = (f"|omega - omega_hat| is {out['abs_error_at_0.5s'][0]:.2g}, {out['abs_error_at_0.5s'][1]:.2g} N m at 0.5 s and "
              f"below 1 % of max |omega| from {out['time_to_1pct_of_max_omega'][0]:.2g} s, "
              f"{out['time_to_1pct_of_max_omega'][1]:.2g} s on (criterion: <= 1 % after 0.5 s); the residual is the lag "
              f"eq. (26) predicts for a varying omega, l(x)^-1 omega' (RMS {lag['rms_measured'][0]:.2g} measured, "
              f"{lag['rms_predicted'][0]:.2g} predicted, joint 1). What it estimates is mostly not the disturbance: "
              f"RMS J^T f = {out['rms_JTf_last_quarter'][0]:.2g}, {out['rms_JTf_last_quarter'][1]:.2g} N m against "
              f"C qd + G = {out['rms_Cqd_plus_G_last_quarter'][0]:.2g}, {out['rms_Cqd_plus_G_last_quarter'][1]:.2g} N m")
    return out, verdict, reason


def check_tracking(R):
    p, c = R["nominal"]["proposed"]["metrics"], R["nominal"]["comparison"]["metrics"]
    sp = R["nominal"]["proposed"]
    mean_z1 = np.mean(window(sp["time"], sp["z1"], _last_quarter(sp)), 0)
    out = {"proposed_max_abs_z1_30_40s": p["max_abs_z1_ss"], "comparison_max_abs_z1_30_40s": c["max_abs_z1_ss"],
           "ratio_comparison_to_proposed": np.divide(c["max_abs_z1_ss"], p["max_abs_z1_ss"]),
           "paper_proposed": PAPER_SS_ERROR, "paper_over_ours": np.divide(PAPER_SS_ERROR, p["max_abs_z1_ss"]),
           "proposed_mean_z1_30_40s": mean_z1,
           "proposed_rms_z1_20_40s": p["rms_z1"], "comparison_rms_z1_20_40s": c["rms_z1"]}
    better = np.all(out["ratio_comparison_to_proposed"] > 1)
    verdict = HOLDS if better else FAILS
    reason = (f"max |z1| over [30, 40] s: proposed {p['max_abs_z1_ss'][0]:.3g}, {p['max_abs_z1_ss'][1]:.3g} rad; comparison "
              f"{c['max_abs_z1_ss'][0]:.3g}, {c['max_abs_z1_ss'][1]:.3g} rad ({out['ratio_comparison_to_proposed'][0]:.0f}x, "
              f"{out['ratio_comparison_to_proposed'][1]:.0f}x larger; criterion: larger for both joints). The paper's own "
              "numbers: C17")
    return out, verdict, reason


def check_paper_numbers(R):
    sp = R["nominal"]["proposed"]
    w = window(sp["time"], sp["z1"], _last_quarter(sp))
    ours = np.max(np.abs(w), 0)
    out = {"paper_abs": PAPER_SS_ERROR, "ours_max_abs_z1_30_40s": ours, "paper_over_ours": np.divide(PAPER_SS_ERROR, ours),
           "ours_mean_z1_30_40s": np.mean(w, 0), "ours_z1_at_40s": sp["z1"][-1]}
    ratio = out["paper_over_ours"]
    # lc, which the paper does not give, moves the steady-state error (the observer's lag follows omega', and
    # the gravity and Coriolis torques in omega scale with lc)
    lc = {}
    for f in LC_FRACTIONS:
        run = R["nominal"] if f == 0.5 else R.get(f"lc_{f:g}")
        if run is None:
            continue
        row = {"lc": [f * x for x in _lengths()]}
        for c in ("proposed", "comparison"):
            m = run[c]["metrics"]["max_abs_z1_ss"]
            row[c] = {"max_abs_z1_30_40s": m, "relative_to_lc_half": np.divide(m, R["nominal"][c]["metrics"]["max_abs_z1_ss"])}
        row["paper_over_ours"] = np.divide(PAPER_SS_ERROR, row["proposed"]["max_abs_z1_30_40s"])
        lc[f"{f:g} l"] = row
    out["lc_sensitivity"] = lc
    verdict = HOLDS if np.all((ratio >= 0.5) & (ratio <= 2.0)) else FAILS
    reason = (f"ours: max |z1| over [30, 40] s {ours[0]:.3g}, {ours[1]:.3g} rad, oscillating about zero (mean "
              f"{out['ours_mean_z1_30_40s'][0]:.2g}, {out['ours_mean_z1_30_40s'][1]:.2g} rad) with the trajectory's period; "
              f"the paper's -9.0e-6 and -1.2e-5 rad are {ratio[0]:.2g}x and {ratio[1]:.2g}x larger (criterion for "
              "'reproduced': within a factor 2). The paper's numbers depend on what it does not give (RBF centres, lc, "
              "eps_bar, its solver); ours are converged (docs/model.md: co-simulation and CVODES agree to 5 digits)"
              + "".join(f"; with lc = {k} the paper's are {v['paper_over_ours'][0]:.2g}x, {v['paper_over_ours'][1]:.2g}x ours"
                        for k, v in lc.items() if k != "0.5 l"))
    return out, verdict, reason


def check_why_better(R):
    full = R["nominal"]["proposed"]["metrics"]["max_abs_z1_ss"]
    out = {"full": full}
    for name in ("no_integral", "no_observer", "no_network"):
        m = R[name]["proposed"]["metrics"]["max_abs_z1_ss"]
        out[name] = {"max_abs_z1_30_40s": m, "ratio_to_full": np.divide(m, full)}
    out["comparison_over_proposed_without_observer"] = np.divide(R["nominal"]["comparison"]["metrics"]["max_abs_z1_ss"],
                                                                 out["no_observer"]["max_abs_z1_30_40s"])
    sc = R["nominal"]["comparison"]  # for the 20 s sweeps: the comparison controller over their window
    out["comparison_max_abs_z1_15_20s"] = np.max(np.abs(window(sc["time"], sc["z1"], 15.0, 20.0)), 0)
    ok = np.all(out["no_integral"]["ratio_to_full"] > 1.5) and np.all(out["no_observer"]["ratio_to_full"] > 1.5)
    verdict = HOLDS if ok else FAILS
    reason = (f"removing the integral term multiplies the steady-state error by {out['no_integral']['ratio_to_full'][0]:.2g}, "
              f"{out['no_integral']['ratio_to_full'][1]:.2g}; removing the observer by {out['no_observer']['ratio_to_full'][0]:.0f}, "
              f"{out['no_observer']['ratio_to_full'][1]:.0f}; removing the network by {out['no_network']['ratio_to_full'][0]:.3f}, "
              f"{out['no_network']['ratio_to_full'][1]:.3f} (criterion: a part matters if removing it costs > 1.5x). Both "
              "named causes hold; the observer is by far the larger, and the network, the paper's title, contributes nothing")
    return out, verdict, reason


def sampled_loop_multipliers(h: float = 1e-3, discretization: str = "exponential-euler", kind: str = "proposed"):
    """Eigenvalues of the paper loop's step map over one Gauss-Seidel exchange of h at the start state (plant,
    controller), linearized from the Blocks the FMUs are made of: the torque set at t_k is held over the step
    while the plant and the controller step.  Returns the eigenvalues away from 1 (|mu - 1| > 0.01)."""
    import casadi as ca

    from .config import config_from_dict

    cfg = config_from_dict({"controller": {"discretization": discretization}})
    P, Cb = cfg.make_block("plant"), cfg.make_block(kind, "controller")
    T, D = cfg.make_block("trajectory"), cfg.make_block("disturbance")

    def outs(blk, y):
        return {k: y[sl] for k, sl in blk.yslices().items()}

    def inputs(blk, vals):
        return ca.vertcat(*[vals[k] if k in vals else ca.MX(blk.u0()[sl]) for k, sl in blk.uslices().items()])

    t = 0.0
    xp, xc = ca.MX.sym("xp", P.nx), ca.MX.sym("xc", Cb.nx)
    yT = outs(T, T.output(t, ca.MX(0, 1), ca.MX(T.u0()), T.p0()))
    yD = outs(D, D.output(t, ca.MX(0, 1), ca.MX(D.u0()), D.p0()))
    yP = outs(P, P.output(t, xp, ca.MX(P.u0()), P.p0()))
    uc = inputs(Cb, {"q": yP["q"], "qd": yP["qd"], "xd": yT["xd"], "xd_dot": yT["xd_dot"], "xd_ddot": yT["xd_ddot"]})
    up = inputs(P, {"tau": outs(Cb, Cb.output(t, xc, uc, Cb.p0()))["tau"], "f": yD["f"]})
    X = ca.vertcat(xp, xc)
    X1 = ca.vertcat(P.step(t, h, xp, up, P.p0()), Cb.step(t, h, xc, uc, Cb.p0()))
    x0p = np.asarray(P.init(P.p0(), P.u0())).ravel()
    x0c = np.asarray(Cb.init(Cb.p0(), np.asarray(ca.Function("u", [xp], [uc])(x0p)).ravel())).ravel()
    J = np.asarray(ca.Function("J", [X], [ca.jacobian(X1, X)])(np.concatenate([x0p, x0c])))
    ev = np.linalg.eigvals(J)
    ev = ev[np.abs(ev - 1) > 0.01]
    return ev[np.argsort(ev.real)]


def startup_alternation(R, h: float = 1e-3) -> dict:
    """The 1 kHz run's start-up alternation (Fig. 6's joint-2 inset): its torque at 1-4 ms against the
    continuous loop's (the CVODES reference), the per-sample ratio of its alternating part (the second
    difference of the deviation from the reference), and the multipliers that predict it: 1 - h a with a the
    fastest eigenvalue of (K2 + M(q0) (K1 + Ks)) M(q0)^-1 (the velocity-error loop: -K2 z2 and M alpha' act on
    qd with slope K2 + M (K1 + Ks)), the observer's I - h diag(L0) M(q0)^-1, and the loop's step map from the
    Blocks, for the digital (exponential-Euler) and the RK4 controllers at 1 ms and the RK4 ones at 0.2 ms."""
    from .arm import paper_arm
    from .plant import arm_dynamics

    sd, sr = R["digital"]["proposed"], R["reference_start"]["proposed"]
    k = np.arange(1, 5)
    if not (np.allclose(sd["time"][k], k * h) and np.allclose(sr["time"][k], k * h)):
        raise RuntimeError("the 1 kHz run and the reference do not share their first output times")
    dev = sd["tau"][:25] - sr["tau"][:25]
    a = dev[1:-1] - 0.5 * (dev[:-2] + dev[2:])  # the alternating part: the smooth deviation has no sign flips
    ratio = a[1:] / a[:-1]
    arm = paper_arm()
    M = np.asarray(arm_dynamics(arm).mass_matrix(sd["q"][0], arm.parameter_vector()))
    Minv = np.linalg.inv(M)
    vel = np.linalg.eigvals((30.0 * np.eye(2) + (30.0 + 5.0) * M) @ Minv).real
    obs = np.linalg.eigvals(np.diag([100.0, 10.0]) @ Minv).real
    from ..cosim.metrics import held_integral

    effort = {c: held_integral(R["digital"][c]["time"], R["digital"][c]["tau"], [0.0, 0.1], square=True)
              for c in ("proposed", "comparison")}
    return {"tau_joint2_1_4ms_1kHz": sd["tau"][k, 1], "tau_joint2_1_4ms_continuous": sr["tau"][k, 1],
            "int_tau2_0_0.1s_1kHz_held": effort,
            "alternating_part_joint2_1_10ms": a[:10, 1], "alternating_ratio_joint2_3_10ms": ratio[1:9, 1],
            "alternating_ratio_joint2_median_3_10ms": float(np.median(ratio[1:9, 1])),
            "velocity_loop_rates_per_s": np.sort(vel), "predicted_multiplier_1_minus_h_a": 1 - h * np.max(vel),
            "observer_rates_per_s": np.sort(obs), "observer_multipliers": 1 - h * np.sort(obs),
            "step_map_multipliers_exponential_euler_1ms": sampled_loop_multipliers(h, "exponential-euler").real,
            "step_map_multipliers_rk4_1ms": sampled_loop_multipliers(h, "rk4").real,
            "step_map_multipliers_rk4_0.2ms": sampled_loop_multipliers(2e-4, "rk4").real}


def check_initial_torque(R):
    """[0, 0.1] s from every exchange of the continuous run (every 0.2 ms; the output grid keeps one in 5), its
    effort from the effort meters (what the plants received), and the continuous torque's own peak from the
    CVODES reference; then the 1 kHz run's start-up (startup_alternation)."""
    sp, sc = R["nominal"]["proposed"]["exchanges"], R["nominal"]["comparison"]["exchanges"]
    t = sp["time"]
    e = t <= 0.1 + 1e-12
    tt, ap, ac = t[e], sp["tau"][e], sc["tau"][e]
    mp, mc = R["nominal"]["proposed"], R["nominal"]["comparison"]
    from .reference import effort_over

    ep, how_p = effort_over(mp, (0.0, 0.1))
    ec, how_c = effort_over(mc, (0.0, 0.1))
    out = {"proposed_abs_tau_at_0": np.abs(ap[0]), "comparison_abs_tau_at_0": np.abs(ac[0]),
           "exchange_step": float(t[1] - t[0]),
           "proposed_int_tau2_0_0.1s": ep, "comparison_int_tau2_0_0.1s": ec, "effort_method": how_c,
           "proposed_peak_0.01_0.1s": np.max(np.abs(window(tt, ap, 0.01, 0.1)), 0),
           "comparison_peak_0.01_0.1s": np.max(np.abs(window(tt, ac, 0.01, 0.1)), 0)}
    out["times_the_larger_one_changes"] = crossings(tt, ac, ap)
    out["fraction_of_0_0.1s_comparison_larger"] = np.mean(np.abs(ac[:-1]) > np.abs(ap[:-1]), axis=0)
    out["proposed_peak_0_0.1s"] = np.max(np.abs(ap), 0)
    out["comparison_peak_0_0.1s"] = np.max(np.abs(ac), 0)
    out["proposed_peak_time"] = tt[np.argmax(np.abs(ap), 0)]
    out["comparison_peak_time"] = tt[np.argmax(np.abs(ac), 0)]
    rs = R["reference_start"]
    out["reference_peak_0_0.1s"] = {c: rs[c]["metrics"]["peak_abs_tau"] for c in rs}
    out["reference_peak_time"] = {c: rs[c]["metrics"]["peak_time_tau"] for c in rs}
    out["reference_int_tau2_0_0.1s"] = {c: rs[c]["metrics"]["effort_tau2"] for c in rs}
    rows = window(mp["time"], np.arange(mp["time"].size), 0.0, 0.1).astype(int)  # the 1 ms output grid
    out["trapezoid_on_the_1ms_grid_int_tau2_0_0.1s"] = {
        c: np.trapezoid(R["nominal"][c]["tau"][rows] ** 2, R["nominal"][c]["time"][rows], axis=0)
        for c in ("proposed", "comparison")}
    out["digital_1kHz_startup"] = startup_alternation(R)
    start_ok = np.all(out["comparison_peak_0_0.1s"] > out["proposed_peak_0_0.1s"])
    verdict = HOLDS if start_ok else CONDITIONAL
    e2 = np.divide(ec, ep)
    rp = out["reference_peak_0_0.1s"]["comparison"]
    st = out["digital_1kHz_startup"]
    reason = (f"the largest amplitude in (0, 0.1) s is the proposed controller's, at t = 0 ({out['proposed_abs_tau_at_0'][0]:.3g}, "
              f"{out['proposed_abs_tau_at_0'][1]:.3g} N m against the comparison's {out['comparison_peak_0_0.1s'][0]:.3g}, "
              f"{out['comparison_peak_0_0.1s'][1]:.3g} N m, joint 1 at the exchange at {1e3 * out['comparison_peak_time'][0]:.2g} ms; "
              f"its continuous torque peaks at {rp[0]:.3g} N m at {1e3 * out['reference_peak_time']['comparison'][0]:.2g} ms, "
              "the CVODES reference; alpha(0) has the extra -Ks S1(0), eqs. 9, 27); the comparison's "
              f"|tau| is the larger on {100 * out['fraction_of_0_0.1s_comparison_larger'][0]:.0f} % of [0, 0.1] s (from "
              f"{out['times_the_larger_one_changes'][0][0]:.3g} s, apart from the zero crossing) and its overshoot peak over "
              f"[0.01, 0.1] s is larger ({out['comparison_peak_0.01_0.1s'][0]:.3g}, {out['comparison_peak_0.01_0.1s'][1]:.3g} "
              f"against {out['proposed_peak_0.01_0.1s'][0]:.3g}, {out['proposed_peak_0.01_0.1s'][1]:.3g} N m); the effort "
              f"int tau^2 over [0, 0.1] s the plants received (effort meters) of the comparison is {e2[0]:.3g}x, {e2[1]:.3g}x "
              "the proposed one's. Condition: the statement holds for the overshoot after the first ~4 ms, not for the "
              "initial peak (criterion for 'holds': the comparison's peak over [0, 0.1] s is the larger). At 1 kHz "
              f"(scenarios/paper.toml) the proposed joint-2 torque alternates at the start ({', '.join(f'{x:.3g}' for x in st['tau_joint2_1_4ms_1kHz'])} "
              f"N m at 1-4 ms against {', '.join(f'{x:.3g}' for x in st['tau_joint2_1_4ms_continuous'])}), each deviation "
              f"{st['alternating_ratio_joint2_median_3_10ms']:.2f} times the previous: the held torque's velocity loop, "
              f"multiplier 1 - h a = {st['predicted_multiplier_1_minus_h_a']:.3f}")
    return out, verdict, reason


def check_energy(R):
    """The effort the plants received over the 40 s, from the effort meters (exact; the trapezoidal rule on
    the 1 ms output grid, shown beside it, is what earlier releases printed)."""
    from .reference import effort_over

    mp, mc = R["nominal"]["proposed"], R["nominal"]["comparison"]
    ep, how = effort_over(mp)
    ec, _ = effort_over(mc)
    ratio = np.divide(ep, ec)
    trap = {c: [np.trapezoid(R["nominal"][c]["tau"][:, j] ** 2, R["nominal"][c]["time"]) for j in range(2)]
            for c in ("proposed", "comparison")}
    out = {"proposed_effort_0_40s": ep, "comparison_effort_0_40s": ec, "ratio": ratio, "method": how,
           "trapezoid_on_the_1ms_grid": {"proposed": trap["proposed"], "comparison": trap["comparison"],
                                         "ratio": np.divide(trap["proposed"], trap["comparison"])}}
    verdict = HOLDS if np.all(ratio <= 1.02) else FAILS
    reason = (f"int tau^2 over 40 s, as the plants received it (effort meters): proposed {ep[0]:.5g}, {ep[1]:.4g}; "
              f"comparison {ec[0]:.5g}, {ec[1]:.4g} N^2 m^2 s (ratio {ratio[0]:.4f}, {ratio[1]:.4f}; criterion: <= 1.02). "
              "Both pay for the same gravity and disturbance; the effort is the same within "
              f"{100 * np.max(np.abs(ratio - 1)):.1f} %")
    return out, verdict, reason


def check_smooth(R):
    out = {}
    win = (1.0, 10.0)
    for name, run, c in (("proposed", "nominal", "proposed"), ("comparison (boundary layer 0.01 rad/s)", "nominal", "comparison"),
                         ("comparison (bare sgn, as printed)", "bare_sign", "comparison"),
                         ("model-based tau_0 (smooth reference)", "nominal", "model_based")):
        s = R[run][c]
        out[name] = {"total_variation_tau_1_10s": total_variation(window(s["time"], s["tau"], *win))}
    ref = out["model-based tau_0 (smooth reference)"]["total_variation_tau_1_10s"]
    for k in list(out):
        out[k]["ratio_to_tau0"] = out[k]["total_variation_tau_1_10s"] / ref
    rp = out["proposed"]["ratio_to_tau0"]
    rc = out["comparison (boundary layer 0.01 rad/s)"]["ratio_to_tau0"]
    rs = out["comparison (bare sgn, as printed)"]["ratio_to_tau0"]
    smooth = lambda r: np.all(r <= 1.1)  # noqa: E731
    verdict = HOLDS if smooth(rp) and smooth(rc) and smooth(rs) else CONDITIONAL if smooth(rp) and smooth(rc) else FAILS
    reason = (f"total variation of tau over [1, 10] s relative to the smooth tau_0: proposed {rp[0]:.3g}, {rp[1]:.3g}; "
              f"comparison with robofmu's boundary layer {rc[0]:.3g}, {rc[1]:.3g}; comparison with the bare sgn(z2) "
              f"printed in Section 4 {rs[0]:.3g}, {rs[1]:.3g} (criterion for smooth: <= 1.1). The comparison "
              "controller is chatter-free only with a boundary layer, which the paper does not mention")
    return out, verdict, reason


def check_bounded(R):
    out = {}
    ok = True
    for c in ("proposed", "comparison"):
        s = R["long"][c]
        t = s["time"]
        row = {}
        for key in ("q", "qd", "z1", "z2", "tau", "W_norm", "omega_hat", "S1"):
            if key not in s:
                continue
            a, b = np.max(np.abs(window(t, s[key], 150.0)), 0), np.max(np.abs(window(t, s[key], 30.0, 40.0)), 0)
            row[key] = {"max_abs_0_200s": np.max(np.abs(s[key]), 0), "max_abs_150_200s": a, "max_abs_30_40s": b}
            ok = ok and bool(np.all(np.isfinite(s[key]))) and bool(np.all(a <= 1.5 * b + 1e-12))
        out[c] = row
    # Theorem 1's rate (31): rho = min(2 Ks, 2 lambda_min(K2 - I/2) / lambda_max(M), sigma gamma, lambda_min(l(x) - I))
    out["theorem1_rho_upper_bound_sigma_gamma"] = 0.2 * 0.1
    verdict = HOLDS if ok else FAILS
    p = out["proposed"]
    reason = ("over 200 s every signal stays finite and its maximum over [150, 200] s is at most 1.5x that over [30, 40] s "
              f"(criterion), for both controllers (proposed: max |tau| over [150, 200] s {p['tau']['max_abs_150_200s'][0]:.3g}, "
              f"{p['tau']['max_abs_150_200s'][1]:.3g} N m; ||W|| {p['W_norm']['max_abs_150_200s'][0]:.2g}, "
              f"{p['W_norm']['max_abs_150_200s'][1]:.2g} N m). Theorem 1's rate (31) is at most sigma gamma = 0.02 1/s "
              "(a 50 s time constant) while the error settles in ~1 s: the bound holds and says little")
    return out, verdict, reason


def check_exact_model(R):
    out = {c: R[c]["model_based"]["metrics"]["max_abs_z1_ss"] for c in ("nominal", "mass", "disturbance", "both")}
    out["proposed_mass"] = R["mass"]["proposed"]["metrics"]["max_abs_z1_ss"]
    verdict = HOLDS if np.all(np.asarray(out["nominal"]) < 1e-8) else FAILS
    reason = (f"tau_0 (13) with the exact model and the true f tracks to {out['nominal'][0]:.2g}, {out['nominal'][1]:.2g} rad "
              f"(criterion: < 1e-8); with the plant's masses 30 % off it degrades to {out['mass'][0]:.2g}, {out['mass'][1]:.2g} rad, "
              f"where the proposed controller keeps {out['proposed_mass'][0]:.2g}, {out['proposed_mass'][1]:.2g} rad")
    return out, verdict, reason


def check_eps_bar(R):
    s0, s1 = R["nominal"]["proposed"], R["eps_bar"]["proposed"]
    w = (7.5, 10.0)
    out = {"mean_omega_minus_omega_hat_eps_bar_0": np.mean(window(s0["time"], s0["omega"] - s0["omega_hat"], *w), 0),
           "mean_omega_minus_omega_hat_eps_bar_0.5": np.mean(window(s1["time"], s1["omega"] - s1["omega_hat"], *w), 0),
           "max_abs_z1_7.5_10s_eps_bar_0": np.max(np.abs(window(s0["time"], s0["z1"], *w)), 0),
           "max_abs_z1_7.5_10s_eps_bar_0.5": np.max(np.abs(window(s1["time"], s1["z1"], *w)), 0)}
    bias = out["mean_omega_minus_omega_hat_eps_bar_0.5"] - out["mean_omega_minus_omega_hat_eps_bar_0"]
    out["bias_added"] = bias
    verdict = FAILS if np.all(np.abs(bias + 0.5) < 0.05) else HOLDS
    reason = (f"with eps_bar = 0.5 N m the estimate is off by {bias[0]:.3g}, {bias[1]:.3g} N m on average (eq. 26 predicts "
              "-eps_bar exactly); the observer is stable at eps_bar = 0 (every other run here), so eps_bar does not "
              "'ensure the stability of the observer' and does not help it estimate anything: it is a bias. The integral "
              f"term absorbs the constant bias in z1 ({out['max_abs_z1_7.5_10s_eps_bar_0.5'][0]:.2g} against "
              f"{out['max_abs_z1_7.5_10s_eps_bar_0'][0]:.2g} rad over [7.5, 10] s, joint 1)")
    return out, verdict, reason


def check_robustness(R):
    out = {}
    for cond in ("nominal", "mass", "disturbance", "both"):
        out[cond] = {c: R[cond][c]["metrics"]["max_abs_z1_ss"] for c in ("proposed", "comparison")}
    base = np.asarray(out["nominal"]["proposed"])
    growth = {cond: np.asarray(out[cond]["proposed"]) / base for cond in ("mass", "disturbance", "both")}
    out["proposed_growth"] = growth
    out["comparison_growth"] = {cond: np.divide(out[cond]["comparison"], out["nominal"]["comparison"])
                                for cond in ("mass", "disturbance", "both")}
    better = all(np.all(np.asarray(out[c]["comparison"]) > np.asarray(out[c]["proposed"])) for c in out if c in
                 ("nominal", "mass", "disturbance", "both"))
    verdict = HOLDS if better and np.all(growth["both"] <= 2.5) else FAILS
    reason = (f"max |z1| over [30, 40] s of the proposed controller grows by {growth['mass'][0]:.3f}x with 30 % mass error, "
              f"{growth['disturbance'][0]:.3f}x with the disturbance doubled and {growth['both'][0]:.3f}x with both (joint 1; "
              "the error is the observer's lag, proportional to omega'); the comparison stays "
              f"{np.min([np.min(np.divide(out[c]['comparison'], out[c]['proposed'])) for c in ('nominal', 'mass', 'disturbance', 'both')]):.0f}x "
              "or more above it in every condition (criterion: better in all four and growth <= 2.5x for 2x disturbance)")
    return out, verdict, reason


def check_convergence_fast(R):
    out = {}
    for c in ("proposed", "comparison"):
        s = R["nominal"][c]
        out[c] = {f"settling_time_{tol:g}": settling_time(s["time"], s["z1"], tol) for tol in (1e-2, 1e-3, 1e-4)}
    short = lambda v: all(x is not None and x < 5 for x in v)  # noqa: E731
    levels = {c: [tol for tol in (1e-4, 1e-3, 1e-2) if short(out[c][f"settling_time_{tol:g}"])] for c in out}
    out["smallest_level_reached_within_5s"] = {c: (min(v) if v else None) for c, v in levels.items()}
    lv = out["smallest_level_reached_within_5s"]
    verdict = HOLDS if lv["proposed"] == 1e-4 and lv["comparison"] == 1e-4 else CONDITIONAL if lv["comparison"] else FAILS
    fmt = lambda v: ", ".join("never" if x is None else f"{x:.3g} s" for x in v)  # noqa: E731
    reason = (f"|z1| stays below 1e-4 rad from {fmt(out['proposed']['settling_time_0.0001'])} (proposed) and "
              f"{fmt(out['comparison']['settling_time_0.0001'])} (comparison); below 1e-3 rad from "
              f"{fmt(out['comparison']['settling_time_0.001'])} and below 1e-2 rad from "
              f"{fmt(out['comparison']['settling_time_0.01'])} (comparison). Criterion: 'a short period' = < 5 s; the "
              f"proposed controller reaches 1e-4 rad within it, the comparison only {lv['comparison']:g} rad")
    return out, verdict, reason


def check_z2_small(R):
    s = R["nominal"]["proposed"]
    t = s["time"]
    out = {"max_abs_z2_after_1s": np.max(np.abs(window(t, s["z2"], 1.0)), 0),
           "max_abs_qd_after_1s": np.max(np.abs(window(t, s["qd"], 1.0)), 0)}
    verdict = HOLDS if np.all(out["max_abs_z2_after_1s"] < 0.01 * out["max_abs_qd_after_1s"]) else FAILS
    reason = (f"|z2| = |x2 - alpha| <= {out['max_abs_z2_after_1s'][0]:.2g}, {out['max_abs_z2_after_1s'][1]:.2g} rad/s after 1 s "
              f"against |x2| up to {out['max_abs_qd_after_1s'][0]:.2g} rad/s (criterion: < 1 %): the substitution "
              "C x2 ~ C alpha of Remark 5 is harmless")
    return out, verdict, reason


CLAIMS = [
    Claim("C1", "abstract; Sec. 3.1, eqs. (16)-(17); Sec. 5",
          "an ANN controller ... achieves an online approximation of the uncertainty; W^T S(Z) estimates "
          "C(x1, x2) alpha + G(x1)",
          "share of the network's target (proposed: C alpha + G, eq. 17; comparison: M alpha' + C alpha + G) that the "
          "network output supplies over the last quarter, 1 - max|eps| / max|target|; also without the observer",
          ("nominal", "no_observer"), check_network_approximates),
    Claim("C2", "Sec. 2.2, eq. (3), Remark 1; Sec. 4 (eta = 10, N = 256)",
          "the Gaussian RBF network (3) with N = 256 nodes of width eta = 10 approximates the unknown function",
          "the 256 basis functions S_j(Z) along the run (t >= 0.5 s): their range, the singular values of the sample "
          "matrix S(Z), and how well one node alone fits the target",
          ("nominal",), check_network_basis),
    Claim("C3", "Sec. 4, Fig. 7",
          "the adaptation weights converge to a positive constant in a short time, reach a stable state faster than [6], "
          "and are bounded",
          "||W_i|| (max over 40 s and over [150, 200] s of a 200 s run; relative variation over the last quarter; time "
          "to stay within 10 % of its last-quarter mean); the 1 kHz run's ||W_i|| (Fig. 7 of scenarios/paper.toml) "
          "against these",
          ("nominal", "long", "digital"), check_weights),
    Claim("C4", "Sec. 4, Fig. 8",
          "the presented method has a smaller approximation error and it converges to near zero within 0.3 s",
          "eps = target - W^T S at 0.3 s and its maximum after 0.3 s, both controllers; the proposed controller's "
          "total uncompensated torque J^T f + C alpha + G - (W^T S - omega_hat)",
          ("nominal",), check_approximation_error),
    Claim("C5", "abstract; contributions (2)-(3); Sec. 4, Figs. 9-10",
          "the disturbance observer accurately estimates the approximation errors and the external disturbance and "
          "achieves the expected effect after 0.5 s",
          "|omega - omega_hat| (omega = W^T S - J^T f - (C qd + G), eq. 19 made exact) at 0.5 s, after 0.5 s, the time "
          "to 1 % of max|omega|; the residual against eq. (26)'s lag l(x)^-1 omega'; what omega consists of",
          ("nominal",), check_observer),
    Claim("C6", "Sec. 4, Figs. 3-4",
          "the two controllers differ significantly in position tracking: the proposed one tracks more accurately than [6]",
          "max |z1| over [30, 40] s and RMS z1 over [20, 40] s of both controllers",
          ("nominal",), check_tracking),
    Claim("C7", "Sec. 4; contribution (1)",
          "the higher accuracy is due to the integral sliding surface and to the observer's compensation of the "
          "approximation errors",
          "max |z1| over [30, 40] s with the integral term, the observer or the network removed (40 s runs; the full "
          "ablation is scenarios/sweeps/ablation.toml)",
          ("nominal", "no_integral", "no_observer", "no_network"), check_why_better),
    Claim("C8", "Sec. 4, Fig. 6",
          "within (0, 0.1) s the comparison controller's amplitude is greater than the proposed one's: it needs more "
          "energy in the initial tracking stage",
          "at every exchange (0.2 ms) over [0, 0.1] s: |tau(0)|, the peaks and their times, the times at which the "
          "larger |tau| changes, peaks over [0.01, 0.1] s; int tau^2 over [0, 0.1] s as the plants received it (effort "
          "meters); the continuous torque's peak (CVODES reference, fine grid); the 1 kHz run's start-up alternation "
          "and the multipliers that predict it",
          ("nominal", "digital", "reference_start"), check_initial_torque),
    Claim("C9", "Sec. 4; contribution (1)",
          "the developed controller improves tracking accuracy without increasing its energy consumption",
          "control effort int tau^2 over the 40 s of both controllers, as the plants received it (effort meters: exact "
          "for the held torque; beside it the trapezoidal rule on the 1 ms output grid)",
          ("nominal",), check_energy),
    Claim("C10", "Sec. 4, Fig. 6",
          "the inputs of both control methods are smooth and without chatter",
          "total variation of tau over [1, 10] s relative to that of the smooth model-based tau_0 on the same "
          "trajectory; the comparison controller with robofmu's boundary layer and with the bare sgn of Section 4",
          ("nominal", "bare_sign"), check_smooth),
    Claim("C11", "abstract; Theorem 1, eqs. (28)-(34); Sec. 5",
          "all closed-loop signals are (semi-globally uniformly) bounded",
          "max |signal| over [150, 200] s of a 200 s run against [30, 40] s: q, qd, z1, z2, tau, ||W||, omega_hat, S1; "
          "Theorem 1's rate rho (31)",
          ("long",), check_bounded),
    Claim("C12", "Remark 3, eq. (13)",
          "with the model-based controller tau_0, S1 and z1 converge to zero",
          "max |z1| over [30, 40] s of tau_0 with the exact model and true f, and under the four conditions",
          ("nominal", "mass", "disturbance", "both"), check_exact_model),
    Claim("C13", "contribution (2); Remark 6; eqs. (20), (23), (26)",
          "the bound eps_bar added in the observer lets it accurately estimate the approximation error and ensures "
          "its stability",
          "mean of omega - omega_hat over [7.5, 10] s with eps_bar = 0.5 N m against eps_bar = 0",
          ("nominal", "eps_bar"), check_eps_bar),
    Claim("C14", "abstract; contribution (1); Sec. 4",
          "the integral sliding surface enhances robustness; the proposed controller is robust to the disturbance and "
          "model uncertainty",
          "max |z1| over [30, 40] s of both controllers on the nominal plant, with 30 % mass mismatch, with 2x the "
          "disturbance, and both",
          ("nominal", "mass", "disturbance", "both"), check_robustness),
    Claim("C15", "Sec. 4",
          "both methods guarantee that the tracking error converges to a small neighbourhood of zero in a short time",
          "settling times of |z1| to 1e-3 and 1e-4 rad",
          ("nominal",), check_convergence_fast),
    Claim("C16", "Remark 5",
          "while z2 converges, x2 can be approximated by alpha in the observer design",
          "max |z2| after 1 s against max |x2|",
          ("nominal",), check_z2_small),
    Claim("C17", "Sec. 4, Figs. 3-4",
          "after the system reaches a stable state, z11 ~ -9.0e-6 and z12 ~ -1.2e-5",
          "max |z1| and the mean of z1 over [30, 40] s of the proposed controller; the same with lc = 0.25 l, 0.75 l "
          "and l (the paper does not give lc; robofmu's default is l / 2) for the plant and the controllers' model",
          ("nominal",) + tuple(f"lc_{f:g}" for f in LC_FRACTIONS if f != 0.5), check_paper_numbers),
]


def measure(claims=None, cache_dir: str | None = None, log=None) -> dict:
    """{claim id: {"where", "statement", "measure", "numbers", "verdict", "reason"}} for the given claims
    (ids; None: all), with only the runs they need."""
    todo = [c for c in CLAIMS if claims is None or c.id in claims]
    names = [n for n in RUNS if any(n in c.runs for c in todo)]
    R = run_all(names, cache_dir, log)
    out = {}
    for c in todo:
        numbers, verdict, reason = c.check(R)
        out[c.id] = {"where": c.where, "statement": c.statement, "measure": c.measure, "runs": list(c.runs),
                     "numbers": _r(numbers), "verdict": verdict, "reason": reason}
    return out


def _print(res: dict) -> None:
    for cid, r in res.items():
        print(f"\n{cid} [{r['where']}]  {r['verdict'].upper()}")
        print(f"  paper:    {r['statement']}")
        print(f"  measured: {r['measure']}")
        print(f"  numbers:  {json.dumps(r['numbers'])}")
        print(f"  why:      {r['reason']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robofmu.robots.claims",
                                 description="Check the paper's claims by co-simulation (docs/claims.md); prints every "
                                             "claim's numbers and verdict and writes DIR/claims.json.")
    ap.add_argument("--out", required=True, help="output directory (claims.json)")
    ap.add_argument("--claim", action="append", help="only this claim (C1 ... C17); repeatable")
    ap.add_argument("--cache", help="FMU cache directory (default: robofmu's)")
    a = ap.parse_args(argv)
    known = {c.id for c in CLAIMS}
    for c in a.claim or []:
        if c not in known:
            print(f"python -m robofmu.robots.claims: unknown claim {c!r}; known: {', '.join(sorted(known))}", file=sys.stderr)
            return 2
    os.makedirs(a.out, exist_ok=True)
    res = measure(a.claim, a.cache, log=lambda s: print(s, file=sys.stderr))
    _print(res)
    with open(os.path.join(a.out, "claims.json"), "w") as fh:
        json.dump(res, fh, indent=1)
    print(f"\nclaims: {os.path.join(a.out, 'claims.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
