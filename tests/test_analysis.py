"""cosim/analysis.py: the stability limit of the master's own recursion, for any FMU graph.

Linear loops whose FMUs integrate exactly over a step (tests/linear_loops.py) have a closed-form
recursion per ordering; the analysis, which knows nothing of that and linearizes the FMUs numerically,
must find the closed form's limit within 1 %."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from robofmu.cosim.analysis import analyze, quick_check
from robofmu.cosim.run import prepare

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
LOOPS = os.path.join(HERE, "linear_loops.py")


def _scenario(tmp_path, name, plant, ctrl, conns, step, ordering="gauss-seidel", starts=""):
    p = tmp_path / f"{name}.toml"
    p.write_text(f'[scenario]\nstop_time = {40 * step!r}\nstep = {step!r}\nordering = "{ordering}"\n'
                 f'connections = {json.dumps(conns)}\n'
                 f'[instances.plant]\nmodel = "{LOOPS}:{plant}"\n[instances.ctrl]\nmodel = "{LOOPS}:{ctrl}"\n{starts}')
    return str(p)


def _limit_of(radius, lo=1e-5, hi=10.0):
    """The largest h with radius(h) <= 1 by bisection on a closed-form spectral radius (reference)."""
    from scipy.optimize import brentq

    hs = np.geomspace(lo, hi, 400)
    r = np.array([radius(h) for h in hs])
    k = int(np.argmax(r > 1 + 1e-12))
    assert r[0] <= 1 and k > 0, "the reference loop must be stable at small steps and unstable at large ones"
    return brentq(lambda h: radius(h) - 1.0, hs[k - 1], hs[k], xtol=1e-12)


def _rho(M):
    return float(np.max(np.abs(np.linalg.eigvals(np.atleast_2d(M)))))


@pytest.fixture(scope="module")
def first_order_gain(tmp_path_factory, fmu_cache):
    tmp = tmp_path_factory.mktemp("fo")
    path = _scenario(tmp, "fo", "first_order", "gain", ["plant.y -> ctrl.e", "ctrl.u -> plant.u"], 0.05)
    return prepare(path)[:2]


def test_first_order_plant_under_gain_closed_forms(first_order_gain):
    """x+ = phi x + gamma u, u = -K x (feedthrough): Gauss-Seidel lambda = phi - gamma K, stable up to
    h = ln((beta + 1)/(beta - 1))/a; Jacobi (the gain sees x one step late) z = (x, x_prev),
    lambda^2 - phi lambda + gamma K = 0, stable up to h = ln(beta/(beta - 1))/a (beta = bK/a)."""
    sc, fmus = first_order_gain
    a, b, K = 2.0, 3.0, 10.0
    beta = b * K / a
    rep = analyze(sc, fmus)
    gs, jac = rep["orderings"]["gauss-seidel"]["limit_s"], rep["orderings"]["jacobi"]["limit_s"]
    assert gs == pytest.approx(math.log((beta + 1) / (beta - 1)) / a, rel=0.01)
    assert jac == pytest.approx(math.log(beta / (beta - 1)) / a, rel=0.01)

    def pc(h):  # predictor-corrector: x~ = phi x - gamma K x, x+ = phi x - gamma K (x + x~)/2
        phi = math.exp(-a * h)
        g = (1 - phi) * b / a
        return abs(phi - g * K * (1 + phi - g * K) / 2)

    assert rep["orderings"]["gauss-seidel-pc"]["limit_s"] == pytest.approx(_limit_of(pc), rel=0.01)
    # at the scenario's step (0.05 s) Gauss-Seidel is stable, Jacobi is not; rho is the closed form's
    phi = math.exp(-a * 0.05)
    g = (1 - phi) * b / a
    assert rep["orderings"]["gauss-seidel"]["rho_at_step"] == pytest.approx(abs(phi - g * K), rel=1e-6)
    assert rep["orderings"]["jacobi"]["stable_at_step"] is False
    assert rep["orderings"]["jacobi"]["rho_at_step"] == pytest.approx(_rho([[phi, -g * K], [1, 0]]), rel=1e-6)
    m = rep["orderings"]["jacobi"]["modes"][0]
    assert set(m["instances"]) <= {"plant", "ctrl"} and m["connections"], m


@pytest.mark.parametrize("ordering", ["gauss-seidel", "jacobi"])
def test_first_order_plant_under_pi_and_delayed_gain(tmp_path, ordering):
    """PI (feedthrough, state s+ = s + h e) and a gain without feedthrough (z+ = -K x, u = z): the limits of the
    hand-written recursions."""
    a, b, Kp, Ki, K = 2.0, 3.0, 4.0, 20.0, 10.0

    def pi_map(h):
        phi = math.exp(-a * h)
        g = (1 - phi) * b / a
        if ordering == "gauss-seidel":  # u = -(Kp x + Ki s); x+ = phi x + g u; s+ = s + h x
            return _rho([[phi - g * Kp, -g * Ki], [h, 1.0]])
        # jacobi: the PI reads x_prev (held); its output u = -(Kp x_prev + Ki s); state (x, s, x_prev); the PI
        # steps with the newly set input x
        return _rho([[phi, -g * Ki, -g * Kp], [h, 1.0, 0.0], [1.0, 0.0, 0.0]])

    def delay_map(h):  # both orderings: u = z (no feedthrough), z+ = -K x
        phi = math.exp(-a * h)
        g = (1 - phi) * b / a
        return _rho([[phi, g], [-K, 0.0]])

    conns = ["plant.y -> ctrl.e", "ctrl.u -> plant.u"]
    for ctrl, ref in (("pi", pi_map), ("delayed_gain", delay_map)):
        sc, fmus, _ = prepare(_scenario(tmp_path, ctrl, "first_order", ctrl, conns, 0.01, ordering))
        got = analyze(sc, fmus, orderings=[ordering])["orderings"][ordering]["limit_s"]
        assert got == pytest.approx(_limit_of(ref), rel=0.01), ctrl


@pytest.mark.parametrize("ordering", ["gauss-seidel", "jacobi", "gauss-seidel-pc"])
def test_second_order_plant_under_pd(tmp_path, ordering):
    """q'' = u/m (exact over a step) under u = -(Kp q + Kd v)."""
    mass, Kp, Kd = 2.0, 400.0, 30.0

    def M(h):
        Phi = np.array([[1.0, h], [0.0, 1.0]])
        G = np.array([[h * h / (2 * mass)], [h / mass]])
        Kg = np.array([[Kp, Kd]])
        if ordering == "gauss-seidel":
            return _rho(Phi - G @ Kg)
        if ordering == "gauss-seidel-pc":
            A1 = Phi - G @ Kg
            return _rho(Phi - G @ Kg @ (np.eye(2) + A1) / 2)
        # jacobi: z = (q, v, q_prev, v_prev); u = -Kg (q_prev, v_prev)
        top = np.hstack([Phi, -G @ Kg])
        return _rho(np.vstack([top, np.hstack([np.eye(2), np.zeros((2, 2))])]))

    path = _scenario(tmp_path, "pd", "double_int", "pd", ["plant.q -> ctrl.q", "plant.v -> ctrl.v", "ctrl.u -> plant.u"],
                     0.01, ordering)
    sc, fmus, _ = prepare(path)
    got = analyze(sc, fmus, orderings=[ordering])["orderings"][ordering]["limit_s"]
    assert got == pytest.approx(_limit_of(M), rel=0.01)


def test_graph_without_loops_and_fmus_that_cannot_be_analysed(tmp_path):
    """A chain without feedback has no loop (no limit from the coupling); a loop through an FMU without FMU
    state (PythonFMU) is named as not analysed, nothing guessed."""
    src = tmp_path / "chain.toml"
    src.write_text(f'[scenario]\nstop_time = 1.0\nstep = 0.1\nconnections = ["ctrl.u -> plant.u"]\n'
                   f'[instances.plant]\nmodel = "{LOOPS}:first_order"\n[instances.ctrl]\nmodel = "{LOOPS}:gain"\n')
    sc, fmus, _ = prepare(str(src))
    rep = analyze(sc, fmus)
    assert rep["loops"] == [] and all(o["limit_s"] is None for o in rep["orderings"].values())
    chk = quick_check(sc, fmus)
    assert chk["stable"] and chk["loops"] == 0


def test_cli_analyze_json(tmp_path, fmu_cache):
    path = _scenario(tmp_path, "fo", "first_order", "gain", ["plant.y -> ctrl.e", "ctrl.u -> plant.u"], 0.05, "jacobi")
    r = subprocess.run([sys.executable, "-m", "robofmu.cli", "analyze", path, "--json", "--at", "0.5,1"],
                       capture_output=True, text=True, env={**os.environ, "ROBOFMU_CACHE": fmu_cache})
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert [p["name"] for p in rep["points"]] == ["start", "t = 0.5 s", "t = 1 s"]
    a, b, K = 2.0, 3.0, 10.0
    beta = b * K / a
    assert rep["orderings"]["jacobi"]["limit_s"] == pytest.approx(math.log(beta / (beta - 1)) / a, rel=0.01)
    bad = subprocess.run([sys.executable, "-m", "robofmu.cli", "analyze", path, "--at", "5"],
                         capture_output=True, text=True, env={**os.environ, "ROBOFMU_CACHE": fmu_cache})
    assert bad.returncode == 2 and "--at" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("ordering", ["gauss-seidel", "jacobi"])
def test_model_exchange_instance_in_a_loop(tmp_path, ordering):
    """A Model Exchange FMU (tests/c_fmus linear: x1' = x2, x2' = -k x1 - c x2 + u, y = x1 + D u), integrated by
    the master to its tolerance, under a sampled gain without feedthrough (z+ = -K y, u = z): the limit of the
    recursion with the exact zero-order-hold discretization of the plant."""
    from scipy.linalg import expm

    import me_fmus

    fmu = me_fmus.build("linear", 2, str(tmp_path / "fmus"))
    k, c, Dp, K = 4.0, 0.4, 0.5, 1.5
    A, B, C = np.array([[0.0, 1.0], [-k, -c]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])

    def radius(h):
        E = expm(np.block([[A, B], [np.zeros((1, 3))]]) * h)
        Phi, G = E[:2, :2], E[:2, 2:]
        if ordering == "gauss-seidel":  # u = z first (no feedthrough), then y = C x + D z
            return _rho(np.block([[Phi, G], [-K * C, -K * Dp * np.ones((1, 1))]]))
        # jacobi: y read with the input held from the last step; state (x, z, u_held)
        return _rho(np.block([[Phi, G, np.zeros((2, 1))], [-K * C, np.zeros((1, 1)), -K * Dp * np.ones((1, 1))],
                              [np.zeros((1, 2)), np.ones((1, 1)), np.zeros((1, 1))]]))

    p = tmp_path / "me.toml"
    p.write_text(f'[scenario]\nstop_time = 0.3\nstep = 0.01\nordering = "{ordering}"\ntolerance = 1e-10\n'
                 f'connections = ["plant.y -> ctrl.e", "ctrl.u -> plant.u"]\n'
                 f'[instances.plant]\nfmu = "{fmu}"\ninterface = "me"\n'
                 f'[instances.ctrl]\nmodel = "{LOOPS}:delayed_gain"\nstart = {{ K = {K} }}\n')
    sc, fmus, _ = prepare(str(p))
    rep = analyze(sc, fmus, orderings=[ordering])
    assert rep["instances"]["plant"]["method"] == "model-exchange"
    assert rep["orderings"][ordering]["limit_s"] == pytest.approx(_limit_of(radius), rel=0.01)


def test_declared_bounds_are_watched(tmp_path):
    """A run reports the first time a signal leaves its declared bounds: an output against its own max, an input
    (not recorded) through the output that drives it against the input's min; summary.json and stderr."""
    p = tmp_path / "lim.toml"
    p.write_text(f'[scenario]\nstop_time = 1.0\nstep = 0.01\n'
                 f'connections = ["plant.y -> ctrl.e", "ctrl.u -> plant.u"]\n'
                 f'[instances.plant]\nmodel = "{LOOPS}:bounded_first_order"\n'
                 f'[instances.ctrl]\nmodel = "{LOOPS}:gain"\nstart = {{ K = 5.0 }}\n')
    from robofmu.cosim.run import run

    r = run(str(p), str(tmp_path / "out"), progress=False, quiet=True, plots=False)
    lim = {v["signal"]: v for v in r.summary["limits"]}
    y, u = r.result.get("plant", "y")[:, 0], r.result.get("ctrl", "u")[:, 0]
    t = r.result.time
    # y starts at 1.0 > 0.9 and decays; u = -5 y < -4 while y > 0.8
    assert lim["plant.y"]["bound"] == "max" and lim["plant.y"]["first_time"] == 0.0 and lim["plant.y"]["extreme"] == 1.0
    k = int(np.argmax(u < -4.0))
    assert lim["plant.u"]["via"] == "ctrl.u" and lim["plant.u"]["first_time"] == t[k] and lim["plant.u"]["limit"] == -4.0
    assert lim["plant.u"]["extreme"] == np.min(u)
    assert len([w for w in r.summary["warnings"] if "exceeds its declared" in w]) == 2
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert {v["signal"] for v in s["limits"]} == {"plant.y", "plant.u"}


def test_python_api_and_an_ssp_archive_give_the_same_analysis(tmp_path, fmu_cache):
    """robofmu.analyze of a TOML scenario and of its SSP export: the same limits (the SSP's FMUs are the same)."""
    import robofmu
    from robofmu.cosim.run import export_ssp

    path = _scenario(tmp_path, "fo", "first_order", "gain", ["plant.y -> ctrl.e", "ctrl.u -> plant.u"], 0.05)
    a = robofmu.analyze(path)
    b = robofmu.analyze(export_ssp(path, str(tmp_path / "fo.ssp")))
    for o in ("jacobi", "gauss-seidel", "gauss-seidel-pc"):
        assert a["orderings"][o]["limit_s"] == pytest.approx(b["orderings"][o]["limit_s"], rel=1e-12)
    assert b["instances"]["plant"]["method"] == "fmu-state"


def test_weight_groups_leave_out_the_law_states_and_the_integrators():
    """The step map of an adaptive controller at a tiny step h: 300 decoupled weights (rate 0.02 1/s, so
    1 - d = 3.1e-7), each driven by one of three law states (rate 5 1/s) that reach 100 weights each, and two
    integrators (diagonal exactly 1, within 3.1e-7 of the weights': equal to them for any absolute tolerance
    above that) fed by the law states.  The group is the 300 weights, neither the law states (coupled to a
    third of the run each) nor the integrators (another rate) are in it, and the reduced eigenvalues are
    numpy's eigenvalues of the whole matrix."""
    from robofmu.cosim.analysis import _scalar_groups, reduced_eigenvalues

    rng = np.random.default_rng(5)
    h, nw = 1.5625e-5, 300
    n = nw + 3 + 2
    M = np.zeros((n, n))
    M[np.arange(nw), np.arange(nw)] = 1 - h * 0.02
    law = nw + np.arange(3)
    integ = nw + 3 + np.arange(2)
    M[law, law] = 1 - h * 5.0
    M[integ, integ] = 1.0
    for j, s in enumerate(law):
        w = np.arange(j * 100, (j + 1) * 100)
        M[w, s] = h * rng.uniform(0.5, 2.0, 100)  # the law drives its weights
        M[s, w] = h * rng.uniform(-1e-3, 1e-3, 100)  # and the weights feed back through the output
    M[np.ix_(integ, law)] = h * rng.uniform(0.5, 1.0, (2, 3))
    groups = _scalar_groups(M)
    assert len(groups) == 1 and np.array_equal(groups[0], np.arange(nw))
    full = np.linalg.eigvals(M)
    red = reduced_eigenvalues(M, groups, vectors=False)[0]
    assert red.size == full.size
    assert max(np.min(np.abs(red - z)) for z in full) < 1e-12
    assert max(np.min(np.abs(full - z)) for z in red) < 1e-12
