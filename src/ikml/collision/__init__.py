"""Collision model of a robot as data: conservative spheres per link, on the chain frames that
carry them, and the self-collision pairs to check (issue 24, part 1).

- `ikml.collision.spheres`: sphere fits of one link's ``<collision>`` geometry (meshes through
  trimesh: the ``[collision]`` extra; boxes, cylinders, spheres, capsules), every surface point
  within ``tol_m`` of the union, with the fit's tightness in its info; on the link's elements
  (`ikml.collision.geometry`), their solids' samples (`ikml.collision.solids`) and minimal
  enclosing balls (`ikml.collision.minball`).
- `ikml.collision.model`: `CollisionModel` (numpy float64 arrays: bodies, carriers, spheres in
  the carriers' frames, per-body bounding spheres, self-collision pairs and which rule removed
  the others); torch FK of the spheres (`CollisionModel.sphere_poses`) and signed
  self-distances.
- `ikml.collision.build`: `build_collision_model`, cached under
  ``<root>/checkpoints/<robot>/collision/``, from a spec: a URDF robot's links
  (`ikml.collision.spec`) or a DH robot's config (`ikml.collision.dh`), and the pairs an SRDF or
  the sampling pass disables (`ikml.collision.srdf`).

DH robots (the paper's iiwa7) have no URDF: their bodies are capsules and spheres in the DH
frames, read from ``conf/collision/<robot>.yaml``.
"""

from ikml.collision.build import build_collision_model
from ikml.collision.dh import collision_config
from ikml.collision.geometry import Geometry, link_geometries
from ikml.collision.model import Body, CollisionModel
from ikml.collision.spheres import SphereFit, capsule_spheres, fit_link, union_distance

__all__ = [
    "Body",
    "CollisionModel",
    "Geometry",
    "SphereFit",
    "build_collision_model",
    "capsule_spheres",
    "collision_config",
    "fit_link",
    "link_geometries",
    "union_distance",
]
