"""robofmu.robots.arm: a planar serial manipulator as data (links, gravity), its presets and checks.

A robot is a table: one `Link` per revolute joint, from the base outwards.  Joint i rotates link i
about the end of link i-1; q_i is measured relative to link i-1 (q_1 from the horizontal x axis).
The chain moves in the vertical plane with gravity along -y (set `gravity = 0` for a horizontal arm).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..codegen.errors import ModelError


@dataclass(frozen=True)
class Link:
    """One rigid link.  SI units throughout."""

    length: float  # l_i [m], joint i to joint i+1 (the last one: to the end effector)
    mass: float  # m_i [kg]
    com: float  # l_ci [m], distance from joint i to the link's centre of mass, along the link
    inertia: float  # I_i [kg m^2], about the centre of mass, axis normal to the plane


@dataclass(frozen=True)
class Arm:
    """A planar serial chain of revolute links."""

    links: tuple[Link, ...]
    gravity: float = 9.81  # g [m/s^2], along -y
    name: str = "arm"

    def __post_init__(self):
        validate_arm(self)

    @property
    def n(self) -> int:
        return len(self.links)

    def scaled_masses(self, factor: float) -> "Arm":
        """The same arm with every mass and inertia scaled (a model-mismatch case)."""
        return replace(self, links=tuple(replace(k, mass=k.mass * factor, inertia=k.inertia * factor) for k in self.links))

    def parameter_vector(self) -> np.ndarray:
        """Numeric values in the order of `arm_parameters(n)`: m, l, lc, I (n each), then g."""
        ls = self.links
        return np.array(
            [k.mass for k in ls] + [k.length for k in ls] + [k.com for k in ls] + [k.inertia for k in ls] + [self.gravity]
        )


def _finite(field_name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ModelError(field_name, value, "not a number") from None
    if not math.isfinite(v):
        raise ModelError(field_name, value, "must be finite")
    return v


def validate_arm(arm: Arm) -> None:
    if not isinstance(arm.links, tuple) or len(arm.links) < 1:
        raise ModelError("arm.links", arm.links, "an arm needs a non-empty tuple of links")
    for i, k in enumerate(arm.links, start=1):
        if not isinstance(k, Link):
            raise ModelError(f"arm.links[{i}]", k, "not a Link")
        if _finite(f"link[{i}].mass", k.mass) <= 0:
            raise ModelError(f"link[{i}].mass", k.mass, "must be > 0 kg")
        if _finite(f"link[{i}].length", k.length) <= 0:
            raise ModelError(f"link[{i}].length", k.length, "must be > 0 m")
        if _finite(f"link[{i}].com", k.com) < 0:
            raise ModelError(f"link[{i}].com", k.com, "must be >= 0 m (distance from joint to centre of mass)")
        if _finite(f"link[{i}].inertia", k.inertia) < 0:
            raise ModelError(f"link[{i}].inertia", k.inertia, "must be >= 0 kg m^2")
    if _finite("arm.gravity", arm.gravity) < 0:
        raise ModelError("arm.gravity", arm.gravity, "must be >= 0 m/s^2 (it acts along -y)")


def paper_arm(lc: tuple[float, float] | None = None, inertia_factor: float = 0.25) -> Arm:
    """The 2-link arm of the paper's Section 4 (eqs. 35-39).

    m1 = 2.00 kg, m2 = 0.85 kg, l1 = 0.35 m, l2 = 0.31 m, I_i = 0.25 m_i l_i^2, g = 9.81 m/s^2.
    The paper never gives l_c1, l_c2: the default is the mid-point l_ci = l_i / 2 (docs/model.md).
    """
    m = (2.00, 0.85)
    l = (0.35, 0.31)
    lc = lc if lc is not None else (l[0] / 2, l[1] / 2)
    links = tuple(Link(length=l[i], mass=m[i], com=lc[i], inertia=inertia_factor * m[i] * l[i] ** 2) for i in range(2))
    return Arm(links=links, gravity=9.81, name="paper_2link")


def uniform_chain(n: int, length: float = 0.3, mass: float = 1.0, gravity: float = 9.81) -> Arm:
    """n identical slender rods (centre of mass at mid-length, I = m l^2 / 12): a generic test chain."""
    if int(n) != n or n < 1:
        raise ModelError("n", n, "number of links must be a positive integer")
    links = tuple(Link(length, mass, length / 2, mass * length**2 / 12) for _ in range(int(n)))
    return Arm(links=links, gravity=gravity, name=f"chain{n}")


PRESETS = {"paper_2link": paper_arm, "chain3": lambda: uniform_chain(3)}


def preset(name: str) -> Arm:
    if name not in PRESETS:
        raise ModelError("arm.preset", name, f"unknown preset; known: {sorted(PRESETS)}")
    return PRESETS[name]()


def arm_from_dict(d: dict) -> Arm:
    """An arm from a config table: {preset = "paper_2link"} or {gravity = .., links = [{length, mass, com, inertia}, ...]}.

    With a preset, `mass_scale` scales every mass and inertia (plant/model mismatch) and `lc` overrides l_c.
    """
    known = {"preset", "gravity", "links", "mass_scale", "lc"}
    for key in d:
        if key not in known:
            raise ModelError(f"arm.{key}", d[key], f"unknown key; known: {sorted(known)}")
    if "preset" in d:
        if "lc" in d and d["preset"] != "paper_2link":
            raise ModelError("arm.lc", d["lc"], "an lc override applies to the paper_2link preset only; give links instead")
        arm = preset(d["preset"]) if "lc" not in d else paper_arm(lc=tuple(float(v) for v in d["lc"]))
    else:
        if "links" not in d:
            raise ModelError("arm", d, "needs either 'preset' or 'links'")
        links = []
        for i, ld in enumerate(d["links"], start=1):
            miss = {"length", "mass", "com", "inertia"} - set(ld)
            extra = set(ld) - {"length", "mass", "com", "inertia"}
            if miss or extra:
                raise ModelError(f"arm.links[{i}]", ld, f"needs exactly length, mass, com, inertia (missing {sorted(miss)}, unknown {sorted(extra)})")
            links.append(Link(**{k: float(v) for k, v in ld.items()}))
        arm = Arm(links=tuple(links), gravity=float(d.get("gravity", 9.81)))
    if "mass_scale" in d:
        s = _finite("arm.mass_scale", d["mass_scale"])
        if s <= 0:
            raise ModelError("arm.mass_scale", s, "must be > 0")
        arm = arm.scaled_masses(s)
    if "gravity" in d and "preset" in d:
        arm = replace(arm, gravity=float(d["gravity"]))
    return arm


def declare_arm(model, arm: Arm, what: str = "", tunable: bool = True):
    """Declare the arm's numbers as parameters of `model` (m, l, lc, I, g); returns pa = [m, l, lc, I, g]."""
    import casadi as ca

    ls = arm.links
    m = model.parameter("m", [k.mass for k in ls], unit="kg", min=0.0, tunable=tunable, description=f"{what}link masses m_i")
    l = model.parameter("l", [k.length for k in ls], unit="m", min=0.0, tunable=tunable, description=f"{what}link lengths l_i")
    lc = model.parameter("lc", [k.com for k in ls], unit="m", min=0.0, tunable=tunable,
                         description=f"{what}joint-to-centre-of-mass distances l_ci")
    inertia = model.parameter("I", [k.inertia for k in ls], unit="kg.m2", min=0.0, tunable=tunable,
                              description=f"{what}link inertias about their centres of mass I_i")
    g = model.parameter("g", arm.gravity, unit="m/s2", min=0.0, tunable=tunable, description=f"{what}gravity along -y")
    return ca.vertcat(m, l, lc, inertia, g)
