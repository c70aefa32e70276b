"""Real robots: URDF arms as plant and controller FMUs, their limits, derived gains, the step analysis.

References: Pinocchio (pip package "pin") for tau_bias and the motion of plant.fmu, at random states
of robofmu's example arm and of third-party URDF files (example-robot-data, when installed); closed
forms for the stability limits of the three orderings; the monolithic CVODES reference for the
paper FMUs' DefaultExperiment; measured bounds (with their reason) for the 6-joint scenario.
"""
import os
import site
import zlib

import numpy as np
import pytest

from robofmu.codegen.errors import ModelError
from robofmu.robots import stability as S
from robofmu.robots.config import config_from_dict
from robofmu.robots.controllers import derived_defaults
from robofmu.robots.urdf import example_urdf

try:
    import pinocchio as pin
except ImportError:  # pragma: no cover
    pin = None
needs_pinocchio = pytest.mark.skipif(pin is None, reason="pinocchio (pip install pin) is not installed")
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _rng(*key):
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def _erd(rel: str) -> str | None:
    """A file of the example-robot-data package (third-party URDFs, BSD-3), or None when not installed."""
    for sp in site.getsitepackages():
        p = os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots", rel)
        if os.path.isfile(p):
            return p
    return None


# name -> (path, load_urdf keywords); third-party files are skipped where the package is missing
ARMS = {
    "ur5_like": (str(example_urdf("ur5_like")), {}),
    "panda_like": (str(example_urdf("panda_like")), {}),
    "planar_3link": (str(example_urdf("planar_3link")), {}),
    # the right arm of a floating-base humanoid, fixed at its torso (light wrist, non-physical gripper inertia)
    "humanoid_arm": (str(example_urdf("humanoid_like")), {"base": "torso", "tip": "r_tcp"}),
    "xarm7": (_erd("xarm_description/urdf/xarm7.urdf"), {}),  # UFactory xArm 7
    "z1": (_erd("z1_description/urdf/z1.urdf"), {"joints": [f"joint{i}" for i in range(1, 7)], "tip": "link06"}),
}


def _arm_or_skip(name):
    path, kw = ARMS[name]
    if path is None:
        pytest.skip("example-robot-data (pip install example-robot-data) is not installed")
    return path, kw


@pytest.fixture(scope="module")
def plant_fmus(tmp_path_factory):
    """{name: (UrdfArm, plant.fmu path)}, built on first use."""
    from robofmu.fmu.build import build_fmu

    root = tmp_path_factory.mktemp("urdf_plants")
    built = {}

    def get(name):
        if name not in built:
            path, kw = _arm_or_skip(name)
            cfg = config_from_dict({"robot": {"urdf": path, **kw}}, where="test")
            fmu = str(root / f"{name}.fmu")
            # -O0: these tests compare values (to 1e-9 relative, 1e-6 rad), not speed; xarm7's plant compiles
            # in 5 s instead of 27 s at -O2, and the optimization level changes results by rounding at most
            build_fmu(cfg.plant_block(), fmu, model_identifier="plant", jobs=2, extra_cflags=["-O0"])
            built[name] = (cfg.arm, fmu)
        return built[name]

    return get


class _Fmu:
    """plant.fmu through fmpy's FMI 2.0 CS interface, re-initialised per start state."""

    def __init__(self, path):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        self.md = read_model_description(path)
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.var = {v.name: v for v in self.md.modelVariables}
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=extract(path),
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="plant")
        self.fmu.instantiate()

    def refs(self, name, n):
        return [self.vr[f"{name}[{i + 1}]"] for i in range(n)]

    def start(self, q0, qd0, tau=None):
        f, n = self.fmu, len(q0)
        f.reset()
        f.setupExperiment(startTime=0.0)
        f.setReal(self.refs("q0", n), list(q0))
        f.setReal(self.refs("qd0", n), list(qd0))
        if tau is not None:
            f.setReal(self.refs("tau", n), list(tau))
        f.enterInitializationMode()
        f.exitInitializationMode()

    def get(self, name, n):
        return np.array(self.fmu.getReal(self.refs(name, n)))


def _pin_arm(arm, path):
    from test_urdf import PinArm  # the same URDF in Pinocchio, coordinates in the arm's order

    return PinArm(arm, path)


def _random_states(arm, k, rng, speed=2.0):
    lo = np.array([-np.pi if v is None else max(v, -np.pi) for v in arm.lower])
    hi = np.array([np.pi if v is None else min(v, np.pi) for v in arm.upper])
    vmax = np.array([speed if not v else min(v, speed) for v in arm.velocity])
    return [(rng.uniform(lo, hi), rng.uniform(-vmax, vmax)) for _ in range(k)]


# --------------------------------------------------------------------------------------------
# plant.fmu of URDF arms against Pinocchio


@needs_pinocchio
@pytest.mark.parametrize("name", list(ARMS))
def test_plant_fmu_tau_bias_is_pinocchio_nonlinear_effects(name, plant_fmus):
    """tau_bias = C(q, qd) qd + G(q) from the FMU equals pinocchio.nonLinearEffects to 1e-9 (relative to the
    largest entry) at 20 random states inside the file's limits; the tip position equals Pinocchio's."""
    arm, fmu_path = plant_fmus(name)
    ref = _pin_arm(arm, ARMS[name][0])
    f = _Fmu(fmu_path)
    worst = 0.0
    for q, qd in _random_states(arm, 20, _rng("nle", name)):
        f.start(q, qd)
        got, want = f.get("tau_bias", arm.n), ref.nle(q, qd)
        err = float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-300))
        worst = max(worst, err)
        assert err < 1e-9, (name, err, got, want)
        p_ref, _ = ref.tip(q)
        assert np.max(np.abs(f.get("p_ee", 3) - p_ref)) < 1e-12
        assert np.max(np.abs(f.get("q", arm.n) - q)) == 0.0
    print(name, f"tau_bias vs nonLinearEffects: worst relative difference {worst:.1e}")


def _fine_pinocchio(ref, x0, tau, t_end=0.5, hf=5e-5):
    """pinocchio.aba integrated by classic RK4 at hf (its error at 5e-5 s is below 1e-10 rad here)."""
    n, x = len(tau), np.array(x0, dtype=float)

    def rhs(x):
        return np.concatenate([x[n:], ref.aba(x[:n], x[n:], tau)])

    for _ in range(int(round(t_end / hf))):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * hf * k1)
        k3 = rhs(x + 0.5 * hf * k2)
        k4 = rhs(x + hf * k3)
        x = x + hf / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@needs_pinocchio
@pytest.mark.parametrize("mode", ["constant torque", "free"])
@pytest.mark.parametrize("name", list(ARMS))
def test_plant_fmu_motion_is_pinocchio_aba(name, mode, plant_fmus):
    """0.5 s from a random state, under a constant torque (gravity held plus ~2 rad/s^2 per joint) or free
    (tau = 0: the arm falls under gravity): plant.fmu at the declared communication step of these builds, 1 ms
    (their suggested step: it follows the derived gains' bandwidth, docs/robot.md), with its default
    integrator (dopri5 to rtol = 1e-6), against pinocchio.aba integrated finely; q within 1e-6 rad, qd within
    1e-5 rad/s (measured values are printed; fixed-step RK4 at 1 ms missed this on the humanoid arm)."""
    arm, fmu_path = plant_fmus(name)
    ref = _pin_arm(arm, ARMS[name][0])
    rng = _rng("motion", name)
    (q0, qd0), = _random_states(arm, 1, rng, speed=0.5)
    # hold against gravity, plus a push of about 2 rad/s^2 per joint (the wrists have 1e-4 kg m^2: a push in
    # units of their effort limit would spin them at thousands of rad/s)
    push = rng.uniform(-2.0, 2.0, arm.n)
    tau = ref.gravity(q0) + ref.mass_matrix(q0) @ push if mode == "constant torque" else np.zeros(arm.n)
    f = _Fmu(fmu_path)
    f.start(q0, qd0, tau)
    h = 1e-3
    for k in range(500):
        f.fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
    q_fmu, qd_fmu = f.get("q", arm.n), f.get("qd", arm.n)
    n = arm.n
    x = _fine_pinocchio(ref, np.concatenate([q0, qd0]), tau)
    dq, dqd = np.max(np.abs(q_fmu - x[:n])), np.max(np.abs(qd_fmu - x[n:]))
    moved = np.max(np.abs(x[:n] - q0))
    print(name, mode, f"after 0.5 s: |q - q_pin| {dq:.1e} rad, |qd - qd_pin| {dqd:.1e} rad/s, motion {moved:.2f} rad")
    assert moved > 0.05  # it does move
    assert dq < 1e-6 and dqd < 1e-5


@needs_pinocchio
@pytest.mark.parametrize("h", [1e-4, 1e-3])
def test_paper_plant_motion_is_pinocchio_aba_of_its_urdf(h, tmp_path):
    """The paper's plant (the planar table, rk43 to rtol = 1e-6) at its declared step of 100 us and at the 1 ms
    of scenarios/paper.toml: 0.5 s free and under the paper's start torque against pinocchio.aba on
    planar_2link.urdf (the same arm, tests/test_urdf.py), integrated finely; q within 1e-6 rad."""
    from robofmu.fmu.build import build_fmu
    from robofmu.robots.urdf import load_urdf

    cfg = config_from_dict({})
    assert cfg.plant_block().options["integrator"] == "rk43"
    fmu = str(tmp_path / "plant.fmu")
    build_fmu(cfg.plant_block(), fmu, model_identifier="plant", extra_cflags=["-O0"])
    urdf = load_urdf(example_urdf("planar_2link"))
    ref = _pin_arm(urdf, urdf.path)
    q0, qd0 = np.array([0.1, 0.2]), np.array([0.3, -0.5])
    for tau in (np.zeros(2), ref.gravity(q0) + np.array([3.0, -1.0])):
        f = _Fmu(fmu)
        f.start(q0, qd0, tau)
        steps = int(round(0.5 / h))
        for k in range(steps):
            f.fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
        x = _fine_pinocchio(ref, np.concatenate([q0, qd0]), tau)
        dq = np.max(np.abs(f.get("q", 2) - x[:2]))
        print(f"paper plant h = {h:g}, tau = {tau.round(3).tolist()}: |q - q_pin| {dq:.1e} rad")
        assert np.max(np.abs(x[:2] - q0)) > 0.05 and dq < 1e-6


@pytest.mark.parametrize("name", ["ur5_like", "humanoid_arm"])
def test_urdf_limits_become_fmu_min_max(name, plant_fmus):
    """The file's limits in modelDescription.xml: position on q0 and the output q, velocity on qd0 and the
    output qd, effort on the input tau (continuous joints: no position bounds, their velocity and effort
    bounds all the same)."""
    arm, fmu_path = plant_fmus(name)
    from fmpy import read_model_description

    var = {v.name: v for v in read_model_description(fmu_path).modelVariables}
    for i in range(arm.n):
        k = f"[{i + 1}]"
        if arm.joint_types[i] == "continuous":
            assert arm.lower[i] is None and var["q" + k].min is None and var["q" + k].max is None
        else:
            assert float(var["q0" + k].min) == arm.lower[i] and float(var["q0" + k].max) == arm.upper[i]
            assert float(var["q" + k].min) == arm.lower[i] and float(var["q" + k].max) == arm.upper[i]
        assert float(var["tau" + k].min) == -arm.effort[i] and float(var["tau" + k].max) == arm.effort[i]
        assert float(var["qd0" + k].max) == arm.velocity[i] and float(var["qd" + k].min) == -arm.velocity[i]
        assert float(var["qd" + k].max) == arm.velocity[i] > 0
        assert var["tau" + k].causality == "input" and var["qd" + k].causality == "output"
        assert var["tau" + k].unit == "N.m" and var["q" + k].unit == "rad"
    # the paper plant keeps its unbounded variables
    blk = config_from_dict({}).plant_block()
    assert all(s.min is None and s.max is None for s in blk.inputs + blk.parameters if s.name in ("tau", "q0", "qd0"))


# --------------------------------------------------------------------------------------------
# [build.robot]: bad input is named before any code is generated


def _good_urdf(tmp_path):
    from test_urdf import _good

    p = tmp_path / "arm3.urdf"
    p.write_text(f'<robot name="t">{_good()}</robot>')
    return p


BAD_ROBOT = [
    ("missing urdf key", {"joints": ["j1"]}, ["robot.urdf = None", "required"]),
    ("no such file", {"urdf": "nowhere/arm.urdf"}, ["robot.urdf = 'nowhere/arm.urdf'", "no such file"]),
    ("unknown key", {"urdf": "@good", "tips": "tool"}, ["robot.tips = 'tool'", "unknown key"]),
    ("joints not a list", {"urdf": "@good", "joints": "j1,j2"}, ["robot.joints = 'j1,j2'", "list of joint names"]),
    ("joint not in file", {"urdf": "@good", "joints": ["j1", "elbow"]}, ["@good", "elbow.joint = 'elbow'", "no such joint"]),
    ("tip not a link", {"urdf": "@good", "tip": "gripper"}, ["@good", "tip = 'gripper'", "no <link>"]),
    ("bad gravity", {"urdf": "@good", "gravity": [0, -9.81]}, ["robot.gravity = [0, -9.81]", "3 finite numbers"]),
    ("not a URDF", {"urdf": "@bad_xml"}, ["@bad_xml", "not well-formed XML"]),
    ("both arm and robot", {"urdf": "@good", "_arm": True}, ["robot", "either [arm]"]),
    ("q0 outside the limits", {"urdf": "@good", "_plant": {"q0": [0.0, 2.0, 0.0]}},
     ["plant.q0[2] = 2.0", "outside the position limits", "j2"]),
    ("bandwidth not positive", {"urdf": "@good", "_controller": {"bandwidth": -5}}, ["controller.bandwidth = -5", "> 0"]),
    ("strict_inertia not a bool", {"urdf": "@good", "strict_inertia": "yes"}, ["robot.strict_inertia = 'yes'", "true or false"]),
    ("strict_inertia refuses the gripper", {"urdf": "humanoid_like", "base": "torso", "tip": "r_tcp", "strict_inertia": True},
     ["humanoid_like.urdf: r_gripper.inertia", "triangle inequality", "strict_inertia refuses it"]),
]


@pytest.mark.parametrize("case, robot, expect", BAD_ROBOT, ids=[b[0] for b in BAD_ROBOT])
def test_bad_robot_table_is_rejected_naming_file_key_and_value(case, robot, expect, tmp_path):
    good = _good_urdf(tmp_path)
    bad_xml = tmp_path / "broken.urdf"
    bad_xml.write_text("<robot name='x'><link name='a'></robot>")
    subs = {"@good": str(good), "@bad_xml": str(bad_xml)}
    robot = {k: (subs.get(v, v) if isinstance(v, str) else v) for k, v in robot.items()}
    d = {"robot": {k: v for k, v in robot.items() if not k.startswith("_")}}
    if robot.get("_arm"):
        d["arm"] = {"preset": "paper_2link"}
    if "_plant" in robot:
        d["plant"] = robot["_plant"]
    if "_controller" in robot:
        d["controller"] = robot["_controller"]
    with pytest.raises(ModelError) as e:
        config_from_dict(d, where="build", base_dir=str(tmp_path))
    msg = str(e.value)
    assert msg.startswith("build: "), msg
    for s in expect:
        assert subs.get(s, s) in msg, (s, msg)


def test_scenario_with_bad_robot_names_the_scenario_file(tmp_path):
    from robofmu.cosim.graph import ScenarioError
    from robofmu.cosim.run import parse_scenario
    sc = tmp_path / "arm.toml"
    sc.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-3\n[build.robot]\nurdf = "ur5_like"\njoints = ["elbow"]\n'
                  '[instances.plant]\nmodel = "plant"\n')
    with pytest.raises(ScenarioError) as e:
        parse_scenario(str(sc))
    msg = str(e.value)
    assert str(sc) in msg and "elbow" in msg and "no such joint" in msg, msg


def test_robot_by_example_name_and_by_relative_path(tmp_path):
    a = config_from_dict({"robot": {"urdf": "ur5_like"}}).arm
    assert a.path == str(example_urdf("ur5_like")) and a.n == 6
    p = _good_urdf(tmp_path)
    b = config_from_dict({"robot": {"urdf": p.name, "joints": ["j2", "j3"]}}, base_dir=str(tmp_path)).arm
    assert b.joints == ("j2", "j3") and b.locked == ("j1",) and b.path == str(p)


# --------------------------------------------------------------------------------------------
# derived per-joint defaults


def test_derived_gains_put_the_fastest_rate_at_the_target_bandwidth():
    """K2 M(q0)^-1 and diag(L0) M(q0)^-1 have their fastest eigenvalue at the targets; the paper arm keeps
    the published gains exactly."""
    for name, bw, obw in (("ur5_like", 100.0, 100.0), ("panda_like", 60.0, 150.0), ("planar_3link", 100.0, 40.0)):
        cfg = config_from_dict({"robot": {"urdf": name}, "controller": {"bandwidth": bw, "observer_bandwidth": obw}})
        c = cfg.controller_cfg("proposed")
        fn = cfg.arm.functions()
        Minv = np.linalg.inv(np.asarray(fn.mass_matrix(cfg.q0(), np.zeros(0))))
        for gain, target in ((c.K2, bw), (c.L0, obw)):
            ev = np.linalg.eigvals(np.diag(gain) @ Minv)
            assert abs(np.max(ev.real) - target) < 1e-9 * target, (name, ev)
            assert np.all(ev.real > 0)
        assert c.K1 == (30.0,) * cfg.arm.n and c.Ks == (5.0,) * cfg.arm.n
        g, s = np.array(c.gamma), np.array(c.sigma)
        assert np.allclose(g * s, 0.02)  # the paper's leakage rate gamma sigma = 0.1 * 0.2
        assert np.allclose(g / np.array(c.K2), 0.1 / 30)  # the paper's adaptation rate per unit of K2 (N = 256)
        assert c.network == {"layout": "product", "groups": 2, "points": 16, "design": "corners"}  # N = 256
    paper = config_from_dict({})
    for kind in ("proposed", "comparison"):
        c = paper.controller_cfg(kind)
        assert (c.K1, c.K2, c.Ks, c.gamma, c.sigma, c.L0, c.f_bar, c.boundary_layer, c.network) == \
               ((30.0, 30.0), (30.0, 30.0), (5.0, 5.0), (0.1, 0.1), (0.2, 0.2), (100.0, 10.0), (2.0, 2.5), 0.01, None)


def test_f_bar_follows_the_disturbance_and_overrides_win():
    cfg = config_from_dict({"robot": {"urdf": "ur5_like"}, "disturbance": {"bias": [0, 0, -9.81], "amplitude": [5, 0, 2]},
                            "controller": {"K2": 50.0, "comparison": {"f_bar": [1, 1, 1]}}})
    p, c = cfg.controller_cfg("proposed"), cfg.controller_cfg("comparison")
    assert p.f_bar == (5.0, 0.0, 11.81) and c.f_bar == (1.0, 1.0, 1.0)
    assert p.K2 == (50.0,) * 6 and c.K2 == (50.0,) * 6
    d = derived_defaults(cfg.arm, f_bound=(5.0, 0.0, 11.81))
    J = np.asarray(cfg.arm.functions().jacobian(cfg.q0(), np.zeros(0)))
    assert d["boundary_layer"] == pytest.approx(np.maximum(0.01, np.abs(J).T @ [5, 0, 11.81] / np.array(d["K2"])))
    blk = cfg.controller_block("comparison")  # one boundary layer per joint, 0.01 rad/s where the slope allows
    assert blk.parameters[[s.name for s in blk.parameters].index("boundary_layer")].size == 6


def test_default_trajectory_holds_the_start_pose():
    cfg = config_from_dict({"robot": {"urdf": "panda_like"}})
    q0 = cfg.q0()
    assert q0[3] == pytest.approx(0.5 * (-3.0718 - 0.0698))  # the elbow's range excludes 0: its middle
    assert cfg.trajectory.bias == tuple(q0) and not any(cfg.trajectory.amplitude)


# --------------------------------------------------------------------------------------------
# the step analysis of a build: the general analysis (cosim/analysis.py) of its loops, through its FMUs
# (the closed forms of the three orderings are in tests/test_analysis.py)


@pytest.fixture(scope="module")
def paper_build_fmus(fmu_cache):
    """The paper preset's five FMUs (the session cache), built by a scenario that uses them all."""
    from robofmu.cosim.graph import Instance, Scenario
    from robofmu.cosim.run import resolve_fmus
    from robofmu.robots.provider import provider

    kinds = ("plant", "proposed", "comparison", "trajectory", "disturbance")
    insts = {k.replace("-", "_"): Instance(k.replace("-", "_"), "builtin", model=k, build={}) for k in kinds}
    sc = Scenario("paper preset", "", 0.0, 1.0, 1e-3, "jacobi", 1e-3, 1e6, insts, [], None, "none", False, {})
    fmus = resolve_fmus(sc)
    return {k: fmus[k.replace("-", "_")] for k in kinds}


def test_build_limits_equal_the_documented_symbolic_ones(paper_build_fmus):
    """The paper preset's Jacobi limits from its FMUs against those of the symbolic analysis this release
    replaced (docs/model.md: 0.327 ms proposed, 0.180 ms comparison; measured again here, before the change,
    0.3278 and 0.1812 ms): within 1 %; the suggested step 0.6 x 0.18 ms rounded down = 100 us is in every FMU."""
    from fmpy import read_model_description

    rep = S.cached_report({})
    assert rep is not None, "the build analysed its loops and cached the report"
    assert rep["kinds"]["proposed"]["limits_s"]["jacobi"] == pytest.approx(3.278e-4, rel=0.01)
    assert rep["kinds"]["comparison"]["limits_s"]["jacobi"] == pytest.approx(1.812e-4, rel=0.01)
    assert set(rep["kinds"]["comparison"]["points"]) == {"start", "on the desired trajectory"}
    assert rep["suggested_step_s"] == 1e-4
    for p in paper_build_fmus.values():
        de = read_model_description(p).defaultExperiment
        assert (float(de.stepSize), float(de.stopTime), float(de.tolerance)) == (1e-4, 40.0, 1e-6)


def test_weight_group_reduction_keeps_every_eigenvalue(paper_build_fmus):
    """reduced_eigenvalues (the network weights split off exactly) against numpy's eigvals of the whole composed
    Jacobi map of the paper's proposed loop."""
    from robofmu.cosim.analysis import GraphAnalysis, _scalar_groups, reduced_eigenvalues

    sc, paths = S.loop_graph({}, "proposed", paper_build_fmus)
    ga = GraphAnalysis(sc, paths)
    try:
        p = ga.take_points()[0]
        M = ga.composed(ga.loops[0], p, 2e-4, "jacobi").M
    finally:
        ga.close()
    groups = _scalar_groups(M)
    assert sum(g.size for g in groups) == 512  # the 256 x 2 weights
    full = np.linalg.eigvals(M)
    red = reduced_eigenvalues(M, groups, vectors=False)[0]
    assert full.size == red.size
    assert abs(np.max(np.abs(full)) - np.max(np.abs(red))) < 1e-12
    assert max(np.min(np.abs(red - z)) for z in full) < 1e-7


def test_run_check_warns_naming_scenario_loops_and_numbers(fmu_cache):
    """The paper graph at h = 0.5 ms under jacobi (its limits: 0.18 ms for the comparison loop, 0.33 ms for the
    proposed one) is unstable in both loops, each named with its limit; at 0.1 ms it is not."""
    from robofmu.cosim.analysis import check_warnings, quick_check
    from robofmu.cosim.run import prepare

    sc, fmus, _ = prepare(os.path.join(ROOT, "scenarios", "paper.toml"), overrides={"ordering": "jacobi", "step": 5e-4})
    chk = quick_check(sc, fmus)
    w = check_warnings(sc, chk)
    assert not chk["stable"] and len(w) == 2, w
    assert all(str(sc.path) in s and "jacobi stability limit" in s and "0.0005 s" in s for s in w)
    lim = {tuple(u["loop"]): u["limit_s"] for u in chk["unstable"]}
    assert lim[("plant_proposed", "proposed")] == pytest.approx(3.28e-4, rel=0.01)
    assert lim[("plant_comparison", "comparison")] == pytest.approx(1.81e-4, rel=0.01)
    sc.step = 1e-4
    chk = quick_check(sc, fmus)
    assert chk["stable"] and check_warnings(sc, chk) == [] and chk["limit_s"] is None


def test_paper_default_experiment_tracks_like_the_reference_under_jacobi(paper_runs, paper_build_fmus):
    """The paper build's suggested step (0.6 x its Jacobi limit of 0.18 ms, rounded down: 100 us) with
    robofmu's Jacobi master (held inputs, one step of delay, as libcosim): max |z1| over [30, 40] s within
    2x of the monolithic CVODES reference for both controllers (measured: equal to 4 digits)."""
    from robofmu.cosim.run import parse_scenario, run
    from robofmu.robots.reference import summary_metrics

    rep = S.cached_report({})
    de = rep["default_experiment"]
    assert de == {"start_time": 0.0, "stop_time": 40.0, "tolerance": 1e-6, "step_size": 1e-4}
    sc = parse_scenario(os.path.join(ROOT, "scenarios", "paper.toml"))
    r = run(sc, None, progress=False, quiet=True, plots=False,
            overrides={"ordering": "jacobi", "step": de["step_size"], "output_interval": 1e-3})
    assert r.complete and r.summary["stability"]["stable"]
    t = r.result.time
    for kind in ("proposed", "comparison"):
        z1 = r.result.get(kind, "z1")
        got = np.max(np.abs(z1[t >= 30 - 1e-9]), axis=0)
        ref = np.array(summary_metrics(paper_runs[kind][2])["max_abs_z1_ss"])
        assert np.all(got < 2 * ref) and np.all(got > 0.5 * ref), (kind, got, ref)
    from fmpy import read_model_description

    md = read_model_description(r.fmus["plant_proposed"])
    assert float(md.defaultExperiment.stopTime) == 40.0 and float(md.defaultExperiment.startTime) == 0.0


# --------------------------------------------------------------------------------------------
# the 6-joint scenario: default gains, suggested step, both controllers


def test_ur5_scenario_tracks_with_default_gains_at_the_suggested_step(tmp_path):
    """scenarios/ur5.toml (10 s, jacobi at the build's suggested 1 ms, gains derived from the arm's inertia).

    Bounds from the measured run (docs/robot.md): the proposed controller's max |z1| over [7.5, 10] s is
    at most 4.1e-4 rad (the wrist joint 4, whose derived K2 is the smallest); bound 1e-3.  The comparison
    controller, without integral surface and observer, leaves 6.8e-4 .. 0.15 rad; it must stay bounded
    (< 0.3 rad) and be at least 10x worse on every joint (measured 32x .. 1210x)."""
    from robofmu.cosim.run import parse_scenario, run
    path = os.path.join(ROOT, "scenarios", "ur5.toml")
    sc = parse_scenario(path)
    r = run(sc, str(tmp_path / "ur5"), progress=False, quiet=True, plots=False)
    assert r.complete, r.result.message
    rep = S.cached_report(sc.instances["plant_proposed"].build)
    assert sc.step == rep["suggested_step_s"] == 1e-3
    assert r.summary["stability"]["stable"] and not any("stability limit" in w for w in r.summary["warnings"])
    # the URDF's velocity limits (declared max of qd) are watched: the start transient exceeds some, each reported
    # with the first time it does, as the recorded table shows
    t = r.result.time
    cols = {c: j for j, c in enumerate(r.result.columns)}
    for v in r.summary.get("limits", []):
        x = r.result.data[:, cols[v["via"] or v["signal"]]]  # an input's values are its source's
        over = x > v["limit"] if v["bound"] == "max" else x < v["limit"]
        assert t[int(np.argmax(over))] == v["first_time"]
        assert v["signal"].split(".", 1)[1].startswith(("qd[", "tau[")), v
    m = {c: np.array(r.summary["controllers"][c]["metrics"]["max_abs_z1_ss"]) for c in ("proposed", "comparison")}
    print("max |z1| [7.5, 10] s:", {k: v.tolist() for k, v in m.items()})
    assert np.all(m["proposed"] < 1e-3), m
    assert np.all(m["comparison"] < 0.3), m
    assert np.all(m["comparison"] > 10 * m["proposed"]), m


def test_build_all_of_a_urdf_arm_records_the_step_and_warns(tmp_path):
    """build_all(robot=...) builds the five FMUs of a URDF arm with the DefaultExperiment in each, records the
    analysis in build.json, warns (callback) about a step above the Jacobi limit, and rejects a bad robot
    table before anything is written."""
    import json

    from fmpy import read_model_description

    from robofmu.robots.project import build_all

    warned = []
    out = tmp_path / "planar3"
    res = build_all(str(out), robot={"urdf": "planar_3link"}, step_size=5e-3, warn=warned.append)
    data = json.loads((out / "build.json").read_text())
    limit = data["stability"]["jacobi_limit_s"]
    assert 3.0e-3 < limit < 3.5e-3 and data["stability"]["suggested_step_s"] == 1e-3  # measured 3.26 ms
    assert len(warned) == 1 and "0.005 s exceeds the Jacobi stability limit" in warned[0] and data["warnings"] == warned
    assert data["arm"]["joints"] == ["joint1", "joint2", "joint3"] and data["config"]["robot"]["urdf"].endswith(".urdf")
    for stem, r in res.items():
        de = read_model_description(r.path).defaultExperiment
        assert (float(de.stepSize), float(de.startTime), float(de.stopTime), float(de.tolerance)) == (5e-3, 0.0, 40.0, 1e-6)
    with pytest.raises(ModelError, match="elbow.joint = 'elbow'"):
        build_all(str(tmp_path / "never"), robot={"urdf": "planar_3link", "joints": ["elbow"]})
    assert not (tmp_path / "never").exists()


def test_a_scenario_reuses_an_equal_robofmu_build(tmp_path, monkeypatch):
    """robofmu build puts its FMUs into the FMU cache under their keys: a scenario with the same build table
    takes them (the same bytes, nothing built) and says so."""
    import hashlib

    from robofmu.cosim.run import resolve_fmus
    from robofmu.cosim.scenario import parse_toml
    from robofmu.robots.project import build_all

    monkeypatch.setenv("ROBOFMU_CACHE", str(tmp_path / "cache"))
    cfg = tmp_path / "cfg.toml"
    cfg.write_text('[arm]\npreset = "paper_2link"\nmass_scale = 1.1\n[experiment]\nstep = 1e-4\n')
    res = build_all(str(tmp_path / "b"), str(cfg), warn=lambda s: None)
    scen = tmp_path / "s.toml"
    scen.write_text('[scenario]\nstop_time = 1.0\nstep = 1e-4\n[build]\narm = { preset = "paper_2link", mass_scale = 1.1 }\n'
                    'experiment = { step = 1e-4 }\n[instances.plant]\nmodel = "plant"\n[instances.proposed]\nmodel = "proposed"\n')
    logged = []
    fmus = resolve_fmus(parse_toml(str(scen)), log=logged.append)

    def sha(p):
        return hashlib.sha256(open(p, "rb").read()).hexdigest()

    assert sha(fmus["plant"]) == sha(res["plant"].path) and sha(fmus["proposed"]) == sha(res["controller_proposed"].path)
    assert logged == ["using 2 cached FMUs (built earlier from the same sources and settings): controller_proposed, plant"]


def test_the_plants_default_experiment_tolerance_is_its_rtol(tmp_path):
    """[plant] rtol = 1e-8 with [experiment] tolerance 1e-6: the plant FMU declares 1e-8 (an importer passing the
    DefaultExperiment's tolerance sets rtol to it, docs/fmu.md), the other FMUs of the build 1e-6; without
    [plant] rtol the plant's rtol and tolerance are the experiment's."""
    from fmpy import read_model_description

    from robofmu.robots.project import build_set

    def tolerances(raw, sub):
        paths = {k: str(tmp_path / sub / f"{k}.fmu") for k in ("plant", "trajectory")}
        build_set(raw, paths)
        out = {}
        for k, p in paths.items():
            md = read_model_description(p)
            rtol = [v.start for v in md.modelVariables if v.name == "rtol"]
            out[k] = (float(md.defaultExperiment.tolerance), float(rtol[0]) if rtol else None)
        return out

    assert tolerances({"plant": {"rtol": 1e-8}, "experiment": {"step": 1e-3}}, "a") == \
        {"plant": (1e-8, 1e-8), "trajectory": (1e-6, None)}
    assert tolerances({"experiment": {"step": 1e-3, "tolerance": 1e-7}}, "b") == \
        {"plant": (1e-7, 1e-7), "trajectory": (1e-7, None)}
