"""The URDF's visuals of a link as trimesh meshes: mesh files resolved inside the URDF's own
package folder (a name from a file never reaches outside it), boxes, cylinders, spheres."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ikml.collision.geometry import resolve_mesh  # the one rule for URDF mesh names

__all__ = ["resolve_mesh", "visual_mesh"]

log = logging.getLogger(__name__)


def visual_mesh(vis, urdf: Path, link: str):
    """A pytorch-kinematics visual as a trimesh, or None (logged) when it cannot be drawn."""
    import trimesh

    kind, param = vis.geom_type, vis.geom_param
    if kind == "box" and param is not None:
        return trimesh.creation.box(extents=np.asarray(param, dtype=float))
    if kind == "cylinder" and param is not None:
        return trimesh.creation.cylinder(radius=float(param[0]), height=float(param[1]))
    if kind == "sphere" and param is not None:
        return trimesh.creation.icosphere(radius=float(param))
    if kind != "mesh" or not param:
        return None
    ref, scale = str(param[0]), param[1] if len(param) > 1 else None
    path = resolve_mesh(ref, urdf)
    if path is None:
        log.warning(
            "mesh %r of link %s is not a file inside %s: skipped", ref, link, urdf.parent.parent
        )
        return None
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises assorted loader errors
        log.warning("mesh %s of link %s does not load (%s): skipped", path, link, exc)
        return None
    if scale is not None:
        mesh.apply_scale(np.broadcast_to(np.asarray(scale, dtype=float), (3,)))
    return mesh
