"""A run's figures drawn in forked processes beside the results (cosim/plots.py draw_in_processes): every
figure drawn once, a failure reported with the figure's name and traceback, cancelling leaves nothing
behind, and a run whose figure fails fails after writing its table, and its summary.json says why the
figures are missing."""
from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PID = os.path.join(ROOT, "examples", "dc_motor_pid.toml")


def _listing(d):
    return lambda: sorted(os.listdir(d))


@pytest.mark.parametrize("count", [9, 1500])  # 1500: more than the queue's records (PIPE_BUF / 4)
def test_every_key_is_drawn_once_by_some_process(tmp_path, count):
    from robofmu.cosim.plots import draw_in_processes

    def draw(k):
        with open(tmp_path / f"{k}.{os.getpid()}", "x"):  # "x": a second draw of k by the same process fails
            pass

    keys = list(range(count))
    got = draw_in_processes(draw, keys, 2, _listing(tmp_path)).wait()
    assert sorted(int(f.split(".")[0]) for f in got) == keys  # each once
    assert len({f.split(".")[1] for f in got}) <= 2 and str(os.getpid()) not in {f.split(".")[1] for f in got}


def test_a_failing_figure_is_reported_with_its_traceback(tmp_path):
    from robofmu.cosim.plots import draw_in_processes

    def draw(k):
        if k == 3:
            raise ValueError("no room for the legend")
        (tmp_path / f"{k}").write_text("ok")

    d = draw_in_processes(draw, list(range(6)), 2, _listing(tmp_path), label=lambda k: f"Figure {k}")
    with pytest.raises(RuntimeError, match="drawing Figure 3 failed: ValueError: no room for the legend") as e:
        d.wait()
    assert "Traceback" in str(e.value.__cause__) and "no room for the legend" in str(e.value.__cause__)


def test_a_drawing_process_that_dies_is_reported(tmp_path):
    from robofmu.cosim.plots import draw_in_processes

    def draw(k):
        os._exit(7)  # as a crash in a library would end it: no message sent

    with pytest.raises(RuntimeError, match="exit code 7"):
        draw_in_processes(draw, [1, 2], 2, _listing(tmp_path)).wait()


def test_an_interrupted_drawing_process_interrupts_the_run(tmp_path):
    import signal

    from robofmu.cosim.plots import draw_in_processes

    def draw(k):
        (tmp_path / f"started{k}").write_text("")
        time.sleep(60)

    d = draw_in_processes(draw, [1, 2], 2, _listing(tmp_path))
    deadline = time.time() + 30
    while len(os.listdir(tmp_path)) < 2 and time.time() < deadline:
        time.sleep(0.05)
    os.kill(d._procs[0].pid, signal.SIGINT)  # one process only: the parent and the other learn it from wait()
    t0 = time.time()
    with pytest.raises(KeyboardInterrupt):
        d.wait()
    assert time.time() - t0 < 10


def test_cancel_stops_the_drawing_and_leaves_no_temporary_file(tmp_path):
    from robofmu.cosim.plots import draw_in_processes, new_figure, save_figure

    def draw(k):
        fig = new_figure()
        fig.subplots().plot([0, 1], [0, 1])
        fig.savefig = lambda *a, **kw: (open(a[0], "w").write("partial"), time.sleep(60))  # stuck while saving
        save_figure(fig, str(tmp_path / f"fig{k}.png"))

    d = draw_in_processes(draw, [1, 2, 3], 2, _listing(tmp_path))
    deadline = time.time() + 30
    while len(os.listdir(tmp_path)) < 2 and time.time() < deadline:  # both processes are inside savefig
        time.sleep(0.05)
    t0 = time.time()
    d.cancel()
    assert time.time() - t0 < 10
    assert os.listdir(tmp_path) == []  # the temporary files went with the interrupt, no figure was renamed


def test_a_run_whose_figure_fails_reports_it_after_writing_the_table(tmp_path, monkeypatch):
    from robofmu.cosim import plots
    from robofmu.cosim.results import read_results
    from robofmu.cosim.run import run
    def broken(*a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plots, "generic_figures", broken)  # the drawing processes are forked: they see it
    out = tmp_path / "pid"
    with pytest.raises(RuntimeError, match="drawing the figure of .* failed: OSError"):
        run(PID, str(out), progress=False, quiet=True)
    summary = json.loads((out / "summary.json").read_text())
    # the simulation's own outcome, and why there is no figure (the CLI exits non-zero)
    assert summary["status"] == "complete" and summary["figures"] == []
    assert "No space left on device" in summary["figures_error"]
    assert read_results(str(out / "results.parquet"))["_status"] == "complete"
    assert not [f for f in os.listdir(out) if f.endswith(".png")]


def test_no_plots_draws_nothing_and_lists_no_figure(tmp_path):
    from robofmu.cosim.run import run
    r = run(PID, str(tmp_path / "pid"), progress=False, quiet=True, plots=False)
    s = json.loads((tmp_path / "pid" / "summary.json").read_text())
    assert r.complete and s["status"] == "complete" and s["figures"] == []
    assert not [f for f in os.listdir(tmp_path / "pid") if f.endswith(".png")]


def _synthetic_loop(t, tau, held, variant):
    n = tau.shape[1]
    z = np.zeros((t.size, n))
    return {"time": t, "q": z, "qd": z, "z1": z + 1e-6, "tau": tau, "W_norm": np.full((t.size, n), 1e-3),
            "tau_held": held, "_variant": variant}


def test_alternation_finds_the_start_up_mode_and_not_a_smooth_start():
    """x_k = smooth_k + c mu^k with mu = -0.6 (a sampled loop's alternating mode on a decaying start): the
    ratio of its alternating part is mu; a smooth decay, or one alternating for fewer than 5 samples, is none."""
    from robofmu.robots.report import alternation

    t = np.arange(0, 0.1, 1e-3)
    smooth = -60.0 * np.exp(-t / 0.02) + 5 * t  # its curvature is small against the alternation
    x = smooth + 30.0 * (-0.6) ** np.arange(t.size)
    a = alternation(t, x)
    assert a is not None and a["ratio"] == pytest.approx(-0.6, abs=0.01) and a["samples"] >= 6
    assert alternation(t, smooth) is None
    short = smooth + np.where(np.arange(t.size) < 3, 30.0 * (-1.0) ** np.arange(t.size), 0.0)
    assert alternation(t, short) is None


def test_fig6_shows_the_alternation_and_fig7_names_the_variant():
    """Fig. 6 draws a held torque as steps, says in its caption which joint alternates at the start and enlarges
    the first samples; Fig. 7 (the weights, which depend on the variant: docs/claims.md) names the variant
    the figure plots; every figure carries it."""
    from robofmu.robots.report import paper_figures

    t = np.arange(0, 1.0 + 1e-9, 1e-3)
    k = np.arange(t.size)
    tau = np.column_stack([-100 * np.exp(-t / 0.02), -60 * np.exp(-t / 0.02) + 30 * (-0.6) ** k])
    runs = {"proposed": _synthetic_loop(t, tau, True, "paper.toml: digital controllers, gauss-seidel every 1 ms"),
            "comparison": _synthetic_loop(t, -90 * np.exp(-np.column_stack([t, t]) / 0.02), True,
                                          "paper.toml: digital controllers, gauss-seidel every 1 ms")}
    figs = paper_figures(runs, None)
    titles = {num: f for num, f in zip((3, 4, 5, 6, 7), figs)}
    fig6 = titles[6]
    ax_j2_inset = fig6.axes[3]
    assert "joint 2: the held torque alternates at the start" in fig6.axes[0].get_title()
    assert "proposed: alternates, x-0.60 per sample" in ax_j2_inset.get_title()
    assert "alternates" not in fig6.axes[1].get_title()  # joint 1 is smooth
    assert ax_j2_inset.get_lines()[0].get_drawstyle() == "steps-post"
    assert ax_j2_inset.child_axes and ax_j2_inset.child_axes[0].get_lines()  # the enlarged first samples
    fig7 = titles[7]
    assert "paper.toml: digital controllers, gauss-seidel every 1 ms" in fig7.axes[0].get_title()
    for f in figs:
        assert any("gauss-seidel every 1 ms" in x.get_text() for x in f.texts)


def test_the_paper_report_says_how_it_got_the_effort_and_the_peak(tmp_path):
    """scenarios/paper.toml records every 1 ms exchange: its torque is what the plants hold over each step, so
    the effort is the sum of tau_k^2 h (exact) and the peak the largest recorded value; recorded every 2 ms the
    effort is the trapezoidal rule of the samples, and summary.json says why.  The keys users read stay."""
    from robofmu.cosim.run import run

    paper = os.path.join(ROOT, "scenarios", "paper.toml")
    keys = {"t_end", "windows", "max_abs_z1_ss", "rms_z1", "peak_abs_tau", "effort_tau2", "final_z1",
            "settling_time_1e-4", "observer_error_abs"}
    a = run(paper, None, progress=False, quiet=True, plots=False, overrides={"stop_time": 0.02})
    m = a.summary["controllers"]["proposed"]["metrics"]
    assert keys <= set(m) and m["methods"] == {"peak_abs_tau": "held", "effort_tau2": "held"}
    tau = a.loops["proposed"]["tau"]
    np.testing.assert_allclose(m["effort_tau2"], np.sum(tau[:-1] ** 2, axis=0) * 1e-3, rtol=1e-13)
    assert m["peak_abs_tau"] == pytest.approx(np.max(np.abs(tau), axis=0).tolist(), rel=1e-15)
    b = run(paper, None, progress=False, quiet=True, plots=False, overrides={"stop_time": 0.02, "output_interval": 2e-3})
    mb = b.summary["controllers"]["proposed"]["metrics"]
    assert mb["methods"]["effort_tau2"] == "trapezoid" and "output_interval" in mb["methods"]["why"]
    tb = b.loops["proposed"]
    np.testing.assert_allclose(mb["effort_tau2"], np.trapezoid(tb["tau"] ** 2, tb["time"], axis=0), rtol=1e-12)
