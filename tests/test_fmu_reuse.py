"""The step computed with the outputs (fmu/c/rf_core.h): a Co-Simulation FMU whose outputs are read at
(t, x, u) computes its next step with them and the doStep that follows takes it.  Whatever a master
does between the read and the step (set other inputs, restore a state, change the step size, read
nothing), the states must be bit for bit those of an instance that never reads its outputs, and the
outputs those of the model's output Function.

Models: "sampled" (update equations that depend on t, a direct-feedthrough output), "dc" (RK4, outputs
that do not depend on the input: setting it keeps the outputs), "ctrl" (a Block without output_step).
Every call into an FMU runs in a subprocess (tests/isolated.py).
"""
from __future__ import annotations

import numpy as np
import pytest

import toy_blocks as tb
from isolated import run_isolated


@pytest.fixture(scope="session")
def root(tmp_path_factory):
    d = tmp_path_factory.getbasetemp() / "toys"
    d.mkdir(exist_ok=True)
    return str(d)


# ------------------------------------------------------------------------------------------
# scenario (executed in the subprocess)
# ------------------------------------------------------------------------------------------

class _Slave:
    """The few calls the scenario needs, for FMI 2.0 (scalar names) and FMI 3.0 (array names)."""

    def __init__(self, d, name):
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        md = read_model_description(d)
        self.v3 = md.fmiVersion.startswith("3")
        cls = FMU3Slave if self.v3 else FMU2Slave
        self.s = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                     instanceName=name)
        self.vr, self.n = {}, {}
        for v in md.modelVariables:
            self.vr.setdefault(v.name, v.valueReference)
            self.n[v.name] = int(np.prod([int(dm.start) for dm in v.dimensions])) if v.dimensions else 1
        self.md = md
        if self.v3:
            self.s.instantiate()
            self.s.enterInitializationMode(startTime=0.0)
        else:
            self.s.instantiate()
            self.s.setupExperiment(startTime=0.0)
            self.s.enterInitializationMode()
        self.s.exitInitializationMode()

    def names(self, what):
        """Variable names in value-reference order: "x" the states, else a causality."""
        vs = sorted(self.md.modelVariables, key=lambda v: v.valueReference)
        if what == "x":
            return [v.name for v in vs if v.name.startswith("x.")]
        return [v.name for v in vs if v.causality == what]

    def size(self, names):
        return sum(self.n[n] for n in names)

    def get(self, names):
        vrs = [self.vr[n] for n in names]
        if self.v3:
            return list(self.s.getFloat64(vrs, nValues=sum(self.n[n] for n in names)))
        return list(self.s.getReal(vrs))

    def set(self, names, values):
        vrs = [self.vr[n] for n in names]
        if self.v3:
            self.s.setFloat64(vrs, list(values))
        else:
            self.s.setReal(vrs, list(values))

    def step(self, t, h):
        self.s.doStep(t, h)

    def state(self):
        return self.s.getFMUState() if self.v3 else self.s.getFMUstate()

    def restore(self, st):
        if self.v3:
            self.s.setFMUState(st)
        else:
            self.s.setFMUstate(st)


def sc_reuse(d, n, h, seed):
    """Instances in lockstep over n steps of h (t_k = k h, the master's time), inputs u_k random:

      plain    set u_k; doStep                                   (never reads its outputs)
      gs       set u_k; read y; doStep                           (Gauss-Seidel: the step is reused)
      jacobi   read y; set u_k; doStep                           (the precomputed step is stale)
      late     set u_k; read y; set u_k + 0.1; doStep            (an input changes after the read)
      late_ref set u_k + 0.1; doStep
      restore  set u_k; read y; save; doStep; read y; restore; doStep   (predictor-corrector pattern)
      halfh    set u_k; read y; doStep(t_k, h/2); read y; doStep(t_k + h/2, h/2)   (a new step size)
      half_ref set u_k; doStep(t_k, h/2); doStep(t_k + h/2, h/2)
      varh     set u_k; read y; doStep(tv_k, hv_k), hv_k = h, h/2, h, ... (the step size of the last step
               is never this one's), tv_k their sum
      varh_ref set u_k; doStep(tv_k, hv_k)
      jitter   set u_k; read y; doStep(t_k + j_k, h), j_k = +-4e-10 alternating: a master time that differs
               from the FMU's by less than its tolerance (the step of a model that depends on t must use it)
      jitter_ref set u_k; doStep(t_k + j_k, h)
    Returns the states after every step of each, and gs's (t, x, u, y) at every read (FMI 3.0 arrays
    serialized row-major: the tests' models have vectors only)."""
    kinds = ("plain", "gs", "jacobi", "late", "late_ref", "restore", "halfh", "half_ref", "varh", "varh_ref",
             "jitter", "jitter_ref")
    S = {k: _Slave(d, k) for k in kinds}
    X = {k: [] for k in kinds}
    sl = S["plain"]
    xn, un, yn = sl.names("x"), sl.names("input"), sl.names("output")
    nu = sl.size(un)
    rng = np.random.default_rng(seed)
    reads = []

    def plain(kind, u, t_, h_):  # set the inputs, step
        S[kind].set(un, u)
        S[kind].step(t_, h_)

    def read_first(kind, u, t_, h_):  # set the inputs, read the outputs, step
        S[kind].set(un, u)
        S[kind].get(yn)
        S[kind].step(t_, h_)

    for k in range(n):
        t = k * h
        uk = list(rng.uniform(-1.0, 1.0, nu))
        ul = [v + 0.1 for v in uk]
        plain("plain", uk, t, h)
        s = S["gs"]
        s.set(un, uk)
        reads.append([t, s.get(xn), uk, s.get(yn)])
        s.step(t, h)
        s = S["jacobi"]
        s.get(yn)
        plain("jacobi", uk, t, h)
        s = S["late"]
        s.set(un, uk)
        s.get(yn)
        plain("late", ul, t, h)
        plain("late_ref", ul, t, h)
        s = S["restore"]
        s.set(un, uk)
        s.get(yn)
        st = s.state()
        s.step(t, h)
        s.get(yn)
        s.restore(st)
        s.step(t, h)
        read_first("halfh", uk, t, h / 2)
        S["halfh"].get(yn)
        S["halfh"].step(t + h / 2, h / 2)
        plain("half_ref", uk, t, h / 2)
        S["half_ref"].step(t + h / 2, h / 2)
        hv, tv = (h if k % 2 == 0 else h / 2), (k // 2) * 1.5 * h + (h if k % 2 else 0.0)
        read_first("varh", uk, tv, hv)
        plain("varh_ref", uk, tv, hv)
        tj = t + (4e-10 if k % 2 == 0 else -4e-10)
        read_first("jitter", uk, tj, h)
        plain("jitter_ref", uk, tj, h)
        for kk in kinds:
            X[kk].append(S[kk].get(xn))
    return {"x": X, "reads": reads}


# ------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("tag,version", [("sampled", 2), ("dc", 2), ("ctrl", 2), ("sampled", 3), ("dc", 3)])
def test_reading_outputs_before_a_step_changes_nothing(root, tag, version):
    built = tb.built(root, tag, version)
    block = built["block"]
    assert (block.output_step is not None) == (tag != "ctrl")  # "ctrl" is the control: no output_step
    h = 1e-3
    r = run_isolated("test_fmu_reuse", "sc_reuse", built["dir"], 400, h, 7, timeout=120)
    X = {k: np.array(v) for k, v in r["x"].items()}
    for kind, ref in (("gs", "plain"), ("jacobi", "plain"), ("restore", "plain"), ("late", "late_ref"),
                      ("halfh", "half_ref"), ("varh", "varh_ref"), ("jitter", "jitter_ref")):
        assert np.array_equal(X[kind], X[ref]), f"{tag} FMI {version}: {kind} differs from {ref} by " \
            f"{np.max(np.abs(X[kind] - X[ref])):.3g}"
    # not vacuous: the later input and the half steps change the states
    assert not np.array_equal(X["late"], X["plain"])
    assert not np.array_equal(X["half_ref"], X["plain"])
    assert not np.array_equal(X["varh_ref"], X["plain"])
    if tag == "sampled":  # its step depends on t: the jitter shows
        assert not np.array_equal(X["jitter_ref"], X["plain"])
    # the outputs gs read are the model's output Function at that point (CasADi's VM, not the C)
    p = block.p0()
    for t, xk, uk, yk in r["reads"][::23]:
        want = np.array(block.output(t, xk, uk, p)).ravel()
        assert np.allclose(yk, want, rtol=1e-13, atol=1e-15), (t, yk, want)


def test_output_step_is_output_and_step_bit_for_bit():
    """Model.compile's output_step against its output and step in CasADi's VM, at random points, for
    update equations and for an RK4 model, and none when the update runs in substeps."""
    rng = np.random.default_rng(3)
    for block in (tb.toy_sampled(), tb.toy_sampled("toy_sampled_mx", symbolics="MX"), tb.dc_motor()):
        p = block.p0()
        for _ in range(5):
            t, h = rng.uniform(0, 10), rng.uniform(1e-4, 1e-1)
            x, u = rng.standard_normal(block.nx), rng.standard_normal(block.nu)
            y2, xn2 = block.output_step(t, h, x, u, p)
            assert np.array_equal(np.array(block.output(t, x, u, p)).ravel(), np.array(y2).ravel())
            assert np.array_equal(np.array(block.step(t, h, x, u, p)).ravel(), np.array(xn2).ravel())
    assert tb.toy_filter(substeps=3).output_step is None
    assert tb.toy_filter(substeps=1).output_step is not None
