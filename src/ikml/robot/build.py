"""Building a `Robot`: from a standard DH table, from a URDF file, or from a config by name.

`from_dh` and `from_urdf` build the float64 pytorch-kinematics chain that every `Robot` holds (the
source of truth); `from_package_urdf` finds the URDF inside an installed data package first (the
real arms of ``conf/robot/``, from ``example-robot-data``: the ``[robots]`` extra); `load_robot`
resolves a name through `ikml.registry` (``conf/robot/<name>.yaml``) and instantiates it. The
builders take millimetres and degrees (the units of DH tables and configs) and hand metres and
radians to the model; the one exception is `from_urdf`'s ``fixed_joints``, in the URDF's own
units (rad, m), as the file's ``<limit>`` values are.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pytorch_kinematics as pk
import torch

from ikml.robot.model import Robot
from ikml.robot.transforms import homogeneous, rot_axis, rot_x, rot_z
from ikml.robot.urdf import (
    JointInfo,
    UrdfInfo,
    chain_between,
    default_robot_name,
    gripper_reasons,
    parse_urdf,
    sanitize_for_pk,
)

__all__ = [
    "find_package_urdf",
    "from_dh",
    "from_package_urdf",
    "from_urdf",
    "load_robot",
    "robot_config_name",
]

log = logging.getLogger(__name__)

_F64 = torch.float64
#: the data packages whose URDFs the robot configs may name -> the pip extra that installs them
#: and the folder (inside the installed files) that relative URDF paths start from
URDF_PACKAGES = {
    "example-robot-data": ("robots", "cmeel.prefix/share/example-robot-data/robots"),
}


def _dh_transform(alpha: float, a: float, d: float) -> np.ndarray:
    """Tz(d) · Tx(a) · Rx(alpha): the fixed part of one standard-DH row [m, rad]."""
    return (
        homogeneous(pos=(0.0, 0.0, d)) @ homogeneous(pos=(a, 0.0, 0.0)) @ homogeneous(rot_x(alpha))
    )


def _t3d(m: np.ndarray) -> pk.Transform3d:
    return pk.Transform3d(matrix=torch.as_tensor(m, dtype=_F64), dtype=_F64)


def from_dh(
    name: str,
    alpha_deg: Sequence[float],
    a_mm: Sequence[float],
    d_mm: Sequence[float],
    limits_deg: Sequence[Sequence[float]],
    theta_offset_deg: Sequence[float] | None = None,
    dof: int = 7,
) -> Robot:
    """A robot from a standard DH table, ``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.

    Args:
        name: identifier, e.g. ``"iiwa7"``.
        alpha_deg, a_mm, d_mm: (n,) link twists [deg], lengths [mm], offsets [mm].
        limits_deg: (n, 2) joint limits [deg].
        theta_offset_deg: (n,) constant joint offsets [deg], zero by default.
        dof: expected number of rows; a table of another length is refused.
    """
    offsets = [0.0] * dof if theta_offset_deg is None else list(theta_offset_deg)
    columns = {
        "alpha_deg": list(alpha_deg),
        "a_mm": list(a_mm),
        "d_mm": list(d_mm),
        "theta_offset_deg": offsets,
        "limits_deg": [list(row) for row in limits_deg],
    }
    for key, col in columns.items():
        if len(col) != dof:
            raise ValueError(f"robot {name!r}: DH column {key} has {len(col)} rows, expected {dof}")
    values = np.array(
        [columns["alpha_deg"], columns["a_mm"], columns["d_mm"], offsets], dtype=np.float64
    )
    if not np.isfinite(values).all():
        raise ValueError(f"robot {name!r}: DH table has non-finite entries: {values.tolist()}")
    alpha = np.deg2rad(values[0])
    a_m, d_m = values[1] / 1000.0, values[2] / 1000.0
    theta0 = np.deg2rad(values[3])

    root = pk.Frame("base")
    parent = root
    fixed_before = np.eye(4)
    for i in range(dof):
        # pk applies joint.offset before the joint motion: Rz(theta0) commutes with Rz(q)
        offset = fixed_before @ homogeneous(rot_z(theta0[i]))
        frame = pk.Frame(
            f"link{i + 1}",
            joint=pk.Joint(
                f"joint{i + 1}",
                offset=_t3d(offset),
                joint_type="revolute",
                axis=(0.0, 0.0, 1.0),
                dtype=_F64,
            ),
        )
        parent.children = [frame]
        parent = frame
        fixed_before = _dh_transform(alpha[i], a_m[i], d_m[i])
    flange = pk.Frame("flange", joint=pk.Joint("flange_fixed", offset=_t3d(fixed_before)))
    parent.children = [flange]
    chain = pk.SerialChain(pk.Chain(root, dtype=_F64), "flange", dtype=_F64)
    limits = np.deg2rad(np.asarray(columns["limits_deg"], dtype=np.float64))
    source = {"kind": "dh", **columns}
    return Robot(chain, name, limits, source)


def from_urdf(
    path: str | Path,
    end_link: str,
    root_link: str = "",
    name: str | None = None,
    limits_deg: Sequence[Sequence[float]] | None = None,
    fixed_joints: Mapping[str, float] | None = None,
) -> Robot:
    """A robot from a URDF file: the chain from ``root_link`` down to ``end_link``.

    The file is read once in float64 (`ikml.robot.urdf.parse_urdf`) and the two links checked
    against its tree before pytorch-kinematics (pk) sees it, so a misspelt, swapped or
    unconnected link is one line naming it. pk then parses a copy without the simulator and
    controller elements it throws on (`sanitize_for_pk`), and every joint's origin and axis in
    its chain is overwritten from the float64 table (pk reads ``rpy`` through float32: ~1e-8 m).

    Revolute, continuous and prismatic joints move; a ``<mimic>`` joint follows its source (not a
    variable of the robot: ``robot.mimic``); continuous joints are ``robot.is_continuous``. A
    movable joint of the chain that looks like a gripper's (`gripper_joints`) is logged as a
    warning with both fixes: end the chain before it, or hold it with ``fixed_joints``.

    Args:
        path: the URDF file.
        end_link: the end-effector link.
        root_link: the base link (the URDF root by default).
        name: identifier used in artefact paths; by default `default_robot_name` of the URDF's
            robot name, the root link and ``end_link``, so that two chains of one file never
            share ``datasets/<name>/``.
        limits_deg: (n, 2) override of the URDF limits of the n variables (the chain's movable
            joints, mimic ones excepted, in chain order) [deg]; rows of prismatic joints [mm].
        fixed_joints: ``{joint: value}`` movable joints of the chain held at ``value`` in the
            joint's own unit [rad for revolute and continuous joints, m for prismatic ones]:
            the motion (a rotation by ``value`` about the axis, or a translation ``value · axis``)
            is folded into the joint's origin in float64. A mimic joint whose source is held is
            held with it.

    Raises:
        ValueError: the file is missing or not a URDF, a link is unknown or the two are not
            connected down the tree, the chain has no movable joint or one ikml cannot move
            (floating, planar), a mimic joint's source is outside the chain, a revolute or
            prismatic variable has no ``<limit>`` or lower >= upper, or ``fixed_joints`` names
            a joint that is not a movable joint of the chain or a value outside its limits.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"URDF file not found: {str(path)!r}")
    text = path.read_text()
    where = f"URDF {str(path)!r}"
    try:
        info = parse_urdf(text)
        chain_joints = chain_between(info, root_link, end_link)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    held = _held_values(info, chain_joints, fixed_joints or {}, where)
    chain_joints = [replace(j, type="fixed") if j.name in held else j for j in chain_joints]
    chain_names = {j.name for j in chain_joints}
    movable = [j for j in chain_joints if j.movable]
    for joint in chain_joints:
        if joint.type != "fixed" and not joint.movable:
            raise ValueError(
                f"{where}: joint {joint.name!r} of the chain is {joint.type}; ikml moves "
                f"revolute, continuous and prismatic joints: start the chain after it with "
                f"robot.root_link={joint.child}"
            )
    if not movable:
        raise ValueError(
            f"{where}: the chain from {root_link or info.root!r} to {end_link!r} has no movable "
            f"joint (joints: {[j.name for j in chain_joints]})"
        )
    grippers = gripper_reasons(info, chain_joints)
    if grippers:
        first = info.joints[next(iter(grippers))]
        # a mimic joint of a held joint is held with it: name only the ones to hold
        to_hold = [j for j in grippers if (info.joints[j].mimic or ("",))[0] not in grippers]
        log.warning(
            "%s: %s of the chain %s like a gripper's (%s); if not part of the arm, end the chain "
            "before it with robot.end_link=%s, or hold it with robot.fixed_joints={%s} (value "
            "in rad, m for a prismatic joint)",
            where,
            f"joint {first.name!r}" if len(grippers) == 1 else f"joints {list(grippers)}",
            "looks" if len(grippers) == 1 else "look",
            "; ".join(f"{j}: {why}" for j, why in grippers.items()),
            first.parent,
            ", ".join(f"{j}: value" for j in to_hold),
        )
    mimic = {}
    for joint in movable:
        if joint.mimic is None:
            continue
        if joint.mimic[0] not in chain_names:
            raise ValueError(
                f"{where}: joint {joint.name!r} mimics {joint.mimic[0]!r}, which is not a "
                f"movable joint of the chain; hold it with robot.fixed_joints={{{joint.name}: "
                f"value}} or end the chain before it with robot.end_link={joint.parent}"
            )
        mimic[joint.name] = joint.mimic
    active = [j for j in movable if j.name not in mimic]
    limits = _limits(active, limits_deg, where)
    root_frame = _pk_root_frame(sanitize_for_pk(text, held), where)
    _patch_f64(root_frame, info, held)
    full = pk.Chain(root_frame, dtype=_F64)
    chain = pk.SerialChain(full, end_link, root_link, dtype=_F64)
    name = name or default_robot_name(info.name, root_link or info.root, end_link)
    source = {
        "kind": "urdf",
        "path": str(path),
        "end_link": end_link,
        "root_link": root_link,
        "urdf_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "name": name,
        "fixed_joints": {k: float(v) for k, v in (fixed_joints or {}).items()},
    }
    if limits_deg is not None:
        source["limits_deg"] = np.asarray(limits_deg, dtype=np.float64).tolist()
    # the older Robot takes neither keyword; a plain revolute arm needs neither
    extra: dict = {}
    if mimic:
        extra["mimic"] = mimic
    continuous = [j.name for j in active if j.type == "continuous"]
    if continuous:
        extra["continuous"] = continuous
    return Robot(chain, name, limits, source, **extra)


def _held_values(
    info: UrdfInfo, chain_joints: list[JointInfo], fixed_joints: Mapping[str, float], where: str
) -> dict[str, float]:
    """``fixed_joints`` checked against the chain, as floats, with the mimic joints of held
    sources held at ``multiplier · value + offset``."""
    by_name = {j.name: j for j in chain_joints}
    movable = sorted(n for n, j in by_name.items() if j.movable)
    held: dict[str, float] = {}
    for joint_name, value in fixed_joints.items():
        joint = by_name.get(str(joint_name))
        if joint is None or not joint.movable:
            what = (
                f"a {joint.type} joint" if joint is not None
                else "in the URDF but not in the chain" if joint_name in info.joints
                else "not a joint of the URDF"
            )  # fmt: skip
            raise ValueError(
                f"{where}: fixed_joints names {joint_name!r}, {what}; the chain's movable joints "
                f"are {movable}"
            )
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            raise ValueError(f"{where}: fixed_joints[{joint_name!r}] must be a finite number "
                             f"[rad | m], got {value!r}")  # fmt: skip
        if joint.type != "continuous" and joint.limits is not None:
            lower, upper = joint.limits
            if not lower <= v <= upper:
                raise ValueError(
                    f"{where}: fixed_joints[{joint_name!r}] = {v} is outside the joint's limits "
                    f"[{lower}, {upper}] [{'m' if joint.type == 'prismatic' else 'rad'}]"
                )
        held[joint.name] = v
    for joint in chain_joints:
        if joint.movable and joint.name not in held and joint.mimic and joint.mimic[0] in held:
            src, mult, off = joint.mimic
            held[joint.name] = mult * held[src] + off
            log.debug("%s: mimic joint %r held with its source %r at %g",
                      where, joint.name, src, held[joint.name])  # fmt: skip
    return held


def _limits(
    active: list[JointInfo], limits_deg: Sequence[Sequence[float]] | None, where: str
) -> np.ndarray:
    """(n, 2) limits of the variables [rad | m]: the URDF's, or ``limits_deg`` [deg | mm]."""
    prismatic = np.array([j.type == "prismatic" for j in active])
    if limits_deg is not None:
        override = np.asarray(limits_deg, dtype=np.float64)
        if override.shape != (len(active), 2):
            raise ValueError(
                f"{where}: limits_deg must be ({len(active)}, 2), one row per variable "
                f"{[j.name for j in active]} [deg, mm for prismatic joints], got "
                f"{list(override.shape)}"
            )
        return np.where(prismatic[:, None], override / 1000.0, np.deg2rad(override))
    rows = []
    for joint in active:
        lim = joint.limits
        if joint.type == "continuous":
            # URDF gives a continuous joint no range: one turn, which wraps
            rows.append(lim if lim is not None and lim[0] < lim[1] else (-math.pi, math.pi))
        elif lim is None or not lim[0] < lim[1]:
            raise ValueError(
                f"{where}: {joint.type} joint {joint.name!r} needs <limit lower=... upper=...> "
                f"with lower < upper, got "
                f"{'no <limit>' if lim is None else f'lower={lim[0]} upper={lim[1]}'}"
            )
        else:
            rows.append(lim)
    return np.asarray(rows, dtype=np.float64).reshape(len(active), 2)


def _pk_root_frame(text: str, where: str) -> pk.Frame:
    try:
        with _parser_messages_logged():
            return pk.build_chain_from_urdf(text.encode())._root
    except Exception as exc:  # pk raises assorted parser errors
        raise ValueError(f"could not parse {where}: {exc}") from exc


def _patch_f64(root_frame: pk.Frame, info: UrdfInfo, held: Mapping[str, float]) -> None:
    """Every joint origin and axis of pk's tree from the float64 table, the held joints' values
    folded into their origins; every other transform cast to float64."""
    stack = [root_frame]
    while stack:
        frame = stack.pop()
        stack.extend(frame.children)
        joint = info.joints.get(frame.joint.name) if frame is not root_frame else None
        if joint is None:  # the root frame: pk's bare joint
            if frame.joint.offset is not None:
                frame.joint.offset = frame.joint.offset.to(frame.joint.offset.device, dtype=_F64)
            frame.joint.axis = frame.joint.axis.to(_F64)
        else:
            origin = np.array(joint.origin)
            if joint.name in held:
                v = held[joint.name]
                motion = (
                    homogeneous(pos=v * joint.axis) if joint.type == "prismatic"
                    else homogeneous(rot_axis(joint.axis, v))
                )  # fmt: skip
                origin = origin @ motion
            frame.joint.offset = _t3d(origin)
            # a fixed joint's axis is unused; a zero one (legal there) must not become NaN
            axis = joint.axis if np.any(joint.axis) else np.array([1.0, 0.0, 0.0])
            frame.joint.axis = torch.tensor(axis, dtype=_F64)  # a copy: the table is read-only
        if frame.link.offset is not None:
            frame.link.offset = frame.link.offset.to(frame.link.offset.device, dtype=_F64)


@contextlib.contextmanager
def _parser_messages_logged() -> Iterator[None]:
    """Route the URDF parser's complaints about tags it does not model (``<dynamics D=...>``,
    ``<ros2_control>``: harmless for kinematics) to the debug log instead of stderr."""
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    previous = core.on_error
    core.on_error = lambda message: log.debug("URDF parser: %s", message)
    try:
        yield
    finally:
        core.on_error = previous


def find_package_urdf(package: str, urdf: str) -> Path:
    """The URDF file ``urdf`` (relative to the package's robots folder, e.g.
    ``"panda_description/urdf/panda.urdf"``) inside the installed data package ``package``.

    Found through the package's installed-files record (``importlib.metadata``), so it works for
    any install location (venv, user site, conda) without importing the package.

    Raises:
        ValueError: the package is not one of `URDF_PACKAGES`, is not installed (the message
            names the pip extra that installs it), or does not ship that file.
    """
    from importlib import metadata

    if package not in URDF_PACKAGES:
        raise ValueError(f"unknown URDF package {package!r}; known: {sorted(URDF_PACKAGES)}")
    extra, folder = URDF_PACKAGES[package]
    rel = PurePosixPath(urdf)
    if rel.is_absolute() or ".." in rel.parts or rel.suffix != ".urdf":
        raise ValueError(f"urdf must be a relative path to a .urdf file in {package}, got {urdf!r}")
    try:
        dist = metadata.distribution(package)
    except metadata.PackageNotFoundError:
        raise ValueError(
            f"this robot is built from the URDF {urdf} of the {package} package, which is not "
            f"installed; install it with `pip install 'ikml[{extra}]'` (or `pip install {package}`)"
        ) from None
    wanted = f"{folder}/{rel}"
    for file in dist.files or ():
        if str(PurePosixPath(*Path(str(file)).parts)) == wanted:
            path = Path(dist.locate_file(file))
            if path.is_file():
                return path
            break
    shipped = sorted(
        str(f)[len(folder) + 1 :]
        for f in dist.files or ()
        if str(f).endswith(".urdf") and str(f).startswith(folder)
    )
    raise ValueError(
        f"{package} {dist.version} has no {urdf} (installed files incomplete?); it ships "
        f"{len(shipped)} URDFs, e.g. {shipped[:5]}"
    )


def from_package_urdf(
    package: str,
    urdf: str,
    end_link: str,
    name: str | None = None,
    root_link: str = "",
    limits_deg: Sequence[Sequence[float]] | None = None,
    fixed_joints: Mapping[str, float] | None = None,
) -> Robot:
    """A robot from a URDF shipped by an installed data package (`find_package_urdf`), built by
    `from_urdf`. The robot's ``source`` names the package, its version and the relative path.

    Args:
        package: ``"example-robot-data"`` (the ``[robots]`` extra).
        urdf: the file, relative to the package's robots folder.
        end_link, name, root_link, limits_deg, fixed_joints: as `from_urdf` (``name=None``
            derives one from the URDF's robot name and the two links).
    """
    from importlib import metadata

    robot = from_urdf(
        find_package_urdf(package, urdf), end_link, root_link, name, limits_deg, fixed_joints
    )
    robot.source.update(
        {"package": package, "package_version": metadata.version(package), "urdf": urdf}
    )
    return robot


#: the ``_target_`` spellings of the URDF builders, whose configs may leave ``name`` null
_URDF_TARGETS = {
    f"ikml.robot{module}.{builder}"
    for module in ("", ".build")
    for builder in ("from_urdf", "from_package_urdf")
}


def robot_config_name(cfg: Any) -> object:
    """The robot name a stage config builds (``cfg.robot.name``), for checks and paths before the
    robot exists.

    A URDF robot config (``robot=urdf``, ``robot=package_urdf``) with ``name: null`` gets
    `default_robot_name` of its file's robot name and links, the name `from_urdf` would give it,
    written into ``cfg.robot.name`` so that the config's ``${robot.name}`` interpolations
    (checkpoint folders) name the same folder. Any other config's name is returned as it is.

    Raises:
        ValueError: a URDF config with a null name lacks its file or end link, or the file is
            not a URDF.
    """
    from omegaconf import OmegaConf, open_dict

    node = OmegaConf.select(cfg, "robot")
    name = OmegaConf.select(cfg, "robot.name")
    if name is not None or node is None or node.get("_target_") not in _URDF_TARGETS:
        return name
    def get(key: str) -> Any:  # None for a missing (``???``) value too
        return OmegaConf.select(node, key, throw_on_missing=False)

    if get("end_link") is None or get("path" if "path" in node else "urdf") is None:
        raise ValueError(
            "a URDF robot needs its file and end link: robot.path (robot=urdf) or robot.urdf "
            "(robot=package_urdf), and robot.end_link"
        )
    path = (
        Path(str(get("path"))) if "path" in node
        else find_package_urdf(str(get("package")), str(get("urdf")))
    )  # fmt: skip
    if not path.is_file():
        raise ValueError(f"URDF file not found: {str(path)!r}")
    try:
        info = parse_urdf(path.read_text())
    except ValueError as exc:
        raise ValueError(f"URDF {str(path)!r}: {exc}") from None
    root_link = str(get("root_link") or "")
    name = default_robot_name(info.name, root_link or info.root, str(get("end_link")))
    with open_dict(node):
        node.name = name
    return name


def load_robot(spec: str | dict | Robot = "iiwa7") -> Robot:
    """A `Robot` by config name (``"iiwa7"``, ``"iiwa7_std"``), a robot config mapping with a
    ``_target_``, or a `Robot` (returned as is).

    Names resolve to ``conf/robot/<name>.yaml``.
    """
    if isinstance(spec, Robot):
        return spec
    from hydra.utils import instantiate
    from omegaconf import DictConfig, OmegaConf

    from ikml.registry import robot_config

    if isinstance(spec, str):
        cfg = robot_config(spec)
    elif isinstance(spec, dict | DictConfig):
        cfg = OmegaConf.create(spec) if isinstance(spec, dict) else spec
    else:
        raise TypeError(
            f"robot spec must be a name, a config or a Robot, got {type(spec).__name__}"
        )
    if "_target_" not in cfg:
        raise ValueError(f"robot config has no _target_: {OmegaConf.to_yaml(cfg)}")
    try:
        robot = instantiate(cfg)
    except Exception as exc:  # Hydra wraps constructor errors; surface the cause
        cause = exc.__cause__ or exc
        if isinstance(cause, ValueError | TypeError):
            raise ValueError(str(cause)) from exc
        raise
    if not isinstance(robot, Robot):
        raise ValueError(f"robot config built a {type(robot).__name__}, not a Robot")
    return robot
