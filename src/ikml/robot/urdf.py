"""A URDF's kinematics read once, in float64, independently of pytorch-kinematics (pk).

pk parses URDFs through float32 (``rpy`` origins off by ~1e-8 m), throws on elements it models
badly (PR2's ``<transmission>``), defaults a missing ``<axis>`` to z (the URDF default is x) and
names a swapped root/end pair with a bare ``KeyError``. So `ikml.robot.build.from_urdf` reads the
file here first:

- `parse_urdf`: the joint table (`JointInfo`: type, parent and child links, origin, axis,
  limits, mimic, soft limits) and the tree (`UrdfInfo`), in file order.
- `chain_between`: the joints from a root link down to an end link, or a one-line ValueError that
  says what is wrong (unknown link and its close matches, links swapped, links on two branches).
- `gripper_joints`: the chain's joints that look like a gripper's (the usual surprise when an end
  link is a finger or a tool frame past the fingers).
- `sanitize_for_pk`: the text pk's parser accepts, with the elements the kinematics does not use
  removed; the builder then overwrites every joint's origin and axis from the float64 table.
- `default_robot_name`: a name that is one path component, distinct per (robot, root, end).
"""

from __future__ import annotations

import difflib
import hashlib
import logging
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ikml.robot.transforms import homogeneous, rot_x, rot_y, rot_z

__all__ = [
    "MOVABLE_TYPES",
    "JointInfo",
    "UrdfInfo",
    "chain_between",
    "default_robot_name",
    "gripper_joints",
    "gripper_reasons",
    "parse_urdf",
    "sanitize_for_pk",
]

log = logging.getLogger(__name__)

#: the joint types a chain may move along (``continuous`` is a revolute joint without limits)
MOVABLE_TYPES = ("revolute", "continuous", "prismatic")
#: the joint types pk's URDF reader turns into frames; any other (``floating``, ``planar``) makes
#: it throw, so `sanitize_for_pk` hands those to it as fixed
_PK_TYPES = ("fixed", *MOVABLE_TYPES)
#: top-level elements for simulators and controllers: nothing in them is kinematics, and pk's
#: reader throws on some (PR2's old-style ``<transmission>``)
_DROPPED_TAGS = ("transmission", "gazebo", "ros2_control", "texture")
#: the longest `default_robot_name` (`ikml.registry.valid_name` allows 100 characters)
_MAX_NAME_CHARS = 100
# names that mark a finger joint; "gripper" alone is not one (Alex's GripperYaw is a wrist)
_GRIPPER_WORDS = ("finger", "jaw")


@dataclass(frozen=True, eq=False)
class JointInfo:
    """One ``<joint>`` of a URDF, in float64.

    Attributes:
        name: the joint's name.
        type: ``"revolute"``, ``"continuous"``, ``"prismatic"``, ``"fixed"`` or another URDF type
            as written (``"floating"``, ``"planar"``).
        parent, child: the link names.
        origin: (4, 4) parent-link-to-joint transform [m]: ``Trans(xyz) · Rz(y) Ry(p) Rx(r)``;
            the identity when the joint has no ``<origin>`` (legal URDF). Read-only.
        axis: (3,) unit axis in the joint frame (URDF default ``1 0 0``); ``(0, 0, 0)`` for a
            fixed joint written with a zero axis (meaningless there, and harmless). Read-only.
        limits: ``(lower, upper)`` from ``<limit>`` [rad | m] (missing attributes are 0, as the
            URDF spec says), or None without ``<limit>``; a continuous joint gets None unless it
            states both bounds.
        mimic: ``(joint_name, multiplier, offset)`` from ``<mimic>`` (defaults 1 and 0 [rad | m]):
            this joint's value is ``multiplier · q[joint_name] + offset``; None when it has none.
        soft_limits: ``(soft_lower_limit, soft_upper_limit)`` from ``<safety_controller>`` [rad |
            m] (a missing one is 0, as the URDF spec says), or None when it states neither.
            Kept as information only: ikml does not apply them (a controller's margin, not the
            joint's range).
    """

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    limits: tuple[float, float] | None = None
    mimic: tuple[str, float, float] | None = None
    soft_limits: tuple[float, float] | None = None

    @property
    def movable(self) -> bool:
        """Whether the joint is one a chain moves along (`MOVABLE_TYPES`)."""
        return self.type in MOVABLE_TYPES


@dataclass(frozen=True, eq=False)
class UrdfInfo:
    """A parsed URDF: its name, links and joints (both in file order) and its tree.

    Attributes:
        name: the ``<robot name=...>``.
        links: every ``<link>`` name.
        joints: name -> `JointInfo`, in file order.
        root: the root link (the one link that no joint has as its child).
        parent_joint: child link -> the name of the joint above it (the root has none).
    """

    name: str
    links: tuple[str, ...]
    joints: Mapping[str, JointInfo]
    root: str
    parent_joint: Mapping[str, str]

    def path_to_root(self, link: str) -> list[str]:
        """The links from ``link`` up to the root, both included."""
        path = [link]
        while path[-1] in self.parent_joint:
            path.append(self.joints[self.parent_joint[path[-1]]].parent)
        return path


# ----------------------------------------------------------------------------- parsing
def _floats(text: str | None, default: str, n: int, where: str) -> list[float]:
    raw = default if text is None else text
    try:
        values = [float(v) for v in raw.split()]
    except ValueError:
        raise ValueError(f"URDF {where}: expected {n} numbers, got {raw!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"URDF {where}: expected {n} finite numbers, got {raw!r}")
    return values


def _attr_float(el: ET.Element, key: str, default: float, where: str) -> float:
    return _floats(el.get(key), str(default), 1, f"{where} {key}")[0]


def _origin(el: ET.Element | None, where: str) -> np.ndarray:
    if el is None:
        return np.eye(4)
    xyz = _floats(el.get("xyz"), "0 0 0", 3, f"{where} <origin xyz>")
    r, p, y = _floats(el.get("rpy"), "0 0 0", 3, f"{where} <origin rpy>")
    return homogeneous(rot_z(y) @ rot_y(p) @ rot_x(r), xyz)


def _joint(el: ET.Element) -> JointInfo:
    name = el.get("name")
    if not name:
        raise ValueError(f"URDF joint without a name: {ET.tostring(el, encoding='unicode')[:120]}")
    where = f"joint {name!r}"
    jtype = el.get("type")
    parent, child = el.find("parent"), el.find("child")
    parent_link = None if parent is None else parent.get("link")
    child_link = None if child is None else child.get("link")
    if not jtype or not parent_link or not child_link:
        raise ValueError(f"URDF {where} needs a type, <parent link=...> and <child link=...>")
    axis_el = el.find("axis")
    axis = np.array(
        _floats(None if axis_el is None else axis_el.get("xyz"), "1 0 0", 3, f"{where} <axis>")
    )
    norm = float(np.linalg.norm(axis))
    if norm > 0.0:
        axis = axis / norm
    elif jtype in ("revolute", "continuous", "prismatic", "planar"):
        raise ValueError(f"URDF {where} ({jtype}) has a zero <axis xyz>: it cannot move")
    limit = el.find("limit")
    limits = None
    if limit is not None and (jtype != "continuous" or {"lower", "upper"} <= set(limit.keys())):
        # URDF's defaults are 0 and 0: a revolute joint written without bounds cannot move, and
        # the builder says so; a continuous joint ignores <limit> unless it states both
        limits = (
            _attr_float(limit, "lower", 0.0, f"{where} <limit>"),
            _attr_float(limit, "upper", 0.0, f"{where} <limit>"),
        )
    mimic_el = el.find("mimic")
    mimic = None
    if mimic_el is not None:
        if not mimic_el.get("joint"):
            raise ValueError(f"URDF {where}: <mimic> names no joint")
        mimic = (
            mimic_el.get("joint"),
            _attr_float(mimic_el, "multiplier", 1.0, f"{where} <mimic>"),
            _attr_float(mimic_el, "offset", 0.0, f"{where} <mimic>"),
        )
    safety = el.find("safety_controller")
    soft = None
    # a <safety_controller> often holds only its gains (PR2's continuous joints): no bounds then
    if safety is not None and {"soft_lower_limit", "soft_upper_limit"} & set(safety.keys()):
        soft = (
            _attr_float(safety, "soft_lower_limit", 0.0, f"{where} <safety_controller>"),
            _attr_float(safety, "soft_upper_limit", 0.0, f"{where} <safety_controller>"),
        )
    origin = _origin(el.find("origin"), where)
    origin.setflags(write=False)
    axis.setflags(write=False)
    return JointInfo(name, jtype, parent_link, child_link, origin, axis, limits, mimic, soft)


def parse_urdf(text: str | bytes) -> UrdfInfo:
    """The kinematic content of a URDF text (`UrdfInfo`), in float64.

    Only the ``<robot>``'s own ``<link>`` and ``<joint>`` children count (a ``<transmission>``
    has ``<joint>`` elements of its own).

    Raises:
        ValueError: the text is not XML, not a ``<robot>``, names a link twice, has a joint with
            unknown links, a link with two parents, no root or two trees, or a malformed number.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"URDF is not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise ValueError(f"URDF's top element must be <robot>, got <{root.tag}>")
    links: list[str] = []
    for el in root.findall("link"):
        link = el.get("name")
        if not link:
            raise ValueError("URDF has a <link> without a name")
        if link in links:
            raise ValueError(f"URDF names link {link!r} twice")
        links.append(link)
    known = set(links)
    joints: dict[str, JointInfo] = {}
    parent_joint: dict[str, str] = {}
    for el in root.findall("joint"):
        joint = _joint(el)
        if joint.name in joints:
            raise ValueError(f"URDF names joint {joint.name!r} twice")
        for role, link in (("parent", joint.parent), ("child", joint.child)):
            if link not in known:
                raise ValueError(
                    f"URDF joint {joint.name!r}: its {role} link {link!r} is not a <link> of the "
                    f"file{_close(link, links)}"
                )
        if joint.child in parent_joint:
            raise ValueError(
                f"URDF link {joint.child!r} is the child of two joints, "
                f"{parent_joint[joint.child]!r} and {joint.name!r}: a URDF is a tree"
            )
        joints[joint.name] = joint
        parent_joint[joint.child] = joint.name
    tops = [link for link in links if link not in parent_joint]
    # a link that no joint touches is a tree of its own; only trees with joints count as roots,
    # unless the robot is a single link
    trees = [link for link in tops if any(j.parent == link for j in joints.values())] or tops
    if len(trees) != 1:
        if not links:
            raise ValueError("URDF has no links (an empty <robot>)")
        raise ValueError(
            "URDF has no root link (its joints form a cycle)"
            if not trees
            else f"URDF has {len(trees)} root links {trees}: a URDF is one tree"
        )
    return UrdfInfo(
        name=root.get("name") or "",
        links=tuple(links),
        joints=MappingProxyType(joints),
        root=trees[0],
        parent_joint=MappingProxyType(parent_joint),
    )


def _close(name: str, choices: Sequence[str]) -> str:
    """'; close matches: [...]' for a misspelt name (nothing when none is close)."""
    close = difflib.get_close_matches(name, list(choices), n=5, cutoff=0.5)
    return f"; close matches: {close}" if close else ""


# ----------------------------------------------------------------------------- the chain
def chain_between(info: UrdfInfo, root_link: str, end_link: str) -> list[JointInfo]:
    """The joints from ``root_link`` down the tree to ``end_link``, in that order (fixed ones
    included); ``root_link=""`` is the URDF's root.

    Raises:
        ValueError (one line): a link that is not in the URDF (with its close matches);
            ``end_link`` above ``root_link`` (the links between them, and the swap that fixes
            it); two links on different branches (their common ancestor and each branch).
    """
    root = root_link or info.root
    for role, link in (("root_link", root), ("end_link", end_link)):
        if link not in info.links:
            raise ValueError(
                f"{role} {link!r} is not a link of URDF robot {info.name!r}"
                f"{_close(link, info.links)} ({len(info.links)} links; root {info.root!r})"
            )
    up_from_end = info.path_to_root(end_link)
    if root in up_from_end:
        links_down = up_from_end[: up_from_end.index(root)][::-1]  # root's child .. end_link
        return [info.joints[info.parent_joint[link]] for link in links_down]
    up_from_root = info.path_to_root(root)
    if end_link in up_from_root:
        between = up_from_root[1 : up_from_root.index(end_link)][::-1]
        raise ValueError(
            f"end_link {end_link!r} is above root_link {root!r} in URDF robot {info.name!r} "
            f"(links from {end_link!r} down to {root!r}: {between}): the two are swapped; use "
            f"root_link={end_link} end_link={root}"
        )
    common = next(link for link in up_from_end if link in up_from_root)
    to_root = up_from_root[: up_from_root.index(common)][::-1]
    to_end = up_from_end[: up_from_end.index(common)][::-1]
    raise ValueError(
        f"root_link {root!r} and end_link {end_link!r} are not connected down the tree of URDF "
        f"robot {info.name!r}: they hang off different branches of their common ancestor "
        f"{common!r} (branch to root_link: {to_root}; branch to end_link: {to_end}); a chain to "
        f"{end_link!r} can start at root_link={common}"
    )


def gripper_reasons(info: UrdfInfo, chain_joints: Sequence[JointInfo]) -> dict[str, str]:
    """`gripper_joints` with the reason each one looks like a gripper's, in chain order."""
    in_chain = {j.name for j in chain_joints}
    movable = [j for j in chain_joints if j.movable]
    out: dict[str, str] = {}
    for i, joint in enumerate(movable):
        followers = sorted(
            k.name for k in info.joints.values()
            if k.mimic is not None and k.mimic[0] == joint.name and k.name not in in_chain
        )  # fmt: skip
        if joint.mimic is not None and joint.mimic[0] not in in_chain:
            out[joint.name] = f"it mimics {joint.mimic[0]!r}, which is outside the chain"
        elif followers:
            out[joint.name] = f"joints outside the chain mimic it: {followers}"
        elif any(word in joint.name.lower() for word in _GRIPPER_WORDS) or (
            "gripper" in joint.name.lower() and joint.type == "prismatic"
        ):
            out[joint.name] = "its name says so"
        elif (
            i == len(movable) - 1
            and len(movable) > 1
            and joint.type == "prismatic"
            and all(j.type in ("revolute", "continuous") for j in movable[:-1])
        ):
            out[joint.name] = "it is the last movable joint, prismatic after revolute ones"
    return out


def gripper_joints(info: UrdfInfo, chain_joints: Sequence[JointInfo]) -> list[str]:
    """The movable joints of a chain (`chain_between`) that look like a gripper's, in chain
    order: one that mimics, or is mimicked by, a joint outside the chain; one whose name says
    finger or jaw (gripper, if it is prismatic); the last movable joint when it is prismatic and
    the others revolute.

    A heuristic for a warning, not a rule: an arm may end in a prismatic joint on purpose."""
    return list(gripper_reasons(info, chain_joints))


# ----------------------------------------------------------------------------- for pk
def sanitize_for_pk(text: str | bytes, fixed_joints: Mapping[str, float] | None = None) -> str:
    """A URDF text that pk's parser (``pk.build_chain_from_urdf``) accepts, with the same tree.

    - ``<transmission>``, ``<gazebo>`` and ``<ros2_control>`` (anywhere) are removed: simulator
      and controller data, which pk throws on (PR2's transmissions); so is every ``<texture>``
      (pk's reader requires a filename that iCub's and Romeo's omit; nothing here draws them).
    - A fixed joint's ``<axis>`` is removed (a zero one would become NaN in pk's normalisation).
    - Every joint named in ``fixed_joints`` becomes ``type="fixed"``; only the type changes: the
      caller folds the joint's held value into its origin (pk's origins are float32 anyway and
      are overwritten from `parse_urdf`'s table).
    - A joint of a type pk's reader does not know (``floating``, ``planar``) becomes fixed: pk
      throws on them anywhere in the file. A chain through one is refused before, by the
      builder.

    What was removed or changed is logged at DEBUG.

    Raises:
        ValueError: the text is not XML, or ``fixed_joints`` names a joint the URDF lacks.
    """
    try:
        robot = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"URDF is not well-formed XML: {exc}") from None
    fixed = dict(fixed_joints or {})
    dropped: list[str] = []
    for parent in list(robot.iter()):
        for child in list(parent):
            if child.tag in _DROPPED_TAGS:
                parent.remove(child)
                dropped.append(f"<{child.tag} {child.get('name') or ''}>".replace(" >", ">"))
    changed: list[str] = []
    names = set()
    for joint in robot.findall("joint"):
        name = joint.get("name")
        names.add(name)
        jtype = joint.get("type")
        if name in fixed:
            joint.set("type", "fixed")
            changed.append(f"{name}: {jtype} -> fixed (held)")
        elif jtype not in _PK_TYPES:
            joint.set("type", "fixed")
            changed.append(f"{name}: {jtype} -> fixed (pk cannot read it)")
        if joint.get("type") == "fixed":
            for axis in joint.findall("axis"):
                joint.remove(axis)
    unknown = sorted(set(fixed) - names)
    if unknown:
        raise ValueError(
            f"fixed_joints names {unknown}, not joints of the URDF"
            f"{_close(unknown[0], sorted(n for n in names if n))}"
        )
    if dropped:
        log.debug("URDF for pk: removed %d elements: %s", len(dropped), ", ".join(dropped))
    if changed:
        log.debug("URDF for pk: joints made fixed: %s", "; ".join(changed))
    return ET.tostring(robot, encoding="unicode")


# ----------------------------------------------------------------------------- names
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def default_robot_name(robot_name: str, root_link: str, end_link: str) -> str:
    """A robot name for artefact paths (``datasets/<name>/...``) when none is given:
    ``<robot>-<root_link>-<end_link>``, so the chains of one URDF to two end links (or from two
    roots) never share a folder.

    The result is one plain path component (`ikml.registry.valid_name`: letters, digits, ``_``
    and ``-``, not starting with ``-``, at most 100 characters). When making it so changed
    anything (a character replaced, the name shortened), a digest of the three names is
    appended, so that two different triples cannot end up with the same name.
    """
    parts = [robot_name or "urdf", root_link or "root", end_link or "end"]
    name = "-".join(_UNSAFE.sub("_", part) for part in parts).lstrip("-")
    if name == "-".join(parts) and len(name) <= _MAX_NAME_CHARS:
        return name
    digest = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:8]
    return f"{name[: _MAX_NAME_CHARS - len(digest) - 1]}-{digest}"
