"""robofmu.cosim.figures: the paper's Figures 3-10 drawn from result signals (reference or co-simulation).

`runs` maps a label ("proposed", "comparison", ...) to signals: time (K,), q, qd, xd, xd_dot, z1, tau,
omega, omega_hat, W_norm, eps (each (K, n); missing keys are skipped).  Every PNG is written to a
temporary name and renamed, so an interrupted run leaves no half-drawn figure.
"""
from __future__ import annotations

import os
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {"proposed": ("tab:blue", "-"), "comparison": ("tab:red", "--"), "model-based": ("tab:green", ":")}


def _style(label, i):
    return STYLE.get(label, (f"C{i}", "-"))


def _save(fig, path):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def paper_figures(runs: dict, out_dir: str) -> list[str]:
    """Figures 3-10 of the paper (for n joints: one tracking figure and one observer figure per joint)."""
    os.makedirs(out_dir, exist_ok=True)
    first = next(iter(runs.values()))
    n = first["q"].shape[1]
    paths = []
    num = 3
    # Figures 3, 4: tracking of joint j and its error
    for j in range(n):
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        a1.plot(first["time"], first["xd"][:, j], "k-", lw=2.5, alpha=0.35, label=f"$x_{{d{j + 1}}}$")
        for i, (lab, s) in enumerate(runs.items()):
            c, ls = _style(lab, i)
            a1.plot(s["time"], s["q"][:, j], color=c, ls=ls, lw=1, label=f"$q_{j + 1}$ {lab}")
            a2.plot(s["time"], s["z1"][:, j], color=c, ls=ls, lw=1, label=lab)
        a1.set_ylabel("angle [rad]")
        _legend(a1, loc="upper right", fontsize=8)
        a1.set_title(f"Trajectory tracking of joint {j + 1} and its error")
        a2.set_ylabel(f"$z_{{1{j + 1}}}$ [rad]")
        a2.set_xlabel("time [s]")
        a2.set_yscale("symlog", linthresh=1e-6)
        a2.grid(alpha=0.3)
        _legend(a2, loc="upper right", fontsize=8)
        paths.append(_save(fig, os.path.join(out_dir, f"fig{num:02d}_tracking_joint{j + 1}.png")))
        num += 1
    # Figure 5: velocities
    fig, axs = plt.subplots(n, 1, figsize=(8, 2.6 * n), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axs)):
        if "xd_dot" in first:
            ax.plot(first["time"], first["xd_dot"][:, j], "k-", lw=2.5, alpha=0.35, label="desired")
        for i, (lab, s) in enumerate(runs.items()):
            c, ls = _style(lab, i)
            ax.plot(s["time"], s["qd"][:, j], color=c, ls=ls, lw=1, label=lab)
        ax.set_ylabel(f"$\\dot q_{j + 1}$ [rad/s]")
        _legend(ax, loc="upper right", fontsize=8)
    np.atleast_1d(axs)[0].set_title("Velocities of the joints")
    np.atleast_1d(axs)[-1].set_xlabel("time [s]")
    paths.append(_save(fig, os.path.join(out_dir, f"fig{num:02d}_velocities.png")))
    num += 1
    # Figure 6: control inputs, with the first 0.1 s enlarged
    fig, axs = plt.subplots(n, 2, figsize=(10, 2.8 * n), gridspec_kw={"width_ratios": [3, 1]})
    axs = np.atleast_2d(axs)
    for j in range(n):
        for i, (lab, s) in enumerate(runs.items()):
            c, ls = _style(lab, i)
            axs[j, 0].plot(s["time"], s["tau"][:, j], color=c, ls=ls, lw=1, label=lab)
            early = s["time"] <= 0.1 + 1e-12
            axs[j, 1].plot(s["time"][early], s["tau"][early, j], color=c, ls=ls, lw=1)
        axs[j, 0].set_ylabel(f"$\\tau_{j + 1}$ [N m]")
        axs[j, 0].set_ylim(*_robust_limits(np.concatenate([s["tau"][s["time"] > 0.5, j] for s in runs.values()])))
        _legend(axs[j, 0], loc="upper right", fontsize=8)
        axs[j, 1].set_title("0 - 0.1 s", fontsize=8)
    axs[0, 0].set_title("Control inputs (left: from 0.5 s on, scaled; right: start)")
    axs[-1, 0].set_xlabel("time [s]")
    paths.append(_save(fig, os.path.join(out_dir, f"fig{num:02d}_control_inputs.png")))
    num += 1
    # Figure 7: weight norms
    fig, ax = plt.subplots(figsize=(8, 4))
    for i, (lab, s) in enumerate(runs.items()):
        if "W_norm" in s:
            c, _ = _style(lab, i)
            for j in range(n):
                ax.plot(s["time"], s["W_norm"][:, j], color=c, ls=["-", "--", ":", "-."][j % 4], lw=1,
                        label=f"$\\|\\hat W_{j + 1}\\|$ {lab}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("norm")
    ax.set_title("Norms of the adaptation weights")
    _legend(ax, fontsize=8)
    paths.append(_save(fig, os.path.join(out_dir, f"fig{num:02d}_weight_norms.png")))
    num += 1
    # Figure 8: approximation errors
    fig, axs = plt.subplots(n, 1, figsize=(8, 2.6 * n), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axs)):
        for i, (lab, s) in enumerate(runs.items()):
            if "eps" in s:
                c, ls = _style(lab, i)
                ax.plot(s["time"], s["eps"][:, j], color=c, ls=ls, lw=1, label=lab)
        ax.set_ylabel(f"$\\varepsilon_{j + 1}$ [N m]")
        _legend(ax, loc="upper right", fontsize=8)
    np.atleast_1d(axs)[0].set_title("Approximation errors of the networks (target - $\\hat W^T S$)")
    np.atleast_1d(axs)[-1].set_xlabel("time [s]")
    paths.append(_save(fig, os.path.join(out_dir, f"fig{num:02d}_approximation_errors.png")))
    num += 1
    # Figures 9, 10: observer, true vs estimated
    obs = {lab: s for lab, s in runs.items() if "omega_hat" in s}
    for j in range(n):
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True,
                                     gridspec_kw={"height_ratios": [2, 1]})
        for i, (lab, s) in enumerate(obs.items()):
            a1.plot(s["time"], s["omega"][:, j], "k-", lw=2.5, alpha=0.35, label=f"$\\omega_{j + 1}$ true ({lab})")
            a1.plot(s["time"], s["omega_hat"][:, j], color=_style(lab, i)[0], lw=1, label=f"$\\hat\\omega_{j + 1}$ {lab}")
            a2.plot(s["time"], s["omega"][:, j] - s["omega_hat"][:, j], color=_style(lab, i)[0], lw=1)
        a1.set_ylabel("[N m]")
        a1.set_ylim(*_robust_limits(np.concatenate([s["omega"][s["time"] > 0.2, j] for s in obs.values()] or [np.zeros(1)])))
        _legend(a1, loc="upper right", fontsize=8)
        a1.set_title(f"Observation effect of joint {j + 1}")
        a2.set_ylabel("error [N m]")
        a2.set_yscale("symlog", linthresh=1e-4)
        a2.set_xlabel("time [s]")
        paths.append(_save(fig, os.path.join(out_dir, f"fig{num:02d}_observer_joint{j + 1}.png")))
        num += 1
    return paths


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
