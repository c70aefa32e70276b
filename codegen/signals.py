"""robofmu.codegen.signals: the desired trajectory x_d(t) and the disturbance force f(t), symbolic in t.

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

from .errors import ModelError
from .params import ParamLayout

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


def signal_parameters(sig: SinusoidStep, prefix: str, unit: str, what: str) -> ParamLayout:
    lay = ParamLayout()
    for key, val in zip(FIELDS, sig.as_array()):
        lay.add(f"{prefix}_{key}", val, _UNITS.get(key, unit if key in ("bias", "amplitude", "step") else ""),
                f"{what}: {key.replace('_', ' ')} per channel")
    return lay


def signal_expression(t, views: dict, prefix: str):
    """s(t) for the parameters `views[prefix_bias]`, ... (MX or SX)."""
    b, a, w, ph, st, ts = (views[f"{prefix}_{k}"] for k in FIELDS)
    return b + a * ca.sin(w * t + ph) + st * ca.if_else(t >= ts, 1, 0)


def signal_with_derivatives(t, views: dict, prefix: str):
    """(s, s', s'') in closed form (the step has zero derivatives)."""
    b, a, w, ph, st, ts = (views[f"{prefix}_{k}"] for k in FIELDS)
    arg = w * t + ph
    s = b + a * ca.sin(arg) + st * ca.if_else(t >= ts, 1, 0)
    ds = a * w * ca.cos(arg)
    dds = -a * w * w * ca.sin(arg)
    return s, ds, dds
