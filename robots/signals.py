"""robofmu.robots.signals: the desired trajectory x_d(t) and the disturbance force f(t) as source Models.

Each channel j is  s_j(t) = bias_j + amp_j sin(freq_j t + phase_j) + step_j H(t - step_time_j)
(H the unit step, H(0) = 1), with every coefficient a tunable parameter.  Sines, cosines
(phase = pi/2), constants, steps and zero are all special cases.  Derivatives are exact (CasADi AD
in t); the step contributes nothing to them, as for a set-point change.

Paper, Section 4: x_d = [0.14 sin(0.5 t), 0.14 cos(0.5 t)],  f = [sin t + 1, 2 cos t + 0.5].
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..codegen.errors import ModelError

FIELDS = ("bias", "amplitude", "frequency", "phase", "step", "step_time")
_UNITS = {"frequency": "rad/s", "phase": "rad", "step_time": "s"}


@dataclass(frozen=True)
class SinusoidStep:
    """Coefficients of `channels` channels of bias + sinusoid + step (see module docstring)."""

    bias: tuple[float, ...]
    amplitude: tuple[float, ...]
    frequency: tuple[float, ...]
    phase: tuple[float, ...]
    step: tuple[float, ...]
    step_time: tuple[float, ...]

    @property
    def channels(self) -> int:
        return len(self.bias)

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in FIELDS], dtype=float)  # 6 x channels

    @staticmethod
    def zero(channels: int) -> "SinusoidStep":
        z = (0.0,) * channels
        return SinusoidStep(z, z, z, z, z, z)

    @classmethod
    def from_dict(cls, d: dict, channels: int, where: str) -> "SinusoidStep":
        """From a config table; missing fields are zero; scalars broadcast to every channel."""
        for key in d:
            if key not in FIELDS:
                raise ModelError(f"{where}.{key}", d[key], f"unknown key; known: {list(FIELDS)}")
        vals = {}
        for key in FIELDS:
            v = d.get(key, 0.0)
            arr = np.atleast_1d(np.asarray(v, dtype=float))
            if arr.size == 1:
                arr = np.full(channels, float(arr[0]))
            if arr.size != channels:
                raise ModelError(f"{where}.{key}", v, f"needs {channels} values (one per channel), got {arr.size}")
            if not np.all(np.isfinite(arr)):
                raise ModelError(f"{where}.{key}", v, "must be finite")
            vals[key] = tuple(float(x) for x in arr)
        return cls(**vals)


def paper_trajectory() -> SinusoidStep:
    return SinusoidStep((0.0, 0.0), (0.14, 0.14), (0.5, 0.5), (0.0, math.pi / 2), (0.0, 0.0), (0.0, 0.0))


def paper_disturbance() -> SinusoidStep:
    return SinusoidStep((1.0, 0.5), (1.0, 2.0), (1.0, 1.0), (0.0, math.pi / 2), (0.0, 0.0), (0.0, 0.0))


def declare_coefficients(model, sig: SinusoidStep, unit: str, what: str, tunable: bool = True) -> dict:
    """Declare the coefficients of `sig` as (tunable) parameters of `model`; returns {field: symbol}."""
    units = {"bias": unit, "amplitude": unit, "step": unit, **_UNITS}
    return {key: model.parameter(key, list(val), unit=units[key], tunable=tunable,
                                 description=f"{what}: {key.replace('_', ' ')} per channel")
            for key, val in zip(FIELDS, sig.as_array())}


def evaluate(t, c: dict):
    """(s, s', s'') at time t for the coefficient symbols c (the step has zero derivatives)."""
    arg = c["frequency"] * t + c["phase"]
    s = c["bias"] + c["amplitude"] * ca.sin(arg) + c["step"] * ca.if_else(t >= c["step_time"], 1, 0)
    ds = c["amplitude"] * c["frequency"] * ca.cos(arg)
    dds = -c["amplitude"] * c["frequency"] * c["frequency"] * ca.sin(arg)
    return s, ds, dds


def trajectory_model(sig: SinusoidStep | None = None, name: str = "trajectory", channels: int = 2):
    """The desired joint trajectory x_d(t) as a source Model: outputs xd, xd_dot, xd_ddot (exact)."""
    from ..codegen.model import Model

    sig = sig or (paper_trajectory() if channels == 2 else SinusoidStep.zero(channels))
    m = Model(name, f"desired joint trajectory x_d(t) = bias + amplitude sin(frequency t + phase) + step H(t - "
                    f"step_time) per joint ({sig.channels} joints), with exact derivatives")
    c = declare_coefficients(m, sig, "rad", "desired joint angle x_d")
    s, ds, dds = evaluate(m.time, c)
    m.output("xd", s, unit="rad", description="desired joint angles x_d(t)")
    m.output("xd_dot", ds, unit="rad/s", description="desired joint velocities x_d'(t)")
    m.output("xd_ddot", dds, unit="rad/s2", description="desired joint accelerations x_d''(t)")
    m.options.update({"kind": "trajectory", "channels": sig.channels})
    return m


def disturbance_model(sig: SinusoidStep | None = None, name: str = "disturbance", channels: int = 2):
    """The end-effector disturbance force f(t) as a source Model: output f = scale * (bias + ...)."""
    from ..codegen.model import Model

    sig = sig or (paper_disturbance() if channels == 2 else SinusoidStep.zero(channels))
    m = Model(name, f"disturbance force f(t) at the end effector, {sig.channels} channels: scale * (bias + amplitude "
                    f"sin(frequency t + phase) + step H(t - step_time))")
    c = declare_coefficients(m, sig, "N", "disturbance force f")
    scale = m.parameter("scale", 1.0, tunable=True, description="factor on the whole force (0 switches it off)")
    s, _, _ = evaluate(m.time, c)
    m.output("f", scale * s, unit="N", description="disturbance force f(t) at the end effector (base frame)")
    m.options.update({"kind": "disturbance", "channels": sig.channels})
    return m
