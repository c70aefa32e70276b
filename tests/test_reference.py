"""Closed loop: CVODES vs RK4, the paper's headline result, metrics, figures and the CLI."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from robofmu.robots.config import BuildConfig, config_from_dict
from robofmu.codegen.errors import ModelError
from robofmu.robots.reference import (closed_loop, closed_loop_signals, read_results, simulate_cvodes,
                                      simulate_rk4, summary_metrics, write_results)


@pytest.fixture(scope="module")
def cfg():
    return BuildConfig()


def test_cvodes_and_rk4_agree(cfg):
    """RK4 at h = 1e-4 against CVODES (rtol 1e-10, atol 1e-12) over the 3 s transient.

    Measured differences: q 1.0e-10 rad, qd 8.9e-9 rad/s, W 1.1e-9, observer state 8.6e-7 N m (of
    188 N m); CVODES at rtol 1e-12 moves them by less than 10x, so they are RK4's h^4 error, mostly
    from the fast observer mode (lambda ~ -1600 1/s, lambda h = 0.16).  Bounds are 10x those.  RK4
    at h = 1e-3 must be ~h^4 = 1e4 times worse (measured 6e3 in q): a wrong RHS or tableau fails."""
    cl = closed_loop(cfg.plant_block(), cfg.controller_block("proposed"))
    a = simulate_cvodes(cl, 3.0, 1e-2)
    b = simulate_rk4(cl, 1e-4, 3.0, 1e-2)
    assert b.complete
    blocks = {"q": (slice(0, 2), 1e-9), "qd": (slice(2, 4), 1e-7), "xi": (slice(4, 6), 1e-10),
              "W": (slice(6, 518), 1e-8), "gamma": (slice(518, 520), 1e-5)}
    for name, (sl, bound) in blocks.items():
        err = np.max(np.abs(a.X[:, sl] - b.X[:, sl]))
        assert err < bound, (name, err)
    c = simulate_rk4(cl, 1e-3, 3.0, 1e-2)
    e_coarse = np.max(np.abs(a.X[:, :2] - c.X[:, :2]))
    e_fine = np.max(np.abs(a.X[:, :2] - b.X[:, :2]))
    assert 1e3 < e_coarse / e_fine < 1e5


def test_model_based_controller_tracks_exactly(cfg):
    """tau_0 of eq. (13) with the exact model cancels everything: S1 and z2 decay exponentially."""
    cl = closed_loop(cfg.plant_block(), cfg.controller_block("model-based"))
    tr = simulate_cvodes(cl, 20.0, 1e-2)
    sig = closed_loop_signals(cl, tr)
    assert np.max(np.abs(sig["z1"][sig["time"] > 15])) < 1e-9


def test_proposed_steady_state_error_far_below_comparison(paper_runs):
    s_p = summary_metrics(paper_runs["proposed"][2])
    s_c = summary_metrics(paper_runs["comparison"][2])
    ep = np.array(s_p["max_abs_z1_ss"])
    ec = np.array(s_c["max_abs_z1_ss"])
    assert np.all(ep < 1e-5), ep  # the paper reports |z11| ~ 9.0e-6, |z12| ~ 1.2e-5
    assert np.all(ec / ep > 50), ec / ep
    assert all(v is not None and v < 3.0 for v in s_p["settling_time_1e-4"])
    assert any(v is None or v > 10.0 for v in s_c["settling_time_1e-4"])


def test_observer_estimates_the_lumped_disturbance(paper_runs):
    sig = paper_runs["proposed"][2]
    t, om, oh = sig["time"], sig["omega"], sig["omega_hat"]
    late = t > 1.0
    # omega swings by several N m; the estimate follows it to a few percent after 1 s
    assert np.max(np.abs(om[late] - oh[late]), axis=0).max() < 0.05 * np.ptp(om[late], axis=0).min() + 0.05
    assert np.max(np.abs(om[t < 0.01] - oh[t < 0.01])) > 1.0  # starts off (omega_hat(0) = 0)


def test_metrics_from_known_signal():
    t = np.linspace(0, 40, 40001)
    z = np.column_stack([1e-3 * np.exp(-t), np.where(t < 5, 1e-2, 1e-5)])
    sig = {"time": t, "z1": z, "tau": np.column_stack([np.cos(t), -2 * np.ones_like(t)])}
    s = summary_metrics(sig)
    assert s["windows"] == {"steady_state": [30.0, 40.0], "rms": [20.0, 40.0], "peak": [0.0, 0.1]}
    assert s["max_abs_z1_ss"][1] == pytest.approx(1e-5)
    assert s["max_abs_z1_ss"][0] == pytest.approx(1e-3 * np.exp(-30), rel=1e-6)
    assert s["peak_abs_tau"] == pytest.approx([1.0, 2.0])
    assert s["effort_tau2"][1] == pytest.approx(4.0 * 40.0, rel=1e-9)
    # windows follow the horizon: a 4 s signal has its steady state in [3, 4] s
    short = summary_metrics({k: v[t <= 4.0] if k != "time" else v[v <= 4.0] for k, v in sig.items()})
    assert short["windows"]["steady_state"] == [3.0, 4.0]
    assert short["max_abs_z1_ss"][1] == pytest.approx(1e-2)
    assert s["settling_time_1e-4"][0] == pytest.approx(np.log(10), abs=1e-3)
    assert s["settling_time_1e-4"][1] == pytest.approx(5.0, abs=1e-3)


def test_results_roundtrip(tmp_path, paper_runs):
    sig = paper_runs["proposed"][2]
    write_results(str(tmp_path), sig, {"x": 1})
    back = read_results(str(tmp_path / "results.csv"))
    for key in ("q", "tau", "omega", "omega_hat", "W_norm", "z1"):
        assert np.array_equal(back[key], sig[key])
    assert json.loads((tmp_path / "summary.json").read_text()) == {"status": "complete", "x": 1}
    assert (tmp_path / "results.csv").read_text().startswith("# status: complete\n")
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]


def test_rk4_beyond_the_stability_limit_diverges_and_says_so(cfg):
    cl = closed_loop(cfg.plant_block(), cfg.controller_block("proposed"))
    tr = simulate_rk4(cl, 4e-3, 2.0, 4e-3)
    assert not tr.complete and "diverged" in tr.message


def test_bad_config_fails_naming_field():
    with pytest.raises(ModelError) as e:
        config_from_dict({"controller": {"proposed": {"K2": [1.0, 0.0]}}})
    assert "controller.K2" in str(e.value)
    with pytest.raises(ModelError) as e:
        config_from_dict({"plant": {"q0": [0.1]}})
    assert "q0" in str(e.value)
    with pytest.raises(ModelError):
        config_from_dict({"colour": {}})


def test_cli_reference_writes_results_summary_and_figures(tmp_path):
    out = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "robofmu.cli", "reference", "--controller", "proposed",
                        "--controller", "model-based", "--t-end", "1", "--dt-out", "1e-3", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    for kind in ("proposed", "model-based"):
        s = json.loads((out / kind / "summary.json").read_text())
        assert s["complete"] and s["controller"] == kind
        assert read_results(str(out / kind / "results.csv"))["time"][-1] == pytest.approx(1.0)
    pngs = sorted(p.name for p in out.iterdir() if p.suffix == ".png")
    assert len(pngs) == 8 and pngs[0].startswith("fig03")
    bad = subprocess.run([sys.executable, "-m", "robofmu.cli", "reference", "--controller", "pid", "--out", str(out)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "pid" in bad.stderr


def test_held_integral_of_a_piecewise_constant_signal_is_exact():
    """x held at x_k over [t_k, t_k+1) on an uneven grid: the integral over a window whose ends fall inside hold
    intervals, written out interval by interval here; the trapezoidal rule, exact for a signal linear between
    the rows, is not this."""
    from robofmu.cosim.metrics import held_integral

    t = np.array([0.0, 0.3, 0.5, 1.2, 2.0, 2.25])
    x = np.column_stack([[2.0, -1.0, 4.0, 0.5, 3.0, 99.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    # [0.1, 1.5]: 0.2 of x0, 0.2 of x1, 0.7 of x2, 0.3 of x3 (the last row holds over nothing)
    want = 0.2 * x[0] + 0.2 * x[1] + 0.7 * x[2] + 0.3 * x[3]
    assert held_integral(t, x, [0.1, 1.5]) == pytest.approx(want.tolist(), rel=1e-14)
    want2 = 0.2 * x[0] ** 2 + 0.2 * x[1] ** 2 + 0.7 * x[2] ** 2 + 0.3 * x[3] ** 2
    assert held_integral(t, x, [0.1, 1.5], square=True) == pytest.approx(want2.tolist(), rel=1e-14)
    whole = float(np.sum(x[:-1, 0] ** 2 * np.diff(t)))
    assert held_integral(t, x[:, 0], square=True) == pytest.approx(whole, rel=1e-14)
    assert abs(np.trapezoid(x[:, 0] ** 2, t) - whole) > 1.0
    assert held_integral(t, x[:, 0], [0.0, 3.0]) is None and held_integral(t[:1], x[:1, 0]) is None


@pytest.fixture(scope="module")
def start_transient(cfg):
    """The comparison loop over its first 20 ms (the peak window of so short a run: all of it), CVODES with the
    effort quadrature and the peak pass, and again on a 10 us output grid without them (an independent
    evaluation of the torque)."""
    cl = closed_loop(cfg.plant_block(), cfg.controller_block("comparison"))
    tr = simulate_cvodes(cl, 0.02, 1e-3)
    fine = simulate_cvodes(cl, 0.02, 1e-5, effort=False, peak_window=None)
    return cl, tr, fine


def test_the_reference_effort_is_the_integral_of_the_continuous_torque(start_transient):
    """The quadrature against Simpson's rule on the 10 us run (error ~1e-9 relative here); the trapezoidal rule
    on the 1 ms grid, which earlier releases reported, is 10 % high on joint 2 (the start transient is faster
    than 1 ms).  The quadrature takes no part in CVODES's error test: the states are those of the run without
    it, bit for bit."""
    from scipy.integrate import simpson

    cl, tr, fine = start_transient
    plain = simulate_cvodes(cl, 0.02, 1e-3, effort=False, peak_window=None)
    assert np.array_equal(tr.X, plain.X) and plain.effort is None and plain.peak is None
    sig = closed_loop_signals(cl, tr)
    tau_f = closed_loop_signals(cl, fine)["tau"]
    exact = simpson(tau_f ** 2, x=fine.t, axis=0)
    m = summary_metrics(sig)
    assert m["methods"]["effort_tau2"] == "quadrature"
    np.testing.assert_allclose(m["effort_tau2"], exact, rtol=1e-6)
    np.testing.assert_allclose(sig["effort_cum"][10], simpson(tau_f[:1001] ** 2, x=fine.t[:1001], axis=0), rtol=1e-6)
    trap = np.trapezoid(sig["tau"] ** 2, sig["time"], axis=0)
    assert trap[1] / exact[1] - 1 > 0.05


def test_the_reference_peak_is_where_the_torque_peaks(start_transient):
    """The comparison controller's joint-1 torque peaks between the 1 ms samples (89.7 N m at 0.23 ms; the grid
    shows its t = 0 value 89.4 N m): summary_metrics reports the peak pass's value, which must match the
    largest |tau| of the independent 10 us run to 1e-5 relative (the parabola through its samples to 1e-7)
    and its time to 10 us; joint 2 peaks at t = 0 exactly."""
    cl, tr, fine = start_transient
    m = summary_metrics(closed_loop_signals(cl, tr))
    tau_f = np.abs(closed_loop_signals(cl, fine)["tau"])
    k = int(np.argmax(tau_f[:, 0]))
    assert m["methods"]["peak_abs_tau"] == "fine grid"
    assert m["peak_abs_tau"][0] == pytest.approx(tau_f[k, 0], rel=1e-5) and m["peak_abs_tau"][0] >= tau_f[k, 0]
    y0, y1, y2 = tau_f[k - 1: k + 2, 0]
    vertex = y1 + (y0 - y2) ** 2 / (8 * (2 * y1 - y0 - y2))
    assert m["peak_abs_tau"][0] == pytest.approx(vertex, rel=1e-7)
    assert m["peak_time_tau"][0] == pytest.approx(fine.t[k], abs=1e-5) and 2e-4 < m["peak_time_tau"][0] < 2.6e-4
    grid = np.max(np.abs(closed_loop_signals(cl, tr)["tau"]), axis=0)
    assert m["peak_abs_tau"][0] - grid[0] > 0.3
    assert m["peak_abs_tau"][1] == pytest.approx(grid[1], rel=1e-12) and m["peak_time_tau"][1] == 0.0
