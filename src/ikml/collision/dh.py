"""A DH robot's collision bodies (it has no URDF): capsules and spheres in its DH frames, read
from ``conf/collision/<robot>.yaml`` (or a mapping / file given as ``config``).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ikml.collision.spec import Spec, rigid_groups
from ikml.collision.spheres import SphereFit, capsule_spheres
from ikml.registry import conf_dir, valid_name

__all__ = ["collision_config", "dh_spec"]


def collision_config(name: str, config: str | os.PathLike | Mapping | None = None) -> dict:
    """The collision block of a DH robot: ``config`` (a mapping or a YAML file), else
    ``conf/collision/<name>.yaml``; ``extends: <other>`` merges ``<other>.yaml`` under it.

    Raises:
        ValueError: no such file, or the file is not a mapping with ``bodies``.
    """
    import yaml

    def read(path: Path, seen: tuple[str, ...]) -> dict:
        if not path.is_file():
            raise ValueError(
                f"no collision config {path} for DH robot {name!r}: write its capsules and spheres "
                f"there (see conf/collision/iiwa7.yaml) or pass config="
            )
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a collision config must be a mapping")
        base = data.pop("extends", None)
        if base is None:
            return data
        if not valid_name(base) or base in seen:
            raise ValueError(f"{path}: extends {base!r} is not a config name (or a cycle)")
        merged = read(path.parent / f"{base}.yaml", (*seen, base))
        merged.update(data)
        return merged

    if isinstance(config, Mapping):
        data = dict(config)
    elif config is not None:
        data = read(Path(config), ())
    else:
        if not valid_name(name):
            raise ValueError(f"robot name {name!r} is not a config name")
        data = read(conf_dir() / "collision" / f"{name}.yaml", (name,))
    if not isinstance(data.get("bodies"), Mapping) or not data["bodies"]:
        raise ValueError(f"collision config of {name!r} has no bodies")
    return data


def _mm3(v: Any, where: str) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{where}: expected [x, y, z] in mm, got {v!r}")
    return arr / 1000.0


def _positive_mm(v: Any, where: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{where}: expected a radius > 0 in mm, got {v!r}")
    return x / 1000.0


def dh_spec(robot, config, tol_m: float) -> Spec:
    name = robot.source.get("derived_from", robot.name)
    cfg = collision_config(name, config)
    where = f"collision config of DH robot {name!r}"
    sized = cfg.get("dh") or {}
    for col in ("d_mm", "a_mm"):
        if col in sized:
            want = np.asarray(sized[col], dtype=np.float64)
            have = np.asarray(robot.source.get(col, []), dtype=np.float64)
            if want.shape != have.shape or not np.allclose(want, have, atol=1e-9):
                raise ValueError(
                    f"{where} was sized for {col} = {want.tolist()}, robot {robot.name!r} has "
                    f"{have.tolist()}: size its bodies for this table (config=...)"
                )
    groups = rigid_groups(robot)
    order = list(groups)
    spec = Spec()
    for frame in order:
        body = cfg["bodies"].get(frame)
        if body is None:
            continue
        centres, radii = [np.zeros((0, 3))], [np.zeros(0)]
        for i, cap in enumerate(body.get("capsules") or ()):
            w = f"{where} body {frame!r} capsule #{i}"
            c, r = capsule_spheres(
                _mm3(cap.get("a_mm"), w),
                _mm3(cap.get("b_mm"), w),
                _positive_mm(cap.get("r_mm"), w),
                tol_m,
            )
            centres.append(c)
            radii.append(r)
        for i, sph in enumerate(body.get("spheres") or ()):
            w = f"{where} body {frame!r} sphere #{i}"
            centres.append(_mm3(sph.get("c_mm"), w)[None])
            radii.append(np.array([_positive_mm(sph.get("r_mm"), w)]))
        c, r = np.concatenate(centres), np.concatenate(radii)
        if not len(r):
            raise ValueError(f"{where}: body {frame!r} has no capsules or spheres")
        exempt = bool(body.get("world_exempt", groups[frame] == 0))
        fit_info = {
            "spheres": len(r), "tol_m": tol_m, "capsules": len(body.get("capsules") or ()),
            "spheres_given": len(body.get("spheres") or ()),
        }  # fmt: skip
        spec.bodies.append({
            "name": frame, "carrier": frame, "pose": np.eye(4), "fit": SphereFit(c, r, fit_info),
            "world_exempt": exempt, "group": groups[frame],
        })  # fmt: skip
    unknown = sorted(set(cfg["bodies"]) - set(order))
    if unknown:
        raise ValueError(f"{where}: bodies {unknown} are not frames of the chain {order}")
    names = [b["name"] for b in spec.bodies]
    for a, b in itertools.pairwise(names):
        spec.adjacent.add(frozenset((a, b)))
    spec.key = {"config": json.loads(json.dumps(cfg, sort_keys=True, default=str)), "chain": order}
    spec.info = {
        "config": "mapping" if isinstance(config, Mapping)
        else str(config or conf_dir() / "collision" / f"{name}.yaml"),
        "skipped_links": {},
    }  # fmt: skip
    return spec
