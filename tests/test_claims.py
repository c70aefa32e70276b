"""The claims study (docs/claims.md): a part of the proposed controller switched off is absent from its
Block (no parameter, state or output of it, no structural dependence, the torque changes by exactly the
part's term written out independently); the measurements against closed forms; the shipped ablation and
sensitivity sweep files; the figures against their tables; an ablated variant co-simulated through FMUs
against the monolithic CVODES reference."""
import itertools
import json
import math
import os

import casadi as ca
import numpy as np
import pytest

from robofmu.robots import ablation as A
from robofmu.robots import claims as C
from robofmu.robots.arm import paper_arm
from robofmu.robots.controllers import controller_block, controller_config

from closed_form_2link import model as closed_form

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEPS = os.path.join(ROOT, "scenarios", "sweeps")
RNG = np.random.default_rng(11)
K1, K2, KS, L0 = 30.0, 30.0, 5.0, np.array([100.0, 10.0])


@pytest.fixture(scope="module")
def blocks():
    off = {"full": {}, "integral": {"integral": False}, "network": {"network": False}, "learning": {"learning": False},
           "observer": {"observer": False}, "model_term": {"model_term": False},
           "observer+model_term": {"observer": False, "model_term": False}}
    return {k: controller_block(controller_config("proposed", components=v)) for k, v in off.items()}


def _M(q):
    arm = paper_arm()
    a, b = arm.links
    return closed_form(q, np.zeros(2), a.mass, b.mass, a.length, b.length, a.com, b.com, a.inertia, b.inertia,
                       arm.gravity)[0]


def _rbf(Z, eta=10.0):
    """Eq. (3) on the 2-level lattice {-1, +1}^8, written out here (not robots/rbf.py)."""
    mu = np.array(list(itertools.product([-1.0, 1.0], repeat=8)))
    return np.exp(-np.sum((Z[None, :] - mu) ** 2, axis=1) / eta ** 2)


def _point():
    t = float(RNG.uniform(0, 40))
    xd = np.array([0.14 * np.sin(0.5 * t), 0.14 * np.cos(0.5 * t)])
    xdd = np.array([0.07 * np.cos(0.5 * t), -0.07 * np.sin(0.5 * t)])
    xddd = np.array([-0.035 * np.sin(0.5 * t), -0.035 * np.cos(0.5 * t)])
    return t, RNG.uniform(-0.5, 0.5, 2), RNG.uniform(-1, 1, 2), xd, xdd, xddd


def _eval(b, t, states, u):
    """The Block's outputs at named states {name: values}; every state must be given."""
    x = np.zeros(b.nx)
    assert set(states) >= set(b.xslices()), (set(b.xslices()), set(states))
    for k, s in b.xslices().items():
        x[s] = states[k]
    y = np.asarray(b.output(t, x, u, b.p0())).ravel()
    xdot = np.asarray(b.deriv(t, x, u, b.p0())).ravel()
    return {k: y[s] for k, s in b.yslices().items()}, {k: xdot[s] for k, s in b.xslices().items()}


PART_NAMES = {  # what each part declares: parameters, states, outputs
    "integral": ({"xi0"}, {"xi"}, {"S1"}),
    "network": ({"gamma", "sigma", "eta", "W0"}, {"W"}, {"nn", "W_norm"}),
    "learning": ({"gamma", "sigma"}, {"W"}, set()),
    "observer": ({"L0", "eps_bar", "omega_hat0"}, {"gamma_obs"}, {"omega_hat"}),
}


@pytest.mark.parametrize("part", sorted(PART_NAMES))
def test_a_removed_part_has_no_parameter_state_or_output(blocks, part):
    full, off = blocks["full"], blocks[part]
    params, states, outputs = PART_NAMES[part]
    for names, got, want in ((params, off.pslices(), full.pslices()), (states, off.xslices(), full.xslices()),
                             (outputs, off.yslices(), full.yslices())):
        assert names <= set(want)  # the full controller has them ...
        assert not names & set(got)  # ... the ablated one has none of them: nothing left to set to zero
    assert off.nx == full.nx - sum(full.xslices()[s].stop - full.xslices()[s].start for s in states)
    assert part in off.options["without"]


def _dependence(b, fn, names, rows=None):
    """Structural (sparsity) dependence of fn's outputs (rows) on the parameters `names`."""
    ps = b.pslices()
    cols = [i for k in names for i in range(ps[k].start, ps[k].stop)]
    J = np.array(ca.DM(fn.jac_sparsity(0, 3), 1))
    return J[slice(None) if rows is None else rows][:, cols].sum()


def test_frozen_weights_have_no_adaptive_law(blocks):
    """With learning off the adaptive law is gone: the full controller's state derivative depends on gamma and
    sigma, the frozen one declares neither, and its torque depends on W0 instead."""
    full, off = blocks["full"], blocks["learning"]
    assert _dependence(full, full.deriv, ("gamma", "sigma")) > 0
    assert not {"gamma", "sigma"} & set(off.pslices())
    assert _dependence(off, off.output, ("W0",)) > 0 and _dependence(full, full.output, ("W0",)) == 0


def test_no_mass_matrix_in_the_torque_without_the_model_term(blocks):
    """Structural (sparsity) dependence of tau and of the state derivative on the arm's numbers m, l, lc, I:
    the model term M alpha' is the only use of M in tau; with the observer removed too, nothing uses them."""
    def arm_dependence(b, fn, rows):
        return _dependence(b, fn, ("m", "l", "lc", "I"), rows)

    tau = lambda b: np.arange(b.yslices()["tau"].start, b.yslices()["tau"].stop)  # noqa: E731
    assert arm_dependence(blocks["full"], blocks["full"].output, tau(blocks["full"])) > 0
    assert arm_dependence(blocks["model_term"], blocks["model_term"].output, tau(blocks["model_term"])) == 0
    b = blocks["observer+model_term"]
    assert arm_dependence(b, b.output, np.arange(b.ny)) == 0
    assert arm_dependence(b, b.deriv, np.arange(b.nx)) == 0
    assert arm_dependence(blocks["model_term"], blocks["model_term"].deriv, np.arange(blocks["model_term"].nx)) > 0


def test_each_removed_part_changes_the_torque_by_exactly_its_term(blocks):
    """tau of eq. (27) minus tau of the ablated Block, at the same states and inputs, against each part's term
    written out from the paper (closed-form M, eq. 3 on the lattice, eq. 24 omega_hat = gamma + L0 qd)."""
    for _ in range(4):
        t, q, qd, xd, xdd, xddd = _point()
        u = np.concatenate([q, qd, xd, xdd, xddd])
        xi, W, gam = RNG.normal(scale=0.01, size=2), RNG.normal(scale=0.1, size=(256, 2)), RNG.normal(size=2)
        st = {"xi": xi, "W": W.ravel(order="F"), "gamma_obs": gam}
        z1 = q - xd
        S1 = z1 + K1 * xi
        alpha = -K1 * z1 - KS * S1 + xdd
        alpha_d = -K1 * (qd - xdd) - KS * (qd - xdd + K1 * z1) + xddd
        z2 = qd - alpha
        S = _rbf(np.concatenate([q, qd, alpha, alpha_d]))
        omega_hat = gam + L0 * qd
        M = _M(q)
        full, _ = _eval(blocks["full"], t, st, u)
        assert np.allclose(full["tau"], -S1 - K2 * z2 + W.T @ S + M @ alpha_d - omega_hat, rtol=1e-12, atol=1e-11)
        terms = {"network": W.T @ S, "observer": -omega_hat, "model_term": M @ alpha_d}
        for part, term in terms.items():
            y, _ = _eval(blocks[part], t, st, u)
            assert np.allclose(full["tau"] - y["tau"], term, rtol=1e-11, atol=1e-11), part
        # learning off: the weights are the parameter W0 (0: the paper's W(0)), no adaptive law
        y, xdot = _eval(blocks["learning"], t, st, u)
        assert np.allclose(full["tau"] - y["tau"], W.T @ S, rtol=1e-11, atol=1e-11)
        assert set(xdot) == {"xi", "gamma_obs"}
        # integral off: S1 = z1 in alpha (9), alpha' and tau (27)
        a0 = -(K1 + KS) * z1 + xdd
        ad0 = -(K1 + KS) * (qd - xdd) + xddd
        S0 = _rbf(np.concatenate([q, qd, a0, ad0]))
        y, _ = _eval(blocks["integral"], t, st, u)
        assert np.allclose(y["tau"], -z1 - K2 * (qd - a0) + W.T @ S0 + M @ ad0 - omega_hat, rtol=1e-12, atol=1e-11)
        # observer law (24) without the network: gamma' = l(x) (eps_bar - tau - omega_hat), eps_bar = 0
        y, xdot = _eval(blocks["network"], t, st, u)
        l = np.diag(L0) @ np.linalg.inv(M)
        assert np.allclose(xdot["gamma_obs"], l @ (-y["tau"] - omega_hat), rtol=1e-10, atol=1e-10)


def test_settling_variation_and_crossing_against_closed_forms():
    t = np.linspace(0.0, 10.0, 100001)
    e = np.exp(-2.0 * t)
    assert C.settling_time(t, e, 1e-3) == pytest.approx(np.log(1e3) / 2.0, abs=2e-4)
    assert C.settling_time(t, np.column_stack([e, 1 + 0 * t]), 0.5) == [pytest.approx(np.log(2) / 2, abs=2e-4), None]
    s = 3.0 * np.sin(2 * np.pi * t)  # 10 periods
    assert C.total_variation(s) == pytest.approx(10 * 4 * 3.0, rel=1e-6)
    assert C.relative_variation(np.column_stack([5 + s, 0 * t + 2])) == pytest.approx([6 / 8, 0.0])
    a = np.column_stack([t, 2 * t])
    assert C.crossings(t, a, np.full_like(a, 4.0)) == [[pytest.approx(4.0, abs=2e-4)], [pytest.approx(2.0, abs=2e-4)]]
    assert C.crossings(t, s, np.full_like(s, 1.5))[0][:2] == [pytest.approx(1 / 12, abs=2e-4), pytest.approx(5 / 12, abs=2e-4)]
    assert C.settling_time(t, np.column_stack([e, e]), [1e-3, 0.5]) == [pytest.approx(np.log(1e3) / 2, abs=2e-4),
                                                                        pytest.approx(np.log(2) / 2, abs=2e-4)]
    # 1 + exp(-t): within 10 % of its last-quarter mean (~1) after ln(10) s
    assert C.convergence_time(t, 1 + np.exp(-t), 0.1) == pytest.approx(np.log(10), abs=5e-3)


def test_observer_lag_prediction_is_the_first_order_filter_solution():
    """eq. (26) with eps_bar = 0 and M = m I: omega_tilde' = omega' - (L0/m) omega_tilde; for omega = A sin(w t) the
    periodic solution is A w (lam cos + w sin)/(lam^2 + w^2), lam = L0/m: the prediction M/L0 omega' is it to w/lam."""
    t = np.linspace(0.0, 20.0, 20001)
    A, w, m, L = 2.0, 1.0, 0.3, np.array([100.0, 30.0])
    omega = np.column_stack([A * np.sin(w * t)] * 2)
    M = np.broadcast_to(m * np.eye(2), (t.size, 2, 2))
    pred = C.observer_lag_prediction(t, omega, M, L)
    for j, lam in enumerate(L / m):
        exact = A * w * (lam * np.cos(w * t) + w * np.sin(w * t)) / (lam ** 2 + w ** 2)
        assert np.max(np.abs(pred[1:-1, j] - exact[1:-1])) <= 1.5 * (w / lam) * np.max(np.abs(exact))


def test_rbf_features_are_the_blocks_basis():
    from robofmu.robots.rbf import make_centres, rbf_basis

    Z = RNG.normal(scale=0.3, size=(5, 8))
    sig = {"q": Z[:, :2], "qd": Z[:, 2:4], "alpha": Z[:, 4:6], "alpha_dot": Z[:, 6:]}
    mu = make_centres(8, None)
    S = C.rbf_features(sig, mu, 10.0)
    for k in range(5):
        assert np.allclose(S[k], np.asarray(rbf_basis(mu)(Z[k], 10.0)).ravel(), rtol=1e-13)
        assert np.allclose(S[k], _rbf(Z[k]), rtol=1e-13)


def test_the_graph_of_a_claims_run():
    sc = C.paper_graph(loops=("proposed", "model_based"), stop_time=2.0, mass_scale=1.3,
                       builds={"proposed": C.components(observer=False)}, starts={"disturbance": {"scale": 2.0}})
    assert set(sc.instances) == {"trajectory", "disturbance", "plant_proposed", "proposed", "plant_model_based",
                                 "model_based"}
    assert ("disturbance.f", "model_based.f") in sc.connections
    assert ("model_based.tau", "plant_model_based.tau") in sc.connections
    assert not any("comparison" in a or "comparison" in b for a, b in sc.connections)
    arm = paper_arm()
    for p in ("plant_proposed", "plant_model_based"):
        assert sc.instances[p].start["m"] == pytest.approx([1.3 * k.mass for k in arm.links])
        assert sc.instances[p].start["I"] == pytest.approx([1.3 * k.inertia for k in arm.links])
    assert sc.instances["disturbance"].start["scale"] == 2.0
    assert sc.instances["proposed"].build["controller"]["proposed"]["components"] == {"observer": False}
    assert sc.stop_time == 2.0


def test_the_shipped_ablation_and_sensitivity_sweeps():
    from robofmu.cosim.sweep import load_sweep

    s = load_sweep(os.path.join(SWEEPS, "ablation.toml"))
    rows = [{k: json.dumps(v) if isinstance(v, bool) else str(v) for k, v in p.items()} for p in s.points]
    variants = {A.variant_label(r) for r in rows}
    singles = {"-" + p for p in A.PARTS}
    pairs = {f"-{a} -{b}" for a, b in itertools.combinations(A.PARTS, 2) if "learning" not in (a, b)}
    assert variants == {"full"} | singles | pairs  # learning pairs = network pairs (W(0) = 0), left out
    conds = [A.condition_label(r) for r in rows]
    assert {c: conds.count(c) for c in set(conds)} == {name: 12 for _, name in A.CONDITIONS}
    assert s.overrides["stop_time"] == 20.0
    assert set(s.kept) == {"proposed", "trajectory", "plant_proposed", "disturbance"}
    counts = {"eta": 28, "gamma": 24, "sigma": 24, "L0": 24, "centres": 20, "nodes": 32}
    for name, (col, _, xf, paper) in A.SENSITIVITY.items():
        s = load_sweep(os.path.join(SWEEPS, f"sensitivity_{name}.toml"))
        assert len(s.points) == counts[name], name
        xs = {xf(json.dumps(p[col]) if isinstance(p[col], list) else str(p[col])) for p in s.points}
        assert paper in xs, name  # the paper's value is a point: the effort is plotted relative to it
        assert {A.condition_label({k: str(v) for k, v in p.items()}) for p in s.points} == {c for _, c in A.CONDITIONS}


def _synthetic_rows():
    rows = []
    for (ms, ds), _ in A.CONDITIONS:
        for i, off in enumerate([(), ("observer",), ("integral", "network")]):
            r = {A.MASS: str(ms), A.DIST: str(ds), "status": "ok"}
            for p in A.PARTS:
                r[A.COMPONENT + p] = "false" if p in off else "true"
            for j in (1, 2):
                r[f"proposed.ss_err[{j}]"] = repr(1e-6 * (i + 1) * ms * ds * j)
                r[f"proposed.effort[{j}]"] = repr(1000.0 * ms + 10 * i + j)
            rows.append(r)
    rows[-1]["status"] = "diverged"
    return rows


def test_ablation_chart_draws_the_table():
    rows = _synthetic_rows()
    fig = A.ablation_chart(rows, None, stop_time=20.0)
    ax_err, ax_eff, ax_rel = fig.axes[0], fig.axes[2], fig.axes[4]
    assert ax_err.get_ylabel() == "max |z1| over [15, 20] s [rad]" and ax_err.get_yscale() == "log"
    assert ax_eff.get_ylabel() == "integral of tau^2 over [0, 20] s [N^2 m^2 s]"
    assert "[-]" in ax_rel.get_ylabel()
    assert "Ablation" in fig._suptitle.get_text()
    assert [t.get_text() for t in fig.axes[5].get_xticklabels()] == ["full", "-observer", "-integral -network"]
    variants, conds, cells = A.ablation_table(rows)
    heights = [b.get_height() for b in ax_err.patches]  # condition by condition, variants in order (joint 1)
    want = [A.metric(cells[(v, c)], "ss_err", 1) for c in conds for v in variants]
    assert np.allclose(heights, want, equal_nan=True) and math.isnan(heights[-1])  # the diverged run: no bar
    rel = [b.get_height() for b in ax_rel.patches]
    assert rel[0] == pytest.approx(1.0) and rel[1] == pytest.approx((1000 + 10 + 1) / (1000 + 1))


def test_sensitivity_plot_draws_medians_relative_to_the_paper(tmp_path):
    rows = []
    for (ms, ds), _ in A.CONDITIONS:
        for eta in (1.0, 10.0, 100.0):
            r = {A.MASS: str(ms), A.DIST: str(ds), "status": "ok", "proposed.eta": str(eta)}
            for j in (1, 2):
                r[f"proposed.ss_err[{j}]"] = repr(1e-6 * eta * ds)
                r[f"proposed.effort[{j}]"] = repr(100.0 * ms * (1 + 0.01 * eta))
            rows.append(r)
    path = A.sensitivity_plot({"eta": rows}, str(tmp_path / "s.png"))
    assert os.path.getsize(path) > 10000
    fig = A.sensitivity_plot({"eta": rows}, None)
    ax, axr = fig.axes[0], fig.axes[1]
    assert ax.get_xscale() == "log" and "[SI units of Z]" in axr.get_xlabel()
    assert ax.get_ylabel().endswith("[rad]") and axr.get_ylabel().endswith("[%]")
    line = ax.get_lines()[0]  # nominal, joint 1
    assert np.allclose(line.get_xdata(), [1, 10, 100]) and np.allclose(line.get_ydata(), [1e-6, 1e-5, 1e-4])
    rel = axr.get_lines()[0].get_ydata()
    assert np.allclose(rel, [100 * (1.01 / 1.1 - 1), 0.0, 100 * (2.0 / 1.1 - 1)])
    md = A.sensitivity_markdown(rows, "eta")
    assert "| 10 (paper) |" in md and "1e-05, 1e-05" in md


@pytest.fixture(scope="module")
def ablated_runs():
    """The proposed controller without its observer, 1 s: co-simulated through FMUs and, independently, the
    monolithic loop with CVODES (rtol 1e-10)."""
    from robofmu.robots.config import config_from_dict
    from robofmu.robots.reference import closed_loop_signals, paper_loop, simulate_cvodes

    cosim = C.run_graph(C.paper_graph(loops=("proposed",), stop_time=1.0,
                                      builds={"proposed": C.components(observer=False)}))["proposed"]
    cl = paper_loop(config_from_dict({"controller": {"proposed": {"components": {"observer": False}}}}), "proposed")
    return cosim, closed_loop_signals(cl, simulate_cvodes(cl, 1.0, 1e-3))


def test_an_ablated_variant_through_fmus_matches_the_monolithic_reference(ablated_runs):
    cosim, ref = ablated_runs
    assert "omega_hat" not in cosim and "omega_hat" not in ref
    assert np.allclose(cosim["time"], ref["time"])
    after = ref["time"] >= 0.05  # the co-simulation holds tau over each 0.2 ms step: the first ms differ most
    for key, tol in (("z1", 1e-3), ("tau", 1e-2), ("nn", 1e-3)):
        scale = np.max(np.abs(ref[key]), axis=0)
        err = np.abs(cosim[key] - ref[key])
        assert np.all(np.max(err, axis=0) <= tol * scale), key
        assert np.all(np.max(err[after], axis=0) <= 1e-4 * scale), key
    late = ref["time"] >= 0.75
    assert np.allclose(np.max(np.abs(cosim["z1"][late]), 0), np.max(np.abs(ref["z1"][late]), 0), rtol=1e-3)
    # without the observer the network does learn: its output is a sizeable part of C alpha + G
    assert np.all(np.max(np.abs(ref["nn"][late]), 0) > 0.1 * np.max(np.abs(ref["nn_target"][late]), 0))


# ---------------------------------------------------------------------------------------------
# the effort and the peaks of the torque the plants receive (issue 20)

SOURCE = '''
import casadi as ca
from robofmu.codegen.model import Model


def src():
    m = Model("src", "two sinusoids of time, no state")
    m.output("u", ca.vertcat(3 * ca.sin(2 * m.time), 1 + ca.cos(5 * m.time)))
    return m
'''


def test_the_effort_meter_integrates_the_input_the_master_holds(tmp_path):
    """An effort meter fed by a source u(t) = [3 sin 2t, 1 + cos 5t], h = 0.05 s: Gauss-Seidel and Jacobi hold
    u(t_k) over each step, so E(T) = sum u(t_k)^2 h; gauss-seidel-pc holds the mean of the predictor's and the
    corrector's value, which for a source without state are u(t_k) and u(t_k+1): E(T) = sum ((u_k + u_k+1)/2)^2 h.
    Both closed forms differ from the trapezoidal rule of u^2 by 0.3-4 % at this step (checked, so the test can
    tell them apart).  About 2 s (two small FMUs)."""
    from robofmu.cosim.metrics import held_integral
    from robofmu.cosim.run import prepare, simulate
    from robofmu.cosim.scenario import scenario_from_dict

    (tmp_path / "src.py").write_text(SOURCE)
    h, T = 0.05, 2.0
    t = np.arange(round(T / h) + 1) * h
    u = np.column_stack([3 * np.sin(2 * t), 1 + np.cos(5 * t)])
    held = np.sum(u[:-1] ** 2, axis=0) * h
    mean = np.sum((0.5 * (u[:-1] + u[1:])) ** 2, axis=0) * h
    trap = np.trapezoid(u ** 2, t, axis=0)
    assert np.all(np.abs(held / trap - 1) > 0.01) and np.all(np.abs(mean / trap - 1) > 0.003)
    for ordering, want in (("gauss-seidel", held), ("jacobi", held), ("gauss-seidel-pc", mean)):
        d = {"scenario": {"stop_time": T, "step": h, "ordering": ordering, "output_interval": h,
                          "connections": ["src.u -> meter.tau"]},
             "instances": {"src": {"model": f"{tmp_path / 'src.py'}:src"}, "meter": {"model": f"{C.__file__}:effort_meter"}}}
        sc, fmus, _ = prepare(scenario_from_dict(d, str(tmp_path / "meter.toml")), str(tmp_path / "cache"))
        res = simulate(sc, fmus, progress=False, quiet=True, isolate=False)
        assert np.allclose(res.time, t, rtol=0, atol=1e-12)
        E = res.get("meter", "effort")
        np.testing.assert_allclose(E[-1], want, rtol=1e-13, err_msg=ordering)
        if ordering != "gauss-seidel-pc":  # the recorded values are the held ones: held_integral gives the same
            np.testing.assert_allclose(held_integral(res.time, res.get("src", "u"), square=True), want, rtol=1e-13)
            np.testing.assert_allclose(held_integral(res.time, res.get("src", "u"), [0.5, 1.2], square=True),
                                       E[24] - E[10], rtol=1e-12)


def test_a_claims_run_keeps_every_exchange_beside_the_rows_of_a_plain_run():
    """run_graph(exchanges=True) records every 0.2 ms exchange of the continuous variant and hands the claims the
    1 ms rows, which must be those of a run that records only them, bit for bit; the effort meters' integral is
    the effort the metrics use.  On the 1 kHz graph (Gauss-Seidel, every exchange recorded) the paper report
    takes the held values instead, and the meter must agree with them.  About 3 s with the session's FMUs."""
    from robofmu.cosim.metrics import held_integral

    a = C.run_graph(C.paper_graph(stop_time=0.02, meters=True), exchanges=True)
    b = C.run_graph(C.paper_graph(stop_time=0.02))
    for c in ("proposed", "comparison"):
        arrays = [k for k, v in b[c].items() if isinstance(v, np.ndarray) and v.shape[:1] == b[c]["time"].shape]
        assert {"time", "q", "tau", "z1"} <= set(arrays)
        for k in arrays:
            assert np.array_equal(a[c][k], b[c][k]), (c, k)
        ex = a[c]["exchanges"]
        assert ex["time"].size == 101 and np.array_equal(ex["tau"][::5], b[c]["tau"])
        assert a[c]["metrics"]["methods"]["effort_tau2"] == "meter"
        assert b[c]["metrics"]["methods"]["effort_tau2"] == "trapezoid"
        e_pc = a[c]["metrics"]["effort_tau2"]  # the pc mean is neither rule on the recorded values
        assert not np.allclose(e_pc, held_integral(ex["time"], ex["tau"], square=True), rtol=1e-4)
    d = C.run_graph(C.paper_graph(scenario=C.DIGITAL_SCENARIO, stop_time=0.02, meters=True, loops=("proposed",)))
    dp = C.run_graph(C.paper_graph(scenario=C.DIGITAL_SCENARIO, stop_time=0.02, loops=("proposed",)))
    sig, plain = d["proposed"], dp["proposed"]
    assert plain["tau_held"] and plain["metrics"]["methods"] == {"peak_abs_tau": "held", "effort_tau2": "held"}
    np.testing.assert_allclose(sig["metrics"]["effort_tau2"], plain["metrics"]["effort_tau2"], rtol=1e-13)
    np.testing.assert_allclose(plain["metrics"]["effort_tau2"],
                               np.sum(plain["tau"][:-1] ** 2, axis=0) * 1e-3, rtol=1e-13)


def test_the_start_up_alternation_is_the_sampled_velocity_loop():
    """The step map of the paper loop over one 1 ms Gauss-Seidel exchange, linearized from the Blocks at the
    start state, has one negative eigenvalue, and it is 1 - h a within 1.5 %, a the fastest rate of the
    velocity-error loop (K2 + M(q0)(K1 + Ks)) M(q0)^-1 written out here from the closed-form M; the
    observer's multipliers 1 - h eig(diag(L0) M^-1) are positive and are in the map too.  The RK4 controllers
    give the same eigenvalue at 1 ms (the hold, not the controller's discretization, makes it) and none
    below 0 at 0.2 ms."""
    from robofmu.robots.config import BuildConfig

    plant = BuildConfig().make_block("plant")
    M = _M(plant.p0()[plant.pslices()["q0"]])
    a = np.max(np.linalg.eigvals((K2 * np.eye(2) + (K1 + KS) * M) @ np.linalg.inv(M)).real)
    obs = np.linalg.eigvals(np.diag(L0) @ np.linalg.inv(M)).real
    for disc in ("exponential-euler", "rk4"):
        ev = C.sampled_loop_multipliers(1e-3, disc).real
        neg = ev[ev < 0]
        assert neg.size == 1 and neg[0] == pytest.approx(1 - 1e-3 * a, rel=0.015), (disc, ev)
        for m in 1 - 1e-3 * obs:
            assert np.min(np.abs(ev - m)) < 0.01 * abs(m) + 2e-3, (disc, m, ev)
    assert np.all(C.sampled_loop_multipliers(2e-4, "rk4").real > 0)


def test_the_model_based_baseline_runs_in_a_scenario_and_matches_the_monolithic_loop():
    """A scenario instance of the built-in `model-based` kind (tau_0 of eq. 13 with the true f, the claims' ideal
    baseline, which `robofmu build` does not write) is built through the provider like the other kinds and,
    co-simulated, follows the monolithic CVODES loop: z1 within 1e-3 of its scale over 0.3 s and within 1e-4
    after the first 50 ms (the held torque of the first steps differs most).  About 10 s (one more FMU)."""
    from robofmu.robots.config import config_from_dict
    from robofmu.robots.reference import closed_loop_signals, paper_loop, simulate_cvodes

    cosim = C.run_graph(C.paper_graph(loops=("model_based",), stop_time=0.3))["model_based"]
    cl = paper_loop(config_from_dict({}), "model-based")
    ref = closed_loop_signals(cl, simulate_cvodes(cl, 0.3, 1e-3))
    assert np.allclose(cosim["time"], ref["time"])
    scale = np.max(np.abs(ref["z1"]), axis=0)
    err = np.abs(cosim["z1"] - ref["z1"])
    assert np.all(np.max(err, axis=0) <= 1e-3 * scale)
    assert np.all(np.max(err[ref["time"] >= 0.05], axis=0) <= 1e-4 * scale)
    assert np.all(np.abs(ref["z1"][-1]) < 0.1 * scale)  # the ideal controller drives z1 towards 0 (7 %, 5 % by 0.3 s)
