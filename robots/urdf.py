"""robofmu.robots.urdf: a serial arm from a URDF file, checked, and its dynamics as named CasADi Functions.

    arm = load_urdf("robots/urdfs/ur5_like.urdf")                 # every movable joint, tip = tool0
    arm = load_urdf(path, joints=["j1", "j2"], tip="link2")       # a sub-chain; the rest locked at 0
    fn = arm.functions()     # the ArmFunctions of robofmu.robots.dynamics, same names and arguments

The file is parsed and checked before any code generation (`load_urdf`); every problem raises
`ModelError` with the message "<file>: <link or joint>.<field> = <value>: <reason>".

The model.  The links are the subtree of the base link (default: the URDF root), fixed to the
world.  Fixed joints are merged (their links ride on their parent).  The generalized coordinates
q are the joints listed in `joints`, in that order (default: every movable joint from the base to
the tip, in chain order); every other movable joint of the model (not listed, beyond the tip, on a
side branch, or a mimic joint) is locked at 0 and its links keep their mass.  revolute and
continuous joints give one angle [rad], prismatic joints one displacement [m]; planar and floating
joints are rejected.  Gravity is a vector in the base frame (default (0, 0, -9.81) m/s^2).

The dynamics (robofmu's convention, as for the planar chain):

    M(q) qdd + C(q, qd) qd + G(q) = tau - J(q)^T f

M is adam's composite-rigid-body mass matrix (adam is floating-base: the identity base transform
is passed and the joint block taken), G and the bias C qd + G come from adam's recursive
Newton-Euler pass, J (3 x n) and p (3) are the linear-velocity Jacobian and the position of the
tip point (the tip link's origin, or `tip_point` in the tip link frame) in the base frame, f is a
3-D force at the tip in the base frame.  C is the Christoffel form computed from M by CasADi AD,

    C_kj = sum_i c_ijk qd_i,   c_ijk = 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k),

so Mdot - 2C is skew-symmetric; C qd equals adam's Coriolis term (tests/test_urdf.py checks it).
forward_dynamics uses the cheaper recursive bias C qd + G and an LDL^T solve written out in SX
(M is symmetric positive definite, so no pivoting).  `pa` is a 0-length parameter vector: the
numbers are in the file; the argument is kept so that callers treat planar and URDF arms alike.
Every Function is SX, built with CasADi's common-subexpression elimination (option cse).

adam 0.5.0 (CasADi backend) has three defects that this module works around, each checked against
Pinocchio in tests/test_urdf.py: a prismatic joint's motion subspace comes out 12 x 1 (it is
replaced by [axis; 0]); a prismatic joint with a rotated origin slides along the axis taken in the
parent frame (the origin is moved into a fixed joint to a massless frame, so the prismatic joint
has none); with exactly two coordinates its joint Jacobian is stacked into one 12 x 1 column (J is
then the AD derivative of adam's tip position).  adam also needs an <origin> in every <inertial>
and joint: the URDF it is given (`UrdfArm.urdf_xml`) is written by this module and always has them.
"""
from __future__ import annotations

import dataclasses

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from ..codegen.errors import ModelError
from .dynamics import ArmFunctions

MOVABLE = ("revolute", "continuous", "prismatic")
SUPPORTED = MOVABLE + ("fixed",)
_UNSUPPORTED = {
    "planar": "planar joints (2 translations in a plane) are not supported; robofmu models serial arms with "
    "revolute, continuous, prismatic and fixed joints",
    "floating": "floating joints (6 DoF) are not supported; robofmu models fixed-base arms: pass base=<the arm's "
    "base link> to model the arm fixed at that link",
}
_TIP_FRAME = "robofmu_tip_point"  # added to the URDF that adam sees when a tip_point is given


@dataclass(frozen=True)
class UrdfInertial:
    """A link's <inertial>: mass [kg], centre of mass pose in the link frame, inertia about the CoM [kg m^2]."""

    mass: float
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]  # ixx, ixy, ixz, iyy, iyz, izz

    def tensor(self) -> np.ndarray:
        ixx, ixy, ixz, iyy, iyz, izz = self.inertia
        return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


@dataclass(frozen=True)
class UrdfLink:
    name: str
    inertial: UrdfInertial | None
    has_geometry: bool  # a <visual> or <collision>


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]  # unit vector (the file's axis, normalised)
    lower: float | None  # position limits [rad or m]; None where absent (always None for continuous)
    upper: float | None
    effort: float | None  # [N m or N]
    velocity: float | None  # [rad/s or m/s]
    mimic: str | None  # the joint this one mimics, if any


@dataclass(frozen=True, eq=False)
class UrdfArm:
    """A fixed-base arm read from a URDF file: the chosen coordinates, limits and the model that adam sees."""

    path: str
    name: str  # the <robot name>
    base: str
    tip: str
    tip_point: tuple[float, float, float]  # in the tip link frame [m]
    joints: tuple[str, ...]  # the generalized coordinates, in order
    joint_types: tuple[str, ...]
    lower: tuple[float | None, ...]  # per coordinate; None where the file gives none
    upper: tuple[float | None, ...]
    effort: tuple[float | None, ...]
    velocity: tuple[float | None, ...]
    locked: tuple[str, ...]  # the other movable joints of the model, held at 0
    chain: tuple[str, ...]  # link names from the base to the tip
    gravity: tuple[float, float, float]  # in the base frame [m/s^2]
    links: tuple[UrdfLink, ...]  # every link of the model (the subtree of the base)
    model_joints: tuple[UrdfJoint, ...]  # every joint of the model
    urdf_xml: str  # the checked model as a minimal URDF (what adam is given)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def total_mass(self) -> float:
        return sum(k.inertial.mass for k in self.links if k.inertial is not None)

    @property
    def tip_frame(self) -> str:
        """The frame whose origin is the tip point (the tip link itself when tip_point is zero)."""
        return self.tip if not any(self.tip_point) else _TIP_FRAME

    def functions(self) -> ArmFunctions:
        """The named SX Functions (built once, then cached)."""
        if "functions" not in self._cache:
            self._cache["functions"] = build_urdf_functions(self)
        return self._cache["functions"]

    def summary(self) -> str:
        """One line per coordinate: name, type, limits (for logs and docs)."""
        def fmt(v):
            return "-" if v is None else f"{v:g}"

        rows = [f"{self.name} ({self.path}): {self.n} joints, base {self.base}, tip {self.tip}, "
                f"total mass {self.total_mass:g} kg, gravity {self.gravity}"]
        for i, j in enumerate(self.joints):
            rows.append(f"  q{i + 1} {j} [{self.joint_types[i]}]: position {fmt(self.lower[i])} .. {fmt(self.upper[i])}, "
                        f"effort {fmt(self.effort[i])}, velocity {fmt(self.velocity[i])}")
        if self.locked:
            rows.append(f"  locked at 0: {', '.join(self.locked)}")
        return "\n".join(rows)


# ---------------------------------------------------------------------------------------------
# parsing


class _Parser:
    """Reads the URDF elements robofmu needs, raising ModelError with the file and element named."""

    def __init__(self, path: str):
        self.file = path

    def error(self, where: str, fld: str, value, reason: str) -> ModelError:
        return ModelError(f"{self.file}: {where}.{fld}" if where else f"{self.file}: {fld}", value, reason)

    def numbers(self, where: str, fld: str, text, count: int, default=None) -> tuple[float, ...]:
        if text is None:
            if default is None:
                raise self.error(where, fld, None, "missing")
            return default
        parts = text.split()
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            hint = " (an unprocessed xacro file? run xacro first)" if "$" in text else ""
            raise self.error(where, fld, text, f"needs {count} numbers{hint}") from None
        if len(vals) != count:
            raise self.error(where, fld, text, f"needs {count} numbers, has {len(vals)}")
        if not all(math.isfinite(v) for v in vals):
            raise self.error(where, fld, text, "numbers must be finite")
        return vals

    def number(self, where: str, fld: str, text, optional: bool = False) -> float | None:
        if text is None and optional:
            return None
        return self.numbers(where, fld, text, 1)[0]

    def origin(self, where: str, el) -> tuple[tuple, tuple]:
        o = el.find("origin")
        if o is None:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        xyz = self.numbers(where, "origin.xyz", o.get("xyz"), 3, (0.0, 0.0, 0.0))
        rpy = self.numbers(where, "origin.rpy", o.get("rpy"), 3, (0.0, 0.0, 0.0))
        return xyz, rpy

    def link(self, el) -> UrdfLink:
        name = el.get("name")
        inertial = None
        ie = el.find("inertial")
        if ie is not None:
            me = ie.find("mass")
            if me is None:
                raise self.error(name, "inertial.mass", None, "an <inertial> needs a <mass value=...>")
            mass = self.number(name, "mass", me.get("value"))
            xyz, rpy = self.origin(name + ".inertial", ie)
            te = ie.find("inertia")
            if te is None:
                raise self.error(name, "inertia", None, "an <inertial> needs an <inertia ixx= ... izz=>")
            comps = tuple(self.number(name, f"inertia.{k}", te.get(k, "0" if k in ("ixy", "ixz", "iyz") else None))
                          for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
            inertial = UrdfInertial(mass, xyz, rpy, comps)
        geometry = el.find("visual") is not None or el.find("collision") is not None
        return UrdfLink(name, inertial, geometry)

    def joint(self, el) -> UrdfJoint:
        name = el.get("name")
        jtype = el.get("type")
        if jtype is None:
            raise self.error(name, "type", None, "missing")
        if jtype in _UNSUPPORTED:
            raise self.error(name, "type", jtype, _UNSUPPORTED[jtype])
        if jtype not in SUPPORTED:
            raise self.error(name, "type", jtype, f"unknown joint type; URDF has {list(SUPPORTED) + list(_UNSUPPORTED)}")
        ends = {}
        for tag in ("parent", "child"):
            e = el.find(tag)
            if e is None or e.get("link") is None:
                raise self.error(name, tag, None, f"a joint needs <{tag} link=...>")
            ends[tag] = e.get("link")
        xyz, rpy = self.origin(name, el)
        axis = (1.0, 0.0, 0.0)
        if jtype in MOVABLE:
            ae = el.find("axis")
            axis = self.numbers(name, "axis.xyz", ae.get("xyz") if ae is not None else None, 3, (1.0, 0.0, 0.0))
            norm = math.sqrt(sum(a * a for a in axis))
            if norm < 1e-9:
                raise self.error(name, "axis.xyz", " ".join(f"{a:g}" for a in axis), "the joint axis must be a non-zero vector")
            axis = tuple(a / norm for a in axis)
        lower = upper = effort = velocity = None
        le = el.find("limit")
        if le is not None and jtype in MOVABLE:
            if jtype != "continuous":
                lower = self.number(name, "limit.lower", le.get("lower"), optional=True)
                upper = self.number(name, "limit.upper", le.get("upper"), optional=True)
            effort = self.number(name, "limit.effort", le.get("effort"), optional=True)
            velocity = self.number(name, "limit.velocity", le.get("velocity"), optional=True)
            if lower is not None and upper is not None and lower > upper:
                raise self.error(name, "limit.lower", lower, f"greater than limit.upper = {upper}")
            for fld, v in (("limit.effort", effort), ("limit.velocity", velocity)):
                if v is not None and v < 0:
                    raise self.error(name, fld, v, "must be >= 0")
        mimic = el.find("mimic")
        return UrdfJoint(name, jtype, ends["parent"], ends["child"], xyz, rpy, axis, lower, upper, effort, velocity,
                         None if mimic is None else mimic.get("joint", "?"))


def _read_xml(file: str):
    try:
        text = Path(file).read_bytes()
    except FileNotFoundError:
        raise ModelError(file, file, "no such file") from None
    except OSError as e:
        raise ModelError(file, file, f"cannot be read ({e.strerror})") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        line, col = e.position
        what = re.sub(r":? *line \d+, column \d+$", "", str(e))
        raise ModelError(f"{file}: xml", f"line {line}, column {col}", f"not well-formed XML ({what})") from None
    if root.tag != "robot":
        raise ModelError(f"{file}: xml", f"<{root.tag}>", "a URDF file has <robot> as its root element")
    return root


def _check_names(p: _Parser, kind: str, elements) -> None:
    seen = set()
    for i, el in enumerate(elements, start=1):
        name = el.get("name")
        if not name:
            raise p.error(f"{kind}[{i}]", "name", name, f"every <{kind}> needs a name")
        if name in seen:
            raise p.error(name, "name", name, f"two <{kind}> elements have this name")
        seen.add(name)


# ---------------------------------------------------------------------------------------------
# the tree, the chain, the checks


def _inertia_problem(t: np.ndarray) -> str | None:
    moments = np.linalg.eigvalsh(t)
    scale = max(float(np.max(np.abs(moments))), 1e-300)
    if moments[0] <= 1e-12 * scale or moments[0] <= 0:
        return f"not positive definite (principal moments {_fmt_moments(moments)}; a point mass needs a small positive inertia)"
    a, b, c = np.sort(moments)
    if a + b < c * (1 - 1e-9):
        return (f"principal moments {_fmt_moments(moments)} violate the triangle inequality "
                f"(I1 + I2 >= I3 holds for every rigid body: {a:.6g} + {b:.6g} < {c:.6g})")
    return None


def _fmt_moments(m) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in np.sort(m)) + ")"


def _fmt_inertia(i: UrdfInertial) -> str:
    return " ".join(f"{k}={v:g}" for k, v in zip(("ixx", "ixy", "ixz", "iyy", "iyz", "izz"), i.inertia))


def load_urdf(path, joints=None, tip=None, gravity=(0.0, 0.0, -9.81), base=None, tip_point=(0.0, 0.0, 0.0)) -> UrdfArm:
    """Parse and check a URDF file; return the arm from `base` (default: the root link) to `tip`.

    joints: the generalized coordinates, in this order (default: every movable joint base -> tip).
    tip: the end-effector link (default: the last link of the serial chain; where the chain forks
         into several branches, the last link they share).
    gravity: 3 numbers in the base frame [m/s^2].   tip_point: 3 numbers in the tip link frame [m].
    """
    file = str(path)
    root_el = _read_xml(file)
    p = _Parser(file)
    link_els, joint_els = root_el.findall("link"), root_el.findall("joint")
    _check_names(p, "link", link_els)
    _check_names(p, "joint", joint_els)
    links = {el.get("name"): el for el in link_els}
    if not links:
        raise ModelError(f"{file}: robot", root_el.get("name"), "has no <link>")

    # connectivity first (so that a loop is reported as a loop), then each joint in detail
    parent_of: dict[str, str] = {}  # child link -> joint name
    for el in joint_els:
        name = el.get("name")
        for tag in ("parent", "child"):
            e = el.find(tag)
            link = None if e is None else e.get("link")
            if link is None:
                raise p.error(name, tag, None, f"a joint needs <{tag} link=...>")
            if link not in links:
                raise p.error(name, tag, link, f"no <link> of that name in the file (links: {sorted(links)})")
        child, parent = el.find("child").get("link"), el.find("parent").get("link")
        if child == parent:
            raise p.error(name, "child", child, "a joint cannot join a link to itself (a loop)")
        if child in parent_of:
            raise p.error(child, "parent", [parent_of[child], name],
                          "the link is the child of two joints: the model has a closed loop, URDF describes trees only")
        parent_of[child] = name
    jel = {el.get("name"): el for el in joint_els}
    roots = [n for n in links if n not in parent_of]
    if len(roots) > 1:
        raise ModelError(f"{file}: robot.roots", roots, "several links have no parent joint; a URDF must be one tree with one root")
    if not roots:
        raise ModelError(f"{file}: robot.roots", [], "every link has a parent joint: the joints form a loop")
    children: dict[str, list[str]] = {n: [] for n in links}  # link -> joints to its children
    for el in joint_els:
        children[el.find("parent").get("link")].append(el.get("name"))
    reached, stack = set(), [roots[0]]
    while stack:
        k = stack.pop()
        reached.add(k)
        stack.extend(jel[j].find("child").get("link") for j in children[k])
    if len(reached) != len(links):
        lost = sorted(set(links) - reached)
        raise p.error(lost[0], "parent", parent_of.get(lost[0]),
                      f"links {lost} are not connected to the root '{roots[0]}': their joints form a loop")

    # the model: the subtree of the base link
    if base is None:
        base = roots[0]
    elif base not in links:
        raise ModelError(f"{file}: base", base, f"no <link> of that name in the file (links: {sorted(links)})")
    sub_links, sub_joints, stack = [], [], [base]
    while stack:
        k = stack.pop(0)
        sub_links.append(k)
        for j in children[k]:
            sub_joints.append(j)
            stack.append(jel[j].find("child").get("link"))
    ulinks = {k: p.link(links[k]) for k in sub_links}
    ujoints = {j: p.joint(jel[j]) for j in sub_joints}

    def path_to(link: str) -> list[str]:
        """Joints from the base to `link` (the link must be in the model)."""
        out = []
        while link != base:
            j = parent_of[link]
            out.append(j)
            link = ujoints[j].parent
        return out[::-1]

    movable = [j for j in sub_joints if ujoints[j].type in MOVABLE]
    if not movable:
        raise ModelError(f"{file}: {base}.joints", [], "no movable (revolute, continuous or prismatic) joint below the base link")

    # joints the user asked for
    if joints is not None:
        if isinstance(joints, str) or not all(isinstance(j, str) for j in joints):
            raise ModelError(f"{file}: joints", joints, "needs a list of joint names")
        joints = list(joints)
        if not joints:
            raise ModelError(f"{file}: joints", joints, "needs at least one joint")
        for j in joints:
            if j not in jel:
                raise ModelError(f"{file}: {j}.joint", j, f"no such joint in the file; the movable joints are {movable}")
            if j not in ujoints:
                raise ModelError(f"{file}: {j}.joint", j, f"not below the base link '{base}'; the movable joints are {movable}")
            if ujoints[j].type not in MOVABLE:
                raise ModelError(f"{file}: {j}.type", ujoints[j].type,
                                 f"a fixed joint cannot be a coordinate; the movable joints are {movable}")
            if ujoints[j].mimic is not None:
                raise ModelError(f"{file}: {j}.mimic", ujoints[j].mimic,
                                 "a mimic joint cannot be a coordinate (robofmu does not couple joints); "
                                 "leave it out to lock it at 0")
        dup = sorted({j for j in joints if joints.count(j) > 1})
        if dup:
            raise ModelError(f"{file}: joints", joints, f"lists {dup} more than once")

    # the tip
    if tip is None:
        want = set(joints) if joints is not None else set(movable)
        leaves = [k for k in sub_links if not children[k]]
        cands = [k for k in leaves if want <= set(path_to(k))]
        if not cands:
            raise ModelError(f"{file}: tip", None,
                             f"the movable joints {sorted(want)} are not on one serial chain (the tree branches); "
                             f"give tip= (the end-effector link, e.g. one of {sorted(leaves)} "
                             "or the link where the branches start)")
        paths = [[base] + [ujoints[j].child for j in path_to(k)] for k in cands]
        common = paths[0]
        for pth in paths[1:]:
            common = [a for a, b in zip(common, pth) if a == b]
        tip = common[-1]
    elif tip not in links:
        raise ModelError(f"{file}: tip", tip, f"no <link> of that name in the file (links: {sorted(links)})")
    elif tip not in ulinks:
        raise ModelError(f"{file}: tip", tip, f"not in the chain: the link is not below the base link '{base}'")
    chain_joints = path_to(tip)
    chain_movable = [j for j in chain_joints if ujoints[j].type in MOVABLE]
    if joints is None:
        if not chain_movable:
            raise ModelError(f"{file}: tip", tip, f"not in the chain: no movable joint between the base '{base}' and this link")
        mim = [j for j in chain_movable if ujoints[j].mimic is not None]
        if mim:
            raise ModelError(f"{file}: {mim[0]}.mimic", ujoints[mim[0]].mimic,
                             "a mimic joint on the chain: robofmu does not couple joints; "
                             "give joints= explicitly (it is then locked at 0)")
        joints = chain_movable
    else:
        off = [j for j in joints if j not in chain_joints]
        if off:
            raise ModelError(f"{file}: {off[0]}.joint", off[0],
                             f"not on the chain from '{base}' to the tip '{tip}' (its movable joints: {chain_movable}); "
                             "joints beyond the tip or on side branches are locked at 0")

    # physical checks on every link of the model
    moving = set()
    for j in sub_joints:  # breadth-first: parents before children
        uj = ujoints[j]
        if uj.type in MOVABLE or uj.parent in moving:
            moving.add(uj.child)
    for k in sub_links:
        lk = ulinks[k]
        if lk.inertial is not None and lk.inertial.mass == 0 and not any(lk.inertial.inertia):
            # <mass value="0"> with a zero inertia: a massless frame written out in full, as many published
            # files do (Pinocchio reads it the same way)
            ulinks[k] = dataclasses.replace(lk, inertial=None)
            continue  # declared massless on purpose: its geometry is only for display or collision
        if lk.inertial is None:
            if lk.has_geometry and k in moving:
                raise p.error(k, "inertial", None,
                              "the link has a <visual>/<collision> but no <inertial>: its mass would be taken as 0; "
                              "add an <inertial> (a massless frame has no geometry)")
            continue
        i = lk.inertial
        if i.mass <= 0:
            raise p.error(k, "mass", i.mass, "must be > 0 kg (a massless frame has no <inertial>)")
        problem = _inertia_problem(i.tensor())
        if problem:
            raise p.error(k, "inertia", _fmt_inertia(i), problem)

    def subtree_mass(link: str) -> float:
        m = ulinks[link].inertial.mass if ulinks[link].inertial is not None else 0.0
        return m + sum(subtree_mass(ujoints[j].child) for j in children[link])

    for j in joints:
        if subtree_mass(ujoints[j].child) <= 0:
            raise ModelError(f"{file}: {j}.child", ujoints[j].child,
                             "the joint moves no mass (no <inertial> beyond it): the mass matrix would be singular")

    g = _three(file, "gravity", gravity)
    tp = _three(file, "tip_point", tip_point)
    chain = tuple([base] + [ujoints[j].child for j in chain_joints])
    co = [ujoints[j] for j in joints]
    return UrdfArm(
        path=file,
        name=root_el.get("name", Path(file).stem),
        base=base,
        tip=tip,
        tip_point=tp,
        joints=tuple(joints),
        joint_types=tuple(j.type for j in co),
        lower=tuple(j.lower for j in co),
        upper=tuple(j.upper for j in co),
        effort=tuple(j.effort for j in co),
        velocity=tuple(j.velocity for j in co),
        locked=tuple(j for j in movable if j not in joints),
        chain=chain,
        gravity=g,
        links=tuple(ulinks[k] for k in sub_links),
        model_joints=tuple(ujoints[j] for j in sub_joints),
        urdf_xml=_model_xml(root_el.get("name", "robot"), [ulinks[k] for k in sub_links],
                            [ujoints[j] for j in sub_joints], tip, tp),
    )


def _three(file: str, name: str, v) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ModelError(f"{file}: {name}", v, "needs 3 numbers") from None
    if len(t) != 3 or not all(math.isfinite(x) for x in t):
        raise ModelError(f"{file}: {name}", v, "needs 3 finite numbers")
    return t


def _model_xml(name: str, links: list[UrdfLink], joints: list[UrdfJoint], tip: str, tip_point) -> str:
    """The checked model as a minimal URDF: no geometry, normalised axes, only the base's subtree."""
    def nums(v):
        return " ".join(repr(float(x)) for x in v)

    robot = ET.Element("robot", name=name)
    for lk in links:
        le = ET.SubElement(robot, "link", name=lk.name)
        if lk.inertial is not None:
            i = lk.inertial
            ie = ET.SubElement(le, "inertial")
            ET.SubElement(ie, "origin", xyz=nums(i.xyz), rpy=nums(i.rpy))
            ET.SubElement(ie, "mass", value=repr(float(i.mass)))
            names = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
            ET.SubElement(ie, "inertia", **{k: repr(float(v)) for k, v in zip(names, i.inertia)})
    for j in joints:
        parent, xyz, rpy = j.parent, j.xyz, j.rpy
        if j.type == "prismatic" and any(rpy):
            # adam 0.5.0 places a prismatic child at xyz + q axis with the axis in the parent frame
            # (URDF: in the joint frame, R(rpy) axis).  Move the joint origin into a fixed joint to
            # a massless frame, so that the prismatic joint itself has no rotation: the same model.
            frame = f"{j.name}_robofmu_origin"
            ET.SubElement(robot, "link", name=frame)
            fe = ET.SubElement(robot, "joint", name=frame + "_joint", type="fixed")
            ET.SubElement(fe, "parent", link=parent)
            ET.SubElement(fe, "child", link=frame)
            ET.SubElement(fe, "origin", xyz=nums(xyz), rpy=nums(rpy))
            parent, xyz, rpy = frame, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        je = ET.SubElement(robot, "joint", name=j.name, type=j.type)
        ET.SubElement(je, "parent", link=parent)
        ET.SubElement(je, "child", link=j.child)
        ET.SubElement(je, "origin", xyz=nums(xyz), rpy=nums(rpy))
        if j.type in MOVABLE:
            ET.SubElement(je, "axis", xyz=nums(j.axis))
            if j.type != "continuous":  # urdf_parser_py wants a <limit>; adam does not use it
                ET.SubElement(je, "limit", lower=repr(j.lower if j.lower is not None else -math.pi),
                              upper=repr(j.upper if j.upper is not None else math.pi),
                              effort=repr(j.effort if j.effort is not None else 0.0),
                              velocity=repr(j.velocity if j.velocity is not None else 0.0))
    if any(tip_point):
        ET.SubElement(robot, "link", name=_TIP_FRAME)
        je = ET.SubElement(robot, "joint", name=_TIP_FRAME + "_joint", type="fixed")
        ET.SubElement(je, "parent", link=tip)
        ET.SubElement(je, "child", link=_TIP_FRAME)
        ET.SubElement(je, "origin", xyz=nums(tip_point), rpy="0 0 0")
    return ET.tostring(robot, encoding="unicode")


# ---------------------------------------------------------------------------------------------
# the Functions


def ldl_solve(M, b):
    """x = M^-1 b for a symmetric positive definite M, by LDL^T written out element by element (SX).

    No pivoting (M is SPD); about n^3/6 multiply-adds for the factorisation, fewer nodes than
    casadi.solve's symbolic QR.
    """
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    D = [None] * n
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k] * D[k]
        D[j] = s
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k] * D[k]
            L[i][j] = s / D[j]
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i] / D[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s
    return ca.vertcat(*x)


def christoffel_coriolis(M, q, qd):
    """C(q, qd) with C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) qd_i, from M(q) by AD.

    With dM_i = dM/dq_i (symmetric):  C = 1/2 (Mdot + B - B^T),  Mdot = sum_i dM_i qd_i,
    B[:, j] = dM_j qd.
    """
    n = M.shape[0]
    D = ca.jacobian(ca.vec(M), q)  # column i = vec(dM/dq_i)
    dM = [ca.reshape(D[:, i], n, n) for i in range(n)]
    Mdot = ca.SX.zeros(n, n)
    for i in range(n):
        Mdot += dM[i] * qd[i]
    B = ca.horzcat(*[dM[j] @ qd for j in range(n)])
    return 0.5 * (Mdot + B - B.T)


def _kindyn(arm: UrdfArm):
    """adam's KinDynComputations for the arm's model, coordinates in the arm's order, gravity set."""
    from adam.casadi import KinDynComputations
    from adam.casadi.casadi_like import CasadiLike

    kd = KinDynComputations(arm.urdf_xml, list(arm.joints), gravity=np.array([*arm.gravity, 0.0, 0.0, 0.0]))
    # adam 0.5.0's CasADi backend stacks a prismatic joint's motion subspace as three scalars and
    # three 3x1 zero vectors: 12 x 1 instead of 6 x 1, and every algorithm then fails.  Give those
    # joints the 6 x 1 subspace [axis; 0] (adam orders spatial vectors linear first) and rebuild
    # adam's per-node cache.  Only done where the bug shows, so a fixed adam is left alone.
    axes = {j.name: j.axis for j in arm.model_joints}
    patched = False
    for joint in kd.rbdalgos.model.joints.values():
        if joint.type == "prismatic" and joint.motion_subspace().array.shape[0] != 6:
            S = CasadiLike(ca.SX(ca.DM([*axes[joint.name], 0.0, 0.0, 0.0])))
            joint.motion_subspace = lambda S=S: S
            patched = True
    if patched:
        kd.rbdalgos._prepare_tree_cache()
    return kd


def build_urdf_functions(arm: UrdfArm) -> ArmFunctions:
    """The ArmFunctions of a URDF arm, from adam's rigid-body algorithms (SX, common subexpressions merged)."""
    n = arm.n
    kd = _kindyn(arm)
    if kd.NDoF != n:
        raise ModelError(f"{arm.path}: joints", arm.joints, f"adam built {kd.NDoF} coordinates instead of {n}")
    q = ca.SX.sym("q", n)
    qd = ca.SX.sym("qd", n)
    tau = ca.SX.sym("tau", n)
    f = ca.SX.sym("f", 3)
    pa = ca.SX.sym("pa", 0)
    b = ca.SX.sym("b", n)
    H = np.eye(4)  # base frame = world frame
    M = kd.mass_matrix(H, q)[6:, 6:]
    G = kd.gravity_term(H, q)[6:]
    h = kd.bias_force(H, q, np.zeros(6), qd)[6:]  # C qd + G, by recursive Newton-Euler
    frame = arm.tip_frame
    p_ee = kd.forward_kinematics(frame, H, q)[:3, 3]
    if n == 2:
        # adam 0.5.0 builds the joint Jacobian by concatenating its 6x1 columns, and its concatenate
        # turns exactly two columns into one 12x1 column (then jacobian() fails): differentiate
        # adam's tip position instead (the same matrix, checked against Pinocchio in the tests).
        J = ca.jacobian(p_ee, q)
    else:
        J = kd.jacobian(frame, H, q)[:3, 6:]  # linear velocity of the tip point, base frame
    C = christoffel_coriolis(M, q, qd)
    com = kd.CoM_position(H, q)
    P = -arm.total_mass * ca.dot(ca.DM(arm.gravity), com)
    T = 0.5 * ca.dot(qd, M @ qd)
    qdd = ldl_solve(M, tau - J.T @ f - h)
    opts = {"cse": True}

    def fun(name, ins, outs, in_names, out_names):
        return ca.Function(name, ins, outs, in_names, out_names, opts)

    return ArmFunctions(
        n=n,
        mass_matrix=fun("mass_matrix", [q, pa], [M], ["q", "pa"], ["M"]),
        coriolis=fun("coriolis", [q, qd, pa], [C], ["q", "qd", "pa"], ["C"]),
        gravity=fun("gravity", [q, pa], [G], ["q", "pa"], ["G"]),
        jacobian=fun("ee_jacobian", [q, pa], [J], ["q", "pa"], ["J"]),
        ee_position=fun("ee_position", [q, pa], [p_ee], ["q", "pa"], ["p"]),
        potential=fun("potential", [q, pa], [P], ["q", "pa"], ["P"]),
        kinetic=fun("kinetic", [q, qd, pa], [T], ["q", "qd", "pa"], ["T"]),
        forward_dynamics=fun("forward_dynamics", [q, qd, tau, f, pa], [qdd], ["q", "qd", "tau", "f", "pa"], ["qdd"]),
        mass_solve=fun("mass_solve", [q, b, pa], [ldl_solve(M, b)], ["q", "b", "pa"], ["Minv_b"]),
        force_dim=3,
        kind="urdf",
    )


def rnea_coriolis_function(arm: UrdfArm) -> ca.Function:
    """(q, qd, pa) -> C(q, qd) qd by adam's recursive Newton-Euler pass with zero gravity (a cross-check of C)."""
    kd = _kindyn(arm)
    q, qd, pa = ca.SX.sym("q", arm.n), ca.SX.sym("qd", arm.n), ca.SX.sym("pa", 0)
    c = kd.coriolis_term(np.eye(4), q, np.zeros(6), qd)[6:]
    return ca.Function("rnea_coriolis", [q, qd, pa], [c], ["q", "qd", "pa"], ["C_qd"], {"cse": True})


URDF_DIR = Path(__file__).parent / "urdfs"


def example_urdf(name: str) -> Path:
    """The path of one of the example URDFs shipped with robofmu (planar_2link, planar_3link, ur5_like, panda_like)."""
    path = URDF_DIR / f"{name}.urdf"
    if not path.is_file():
        known = sorted(p.stem for p in URDF_DIR.glob("*.urdf"))
        raise ModelError("urdf", name, f"no such example; known: {known}")
    return path
