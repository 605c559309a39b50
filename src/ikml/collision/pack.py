"""The collision scene of one solve, packed for the compiled kernel.

`Scene` holds what a solve checks: the robot's bodies (spheres riding on frames of its chain),
the self-collision pairs, the `World`, the margin and the LM's hinge settings. `Scene.kernel`
lays it out as ``(cgeo, cpairs)``, the arrays `ikml.kernels.chain._collisions` reads (its
comment documents the rows): each sphere's centre re-expressed in the compiled frame it rides
on (the chain's pose after that many physical joints), so the kernel needs no transform per
link beyond the frames its FK pass already has.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ikml.cache import KeyedCache
from ikml.collision.build import build_collision_model
from ikml.collision.model import Body
from ikml.collision.world import ROW, World
from ikml.options import option_float
from ikml.robot import Robot

# collision models per robot (their disk cache is the artefact; this spares the file read and
# the packing per call) and scenes per (robot, world, flags): an `ikml.IK` builds one once
_MODELS: KeyedCache = KeyedCache(16)
_SCENES: KeyedCache = KeyedCache(64)

__all__ = ["Body", "Scene", "as_world", "collision_model", "collision_scene", "scene_for"]


def _frame_index(robot: Robot) -> tuple[dict[str, int], dict[str, np.ndarray]]:
    """Per serial frame name: the compiled frame k it rides on (k movable joints from the root
    up to and including its own) and the constant C with pose(frame) = F_k · C."""
    q0 = torch.zeros(1, robot.dof, dtype=torch.float64)
    compiled = robot.frames(q0)[0].numpy()  # (m + 1, 4, 4) the compiled frames at q = 0
    poses = robot.chain.forward_kinematics(robot.full_q(q0), end_only=False)
    index, const = {}, {}
    k = 0
    for frame in robot.chain._serial_frames:
        if frame.joint.joint_type != "fixed":
            k += 1
        name = frame.name
        t = poses[name].get_matrix()[0].double().numpy()
        index[name] = k
        const[name] = np.linalg.solve(compiled[k], t)
    return index, const


@dataclass
class Scene:
    """What one solve checks for collisions.

    Args:
        robot: the arm.
        bodies: its bodies (`ikml.collision.model.Body`: spheres on a frame of the chain;
            the self-collision pairs index into them).
        pairs: (P, 2) body index pairs checked against each other (empty: no self-collision).
        world: the obstacles, or None.
        margin_m: a configuration is collision-free when every distance is >= this [m].
        activation_m: the LM's hinge rows act below margin + this distance [m].
        weight: the hinge rows' weight (metres of residual per metre of distance).
        gate_m: a candidate's collisions enter its step once its position error is below
            this [m] (<= 0: at every step); a converged candidate is always checked.
    """

    robot: Robot
    bodies: Sequence[Body]
    pairs: np.ndarray
    world: World | None = None
    margin_m: float = 0.0
    activation_m: float = 0.01
    weight: float = 1.0
    gate_m: float = 0.002
    _packed: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("margin_m", "activation_m", "weight", "gate_m"):
            v = float(getattr(self, name))
            low = -math.inf if name == "margin_m" else 0.0
            if not (math.isfinite(v) and v >= low) or (name == "margin_m" and abs(v) > 1.0):
                raise ValueError(f"{name} must be a finite number of metres >= {low}, got {v!r}")
            setattr(self, name, v)
        self.pairs = np.asarray(self.pairs, dtype=np.int64).reshape(-1, 2)
        if len(self.pairs) and (self.pairs.min() < 0 or self.pairs.max() >= len(self.bodies)):
            raise ValueError(f"pairs index {len(self.bodies)} bodies: got {self.pairs.tolist()}")

    @property
    def empty(self) -> bool:
        """Nothing to check: no pairs and no obstacles."""
        return len(self.pairs) == 0 and (self.world is None or len(self.world) == 0)

    def kernel(self) -> tuple[np.ndarray, np.ndarray]:
        """(cgeo (R, 20), cpairs (P, 2)): the packed scene (cached)."""
        if self._packed is None:
            self._packed = self._pack()
        return self._packed

    def _pack(self) -> tuple[np.ndarray, np.ndarray]:
        index, const = _frame_index(self.robot)
        spheres, bodies = [], []
        for b in self.bodies:
            if b.carrier not in index:
                raise ValueError(
                    f"body {b.name!r} rides on {b.carrier!r}, which is not a frame of robot "
                    f"{self.robot.name!r}'s chain {sorted(index)}"
                )
            k, c = index[b.carrier], const[b.carrier]
            centers = np.asarray(b.centers_m, dtype=np.float64).reshape(-1, 3)
            radii = np.asarray(b.radii_m, dtype=np.float64).reshape(-1)
            local = centers @ c[:3, :3].T + c[:3, 3]
            first = len(spheres)
            spheres.extend([k, *p, r] for p, r in zip(local, radii))
            # the bounding sphere of the body: its spheres' centroid, covering every sphere
            if len(local):
                mid = local.mean(axis=0)
                reach = float((np.linalg.norm(local - mid, axis=1) + radii).max())
            else:
                mid, reach = np.zeros(3), 0.0
            bodies.append([k, *mid, reach, first, len(spheres), float(b.world_exempt)])
        world = self.world.packed if self.world is not None else np.zeros((0, ROW))
        cgeo = np.zeros((1 + len(spheres) + len(bodies) + len(world), ROW))
        cgeo[0, :7] = [len(spheres), len(bodies), len(world), self.margin_m, self.activation_m,
                       self.weight, self.gate_m]  # fmt: skip
        s0, b0 = 1, 1 + len(spheres)
        if spheres:
            cgeo[s0:b0, :5] = np.asarray(spheres)
        if bodies:
            cgeo[b0 : b0 + len(bodies), :8] = np.asarray(bodies)
        cgeo[b0 + len(bodies) :] = world
        cgeo.setflags(write=False)
        pairs = np.ascontiguousarray(self.pairs)
        pairs.setflags(write=False)
        return cgeo, pairs

    def host_distances(self, q: np.ndarray) -> np.ndarray:
        """(B,) the raw minimum distance [m] over the scene of q (B, n) float64, in one compiled
        pass (inf where nothing is checked)."""
        from ikml import kernels
        from ikml.kernels.chain import min_distances

        q = np.ascontiguousarray(q, dtype=np.float64)
        if self.empty:
            return np.full(q.shape[0], np.inf)
        pre, post, _ = self.robot.kernel_chain(np.float64)
        cgeo, cpairs = self.kernel()
        return min_distances(q, pre, post, cgeo, cpairs, kernels.threads_for(q.shape[0]))

    # ------------------------------------------------------------------ torch reference
    def sphere_centers(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """Sphere centres (B, S, 3) [m] in the base frame at q (B, n), differentiable, their
        radii (S,) and body index (S,): the torch twin of the kernel's placement."""
        cgeo, _ = self.kernel()
        n_s = int(cgeo[0, 0])
        sph = torch.tensor(cgeo[1 : 1 + n_s, :5], dtype=q.dtype, device=q.device)
        frames = self.robot.frames(q)  # (B, m + 1, 4, 4)
        k = sph[:, 0].long()
        rot = frames[:, k, :3, :3]  # (B, S, 3, 3)
        centers = (rot @ sph[:, 1:4, None])[..., 0] + frames[:, k, :3, 3]
        n_b = int(cgeo[0, 1])
        body_rows = cgeo[1 + n_s : 1 + n_s + n_b]
        body = np.zeros(n_s, dtype=np.int64)
        for i, row in enumerate(body_rows):
            body[int(row[5]) : int(row[6])] = i
        return centers, sph[:, 4], body

    def min_distances(self, q: torch.Tensor) -> torch.Tensor:
        """(B,) the raw minimum distance [m] over the scene at q (B, n), differentiable (inf
        where nothing is checked): the torch path's check, the kernel's twin."""
        b = q.shape[0]
        out = torch.full((b,), math.inf, dtype=q.dtype, device=q.device)
        if self.empty:
            return out
        centers, radii, body = self.sphere_centers(q)
        cgeo, pairs = self.kernel()
        n_s, n_b = int(cgeo[0, 0]), int(cgeo[0, 1])
        exempt = cgeo[1 + n_s : 1 + n_s + n_b, 7] != 0
        parts = [out]
        if self.world is not None and len(self.world):
            keep = torch.as_tensor(~exempt[body], device=q.device)
            if bool(keep.any()):
                d = self.world.distances(centers[:, keep], radii[keep])  # (B, S', K)
                parts.append(d.flatten(1).amin(dim=1))
        for a, c in pairs.tolist():
            ia = torch.as_tensor(np.flatnonzero(body == a), device=q.device)
            ic = torch.as_tensor(np.flatnonzero(body == c), device=q.device)
            if len(ia) == 0 or len(ic) == 0:
                continue
            diff = centers[:, ia, None, :] - centers[:, None, ic, :]
            dist = (diff * diff).sum(-1).clamp_min(1e-300).sqrt()
            d = dist - radii[ia][:, None] - radii[ic][None, :]
            parts.append(d.flatten(1).amin(dim=1))
        return torch.stack(parts).amin(dim=0)


def as_world(world) -> World | None:
    """A `World` from a World, a mapping of its keyword arguments, a YAML file's path, or the
    name of a scene of ``conf/world/`` (``"table_shelf"``); None stays None."""
    if world is None or isinstance(world, World):
        return world
    if isinstance(world, str) and not world.endswith((".yaml", ".yml")):
        from ikml.registry import check_name, conf_dir

        path = conf_dir() / "world" / f"{check_name(world, 'world')}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in (conf_dir() / "world").glob("*.yaml"))
            raise ValueError(f"unknown world {world!r}; conf/world has {known}")
        return World.from_yaml(path)
    if isinstance(world, str | Path):
        return World.from_yaml(world)
    return World.from_config(world) or World()


def collision_model(robot: Robot):
    """`build_collision_model(robot)` with its defaults, kept per robot in this process."""
    key = (id(robot), robot.hash, robot.source.get("urdf_sha256"))
    return _MODELS.get(key, build_collision_model, robot)


def scene_for(
    robot: Robot,
    world=None,
    self_collision: bool = False,
    collision_margin_m: float = 0.0,
    model=None,
    **options,
) -> Scene | None:
    """The collision scene of a solve: ``robot``'s collision model (`build_collision_model`,
    cached on disk per robot), its self-collision pairs where ``self_collision``, the world
    (`as_world`), the margin [m]; None when there is nothing to check (no world, no
    self-collision). ``options``: `Scene`'s activation_m, weight, gate_m."""
    w = as_world(world)
    if (w is None or len(w) == 0) and not self_collision:
        return None
    if not isinstance(self_collision, bool | np.bool_):
        raise ValueError(f"self_collision must be True or False, got {self_collision!r}")
    if model is None:
        model = collision_model(robot)
    pairs = model.pairs if self_collision else np.zeros((0, 2), dtype=np.int64)
    key = (id(model), id(w) if w is not None else None, bool(self_collision),
           float(collision_margin_m), tuple(sorted(options.items())))  # fmt: skip
    return _SCENES.get(key, lambda: Scene(robot, model.bodies, pairs, w, collision_margin_m,
                                          **options))  # fmt: skip


def collision_scene(robot: Robot, solved: Robot, world, self_collision, collision_margin_m):
    """The `Scene` of a solve on ``solved`` (``robot`` itself, or its copy with a margin's
    limits or a tool: the same chain frames), from ``robot``'s collision model; None when there
    is nothing to check. The keywords of `ikml.solve`, validated and named."""
    if not isinstance(self_collision, bool | np.bool_):
        raise ValueError(f"self_collision must be True or False, got {self_collision!r}")
    margin = option_float("collision_margin_m", collision_margin_m, -0.05, 1.0)
    if world is None and not self_collision:
        return None
    return scene_for(solved, world, bool(self_collision), margin, model=collision_model(robot))
