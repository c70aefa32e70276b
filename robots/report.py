"""robofmu.robots.report: the paper's report on any result that has the paper's signals.

A co-simulation graph has a *paper loop* for every controller instance C with inputs q, qd, xd and
outputs tau, z1 whose q comes from a plant instance P with outputs q, qd, tau_f and tau_bias (both
are recorded).  For each loop, `loop_signals` assembles the signal dict of the reference
(robots/reference.closed_loop_signals): time, q, qd, xd, xd_dot, z1, z2, tau, alpha, alpha_dot, S1,
nn, W_norm, omega_hat, tau_f, tau_bias, omega and, when P is a built-in plant, the network's target
and approximation error eps.  `paper_figures` draws the paper's Figures 3-10 from such dicts
(reference or co-simulation); every figure names the variant it plots (the dicts' "_variant": scenario,
the controllers' discretization, ordering and step), Fig. 7 in its title; Fig. 6 draws a torque the
plant holds between exchanges ("tau_held") as steps and names, with its measured per-sample ratio, a
start-up alternation (`alternation`) in the caption, enlarging the first samples.  Figures are made without pyplot (no backend is forced) and written
to a temporary name and renamed, so an interrupted run leaves no half-drawn figure.
"""
from __future__ import annotations

import os

import numpy as np

from ..cosim.plots import decimate, draw_in_processes, new_figure, plain_log_ticks, save_figure

STYLE = {"proposed": ("tab:blue", "-"), "comparison": ("tab:red", "--"), "model-based": ("tab:green", ":")}


def _style(label, i):
    return STYLE.get(label, (f"C{i}", "-"))


def _subplots(rows=1, cols=1, **kw):
    """Figure and axes with margins fixed in inches: matplotlib's constrained layout measured every text
    box and took 60 % of the drawing time of these figures."""
    w, h = kw.pop("figsize", (8, 5))
    fig = new_figure(figsize=(w, h))
    axs = fig.subplots(rows, cols, **kw)
    top, bottom, left, right, gap, wgap = 0.62, 0.55, 0.95, 0.2, 0.6, 0.85  # inches (two title lines)
    ah = max(0.3, (h - top - bottom - (rows - 1) * gap) / rows)
    aw = max(0.3, (w - left - right - (cols - 1) * wgap) / cols)
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        hspace=gap / ah, wspace=wgap / aw)
    return fig, axs


def _plot(ax, t, y, *args, **kw):
    """ax.plot of a long series, decimated (min/max per bucket: peaks survive)."""
    td, yd = decimate(np.asarray(t), np.asarray(y))
    return ax.plot(td, yd, *args, **kw)


TARGETS = {"proposed": "$C(q,\\dot q)\\alpha + G(q)$ (eq. 17)",
           "comparison": "$M(q)\\dot\\alpha + C(q,\\dot q)\\alpha + G(q)$ (ref. [6])"}


def paper_figures(runs: dict, out_dir: str | None, jobs: int = 2, want=None) -> list:
    """The paper's Figures 3-10 from signal dicts {label: signals} (for n joints: one tracking figure and one
    observer figure per joint); written as PNGs into out_dir (returns the paths), or returned as
    matplotlib Figures when out_dir is None.  Long series are decimated for drawing; with out_dir, `jobs`
    forked processes draw the figures in parallel (start_paper_figures).  want(number): draw only the
    figures it is true for (it is asked once per figure, in figure order)."""
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
    if want is None and out_dir is not None and jobs > 1:
        return start_paper_figures(runs, out_dir, jobs).wait()
    want = want or (lambda num: True)

    def _save(fig, name):
        if variant:
            fig.text(0.005, 0.005, variant, ha="left", va="bottom", fontsize=6, color="0.35")
        return fig if out_dir is None else save_figure(fig, os.path.join(out_dir, name))

    first = next(iter(runs.values()))
    n = first["q"].shape[1]
    variant = variant_label(runs)
    paths = []
    num = 3
    # Figures 3, 4: tracking of joint j and its error
    for j in range(n):
        if not want(num):
            num += 1
            continue
        fig, (a1, a2) = _subplots(2, 1, figsize=(8, 6), sharex=True)
        if "xd" in first:
            _plot(a1, first["time"], first["xd"][:, j], "k-", lw=2.5, alpha=0.35, label=f"$x_{{d{j + 1}}}$ desired")
        for i, (lab, s) in enumerate(runs.items()):
            c, ls = _style(lab, i)
            _plot(a1, s["time"], s["q"][:, j], color=c, ls=ls, lw=1, label=f"$q_{j + 1}$ {lab}")
            _plot(a2, s["time"], s["z1"][:, j], color=c, ls=ls, lw=1, label=lab)
        a1.set_ylabel(f"joint angle $q_{j + 1}$ [rad]")
        _legend(a1, loc="upper right", fontsize=8)
        a1.set_title(f"Fig. {num}: tracking of joint {j + 1} (top) and its error $z_{{1{j + 1}}} = q_{j + 1} - x_{{d{j + 1}}}$ (bottom)")
        a2.set_ylabel(f"$z_{{1{j + 1}}}$ [rad] (symlog)")
        a2.set_xlabel("time [s]")
        a2.set_yscale("symlog", linthresh=1e-6)
        plain_log_ticks(a2)
        a2.grid(alpha=0.3)
        _legend(a2, loc="upper right", fontsize=8)
        paths.append(_save(fig, f"fig{num:02d}_tracking_joint{j + 1}.png"))
        num += 1
    # Figure 5: velocities
    if want(num):
        fig, axs = _subplots(n, 1, figsize=(8, 2.6 * n), sharex=True)
        for j, ax in enumerate(np.atleast_1d(axs)):
            if "xd_dot" in first:
                _plot(ax, first["time"], first["xd_dot"][:, j], "k-", lw=2.5, alpha=0.35, label="desired $\\dot x_d$")
            for i, (lab, s) in enumerate(runs.items()):
                c, ls = _style(lab, i)
                _plot(ax, s["time"], s["qd"][:, j], color=c, ls=ls, lw=1, label=lab)
            ax.set_ylabel(f"$\\dot q_{j + 1}$ [rad/s]")
            _legend(ax, loc="upper right", fontsize=8)
        np.atleast_1d(axs)[0].set_title(f"Fig. {num}: joint velocities and the desired velocities")
        np.atleast_1d(axs)[-1].set_xlabel("time [s]")
        paths.append(_save(fig, f"fig{num:02d}_velocities.png"))
    num += 1
    # Figure 6: control inputs, with the first 0.1 s enlarged
    if want(num):
        fig, axs = _subplots(n, 2, figsize=(10, 2.8 * n), gridspec_kw={"width_ratios": [3, 1]})
        axs = np.atleast_2d(axs)
        zooms = {}
        for j in range(n):
            notes = []
            for i, (lab, s) in enumerate(runs.items()):
                c, ls = _style(lab, i)
                _plot(axs[j, 0], s["time"], s["tau"][:, j], color=c, ls=ls, lw=1, label=lab)
                early = s["time"] <= s["time"][0] + 0.1 + 1e-12
                # a held torque (what the plant receives between exchanges) is drawn as the steps it is
                axs[j, 1].plot(s["time"][early], s["tau"][early, j], color=c, ls=ls, lw=1,
                               drawstyle="steps-post" if s.get("tau_held") else "default")
                alt = alternation(s["time"][early], s["tau"][early, j])
                if alt is not None:
                    notes.append(f"{lab}: alternates, x{alt['ratio']:.2f} per sample")
                    zoom = zooms.get(j)
                    if zoom is None:  # the first samples enlarged, where the alternation is
                        zoom = zooms[j] = axs[j, 1].inset_axes([0.42, 0.08, 0.55, 0.5])
                        zoom.tick_params(labelsize=5)
                        zoom.set_title(f"first {alt['samples'] + 3} samples", fontsize=5, pad=1)
                    m = alt["samples"] + 4
                    zoom.plot(s["time"][:m] * 1e3, s["tau"][:m, j], color=c, ls=ls, lw=0.8, drawstyle="steps-post")
                    zoom.set_xlabel("ms", fontsize=5, labelpad=0)
            axs[j, 0].set_ylabel(f"$\\tau_{j + 1}$ [N m]")
            late = [s["tau"][s["time"] > 0.5, j] for s in runs.values()]
            if any(v.size for v in late):
                axs[j, 0].set_ylim(*_robust_limits(np.concatenate(late)))
            _legend(axs[j, 0], loc="upper right", fontsize=8)
            axs[j, 1].set_title("first 0.1 s (the paper's inset)" + "".join("\n" + x for x in notes), fontsize=7)
            axs[j, 1].set_ylabel("[N m]", fontsize=8)
        alternating = [j + 1 for j in range(n) for s in runs.values()
                       if alternation(s["time"][s["time"] <= s["time"][0] + 0.1 + 1e-12],
                                      s["tau"][s["time"] <= s["time"][0] + 0.1 + 1e-12, j]) is not None]
        caption = ""
        if alternating:
            js = sorted(set(alternating))
            caption = (f"\n{'joints' if len(js) > 1 else 'joint'} {', '.join(str(j) for j in js)}: the held torque "
                       "alternates at the start (sampled velocity loop, multiplier 1 - h a < 0; docs/model.md)")
        axs[0, 0].set_title(f"Fig. {num}: joint torques (left: axis scaled to t > 0.5 s; right: the start)"
                            + caption, fontsize=9 if caption else None)
        axs[-1, 0].set_xlabel("time [s]")
        axs[-1, 1].set_xlabel("time [s]")
        paths.append(_save(fig, f"fig{num:02d}_control_inputs.png"))
    num += 1
    # Figure 7: the weights: their norms on a log axis, and the largest weights themselves where recorded
    if want(num):
        fig, (a1, a2) = _subplots(2, 1, figsize=(8, 6.5))  # bottom: its own x axis (time, or node index)
        shown, lows = None, []
        for i, (lab, s) in enumerate(runs.items()):
            c, _ = _style(lab, i)
            if "W_norm" in s:
                pos = s["time"] > s["time"][0]
                for j in range(n):
                    w = s["W_norm"][pos, j]
                    _plot(a1, s["time"][pos], w, color=c, ls=["-", "--", ":", "-."][j % 4],
                          lw=1, label=f"$\\|\\hat W_{j + 1}\\|$ {lab} (final {s['W_norm'][-1, j]:.2g} N m)")
                    if np.any(w > 0):
                        lows.append(np.min(w[w > 0]))
            if "W" in s and s["W"].shape[1]:  # trajectories of the 6 largest weights
                W = s["W"]
                for k in np.argsort(-np.abs(W[-1]))[:6]:
                    _plot(a2, s["time"], W[:, k], color=c, lw=0.8, alpha=0.8)
                shown = "time"
            elif "W_final" in s and s["W_final"].size and shown != "time":  # the learned weights, node x joint
                Wf = s["W_final"].reshape(-1, n, order="F")
                for j in range(n):
                    a2.plot(np.arange(1, Wf.shape[0] + 1), Wf[:, j], color=c, ls=["-", "--", ":", "-."][j % 4], lw=0.8,
                            label=f"joint {j + 1} {lab}")
                shown = "final"
        a1.set_yscale("log")
        plain_log_ticks(a1)
        if lows:
            a1.set_ylim(bottom=max(min(lows) / 3, 1e-12))
        a1.set_ylabel("$\\|\\hat W_i\\|$ [N m] (log)")
        a1.set_xlabel("time [s]")
        a1.grid(alpha=0.3, which="both")
        _legend(a1, fontsize=7, loc="lower right")
        a1.set_title(f"Fig. {num}: adaptation weights: norms per joint (top) and "
                     + ("the 6 largest weights" if shown == "time" else "the weights at the end of the run" if shown
                        else "the weights (not recorded)") + " (bottom)" + (f"\n{variant}" if variant else ""),
                     fontsize=10 if not variant else 9)
        if shown == "time":
            a2.set_ylabel("$\\hat W_{kj}$ [N m]")
            a2.set_xlabel("time [s]")
        elif shown == "final":
            a2.set_ylabel("final $\\hat W_{kj}$ [N m]")
            a2.set_xlabel("RBF node k")
            _legend(a2, fontsize=7, loc="upper right")
        else:
            a2.text(0.5, 0.5, "weights not recorded", ha="center", va="center", transform=a2.transAxes, color="0.4")
            a2.set_yticks([])
        paths.append(_save(fig, f"fig{num:02d}_weight_norms.png"))
    num += 1
    # Figure 8: what each network is meant to approximate, its output, and the error
    if want(num):
        fig, axs = _subplots(2 * n, 1, figsize=(8, 2.3 * 2 * n), sharex=True)
        axs = np.atleast_1d(axs)
        for j in range(n):
            a_out, a_err = axs[2 * j], axs[2 * j + 1]
            for i, (lab, s) in enumerate(runs.items()):
                c, ls = _style(lab, i)
                if "nn_target" in s:
                    _plot(a_out, s["time"], s["nn_target"][:, j], color=c, ls=":", lw=1.5, label=f"target {lab}")
                if "nn" in s:
                    _plot(a_out, s["time"], s["nn"][:, j], color=c, ls="-", lw=1, label=f"network output {lab}")
                if "eps" in s:
                    _plot(a_err, s["time"], s["eps"][:, j], color=c, ls=ls, lw=1, label=lab)
            a_out.set_ylabel(f"joint {j + 1} [N m]")
            a_err.set_ylabel(f"$\\varepsilon_{j + 1}$ [N m]")
            a_err.set_yscale("symlog", linthresh=1e-3)
            plain_log_ticks(a_err)
            _legend(a_out, loc="upper right", fontsize=7)
            _legend(a_err, loc="upper right", fontsize=7)
        kinds = [lab for lab in runs if lab in TARGETS] or list(TARGETS)
        axs[0].set_title(f"Fig. {num}: network output $\\hat W^T S(Z)$ against its target, and the error "
                         "$\\varepsilon$ = target - output\n" + "; ".join(f"{k}: {TARGETS[k]}" for k in kinds), fontsize=9)
        axs[-1].set_xlabel("time [s]")
        paths.append(_save(fig, f"fig{num:02d}_approximation_errors.png"))
    num += 1
    # Figures 9, 10: observer, true vs estimated
    obs = {lab: s for lab, s in runs.items() if "omega_hat" in s}
    for j in range(n):
        if not want(num):
            num += 1
            continue
        fig, (a1, a2) = _subplots(2, 1, figsize=(8, 5.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
        for i, (lab, s) in enumerate(obs.items()):
            _plot(a1, s["time"], s["omega"][:, j], "k-", lw=2.5, alpha=0.35, label=f"$\\omega_{j + 1}$ true ({lab})")
            _plot(a1, s["time"], s["omega_hat"][:, j], color=_style(lab, i)[0], lw=1, label=f"$\\hat\\omega_{j + 1}$ {lab}")
            _plot(a2, s["time"], s["omega"][:, j] - s["omega_hat"][:, j], color=_style(lab, i)[0], lw=1)
        a1.set_ylabel(f"lumped disturbance $\\omega_{j + 1}$ [N m]")
        lim = [s["omega"][s["time"] > 0.2, j] for s in obs.values()]
        if any(v.size for v in lim):
            a1.set_ylim(*_robust_limits(np.concatenate(lim)))
        _legend(a1, loc="upper right", fontsize=8)
        a1.set_title(f"Fig. {num}: disturbance observer, joint {j + 1}: $\\omega$ = $\\hat W^T S$ - $J^T f$ - "
                     "(C qd + G) and its estimate (top), the error (bottom)", fontsize=9)
        a2.set_ylabel("$\\omega - \\hat\\omega$ [N m]")
        a2.set_yscale("symlog", linthresh=1e-4)
        plain_log_ticks(a2)
        a2.set_xlabel("time [s]")
        paths.append(_save(fig, f"fig{num:02d}_observer_joint{j + 1}.png"))
        num += 1
    return paths


def variant_label(runs: dict) -> str:
    """What the figures show: the signal dicts' "_variant" (the scenario, its controllers' discretization,
    ordering and step; or the monolithic reference's method), distinct ones joined."""
    seen = []
    for lab, s in runs.items():
        v = s.get("_variant")
        if v and v not in seen:
            seen.append(v)
    return "; ".join(seen)


def alternation(t, x, samples: int = 24, floor: float = 0.01):
    """A start-up alternation of a sampled signal, or None: its deviation from the mean of its neighbours,
    d_k = x_k - (x_(k-1) + x_(k+1)) / 2 over the first `samples` samples, changes sign from each sample to the
    next at least 4 times in a row (while |d_k| is above `floor` x its largest value).  Returns
    {"ratio": the median of d_(k+1) / d_k over that run (the per-sample multiplier of the alternating mode),
    "samples": how many samples it lasts}.  A smooth signal's d_k is its curvature and keeps its sign."""
    x = np.asarray(x, dtype=float)[: samples + 2]
    if x.size < 7 or not np.all(np.isfinite(x)):
        return None
    d = x[1:-1] - 0.5 * (x[:-2] + x[2:])
    big = np.abs(d) > floor * np.max(np.abs(d)) if np.max(np.abs(d)) > 0 else np.zeros(d.size, bool)
    flips = (d[1:] * d[:-1] < 0) & big[1:] & big[:-1]
    best, cur, end = 0, 0, 0
    for k, f in enumerate(flips):
        cur = cur + 1 if f else 0
        if cur > best:
            best, end = cur, k + 1
    if best < 4:
        return None
    r = d[end - best + 1: end + 1] / d[end - best: end]
    return {"ratio": float(np.median(r)), "samples": int(best + 1)}


def start_paper_figures(runs: dict, out_dir: str, jobs: int = 2):
    """paper_figures(runs, out_dir) in `jobs` forked processes, returning at once a cosim.plots.Drawing
    whose wait() returns every path in figure order (and raises if a figure failed): the caller writes
    the results meanwhile.  The processes share the signals copy-on-write and take the next figure as they
    finish one."""
    os.makedirs(out_dir, exist_ok=True)
    nums = []

    def note(num):  # a dry pass lists the figures paper_figures would draw for these runs, drawing none
        nums.append(num)
        return False

    paper_figures(runs, None, jobs=1, want=note)

    def listing():
        return [os.path.join(out_dir, f) for f in sorted(os.listdir(out_dir))
                if f.startswith("fig") and f.endswith(".png")]

    return draw_in_processes(lambda num: paper_figures(runs, out_dir, jobs=1, want=lambda k: k == num),
                             nums, jobs, listing, label=lambda num: f"Figure {num}")


def _legend(ax, **kw):
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _robust_limits(v):
    v = v[np.isfinite(v)] if v.size else np.zeros(1)
    if v.size == 0:
        return -1.0, 1.0
    lo, hi = float(np.min(v)), float(np.max(v))
    pad = 0.1 * max(hi - lo, 1e-9)
    return lo - pad, hi + pad


# ---------------------------------------------------------------------------------------------
# paper loops in a co-simulation graph

PLANT_OUTPUTS = ("q", "qd", "tau_f", "tau_bias")
CONTROLLER_SIGNALS = ("xd", "xd_dot", "z1", "z2", "tau", "alpha", "alpha_dot", "S1", "nn", "W_norm", "omega_hat")


def _stem(ref: str) -> tuple[str, str]:
    inst, var = ref.split(".", 1)
    return inst, var.split("[", 1)[0]


def _names(md, causality: str) -> set:
    return {v.name.split("[", 1)[0] for v in md.modelVariables if v.causality == causality}


def find_loops(connections, mds: dict) -> dict:
    """{controller instance: {"plant": P, "trajectory": T or None}} for every paper loop of the graph."""
    loops = {}
    for a, b in connections:
        (p, pv), (c, cv) = _stem(a), _stem(b)
        if cv != "q" or pv != "q" or c in loops:
            continue
        mc, mp = mds.get(c), mds.get(p)
        if mc is None or mp is None:
            continue
        if {"tau", "z1"} <= _names(mc, "output") and {"q", "qd", "xd"} <= _names(mc, "input") \
                and set(PLANT_OUTPUTS) <= _names(mp, "output"):
            traj = next((_stem(x)[0] for x, y in connections if _stem(y) == (c, "xd")), None)
            loops[c] = {"plant": p, "trajectory": traj}
    return loops


def loop_signals(res, controller: str, plant: str, trajectory: str | None = None) -> dict | None:
    """The reference's signal dict of one loop from a CosimResult (None if a needed signal was not
    recorded).  x_d and x_d' come from the controller's recorded inputs or else from the trajectory
    instance that feeds them."""
    sig = {"time": res.time}
    for key in PLANT_OUTPUTS:
        if not res.has(plant, key):
            return None
        sig[key] = res.get(plant, key)
    for key in CONTROLLER_SIGNALS:
        if res.has(controller, key):
            sig[key] = res.get(controller, key)
        elif key in ("xd", "xd_dot") and trajectory and res.has(trajectory, key):
            sig[key] = res.get(trajectory, key)
    if "z1" not in sig or "tau" not in sig:
        return None
    if "nn" in sig:
        # eq. (19) made exact: M x2' = tau - W^T S + omega  =>  omega = W^T S - J^T f - (C qd + G)
        sig["omega"] = sig["nn"] - sig["tau_f"] - sig["tau_bias"]
    return sig


def add_network_target(sig: dict, plant_build: dict, plant_start: dict, kind: str) -> None:
    """sig["nn_target"], sig["eps"] for a built-in plant (its arm and start values): what the network is
    meant to approximate, with the plant's true model, and the network's error against it."""
    from .config import config_from_dict
    from .reference import network_target

    if "nn" not in sig or "alpha" not in sig or kind not in ("proposed", "comparison"):
        return
    blk = config_from_dict(plant_build, where="build").make_block("plant")
    params = {k: v for k, v in plant_start.items() if k in blk.pslices()}
    p = blk.params_with(**params)
    fns = blk.arm_functions
    scale = float(p[blk.pslices()["mass_scale"]][0]) if "mass_scale" in blk.pslices() else 1.0
    sig["nn_target"] = network_target(fns, p[: fns.n_params], kind, sig, scale)
    sig["eps"] = sig["nn_target"] - sig["nn"]
