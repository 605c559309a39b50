"""Building a `Robot`: from a standard DH table, from a URDF file, or from a config by name.

`from_dh` and `from_urdf` build the float64 pytorch-kinematics chain that every `Robot` holds (the
source of truth); `from_package_urdf` finds the URDF inside an installed data package first (the
real arms of ``conf/robot/``, from ``example-robot-data``: the ``[robots]`` extra); `load_robot`
resolves a name through `ikml.registry` (``conf/robot/<name>.yaml``) and instantiates it. The
builders take millimetres and degrees (the units of DH tables and configs) and hand metres and
radians to the model.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from pathlib import Path, PurePosixPath

import numpy as np
import pytorch_kinematics as pk
import torch

from ikml.robot.model import Robot
from ikml.robot.transforms import homogeneous, rot_x, rot_y, rot_z

__all__ = ["find_package_urdf", "from_dh", "from_package_urdf", "from_urdf", "load_robot"]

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
) -> Robot:
    """A robot from a URDF file, parsed by pytorch-kinematics with origins kept in float64.

    pk converts URDF ``rpy`` through float32 (FK off by ~1e-8 m); the origins are re-read here
    in float64 and written back into the frames before the chain is built.

    Args:
        path: the URDF file.
        end_link: the end-effector link.
        root_link: the base link (the URDF root by default).
        name: identifier (the file stem by default).
        limits_deg: (n, 2) override of the URDF joint limits [deg].
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"URDF file not found: {str(path)!r}")
    text = path.read_text()
    try:
        with _parser_messages_logged():
            root_frame = pk.build_chain_from_urdf(text.encode())._root
    except Exception as exc:  # pk raises assorted parser errors
        raise ValueError(f"could not parse URDF {str(path)!r}: {exc}") from exc
    origins = _urdf_origins_f64(text)

    def patch(frame: pk.Frame) -> None:
        joint_origin = origins["joint"].get(frame.joint.name)
        if joint_origin is not None:
            frame.joint.offset = _t3d(joint_origin)
        axis = origins["axis"].get(frame.joint.name)
        # pk normalises axes in float32; off-axis joints need the float64 unit vector
        frame.joint.axis = (
            frame.joint.axis.to(_F64)
            if axis is None
            else torch.as_tensor(axis / np.linalg.norm(axis), dtype=_F64)
        )
        if frame.link.offset is not None:
            frame.link.offset = frame.link.offset.to(frame.link.offset.device, dtype=_F64)
        for child in frame.children:
            patch(child)

    patch(root_frame)
    full = pk.Chain(root_frame, dtype=_F64)
    names = set(full.get_frame_names(exclude_fixed=False))
    for link in (end_link, root_link):
        if link and link not in names:
            raise ValueError(f"link {link!r} not in URDF {str(path)!r}; links: {sorted(names)}")
    chain = pk.SerialChain(full, end_link, root_link, dtype=_F64)
    if limits_deg is None:
        low, high = chain.get_joint_limits()
        limits = np.stack([low, high], axis=1)
    else:
        limits = np.deg2rad(np.asarray(limits_deg, dtype=np.float64))
    digest = hashlib.sha256(text.encode()).hexdigest()
    source = {
        "kind": "urdf",
        "path": str(path),
        "end_link": end_link,
        "root_link": root_link,
        "urdf_sha256": digest,
    }
    return Robot(chain, name or path.stem, limits, source)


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
    name: str,
    root_link: str = "",
    limits_deg: Sequence[Sequence[float]] | None = None,
) -> Robot:
    """A robot from a URDF shipped by an installed data package (`find_package_urdf`), built by
    `from_urdf`. The robot's ``source`` names the package, its version and the relative path.

    Args:
        package: ``"example-robot-data"`` (the ``[robots]`` extra).
        urdf: the file, relative to the package's robots folder.
        end_link, root_link, name, limits_deg: as `from_urdf`.
    """
    from importlib import metadata

    robot = from_urdf(find_package_urdf(package, urdf), end_link, root_link, name, limits_deg)
    robot.source.update(
        {"package": package, "package_version": metadata.version(package), "urdf": urdf}
    )
    return robot


def _urdf_origins_f64(text: str) -> dict[str, dict[str, np.ndarray]]:
    """Joint origins of a URDF as float64 4x4 matrices (xyz, then R = Rz(y) Ry(p) Rx(r)) and
    joint axes as float64 vectors, by joint name."""
    out: dict[str, dict[str, np.ndarray]] = {"joint": {}, "axis": {}}
    root = ET.fromstring(text)
    for joint in root.iter("joint"):
        axis = joint.find("axis")
        if axis is not None:
            out["axis"][joint.get("name")] = np.array(
                [float(v) for v in axis.get("xyz", "1 0 0").split()], dtype=np.float64
            )
        origin = joint.find("origin")
        if origin is None:
            continue
        xyz = [float(v) for v in origin.get("xyz", "0 0 0").split()]
        r, p, y = (float(v) for v in origin.get("rpy", "0 0 0").split())
        out["joint"][joint.get("name")] = homogeneous(rot_z(y) @ rot_y(p) @ rot_x(r), xyz)
    return out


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
