"""robofmu.robots.config: a build configuration (TOML table) -> the robot application's Models.

    [arm]            plant arm: preset = "paper_2link" (mass_scale, lc, gravity) or links = [...]
    [model]          the controllers' nominal model (same keys; default: the plant arm)
    [trajectory]     x_d(t): bias, amplitude, frequency, phase, step, step_time (per joint)
    [disturbance]    f(t):   same keys, 2 channels
    [plant]          q0, qd0, substeps
    [controller]     K1, K2, Ks, gamma, sigma, eta, observer_gain, eps_bar, f_bar, boundary_layer, substeps,
                     discretization ("rk4" | "exponential-euler"), components ({part = false})
    [controller.proposed] / [controller.comparison] / [controller.model-based]  per-controller overrides
    [network]        layout = "lattice" | "random" | "explicit", levels, nodes, low, high, seed, centres

`BuildConfig.model(kind)` gives the Model of a built-in kind: "plant", "trajectory", "disturbance" or a
controller kind ("proposed", "comparison", "model-based").  Every key is checked; an unknown key or a
bad value raises ModelError naming `section.key`.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

from ..codegen.errors import ModelError
from .arm import Arm, arm_from_dict, paper_arm
from .controllers import KINDS, ControllerConfig, controller_block, controller_config, controller_model
from .plant import plant_block, plant_model
from .signals import SinusoidStep, disturbance_model, paper_disturbance, paper_trajectory, trajectory_model

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SECTIONS = {"arm", "model", "trajectory", "disturbance", "plant", "controller", "network"}
CONTROLLER_KEYS = {"K1", "K2", "Ks", "gamma", "sigma", "eta", "observer_gain", "eps_bar", "f_bar", "boundary_layer", "substeps",
                   "discretization", "components"}
SOURCES = ("trajectory", "disturbance")
BUILTIN_KINDS = ("plant",) + KINDS + SOURCES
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
        if self.network is not None:
            kw["network"] = self.network
        return controller_config(kind, **kw)

    def plant_model(self, name: str = "plant"):
        return plant_model(self.arm, q0=self.plant.get("q0"), qd0=self.plant.get("qd0"),
                           substeps=int(self.plant.get("substeps", 1)), name=name)

    def plant_block(self, name: str = "plant"):
        return plant_block(self.arm, q0=self.plant.get("q0"), qd0=self.plant.get("qd0"),
                           substeps=int(self.plant.get("substeps", 1)), name=name)

    def controller_block(self, kind: str, name: str | None = None):
        return controller_block(self.controller_cfg(kind), name=name)

    def make_model(self, kind: str, name: str | None = None):
        """The Model of a built-in kind (BUILTIN_KINDS), named `name` (default: the kind)."""
        if kind == "plant":
            return self.plant_model(name or "plant")
        if kind == "trajectory":
            return trajectory_model(self.trajectory, name or "trajectory")
        if kind == "disturbance":
            return disturbance_model(self.disturbance, name or "disturbance")
        if kind in KINDS:
            return controller_model(self.controller_cfg(kind), name or "controller_" + kind.replace("-", "_"))
        raise ModelError("model", kind, f"unknown built-in model; known: {list(BUILTIN_KINDS)}")

    def make_block(self, kind: str, name: str | None = None):
        """make_model(kind, name).compile() with the application data attached (arm functions, centres)."""
        if kind == "plant":
            return self.plant_block(name or "plant")
        if kind in KINDS:
            return self.controller_block(kind, name)
        return self.make_model(kind, name).compile()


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
    nf = 2 if isinstance(cfg.arm, Arm) else 3
    if "disturbance" in d:
        cfg.disturbance = SinusoidStep.from_dict(d["disturbance"], nf, f"{where}: disturbance")
    elif n != 2 or nf != 2:
        cfg.disturbance = SinusoidStep.zero(nf)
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
        cfg.plant_model()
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
