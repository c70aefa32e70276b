"""robofmu.codegen.config: a build configuration (TOML table) -> the plant and controller Blocks.

    [arm]            plant arm: preset = "paper_2link" (mass_scale, lc, gravity) or links = [...]
    [model]          the controllers' nominal model (same keys; default: the plant arm)
    [trajectory]     x_d(t): bias, amplitude, frequency, phase, step, step_time (per joint)
    [disturbance]    f(t):   same keys, 2 channels
    [plant]          q0, qd0, substeps
    [controller]     K1, K2, Ks, gamma, sigma, eta, observer_gain, eps_bar, f_bar, boundary_layer, substeps,
                     discretization ("rk4" | "exponential-euler")
    [controller.proposed] / [controller.comparison] / [controller.model-based]  per-controller overrides
    [network]        layout = "lattice" | "random" | "explicit", levels, nodes, low, high, seed, centres

Every key is checked; an unknown key or a bad value raises ModelError naming `section.key`.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

from .controllers import KINDS, ControllerConfig, controller_block, controller_config
from .errors import ModelError
from .plant import plant_block
from .robot import Arm, arm_from_dict, paper_arm
from .signals import SinusoidStep, paper_disturbance, paper_trajectory

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SECTIONS = {"arm", "model", "trajectory", "disturbance", "plant", "controller", "network"}
CONTROLLER_KEYS = {"K1", "K2", "Ks", "gamma", "sigma", "eta", "observer_gain", "eps_bar", "f_bar", "boundary_layer", "substeps",
                   "discretization"}
PLANT_KEYS = {"q0", "qd0", "substeps"}


@dataclass
class BuildConfig:
    arm: Arm = field(default_factory=paper_arm)
    model: Arm | None = None
    trajectory: SinusoidStep = field(default_factory=paper_trajectory)
    disturbance: SinusoidStep = field(default_factory=paper_disturbance)
    plant: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    per_controller: dict = field(default_factory=dict)
    network: dict | None = None

    def controller_cfg(self, kind: str) -> ControllerConfig:
        kw = dict(self.controller)
        kw.update(self.per_controller.get(kind, {}))
        kw["arm"] = self.model or self.arm
        kw["trajectory"] = self.trajectory
        kw["disturbance"] = self.disturbance
        if self.network is not None:
            kw["network"] = self.network
        return controller_config(kind, **kw)

    def plant_block(self, name: str = "plant"):
        return plant_block(self.arm, self.disturbance, q0=self.plant.get("q0"), qd0=self.plant.get("qd0"),
                           substeps=int(self.plant.get("substeps", 1)), name=name)

    def controller_block(self, kind: str, name: str | None = None):
        return controller_block(self.controller_cfg(kind), name=name)


def config_from_dict(d: dict, where: str = "config") -> BuildConfig:
    for key in d:
        if key not in SECTIONS:
            raise ModelError(f"{where}: {key}", d[key], f"unknown section; known: {sorted(SECTIONS)}")
    cfg = BuildConfig()
    if "arm" in d:
        cfg.arm = arm_from_dict(d["arm"])
    if "model" in d:
        cfg.model = arm_from_dict(d["model"])
    n = cfg.arm.n
    if cfg.model is not None and cfg.model.n != n:
        raise ModelError(f"{where}: model", cfg.model.n, f"the nominal model must have the plant's {n} links")
    if "trajectory" in d:
        cfg.trajectory = SinusoidStep.from_dict(d["trajectory"], n, f"{where}: trajectory")
    elif n != 2:
        cfg.trajectory = SinusoidStep.zero(n)
    if "disturbance" in d:
        cfg.disturbance = SinusoidStep.from_dict(d["disturbance"], 2, f"{where}: disturbance")
    elif n != 2:
        cfg.disturbance = SinusoidStep.zero(2)
    for key, val in d.get("plant", {}).items():
        if key not in PLANT_KEYS:
            raise ModelError(f"{where}: plant.{key}", val, f"unknown key; known: {sorted(PLANT_KEYS)}")
        cfg.plant[key] = val
    for key, val in d.get("controller", {}).items():
        if key in KINDS:
            if not isinstance(val, dict):
                raise ModelError(f"{where}: controller.{key}", val, "must be a table of overrides")
            for k2 in val:
                if k2 not in CONTROLLER_KEYS:
                    raise ModelError(f"{where}: controller.{key}.{k2}", val[k2], f"unknown key; known: {sorted(CONTROLLER_KEYS)}")
            cfg.per_controller[key] = dict(val)
        elif key in CONTROLLER_KEYS:
            cfg.controller[key] = val
        else:
            raise ModelError(f"{where}: controller.{key}", val, f"unknown key; known: {sorted(CONTROLLER_KEYS | set(KINDS))}")
    if "network" in d:
        cfg.network = dict(d["network"])
    # build-time checks of everything, so errors surface before any code is generated
    try:
        cfg.plant_block()
    except ModelError as e:
        raise ModelError(f"{where}: {e.field}", e.value, e.reason) from None
    for kind in KINDS:
        try:
            cfg.controller_cfg(kind)
        except ModelError as e:
            raise ModelError(f"{where}: controller.{e.field}", e.value, e.reason) from None
    return cfg


def load_config(path: str | None) -> BuildConfig:
    """A BuildConfig from a TOML file (None: the paper preset)."""
    if path is None:
        return BuildConfig()
    try:
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError:
        raise ModelError("config", path, "file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ModelError("config", path, f"not valid TOML: {e}") from None
    return config_from_dict(d, where=str(path))
