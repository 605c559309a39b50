"""Collision-aware IK (issue #24): ikml's ``lm`` with a world and self-collision against plain
``lm``, on seeded MotionBenchMaker-like Panda scenes, every answer judged by an exact checker.

Robot: the Panda of example-robot-data to ``panda_hand_tcp`` (``panda_tcp``: the hand and the
fingers in its collision model, the fingers held at their lower limit, closed). Scenes: the
three of ``conf/world/`` (``table_shelf``, ``bins``, ``cage``) and ``--n-random`` random-box
scenes (a seeded ``numpy.random.Generator`` per scene: the table and 4-8 boxes in the
workspace, away from the base). ``--n`` targets in all, split evenly over the scenes: per scene,
joint vectors uniform in the limits that the exact judge finds collision-free (world and self),
their ``panda_hand_tcp`` poses the targets (every target has a collision-free witness).

The exact judge (the benchmark's only, never in ikml's solve path): python-fcl on the URDF's
``<collision>`` geometry, each element its own FCL object (the Panda's collision STLs are
convex hulls: ``fcl.Convex``, GJK/EPA signed distances; a non-convex mesh would be a
``BVHModel``; boxes, cylinders and spheres as FCL primitives), posed by pytorch-kinematics FK of
the full chain (``robot.chain.forward_kinematics(robot.full_q(q), end_only=False)``) and, for
links off the chain (the fingers), their URDF joints held at their lower limits (mimic joints
following their source) after ``panda_hand``; the world's boxes, spheres and capsules as FCL
primitives. Checked: every link against every obstacle (``panda_link0``, which never moves, once
per scene: a scene where it touches an obstacle is refused), and the self-collision pairs of
ikml's collision model (``model.pairs``, by link name: every pair minus those on one rigid body,
URDF-adjacent links and the SRDF's ``<disable_collisions>``). As a diagnostic it also checks the
SRDF-disabled pairs that are neither adjacent nor on one rigid body ("srdf-only" collisions:
reported, never counted). A configuration collides when a signed distance is < 0; distances are
exact below ``--cutoff-m`` (element pairs whose bounding boxes are farther apart are not asked),
larger ones are reported as the cutoff.

Per scene and overall, side by side in one run, quiet and again with a process burning one core
(``_common.core_hog``):

- plain ``lm`` (no collisions): success (< 1 mm, < 0.01 rad, within the limits, by ikml's
  float64 FK) and the share of its successes the judge finds colliding;
- aware ``lm`` (``world=`` + ``self_collision=True``, ``--margin-m``): success (its own flag,
  which needs the sphere model's collision-free), false claims (successes the judge finds
  colliding; the issue's target: 0);
- time per target batched (one ``ikml.solve`` call on a scene's targets, the best of 3 after a
  warm call) and one target per call (``ikml.IK``, aware and plain in turns target by target):
  p50 / p99; the ratios aware / plain (goals: batched <= 3x, single p50 <= 4x).

Published anchors are printed and stored beside ours (their numbers, their hardware; not
measured here). Where aware ``lm`` misses a target the closing notes say by how much (the
answer's sphere-model and exact distances and its pose error), and every false claim is listed
with its configuration, the link pair (or obstacle) and the exact penetration depth.

    pip install -e '.[robots,dev]'                             # python-fcl is in [dev]
    python benchmarks/bench_collision.py                       # 10^4 targets: ~5-10 min, 2 cores
    python benchmarks/bench_collision.py --n 500 --n-random 2  # a development run: ~30 s
    python benchmarks/bench_collision.py --quick               # seconds: a smoke run

Writes ``outputs/benchmarks/bench_collision.json``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch
from _common import core_hog, write_result

import ikml
from ikml.collision.geometry import resolve_mesh
from ikml.collision.pack import as_world, collision_model, collision_scene
from ikml.collision.world import World
from ikml.problem import IKProblem
from ikml.robot.transforms import rot_x, rot_y, rot_z

POS_TOL_MM = 1.0
ROT_TOL_RAD = 0.01
ROT_TOL_DEG = math.degrees(ROT_TOL_RAD) * (1 - 1e-9)  # ikml's threshold is strict: < 0.01 rad
REPEATS = 3  # batched timings: the best of this many calls (a shared machine's noise is one-sided)
CONF_SCENES = ("table_shelf", "bins", "cage")
TABLE = {"center": [0.45, 0.0, -0.035], "size": [1.3, 1.4, 0.05]}  # conf/world's table
PANDA = {
    "package": "example-robot-data",
    "urdf": "panda_description/urdf/panda.urdf",
    "end_link": "panda_hand_tcp",
    "name": "panda_tcp",
    "root_link": "panda_link0",
}
# the goals: aware / plain time per target
GOAL_X_BATCH, GOAL_X_SINGLE_P50, GOAL_FALSE_CLAIMS = 3.0, 4.0, 0

# published figures (their papers and READMEs, their hardware): beside ours, not measured here
ANCHORS = [
    {
        "name": "cuRobo v2",
        "what": "100 collision-free Franka IK targets in one batch on a GPU",
        "ms_per_batch": 2.73,
        "us_per_target": 27.3,
        "hardware": "GPU",
    },
    {
        "name": "PyRoki",
        "what": "collision IK, 27-38 ms a solve",
        "ms_per_solve": [27.0, 38.0],
        "hardware": "as published",
    },
    {
        "name": "HJCD-IK",
        "what": "solutions filtered by a collision check with a margin (no per-target time "
        "quoted here)",
        "hardware": "as published",
    },
]


def panda_tcp():
    return ikml.robot.from_package_urdf(
        PANDA["package"],
        PANDA["urdf"],
        PANDA["end_link"],
        name=PANDA["name"],
        root_link=PANDA["root_link"],
    )


# --------------------------------------------------------------------------- the exact judge
def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF's rotation: Rz(y) Ry(p) Rx(r)."""
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def _floats(text: str | None, default: str) -> np.ndarray:
    return np.array([float(v) for v in (text if text is not None else default).split()])


def _origin(el) -> np.ndarray:
    t = np.eye(4)
    if el is not None:
        t[:3, :3] = _rpy(*_floats(el.get("rpy"), "0 0 0"))
        t[:3, 3] = _floats(el.get("xyz"), "0 0 0")
    return t


def _box_corners(half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return signs * half


class ExactJudge:
    """python-fcl on a URDF robot's ``<collision>`` elements and a `World`'s primitives (see
    the module doc). ``check(q)`` -> per configuration: signed min distance (capped at
    ``cutoff_m``), whether it collides (on the model's pairs or the world), the worst contact,
    whether an SRDF-disabled pair collides."""

    def __init__(self, robot, model, world: World, cutoff_m: float = 0.05) -> None:
        import fcl
        import trimesh

        self.fcl, self.robot, self.cutoff_m = fcl, robot, float(cutoff_m)
        urdf = Path(robot.source["path"])
        root = ET.parse(urdf).getroot()
        chain_frames = [f.name for f in robot.chain._serial_frames]
        by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
        by_name = {j.get("name"): j for j in root.findall("joint")}
        self.convex_meshes, self.bvh_meshes = [], []

        def held(joint) -> float:
            mimic = joint.find("mimic")
            if mimic is not None:
                src = by_name[mimic.get("joint")]
                return float(mimic.get("multiplier", 1.0)) * held(src) + float(
                    mimic.get("offset", 0.0)
                )
            lim = joint.find("limit")
            return float(lim.get("lower", 0.0)) if lim is not None else 0.0

        def placement(link: str):
            """(chain frame, link pose in it, joints held) or None."""
            t, held_joints = np.eye(4), {}
            while link not in chain_frames:
                j = by_child.get(link)
                if j is None:
                    return None
                motion = np.eye(4)
                kind = j.get("type")
                if kind in ("prismatic", "revolute", "continuous"):
                    v = held(j)
                    held_joints[j.get("name")] = v
                    axis = _floats(
                        j.find("axis").get("xyz") if j.find("axis") is not None else None, "1 0 0"
                    )
                    axis = axis / np.linalg.norm(axis)
                    if kind == "prismatic":
                        motion[:3, 3] = v * axis
                    else:
                        k = np.array(
                            [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]
                        )
                        motion[:3, :3] = np.eye(3) + math.sin(v) * k + (1 - math.cos(v)) * k @ k
                elif kind != "fixed":
                    return None
                t = _origin(j.find("origin")) @ motion @ t
                link = j.find("parent").get("link")
            return link, t, held_joints

        self.elements = []  # dicts: link, frame, T (frame -> element), obj, pts (local, for AABBs)
        self.held_joints: dict[str, float] = {}
        for link_el in root.findall("link"):
            name = link_el.get("name")
            cols = link_el.findall("collision")
            if not cols:
                continue
            place = placement(name)
            if place is None:
                continue
            frame, t_link, held_joints = place
            self.held_joints.update(held_joints)
            for col in cols:
                shape = next(iter(col.find("geometry")))
                t_el = t_link @ _origin(col.find("origin"))
                if shape.tag == "mesh":
                    path = resolve_mesh(shape.get("filename"), urdf)
                    if path is None:
                        raise ValueError(f"link {name}: mesh {shape.get('filename')!r} not found")
                    mesh = trimesh.load(path, force="mesh")
                    mesh.apply_scale(_floats(shape.get("scale"), "1 1 1"))
                    hull = mesh.convex_hull
                    if abs(hull.volume - mesh.volume) <= 1e-3 * hull.volume:
                        # the mesh is its own convex hull: GJK / EPA, exact signed distances
                        v = np.asarray(hull.vertices, float)
                        f = np.asarray(hull.faces, np.int64)
                        flat = np.hstack([np.full((len(f), 1), 3), f]).ravel()
                        geom = fcl.Convex(v, len(f), flat)
                        self.convex_meshes.append(path.name)
                    else:
                        v = np.asarray(mesh.vertices, float)
                        geom = fcl.BVHModel()
                        geom.beginModel(len(v), len(mesh.faces))
                        geom.addSubModel(v, np.asarray(mesh.faces, np.int64))
                        geom.endModel()
                        self.bvh_meshes.append(path.name)
                    pts = v
                elif shape.tag == "box":
                    size = _floats(shape.get("size"), "0 0 0")
                    geom, pts = fcl.Box(*size), _box_corners(size / 2)
                elif shape.tag == "cylinder":
                    r, h = float(shape.get("radius")), float(shape.get("length"))
                    geom, pts = fcl.Cylinder(r, h), _box_corners(np.array([r, r, h / 2]))
                elif shape.tag == "sphere":
                    r = float(shape.get("radius"))
                    geom, pts = fcl.Sphere(r), _box_corners(np.full(3, r))
                else:
                    raise ValueError(f"link {name}: unsupported <{shape.tag}>")
                obj = fcl.CollisionObject(geom, fcl.Transform())
                self.elements.append(
                    {
                        "link": name,
                        "frame": frame,
                        "T": t_el,
                        "obj": obj,
                        "pts": np.asarray(pts, float),
                    }
                )
        self.links = list(dict.fromkeys(e["link"] for e in self.elements))
        missing = set(model.body_names) - set(self.links)
        if missing:
            raise ValueError(f"the judge has no geometry for the model's bodies {sorted(missing)}")

        # self pairs: the model's (by name); and the SRDF-disabled ones beyond adjacency
        self.pairs = [tuple(p) for p in model.pair_names()]
        disabled = {(a, b): rule for a, b, rule in model.info.get("disabled", [])}
        self.srdf_only = [p for p, rule in disabled.items() if rule == "srdf"]
        # the world
        self.world_objs, self.world_lo, self.world_hi, self.world_names = [], [], [], []
        for i, b in enumerate(world.boxes):
            rot, c, size = _rpy(*b["rpy"]), np.asarray(b["center"]), np.asarray(b["size"])
            corners = _box_corners(size / 2) @ rot.T + c
            self._add_world(fcl.Box(*size), rot, c, corners, f"box{i}")
        for i, s in enumerate(world.spheres):
            c, r = np.asarray(s["center"]), float(s["radius"])
            self._add_world(fcl.Sphere(r), np.eye(3), c, np.stack([c - r, c + r]), f"sphere{i}")
        for i, k in enumerate(world.capsules):
            a, b, r = np.asarray(k["a"]), np.asarray(k["b"]), float(k["radius"])
            axis = b - a
            length = float(np.linalg.norm(axis))
            z = axis / length
            x = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
            x /= np.linalg.norm(x)
            rot = np.stack([x, np.cross(z, x), z], axis=1)
            ends = np.stack([a - r, a + r, b - r, b + r])
            self._add_world(fcl.Capsule(r, length), rot, (a + b) / 2, ends, f"capsule{i}")
        if len(world.cloud_spheres):
            raise ValueError("the judge takes boxes, spheres and capsules, not point clouds")
        self.world_lo = np.array(self.world_lo).reshape(-1, 3)
        self.world_hi = np.array(self.world_hi).reshape(-1, 3)

        # element pairs: (i, j, kind) with kind 0 world (j: obstacle), 1 model pair, 2 srdf-only
        link_elems = {
            lk: [i for i, e in enumerate(self.elements) if e["link"] == lk] for lk in self.links
        }
        # the root's rigid body (frames before the first movable joint) never moves: checked
        # against the world once (`static_contacts`), not per configuration
        rigid_root = []
        for f in robot.chain._serial_frames:
            if f.joint.joint_type != "fixed" and rigid_root:
                break
            rigid_root.append(f.name)
        self.static = [i for i, e in enumerate(self.elements) if e["frame"] in rigid_root]
        wp, sp = [], []
        for i in range(len(self.elements)):
            for j in range(len(self.world_objs)):
                if i not in self.static:
                    wp.append((i, j))
        for kind, pairs in ((1, self.pairs), (2, self.srdf_only)):
            for a, b in pairs:
                for i in link_elems.get(a, []):
                    for j in link_elems.get(b, []):
                        sp.append((i, j, kind))
        self.world_pairs = np.array(wp, dtype=np.int64).reshape(-1, 2)
        self.self_pairs = np.array(sp, dtype=np.int64).reshape(-1, 3)
        self.frames = sorted({e["frame"] for e in self.elements}, key=chain_frames.index)
        self._memo: dict[bytes, tuple] = {}
        self.calls = 0

    def _add_world(self, geom, rot, center, pts, name) -> None:
        fcl = self.fcl
        self.world_objs.append(fcl.CollisionObject(geom, fcl.Transform(rot, center)))
        self.world_lo.append(pts.min(axis=0))
        self.world_hi.append(pts.max(axis=0))
        self.world_names.append(name)

    def static_contacts(self) -> list[tuple[str, float]]:
        """(label, signed distance [m]) of the root's links against each obstacle within the
        cutoff (they never move)."""
        fcl, out = self.fcl, []
        poses = self.element_poses(np.zeros((1, self.robot.dof)))[0]
        req = fcl.DistanceRequest(enable_signed_distance=True)
        for i in self.static:
            o = self.elements[i]["obj"]
            o.setTransform(fcl.Transform(poses[i, :3, :3], poses[i, :3, 3]))
            for j, w in enumerate(self.world_objs):
                d = fcl.distance(o, w, req, fcl.DistanceResult())
                if d < self.cutoff_m:
                    out.append((f"{self.elements[i]['link']} / {self.world_names[j]}", float(d)))
        return out

    def describe(self) -> dict:
        return {
            "checker": f"python-fcl {getattr(self.fcl, '__version__', '?')} signed distances "
            "(GJK/EPA on convex meshes and primitives)",
            "geometry": "the URDF's <collision> elements, each its own FCL object",
            "convex_meshes": self.convex_meshes,
            "bvh_meshes": self.bvh_meshes,
            "links": self.links,
            "held_joints": self.held_joints,
            "finger_opening": "each held joint at its lower limit (mimic joints follow)",
            "pairs": "ikml's collision model pairs (model.pairs, by link name): all pairs minus "
            "one rigid body, URDF-adjacent, SRDF-disabled",
            "pairs_checked": [list(p) for p in self.pairs],
            "srdf_only_pairs_diagnostic": [list(p) for p in self.srdf_only],
            "world": "every link against every obstacle; the root's rigid body (panda_link0) "
            "once per scene (it never moves; a scene where it touches an obstacle is refused)",
            "cutoff_m": self.cutoff_m,
        }

    def element_poses(self, q: np.ndarray) -> np.ndarray:
        """(B, E, 4, 4) every collision element's pose in the base frame."""
        q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))
        with torch.no_grad():
            fk = self.robot.chain.forward_kinematics(self.robot.full_q(q_t), end_only=False)
        b = q_t.shape[0]
        mats = {f: fk[f].get_matrix().double().expand(b, 4, 4).numpy() for f in self.frames}
        return np.stack([mats[e["frame"]] @ e["T"] for e in self.elements], axis=1)

    def check(self, q: np.ndarray) -> list[tuple]:
        """Per row of q (B, n): (distance_m, colliding, worst, srdf_only) with worst (label,
        depth_m) of the deepest contact or None, srdf_only the label of the deepest colliding
        SRDF-disabled pair or None (memoised by q)."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        out: list = [None] * len(q)
        todo = []
        for i, row in enumerate(q):
            if not np.isfinite(row).all():
                out[i] = (-math.inf, True, ("not a configuration (NaN)", math.inf), None)
                continue
            hit = self._memo.get(row.tobytes())
            if hit is None:
                todo.append(i)
            else:
                out[i] = hit
        if todo:
            poses = self.element_poses(q[todo])
            lo, hi = self._aabbs(poses)
            for k, i in enumerate(todo):
                res = self._check_one(poses[k], lo[k], hi[k])
                self._memo[q[i].tobytes()] = res
                out[i] = res
        return out

    def _aabbs(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        los, his = [], []
        for e, el in enumerate(self.elements):
            pts = (
                np.einsum("bij,kj->bki", poses[:, e, :3, :3], el["pts"]) + poses[:, e, None, :3, 3]
            )
            los.append(pts.min(axis=1))
            his.append(pts.max(axis=1))
        return np.stack(los, axis=1), np.stack(his, axis=1)  # (B, E, 3)

    def _check_one(self, poses, lo, hi) -> tuple:
        fcl = self.fcl
        self.calls += 1
        cut = self.cutoff_m
        wi, wj = self.world_pairs[:, 0], self.world_pairs[:, 1]
        gap_w = np.linalg.norm(
            np.maximum(0, np.maximum(self.world_lo[wj] - hi[wi], lo[wi] - self.world_hi[wj])),
            axis=1,
        )
        si, sj = self.self_pairs[:, 0], self.self_pairs[:, 1]
        gap_s = np.linalg.norm(np.maximum(0, np.maximum(lo[sj] - hi[si], lo[si] - hi[sj])), axis=1)
        posed = set()

        def obj(e):
            o = self.elements[e]["obj"]
            if e not in posed:
                o.setTransform(fcl.Transform(poses[e, :3, :3], poses[e, :3, 3]))
                posed.add(e)
            return o

        req = fcl.DistanceRequest(enable_signed_distance=True)
        best, worst, srdf_hit, srdf_d = cut, None, None, 0.0
        for p in np.flatnonzero(gap_w < cut):
            i, j = wi[p], wj[p]
            d = fcl.distance(obj(i), self.world_objs[j], req, fcl.DistanceResult())
            if d < best:
                best = d
                worst = (f"{self.elements[i]['link']} / {self.world_names[j]}", -d)
        for p in np.flatnonzero(gap_s < cut):
            i, j, kind = self.self_pairs[p]
            d = fcl.distance(obj(i), obj(j), req, fcl.DistanceResult())
            if kind == 2:
                if d < srdf_d:
                    srdf_d = d
                    srdf_hit = f"{self.elements[i]['link']} / {self.elements[j]['link']}"
                continue
            if d < best:
                best = d
                worst = (f"{self.elements[i]['link']} / {self.elements[j]['link']}", -d)
        colliding = best < 0
        return (float(best), bool(colliding), worst if colliding else None, srdf_hit)


# --------------------------------------------------------------------------- scenes and targets
def random_world(rng: np.random.Generator) -> dict:
    """The table and 4-8 boxes in the Panda's workspace (0.3-0.8 m out, 0-0.8 m up, any yaw;
    none within 0.2 m of the base's vertical axis), as `World`'s keyword arguments."""
    boxes = [dict(TABLE)]
    for _ in range(int(rng.integers(4, 9))):
        while True:
            size = rng.uniform(0.04, 0.30, 3)
            r, phi = rng.uniform(0.3, 0.8), rng.uniform(-math.pi, math.pi)
            on_table = rng.random() < 0.5
            z = size[2] / 2 - 0.01 if on_table else rng.uniform(0.1, 0.8)
            center = [r * math.cos(phi), r * math.sin(phi), z]
            if r - float(np.linalg.norm(size[:2])) / 2 >= 0.2:
                break
        boxes.append(
            {
                "center": [float(c) for c in center],
                "size": [float(s) for s in size],
                "rpy": [0.0, 0.0, float(rng.uniform(-math.pi, math.pi))],
            }
        )
    return {"boxes": boxes}


def scene_targets(robot, judge: ExactJudge, n: int, seed: int, chunk: int = 512):
    """n joint vectors uniform in the limits that the judge finds collision-free, (n, 7), and
    the share of draws that were."""
    gen = torch.Generator().manual_seed(seed)
    kept, drawn = [], 0
    while sum(len(k) for k in kept) < n:
        q = robot.sample_q(chunk, gen).numpy()
        drawn += chunk
        free = np.array([not c for _, c, _, _ in judge.check(q)])
        kept.append(q[free])
        if drawn >= 200 * n + 20 * chunk and sum(len(k) for k in kept) < n:
            raise RuntimeError(f"the scene leaves too few free configurations: {drawn} drawn")
    qs = np.concatenate(kept)
    return qs[:n], float(len(qs) / drawn)


# --------------------------------------------------------------------------- measurements
def solved(robot, q: np.ndarray, poses: torch.Tensor):
    """(ok (B,), err_mm (B,), rot_rad (B,)) by ikml's float64 FK, within the limits."""
    q = np.asarray(q, dtype=np.float64)
    finite = np.isfinite(q).all(axis=1)
    q_t = torch.as_tensor(np.where(finite[:, None], q, 0.0))
    err_m, rot = IKProblem(robot, poses).errors(q_t)
    inside = robot.within_limits(q_t, tol_rad=1e-9)
    ok = (err_m * 1000 < POS_TOL_MM) & (rot < ROT_TOL_RAD) & inside
    return ok.numpy() & finite, err_m.numpy() * 1000, rot.numpy()


def batched(robot, poses, seed: int, **kw):
    """One ``ikml.solve`` call on every target: (IKResult, seconds, the best of REPEATS)."""

    def call():
        return ikml.solve(poses, method="lm", robot=robot, rot_tol_deg=ROT_TOL_DEG, seed=seed, **kw)

    call()  # warm: compile, caches, the scene
    best, res = math.inf, None
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        res = call()
        best = min(best, time.perf_counter() - t0)
    return res, best


def single_in_turns(ik_plain, ik_aware, mats: np.ndarray):
    """Each target one call, plain then aware in turns (drift cancels): (q_plain, q_aware,
    success_aware, dist_aware, t_plain (B,), t_aware (B,))."""
    ik_plain(mats[:1])
    ik_aware(mats[:1])
    b = len(mats)
    qp, qa = np.empty((b, 7)), np.empty((b, 7))
    sa, da = np.empty(b, bool), np.empty(b)
    tp, ta = np.empty(b), np.empty(b)
    for i in range(b):
        t = mats[i : i + 1]
        t0 = time.perf_counter()
        op = ik_plain(t, seed=i)
        t1 = time.perf_counter()
        oa = ik_aware(t, seed=i)
        t2 = time.perf_counter()
        qp[i], qa[i], sa[i], da[i] = op.q[0], oa.q[0], oa.success[0], oa.min_distance_m[0]
        tp[i], ta[i] = t1 - t0, t2 - t1
    return qp, qa, sa, da, tp, ta


def run_scene(args, robot, scene: dict, load: str) -> tuple[dict, dict]:
    """One scene under one load: (row, details for the notes)."""
    world, judge, poses = scene["world"], scene["judge"], scene["poses"]
    n = len(poses)
    aware_kw = dict(world=world, self_collision=True, collision_margin_m=args.margin_m)
    res_p, t_p = batched(robot, poses, args.seed)
    res_a, t_a = batched(robot, poses, args.seed, **aware_kw)
    q_p, q_a = res_p.q.double().numpy(), res_a.q.double().numpy()
    ok_p, _, _ = solved(robot, q_p, poses)
    ok_a_fk, err_a, rot_a = solved(robot, q_a, poses)
    claim_a = res_a.success.numpy().astype(bool)  # aware: reached AND sphere-model free
    dist_a = res_a.min_distance_m.double().numpy()
    ex_p, ex_a = judge.check(q_p), judge.check(q_a)
    col_p = np.array([c for _, c, _, _ in ex_p])
    col_a = np.array([c for _, c, _, _ in ex_a])
    false_a = claim_a & col_a
    # the same two timings on the targets aware lm solves: what the misses (every restart
    # spent) add to its time
    if claim_a.all() or not claim_a.any():
        t_p_ok, t_a_ok, n_ok = t_p, t_a, n
    else:
        sub = poses[torch.as_tensor(claim_a)]
        _, t_p_ok = batched(robot, sub, args.seed)
        _, t_a_ok = batched(robot, sub, args.seed, **aware_kw)
        n_ok = len(sub)

    m = min(args.n_single, n) if args.n_single else n
    mats = poses[:m].numpy()
    ik_plain = ikml.IK("lm", robot=robot, rot_tol_deg=ROT_TOL_DEG)
    ik_aware = ikml.IK("lm", robot=robot, rot_tol_deg=ROT_TOL_DEG, **aware_kw)
    qs_p, qs_a, claim_s, _, tp, ta = single_in_turns(ik_plain, ik_aware, mats)
    ok_sp, _, _ = solved(robot, qs_p, poses[:m])
    col_sp = np.array([c for _, c, _, _ in judge.check(qs_p)])
    col_sa = np.array([c for _, c, _, _ in judge.check(qs_a)])
    false_s = claim_s & col_sa

    p50 = lambda x: float(np.percentile(x, 50) * 1e6)  # noqa: E731
    p99 = lambda x: float(np.percentile(x, 99) * 1e6)  # noqa: E731
    share = lambda a, b: float(a.sum() / b.sum()) if b.sum() else math.nan  # noqa: E731
    row = {
        "scene": scene["name"],
        "load": load,
        "n": n,
        "n_single": m,
        "free_share_of_draws": scene["free_share"],
        # targets whose (exact-free) witness the sphere model calls colliding: its conservatism
        "witness_sphere_colliding": scene["witness_sphere_colliding"],
        "plain_success": float(ok_p.mean()),
        "plain_colliding_share": share(ok_p & col_p, ok_p),
        "aware_success": float(claim_a.mean()),
        "aware_success_exact_free": float((ok_a_fk & ~col_a).mean()),
        "aware_false_claims": int(false_a.sum()),
        "aware_srdf_only_collisions": int(sum(s is not None for _, _, _, s in ex_a)),
        "witness_srdf_only_collisions": scene["witness_srdf_only"],
        "single_plain_success": float(ok_sp.mean()),
        "single_plain_colliding_share": share(ok_sp & col_sp, ok_sp),
        "single_aware_success": float(claim_s.mean()),
        "single_aware_false_claims": int(false_s.sum()),
        "us_batch_plain": t_p / n * 1e6,
        "us_batch_aware": t_a / n * 1e6,
        "x_batch": t_a / t_p,
        "n_solved": int(n_ok),
        "us_batch_plain_solved": t_p_ok / n_ok * 1e6,
        "us_batch_aware_solved": t_a_ok / n_ok * 1e6,
        "x_batch_solved": t_a_ok / t_p_ok,
        "us_single_plain_p50": p50(tp),
        "us_single_plain_p99": p99(tp),
        "us_single_aware_p50": p50(ta),
        "us_single_aware_p99": p99(ta),
        "x_single_p50": p50(ta) / p50(tp),
        "x_single_p99": p99(ta) / p99(tp),
        "_t_batch": (t_p, t_a, t_p_ok, t_a_ok),
        "_t_single": (tp, ta),
    }
    miss = ~claim_a
    ex_dist = np.array([d for d, _, _, _ in ex_a])
    edge = claim_a & (dist_a < 0.002)  # claimed at the sphere model's boundary (within 2 mm)
    missed_s = ~claim_s
    details = {
        "claims": {
            # how close the claimed successes come: the sphere model's and the judge's distance
            "dist_sphere_mm_min": float(dist_a[claim_a].min() * 1e3) if claim_a.any() else None,
            "dist_exact_mm_min": float(ex_dist[claim_a].min() * 1e3) if claim_a.any() else None,
            "within_2mm_of_spheres": int(edge.sum()),
            "their_dist_exact_mm_min": float(ex_dist[edge].min() * 1e3) if edge.any() else None,
        },
        "single_time_us": {
            "aware_solved_mean": float(ta[~missed_s].mean() * 1e6) if (~missed_s).any() else None,
            "aware_missed_mean": float(ta[missed_s].mean() * 1e6) if missed_s.any() else None,
            "aware_missed": int(missed_s.sum()),
        },
        "misses": {
            "count": int(miss.sum()),
            "pose_not_reached": int((miss & ~ok_a_fk).sum()),
            "reached_but_sphere_colliding": int((miss & ok_a_fk).sum()),
            "dist_sphere_m_p50": _p50(dist_a[miss]),
            "dist_exact_m_p50": _p50(ex_dist[miss]),
            "err_mm_p50": _p50(err_a[miss]),
            "rot_deg_p50": _p50(np.degrees(rot_a[miss])),
            "worst": [
                {
                    "index": int(i),
                    "dist_sphere_m": float(dist_a[i]),
                    "dist_exact_m": float(ex_dist[i]),
                    "err_mm": float(err_a[i]),
                    "rot_deg": float(np.degrees(rot_a[i])),
                }
                for i in np.flatnonzero(miss)[np.argsort(-err_a[miss])][: args.show]
            ],
        },
        "false_claims": [
            {
                "index": int(i),
                "q": q_a[i].tolist(),
                "pair": ex_a[i][2][0],
                "depth_mm": ex_a[i][2][1] * 1e3,
                "dist_sphere_m": float(dist_a[i]),
                "err_mm": float(err_a[i]),
            }
            for i in np.flatnonzero(false_a)
        ]
        + [
            {
                "index": int(i),
                "single": True,
                "q": qs_a[i].tolist(),
                "pair": judge.check(qs_a[i : i + 1])[0][2][0],
                "depth_mm": judge.check(qs_a[i : i + 1])[0][2][1] * 1e3,
            }
            for i in np.flatnonzero(false_s)
        ],
        "plain_colliding_pairs": _count([ex_p[i][2][0] for i in np.flatnonzero(ok_p & col_p)]),
        "aware_srdf_only_pairs": _count([x[3] for x in ex_a if x[3] is not None]),
        "witness_srdf_only_pairs": scene["witness_srdf_only_pairs"],
    }
    return row, details


def _p50(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def _count(labels: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for lab in labels:
        key = (
            lab.split(" / ")[0]
            + " / "
            + (
                "world"
                if any(w in lab for w in ("box", "sphere", "capsule"))
                else lab.split(" / ")[1]
            )
        )
        out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _pooled_share(rows: list[dict]) -> float:
    """single plain lm: colliding successes over successes, pooled over the scenes."""
    ok = sum(r["single_plain_success"] * r["n_single"] for r in rows)
    col = sum(
        r["single_plain_colliding_share"] * r["single_plain_success"] * r["n_single"]
        for r in rows
        if r["single_plain_success"] > 0
    )
    return col / ok if ok else math.nan


def overall(rows: list[dict], load: str) -> dict:
    """The scenes pooled: shares over all targets, times summed, single p50/p99 over every
    target's own time."""
    mine = [r for r in rows if r["load"] == load]
    n = sum(r["n"] for r in mine)
    m = sum(r["n_single"] for r in mine)
    w = lambda k: sum(r[k] * r["n"] for r in mine) / n  # noqa: E731
    ws = lambda k: sum(r[k] * r["n_single"] for r in mine) / m  # noqa: E731
    plain_ok = sum(r["plain_success"] * r["n"] for r in mine)
    plain_col = sum(
        r["plain_colliding_share"] * r["plain_success"] * r["n"]
        for r in mine
        if r["plain_success"] > 0
    )
    t_p = sum(r["_t_batch"][0] for r in mine)
    t_a = sum(r["_t_batch"][1] for r in mine)
    t_p_ok = sum(r["_t_batch"][2] for r in mine)
    t_a_ok = sum(r["_t_batch"][3] for r in mine)
    n_ok = sum(r["n_solved"] for r in mine)
    tp = np.concatenate([r["_t_single"][0] for r in mine])
    ta = np.concatenate([r["_t_single"][1] for r in mine])
    return {
        "scene": "overall",
        "load": load,
        "n": n,
        "n_single": m,
        "free_share_of_draws": w("free_share_of_draws"),
        "witness_sphere_colliding": w("witness_sphere_colliding"),
        "plain_success": plain_ok / n,
        "plain_colliding_share": plain_col / plain_ok if plain_ok else math.nan,
        "aware_success": w("aware_success"),
        "aware_success_exact_free": w("aware_success_exact_free"),
        "aware_false_claims": sum(r["aware_false_claims"] for r in mine),
        "aware_srdf_only_collisions": sum(r["aware_srdf_only_collisions"] for r in mine),
        "single_plain_success": ws("single_plain_success"),
        "single_plain_colliding_share": _pooled_share(mine),
        "single_aware_success": ws("single_aware_success"),
        "single_aware_false_claims": sum(r["single_aware_false_claims"] for r in mine),
        "us_batch_plain": t_p / n * 1e6,
        "us_batch_aware": t_a / n * 1e6,
        "x_batch": t_a / t_p,
        "n_solved": n_ok,
        "us_batch_plain_solved": t_p_ok / n_ok * 1e6,
        "us_batch_aware_solved": t_a_ok / n_ok * 1e6,
        "x_batch_solved": t_a_ok / t_p_ok,
        "us_single_plain_p50": float(np.percentile(tp, 50) * 1e6),
        "us_single_plain_p99": float(np.percentile(tp, 99) * 1e6),
        "us_single_aware_p50": float(np.percentile(ta, 50) * 1e6),
        "us_single_aware_p99": float(np.percentile(ta, 99) * 1e6),
        "x_single_p50": float(np.percentile(ta, 50) / np.percentile(tp, 50)),
        "x_single_p99": float(np.percentile(ta, 99) / np.percentile(tp, 99)),
    }


# --------------------------------------------------------------------------- printing
def print_table(rows: list[dict]) -> None:
    head = (
        f"{'scene':12s} {'load':5s} {'n':>5s} {'plain ok':>8s} {'plain col':>9s} "
        f"{'aware ok':>8s} {'false':>5s} {'sgl ok':>6s} {'sgl fls':>7s} {'us plain':>8s} "
        f"{'us aware':>8s} {'x batch':>7s} {'x solved':>8s} {'p50 plain':>9s} {'p50 aware':>9s} "
        f"{'p99 plain':>9s} {'p99 aware':>9s} {'x p50':>6s} {'x p99':>6s}"
    )
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        print(
            f"{r['scene']:12s} {r['load']:5s} {r['n']:>5d} {r['plain_success']:>8.3f} "
            f"{r['plain_colliding_share']:>9.3f} {r['aware_success']:>8.3f} "
            f"{r['aware_false_claims']:>5d} {r['single_aware_success']:>6.3f} "
            f"{r['single_aware_false_claims']:>7d} {r['us_batch_plain']:>8.1f} "
            f"{r['us_batch_aware']:>8.1f} {r['x_batch']:>7.2f} {r['x_batch_solved']:>8.2f} "
            f"{r['us_single_plain_p50']:>9.1f} "
            f"{r['us_single_aware_p50']:>9.1f} {r['us_single_plain_p99']:>9.1f} "
            f"{r['us_single_aware_p99']:>9.1f} {r['x_single_p50']:>6.2f} {r['x_single_p99']:>6.2f}"
        )
    print(
        f"goals: false claims {GOAL_FALSE_CLAIMS}, x batch <= {GOAL_X_BATCH:g}, "
        f"x p50 (single) <= {GOAL_X_SINGLE_P50:g}. plain col: share of plain lm's successes the "
        "exact judge finds colliding; aware ok: ikml's own success (reached and sphere-model "
        "free); false: aware successes the judge finds colliding; x solved: x batch on the "
        "targets aware lm solves; sgl: ikml.IK one target a call"
    )


def print_anchors(rows: list[dict]) -> None:
    print("\nanchors (published, their hardware; not measured here) beside ours (this CPU):")
    for a in ANCHORS:
        fig = (
            f"{a['us_per_target']:.1f} us/target ({a['ms_per_batch']} ms per 100)"
            if "us_per_target" in a
            else f"{a['ms_per_solve'][0]:g}-{a['ms_per_solve'][1]:g} ms a solve"
            if "ms_per_solve" in a
            else "-"
        )
        print(f"  {a['name']:10s} {fig:34s} {a['what']} [{a['hardware']}]")
    for r in rows:
        if r["scene"] == "overall":
            print(
                f"  {'ikml lm':10s} {r['us_batch_aware']:.1f} us/target batched, "
                f"{r['us_single_aware_p50'] / 1e3:.3f} ms p50 / "
                f"{r['us_single_aware_p99'] / 1e3:.3f} ms p99 one target a call "
                f"[{r['load']}, this CPU]"
            )


def print_notes(rows: list[dict], details: dict, args) -> None:
    print()
    for r in rows:
        tag = f"{r['scene']} [{r['load']}]"
        if r["scene"] == "overall":
            for key, goal, what in (
                ("x_batch", GOAL_X_BATCH, "batched"),
                ("x_single_p50", GOAL_X_SINGLE_P50, "single p50"),
            ):
                if r[key] > goal:
                    print(f"{tag}: {what} aware / plain {r[key]:.2f}x > {goal:g}x")
            print(
                f"{tag}: on the {r['n_solved']} targets aware lm solves, batched "
                f"{r['us_batch_aware_solved']:.1f} vs {r['us_batch_plain_solved']:.1f} us/target: "
                f"{r['x_batch_solved']:.2f}x (the {r['n'] - r['n_solved']} misses spend every "
                "restart)"
            )
            continue
        if r["load"] != "quiet":
            continue  # the answers are the same under load: one note per scene
        d = details[r["scene"]]["misses"]
        if d["count"]:
            print(
                f"{tag}: aware lm misses {d['count']} of {r['n']} ({d['pose_not_reached']} pose "
                f"not reached, {d['reached_but_sphere_colliding']} reached but colliding by the "
                f"spheres; {r['witness_sphere_colliding']:.3f} of the witnesses collide by the "
                f"spheres): median sphere distance {d['dist_sphere_m_p50'] * 1e3:.1f} mm, exact "
                f"{d['dist_exact_m_p50'] * 1e3:.1f} mm, pose error {d['err_mm_p50']:.3g} mm / "
                f"{d['rot_deg_p50']:.3g} deg"
            )
            for w in d["worst"]:
                print(
                    f"    target {w['index']}: sphere {w['dist_sphere_m'] * 1e3:+.1f} mm, exact "
                    f"{w['dist_exact_m'] * 1e3:+.1f} mm, error {w['err_mm']:.3g} mm "
                    f"{w['rot_deg']:.3g} deg"
                )
        c, st = details[r["scene"]]["claims"], details[r["scene"]]["single_time_us"]
        if c["dist_exact_mm_min"] is not None:
            print(
                f"{tag}: aware claims come to {c['dist_sphere_mm_min']:.2f} mm by the spheres, "
                f"{c['dist_exact_mm_min']:.2f} mm exactly; {c['within_2mm_of_spheres']} within "
                "2 mm of the spheres"
                + (
                    f" (exactly >= {c['their_dist_exact_mm_min']:.2f} mm)"
                    if c["within_2mm_of_spheres"]
                    else ""
                )
            )
        if st["aware_missed"]:
            print(
                f"{tag}: ikml.IK aware: {st['aware_missed']} missed, {st['aware_missed_mean']:.0f} "
                f"us a call on them vs {st['aware_solved_mean']:.0f} us on the solved (the p99)"
            )
        if r["aware_srdf_only_collisions"] or r["witness_srdf_only_collisions"]:
            top = ", ".join(
                f"{k} {v}"
                for k, v in list(details[r["scene"]]["aware_srdf_only_pairs"].items())[:3]
            )
            print(
                f"{tag}: {r['aware_srdf_only_collisions']} aware answers ({top}) and "
                f"{r['witness_srdf_only_collisions']} witnesses collide on a pair the SRDF "
                "disables (not counted)"
            )
        pairs = details[r["scene"]]["plain_colliding_pairs"]
        if pairs:
            top = ", ".join(f"{k} {v}" for k, v in list(pairs.items())[:4])
            print(f"{tag}: plain lm's colliding successes: {top}")
        for f in details[r["scene"]]["false_claims"]:
            print(
                f"{tag}: FALSE CLAIM{' (single)' if f.get('single') else ''} target "
                f"{f['index']}: {f['pair']} penetrates {f['depth_mm']:.2f} mm (sphere model "
                f"{f.get('dist_sphere_m', math.nan) * 1e3:+.2f} mm) at q = "
                f"{np.array2string(np.asarray(f['q']), precision=4, separator=', ')}"
            )


# --------------------------------------------------------------------------- the run
def build_scenes(args, robot, model) -> list[dict]:
    names = [s for s in args.scenes.split(",") if s]
    worlds = [(name, as_world(name)) for name in names]
    for k in range(args.n_random):
        rng = np.random.default_rng([args.seed, 1000 + k])
        worlds.append((f"random{k}", World(**random_world(rng))))
    per = max(1, args.n // len(worlds))
    scenes = []
    sphere_scene_kw = dict(self_collision=True, collision_margin_m=0.0)
    for i, (name, world) in enumerate(worlds):
        t0 = time.perf_counter()
        judge = ExactJudge(robot, model, world, args.cutoff_m)
        # panda_link0 is static: a scene where it touches an obstacle has no free configuration
        touching = [(lab, d) for lab, d in judge.static_contacts() if d < 0]
        if touching:
            raise RuntimeError(f"scene {name}: the robot's base touches {touching}")
        qs, share = scene_targets(robot, judge, per, args.seed + 17 * i)
        srdf = [x[3] for x in judge.check(qs) if x[3] is not None]
        sc = collision_scene(robot, robot, world, **sphere_scene_kw)
        witness_d = sc.host_distances(qs)
        scenes.append(
            {
                "name": name,
                "world": world,
                "judge": judge,
                "q_witness": qs,
                "poses": robot.fk_pose(torch.as_tensor(qs)),
                "free_share": share,
                "witness_sphere_colliding": float((witness_d < 0).mean()),
                "witness_sphere_dist_m_min": float(witness_d.min()),
                "obstacles": len(world),
                "witness_srdf_only": len(srdf),
                "witness_srdf_only_pairs": _count(srdf),
            }
        )
        print(
            f"  scene {name}: {len(world)} obstacles, {per} targets ({share:.2f} of uniform draws "
            f"exactly free, {scenes[-1]['witness_sphere_colliding']:.3f} of the witnesses "
            f"colliding by the spheres) in {time.perf_counter() - t0:.1f} s",
            flush=True,
        )
    return scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000, help="targets over all scenes")
    parser.add_argument("--n-random", type=int, default=3, help="random-box scenes")
    parser.add_argument("--scenes", default=",".join(CONF_SCENES), help="conf/world scenes")
    parser.add_argument(
        "--n-single", type=int, default=0, help="targets per scene for ikml.IK one a call (0: all)"
    )
    parser.add_argument("--margin-m", type=float, default=0.0, help="aware: collision_margin_m")
    parser.add_argument(
        "--cutoff-m",
        type=float,
        default=0.05,
        help="the judge's distances are exact below this [m]",
    )
    parser.add_argument("--show", type=int, default=3, help="worst misses listed per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-hog", action="store_true", help="skip the run with a core hog")
    parser.add_argument("--quick", action="store_true", help="a tiny run: a smoke test")
    parser.add_argument("--out", default="outputs/benchmarks/bench_collision.json")
    args = parser.parse_args()
    if args.quick:
        args.n, args.n_random = 60, 1

    robot = panda_tcp()
    model = collision_model(robot)
    print(
        f"{robot.name}: {model.n_bodies} bodies, {model.n_spheres} spheres, "
        f"{len(model.pairs)} self pairs; building scenes",
        flush=True,
    )
    scenes = build_scenes(args, robot, model)

    rows, details = [], {}
    for load in ("quiet",) if args.no_hog else ("quiet", "hog"):
        with core_hog(load == "hog"):
            for sc in scenes:
                row, det = run_scene(args, robot, sc, load)
                rows.append(row)
                details.setdefault(sc["name"], det)
                print(f"  [{load}] {sc['name']}: done", flush=True)
        rows.append(overall(rows, load))
    order = {s["name"]: i for i, s in enumerate(scenes)} | {"overall": len(scenes)}
    rows.sort(key=lambda r: (order[r["scene"]], r["load"] != "quiet"))
    print_table(rows)
    print_anchors(rows)
    print_notes(rows, details, args)

    judge0 = scenes[0]["judge"]
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "ikml": getattr(ikml, "__version__", None),
        "args": vars(args),
        "robot": {
            **PANDA,
            "dof": robot.dof,
            "hash": robot.hash,
            "package_version": robot.source.get("package_version"),
        },
        "model": {
            "bodies": list(model.body_names),
            "spheres": model.n_spheres,
            "pairs": model.info.get("pairs"),
            "tol_m": model.info["options"]["tol_m"],
            "held_joints": model.info.get("held_joints"),
        },
        "judge": judge0.describe(),
        "success": f"< {POS_TOL_MM} mm and < {ROT_TOL_RAD} rad by ikml's FK, within the limits; "
        "aware: ikml's own flag (also sphere-model collision-free at margin_m)",
        "timing": f"batched: one ikml.solve per scene, best of {REPEATS} after a warm call; "
        "single: ikml.IK one target a call, plain and aware in turns",
    }
    skip = ("world", "judge", "q_witness", "poses")
    scene_meta = [
        {k: v for k, v in s.items() if k not in skip} | {"world": _world_doc(s["world"])}
        for s in scenes
    ]
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    out = Path(args.out)
    write_result(
        out,
        {
            "meta": meta,
            "scenes": scene_meta,
            "rows": clean,
            "details": details,
            "anchors": ANCHORS,
            "goals": {
                "false_claims": GOAL_FALSE_CLAIMS,
                "x_batch_max": GOAL_X_BATCH,
                "x_single_p50_max": GOAL_X_SINGLE_P50,
            },
        },
    )
    print(f"\nwrote {out}")


def _world_doc(world: World) -> dict:
    lst = lambda items: [{k: np.asarray(v).tolist() for k, v in it.items()} for it in items]  # noqa: E731
    return {
        "boxes": lst(world.boxes),
        "spheres": lst(world.spheres),
        "capsules": lst(world.capsules),
    }


if __name__ == "__main__":
    main()
