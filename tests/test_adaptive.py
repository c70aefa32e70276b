"""Error-controlled CS steps (codegen/adaptive.py): the pairs against closed forms, the generated C loop against
the Block's CasADi step bit for bit (also through rejections and the first-order hold), failure as Discard."""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from robofmu.codegen import adaptive
from robofmu.codegen.errors import ModelError
from robofmu.codegen.model import Model

W, ZETA = 2 * math.pi, 0.05  # 1 Hz, lightly damped


def oscillator(method="dopri5", rtol=1e-8, substeps=1, tunable=True) -> Model:
    """x'' + 2 zeta w x' + w^2 x = u: closed form below; rtol a tunable parameter."""
    m = Model("osc", "damped oscillator", integrator="rk4")
    tol = m.parameter("rtol", rtol, min=1e-14, max=0.1, tunable=tunable)
    u = m.input("u", 0.0)
    x = m.state("x", 1.0, nominal=1.0)
    v = m.state("v", 0.0, nominal=W)
    m.der(x, v)
    m.der(v, u - 2 * ZETA * W * v - W * W * x)
    m.output("x", x)
    m.output("energy", 0.5 * v * v + 0.5 * W * W * x * x)
    m.set_integrator(method, substeps, rtol=tol)
    return m


def exact(t, x0, v0, u):
    """The oscillator's solution with u held, from (x0, v0) at 0."""
    wd = W * math.sqrt(1 - ZETA ** 2)
    xs = u / W ** 2
    a, s = x0 - xs, ZETA * W
    b = (v0 + s * a) / wd
    e = math.exp(-s * t)
    x = xs + e * (a * math.cos(wd * t) + b * math.sin(wd * t))
    v = e * (-s * (a * math.cos(wd * t) + b * math.sin(wd * t)) + (-a * wd * math.sin(wd * t) + b * wd * math.cos(wd * t)))
    return np.array([x, v])


TOLS = {"dopri5": (1e-8, 1e-5), "rk43": (1e-8, 1e-5), "bs32": (1e-6, 1e-3)}  # bs32 is third order: looser


@pytest.mark.parametrize("method", adaptive.METHODS)
def test_one_long_step_meets_its_tolerance_against_the_closed_form(method):
    """One communication step over a full period (w h = 2 pi: far beyond one attempt): the error stays within
    100 rtol (the tolerance bounds each substep's local error, not their sum); the Python loop and the Block's
    CasADi step agree bit for bit; a looser rtol takes fewer attempts and is less accurate (the tolerance is
    what sets the accuracy)."""
    results = {}
    tight, loose = TOLS[method]
    for rtol in (tight, loose):
        blk = oscillator(method, rtol).compile()
        ad = blk.adaptive
        p, x0, h = blk.p0(), np.array([1.0, 0.3]), 1.0
        got = np.array(blk.step(0.0, h, x0, [0.7], p)).ravel()
        loop, attempts, rejected = ad.trace(0.0, h, x0, [0.7], p)
        assert np.array_equal(got, loop)  # the same attempts in the same order
        err = float(np.max(np.abs(got - exact(h, 1.0, 0.3, 0.7)) / np.array([1.0, W])))
        results[rtol] = (err, attempts, rejected)
    print(method, results)
    (err8, n8, r8), (err5, n5, _) = results[tight], results[loose]
    assert n8 > 5 and r8 >= 1  # it did subdivide, and it rejected its first (full-length) try
    assert err8 < 100 * tight
    assert n5 < n8 and err5 > 10 * err8


def test_rk43_is_classic_rk4_when_one_attempt_covers_the_step():
    """An accepted full-length rk43 attempt is exactly the classic RK4 step (the estimate only decides)."""
    from robofmu.codegen.integrators import rk4_step

    blk = oscillator("rk43", 1e-6).compile()
    rk4 = rk4_step(blk.deriv, 1)
    p, x0 = blk.p0(), np.array([0.2, -0.1])
    for h in (1e-4, 1e-3):
        a = np.array(blk.step(0.0, h, x0, [0.3], p)).ravel()
        _, attempts, _ = blk.adaptive.trace(0.0, h, x0, [0.3], p)
        assert attempts == 1 and np.array_equal(a, np.array(rk4(0.0, h, x0, [0.3], p)).ravel())


def test_a_nan_attempt_is_rejected_and_retried_shorter():
    """x' = -sqrt(x), x(0) = 1: x(t) = (1 - t/2)^2.  Over h = 1.8 a full-length attempt takes sqrt of a
    negative stage value (NaN): it is rejected, and the shorter ones land on the closed form."""
    m = Model("drain", integrator="rk4")
    x = m.state("x", 1.0)
    m.der(x, -ca.sqrt(x))
    m.output("x", x)
    m.set_integrator("dopri5", rtol=1e-10)
    blk = m.compile()
    x1, attempts, rejected = blk.adaptive.trace(0.0, 1.8, [1.0], np.zeros(0), np.zeros(0))
    z = np.array(blk.adaptive.body(0.0, 1.8, np.array(blk.adaptive.init(0.0, 1.8, [1.0], np.zeros(0), np.zeros(0))).ravel(),
                                   np.zeros(0), np.zeros(0))).ravel()
    assert z[0] == 0.0 and z[1] == pytest.approx(0.2 * 1.8)  # the first attempt: NaN, rejected, 5x shorter
    assert rejected >= 1 and abs(float(x1[0]) - (1 - 0.9) ** 2) < 1e-8, (x1, attempts)


def test_declaration_checks_of_the_tolerance():
    m = Model("m")
    x = m.state("x", 1.0)
    m.der(x, -x)
    with pytest.raises(ModelError, match="m.rtol.*in \\(0, 1\\)"):
        m.set_integrator("dopri5", rtol=2.0)
    with pytest.raises(ModelError, match="fixed steps"):
        m.set_integrator("rk4", rtol=1e-6)
    u = m.input("u", 0.0)
    m.set_integrator("dopri5", rtol=1e-6 + 1e-9 * u)
    with pytest.raises(ModelError, match="rtol"):
        m.compile()  # the tolerance may depend on parameters only


@pytest.fixture(scope="module")
def osc_fmu(tmp_path_factory):
    """The oscillator (dopri5, rtol tunable) as an FMU, built once."""
    from robofmu.fmu.build import build_fmu

    blk = oscillator("dopri5", 1e-8).compile()
    path = str(tmp_path_factory.mktemp("adaptive") / "osc.fmu")
    build_fmu(blk, path, model_identifier="osc", extra_cflags=["-Werror"])
    return blk, path


def test_generated_loop_equals_the_block_step_bit_for_bit(osc_fmu):
    """robofmu's verifier at a communication step of 0.3 s (several attempts and rejections per step): the
    FMU's C loop around the attempt Function gives the Block's CasADi step bit for bit, also for the
    first-order-hold step (step_du), the output step, Model Exchange and directional derivatives."""
    from robofmu.fmu.verify import verify_fmu

    blk, path = osc_fmu
    _, attempts, rejected = blk.adaptive.trace(0.0, 0.3, np.array([1.0, 0.0]), [0.0], blk.p0())
    assert attempts >= 4 and rejected >= 1
    rep = verify_fmu(blk, path, h=0.3, duration=3.0)
    assert rep.ok, rep.failures[:3]
    assert rep.bit_identical and {"state", "step_du", "output"} <= set(rep.quantities)


def test_tunable_rtol_and_a_step_that_cannot_be_met_is_discarded(osc_fmu):
    """rtol set through FMI changes the step (to what the Block gives with that rtol); a step that cannot be
    covered in MAX_ATTEMPTS attempts (rtol 1e-300, below what doubles resolve: every attempt is rejected until
    the substeps vanish) makes doStep return Discard and keeps the state."""
    from fmpy import extract, read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave

    blk, path = osc_fmu
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier="osc", instanceName="osc")
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    f.setReal([vr["rtol"]], [1e-4])
    f.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.5)
    got = f.getReal([vr["x"]])[0]
    p = blk.params_with(rtol=1e-4)
    want = float(np.array(blk.step(0.0, 0.5, blk.init(p, blk.u0()), blk.u0(), p))[0, 0])
    assert got == want and abs(got - exact(0.5, 1.0, 0.0, 0.0)[0]) > 1e-9  # looser than the 1e-8 default
    f.setReal([vr["rtol"]], [1e-300])
    with pytest.raises(FMICallException) as e:
        f.doStep(currentCommunicationPoint=0.5, communicationStepSize=0.5)
    assert e.value.status == 2  # fmi2Discard
    assert f.getReal([vr["x"]])[0] == got
    f.terminate()
    f.freeInstance()


def _block_x(blk, rtol, h):
    p = blk.params_with(rtol=rtol)
    return float(np.array(blk.step(0.0, h, blk.init(p, blk.u0()), blk.u0(), p))[0, 0])


@pytest.mark.parametrize("fmi", [2, 3])
def test_an_importers_tolerance_is_the_integrators(osc_fmu, tmp_path, fmi):
    """The tolerance an importer gives (fmi2SetupExperiment, fmi3EnterInitializationMode) sets the tunable rtol
    parameter, so the step is the Block's with that rtol, bit for bit; without one the declared rtol (1e-8,
    also the DefaultExperiment's tolerance) stays; an rtol the importer set itself wins; a tolerance below the
    parameter's declared min is raised to it with a warning status, one not in (0, 1) leaves rtol alone with a
    warning.  fmpy's simulate_fmu passes its relative_tolerance the same way."""
    from fmpy import extract, read_model_description, simulate_fmu
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    from robofmu.fmu.build import build_fmu

    blk, path = osc_fmu
    if fmi == 3:
        path = str(tmp_path / "osc3.fmu")
        build_fmu(blk, path, model_identifier="osc", extra_cflags=["-Werror"], fmi_version=3)
    md = read_model_description(path)
    assert float(md.defaultExperiment.tolerance) == 1e-8
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = extract(path)
    h = 0.5

    def run(tol=None, own=None):
        f = (FMU2Slave if fmi == 2 else FMU3Slave)(guid=md.guid, unzipDirectory=unzip, modelIdentifier="osc",
                                                  instanceName="osc")
        f.instantiate()
        if own is not None:
            (f.setReal if fmi == 2 else f.setFloat64)([vr["rtol"]], [own])
        if fmi == 2:
            status = f.fmi2SetupExperiment(f.component, tol is not None, tol or 0.0, 0.0, False, 0.0)
            f.enterInitializationMode()
        else:
            status = f.fmi3EnterInitializationMode(f.component, tol is not None, tol or 0.0, 0.0, False, 0.0)
        f.exitInitializationMode()
        get = f.getReal if fmi == 2 else f.getFloat64
        rtol = get([vr["rtol"]])[0]
        f.doStep(0.0, h)
        x = get([vr["x"]])[0]
        f.terminate()
        f.freeInstance()
        return status, rtol, x

    assert run() == (0, 1e-8, _block_x(blk, 1e-8, h))
    assert run(1e-4) == (0, 1e-4, _block_x(blk, 1e-4, h))
    assert _block_x(blk, 1e-4, h) != _block_x(blk, 1e-8, h)
    assert run(1e-4, own=1e-3) == (0, 1e-3, _block_x(blk, 1e-3, h))
    assert run(1e-20) == (1, 1e-14, _block_x(blk, 1e-14, h))  # status 1: fmiXWarning
    assert run(2.0) == (1, 1e-8, _block_x(blk, 1e-8, h))
    # fmpy: its relative_tolerance reaches the integrator; the exact solution tells the runs apart
    res = {tol: simulate_fmu(path, stop_time=2.0, output_interval=0.5, relative_tolerance=tol, output=["x"])
           for tol in (1e-3, 1e-9)}
    err = {tol: abs(float(r["x"][-1]) - exact(2.0, 1.0, 0.0, 0.0)[0]) for tol, r in res.items()}
    assert err[1e-9] < 1e-7 < err[1e-3]
