"""robofmu.cosim.plots: generic plots of any co-simulation result, one figure per instance.

Every recorded variable of an instance gets a panel (a vector's elements share one), with its unit on
the axis and the instance in the title; data are decimated to at most `max_points` samples per curve
(min/max per bucket, so peaks survive).  Figures are matplotlib `Figure` objects made without pyplot,
so nothing here selects or changes a backend; PNGs are written to a temporary name and renamed.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np


def new_figure(**kw):
    from matplotlib.figure import Figure

    return Figure(**kw)


def save_figure(fig, path: str, dpi: int = 110) -> str:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi)
        m = os.umask(0)
        os.umask(m)
        os.chmod(tmp, 0o666 & ~m)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


_SUPERSCRIPT = str.maketrans("-0123456789", "\u207b\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079")


def _plain_tick(s: str) -> str:
    """'$\\mathdefault{-10^{-3}}$' -> '\u221210\u207b\u00b3': a log axis' mathtext tick label as plain text;
    anything else unchanged."""
    head, tail = "$\\mathdefault{", "}$"
    if not (s.startswith(head) and s.endswith(tail)):
        return s
    body = s[len(head):-len(tail)].replace("\\times", "\u00d7")
    if "^{" in body:
        base, _, exp = body.partition("^{")
        if not exp.endswith("}"):
            return s
        body = base + exp[:-1].translate(_SUPERSCRIPT)
    if any(c in body for c in "\\{}^$"):
        return s
    return body.replace("-", "\u2212", 1) if body.startswith("-") else body


def plain_log_ticks(ax, which: str = "y") -> None:
    """Tick labels of a log or symlog axis as plain text (10\u207b\u00b3) instead of mathtext: parsing those
    labels took 13 % of the paper figures' drawing CPU (median of paired rounds).  Call after set_yscale /
    set_xscale, which install the formatters this wraps."""
    from matplotlib.ticker import Formatter

    class _Plain(Formatter):
        def __init__(self, inner):
            self.inner = inner

        def set_axis(self, axis):
            super().set_axis(axis)
            self.inner.set_axis(axis)

        def set_locs(self, locs):
            self.inner.set_locs(locs)

        def __call__(self, x, pos=None):
            return _plain_tick(self.inner(x, pos))

        def format_ticks(self, values):
            self.set_locs(values)
            return [self(v, i) for i, v in enumerate(values)]

    axis = ax.yaxis if which == "y" else ax.xaxis
    axis.set_major_formatter(_Plain(axis.get_major_formatter()))
    axis.set_minor_formatter(_Plain(axis.get_minor_formatter()))


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = 2000):
    """(t, y) with at most ~max_points samples: per bucket the first time with the bucket's min and max
    (NaN ignored unless the whole bucket is NaN).  Vectorized: a Python loop over the buckets took about
    1 s (profiled) of a paper run's figures."""
    n = t.size
    if n <= max_points:
        return t, y
    b = max_points // 2
    edges = np.linspace(0, n, b + 1).astype(int)
    lo, hi = edges[:-1], edges[1:]
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    y2 = y if y.ndim == 2 else y[:, None]
    tt = np.empty(2 * lo.size, dtype=t.dtype)
    tt[0::2], tt[1::2] = t[lo], t[hi - 1]
    out = np.empty((2 * lo.size, y2.shape[1]), dtype=np.result_type(y2.dtype, np.float64))
    out[0::2] = np.fmin.reduceat(y2, lo, axis=0)  # buckets are contiguous: [lo[i], lo[i+1]), the last to n
    out[1::2] = np.fmax.reduceat(y2, lo, axis=0)
    return tt, (out if y.ndim == 2 else out[:, 0])


def _groups(columns: list[str]) -> dict:
    """{instance: {variable stem: [column indices]}} in column order."""
    out: dict = {}
    for j, c in enumerate(columns):
        inst, var = c.split(".", 1)
        stem = var.split("[", 1)[0]
        out.setdefault(inst, {}).setdefault(stem, []).append(j)
    return out


def generic_figures(res, out_dir: str | None = None, max_panels: int = 12, title: str = "") -> list:
    """One figure per instance (at most max_panels variables each); returns the Figures, and writes
    plot_<instance>.png into out_dir when given."""
    figs, paths = [], []
    if res.time.size == 0:
        return figs
    for inst, vars_ in _groups(res.columns).items():
        items = list(vars_.items())[:max_panels]
        rows = len(items)
        fig = new_figure(figsize=(8, 1.9 * rows + 0.8), layout="constrained")
        axs = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
        for ax, (stem, idx) in zip(axs, items):
            t, y = decimate(res.time, res.data[:, idx])
            for k, j in enumerate(idx):
                ax.plot(t, y[:, k], lw=1, label=res.columns[j].split(".", 1)[1] if len(idx) > 1 else None)
            unit = res.units.get(res.columns[idx[0]], "")
            ax.set_ylabel(f"{stem} [{unit}]" if unit else stem, fontsize=8)
            ax.grid(alpha=0.3)
            if len(idx) > 1 and len(idx) <= 8:
                ax.legend(fontsize=7, loc="upper right")
        axs[-1].set_xlabel("time [s]")
        more = len(vars_) - len(items)
        fig.suptitle(f"{title + ': ' if title else ''}instance {inst}" + (f" ({more} more variables not shown)" if more else ""))
        figs.append(fig)
        if out_dir:
            paths.append(save_figure(fig, os.path.join(out_dir, f"plot_{inst}.png")))
    return figs
