"""The collision model (`ikml.collision`): conservative sphere fits (every sampled point of every
collision solid, drawn here with other seeds and samplers than the fit's, lies within tol of the
spheres), bodies and carriers, self-collision pairs by rule (adjacent, SRDF, always/never by
sampling), the cache, torch FK of the spheres against pytorch-kinematics, and the iiwa7's DH
model covering its links."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from conftest import installed, needs_robots

import ikml.collision.build as cb
import ikml.collision.model as cm
from ikml.collision import (
    CollisionModel,
    build_collision_model,
    capsule_spheres,
    fit_link,
    link_geometries,
    union_distance,
)
from ikml.collision.srdf import parse_srdf
from ikml.robot import from_dh, from_urdf, load_robot
from ikml.robot.transforms import homogeneous, rot_x, rot_y, rot_z

TOL = 0.002
needs_trimesh = pytest.mark.skipif(
    not installed("trimesh"), reason="trimesh is not installed: pip install -e '.[collision]'"
)

LIM = 'effort="1" velocity="1"'


def _col(shape: str, xyz: str = "0 0 0", rpy: str = "0 0 0") -> str:
    return f'<collision><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{shape}</geometry></collision>'


def _joint(
    name: str, kind: str, parent: str, child: str, xyz: str = "0 0 0", rest: str = ""
) -> str:
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}"/>{rest}</joint>'
    )


def _toy_urdf(mesh: bool = False, box_z: float = 0.1) -> str:
    """A 3-joint arm of primitives: a box base, a cylinder + sphere link, a rotated box +
    cylinder link (fixed to a mount without geometry after joint 2) with a 0.25 m ball round
    joint 2 (always into the base), a box link that folds back onto link 1, a tool body on a
    fixed frame past the end link, two fingers (one a mimic) past the last movable joint, a cover
    fixed to link 1 (always into the base), a perch on the base out of reach (never hit), a link
    on a revolute branch off link 1 (not a body)."""
    extra = (
        _col('<mesh filename="cube.obj" scale="2 1 0.5"/>', "0 0 0.31", "0.2 0 0") if mesh else ""
    )
    finger = _col('<box size="0.01 0.01 0.04"/>', "0 0 0.02")

    def rev(lo: float, hi: float, axis: str) -> str:
        return f'<axis xyz="{axis}"/><limit lower="{lo}" upper="{hi}" {LIM}/>'

    links = {
        "base": _col(f'<box size="0.3 0.2 {box_z}"/>', f"0 0 {box_z / 2}"),
        "l1": _col('<cylinder radius="0.05" length="0.3"/>', "0 0 0.15")
        + _col('<sphere radius="0.06"/>', "0 0 0.3"),
        "l2_mount": "",
        "l2": _col('<box size="0.06 0.05 0.25"/>', "0 0 0.125", "0.3 0.2 0.1")
        + _col('<cylinder radius="0.03" length="0.12"/>', "0 0 0.25", "1.5707963267948966 0 0")
        + _col('<sphere radius="0.25"/>'),
        "l3": _col('<box size="0.04 0.04 0.3"/>', "0 0 0.15") + extra,
        "tool": "",
        "tool_body": _col('<sphere radius="0.02"/>', "0 0 0.02"),
        "finger_l": finger,
        "finger_r": finger,
        "cover": _col('<box size="0.02 0.1 0.1"/>'),
        "perch": _col('<sphere radius="0.03"/>'),
        "side": _col('<sphere radius="0.02"/>'),
    }
    joints = [
        _joint("j1", "revolute", "base", "l1", rest=rev(-2, 2, "0 0 1")),
        _joint("j2", "revolute", "l1", "l2_mount", "0 0 0.3", rev(-1.5, 1.5, "0 1 0")),
        _joint("mount_joint", "fixed", "l2_mount", "l2"),
        _joint("j3", "revolute", "l2", "l3", "0 0 0.25", rev(-2.8, 2.8, "0 1 0")),
        _joint("tool_joint", "fixed", "l3", "tool", "0 0 0.3"),
        _joint("tool_body_joint", "fixed", "tool", "tool_body").replace(
            '<origin xyz="0 0 0"/>', '<origin xyz="0 0.01 0" rpy="0.4 0 0"/>'
        ),
        _joint(
            "finger_l_joint", "prismatic", "l3", "finger_l", "0 0 0.3", rev(0.01, 0.04, "0 1 0")
        ),
        _joint(
            "finger_r_joint",
            "prismatic",
            "l3",
            "finger_r",
            "0 0 0.3",
            rev(-0.04, -0.01, "0 1 0") + '<mimic joint="finger_l_joint" multiplier="-1"/>',
        ),
        _joint("cover_joint", "fixed", "l1", "cover", "0.06 0 0.1"),
        _joint("perch_joint", "fixed", "base", "perch", "0 -0.6 0.05"),
        _joint("side_joint", "revolute", "l1", "side", "0.1 0 0.1", rev(-1, 1, "0 0 1")),
    ]
    body = "\n".join(f'  <link name="{k}">{v}</link>' for k, v in links.items())
    return (
        f'<?xml version="1.0"?>\n<robot name="toy">\n{body}\n  '
        + "\n  ".join(joints)
        + "\n</robot>\n"
    )


CUBE_OBJ = "\n".join(
    [f"v {x} {y} {z}" for x in (-0.01, 0.01) for y in (-0.01, 0.01) for z in (-0.01, 0.01)]
    + [f"f {a} {b} {c}" for a, b, c in [
        (1, 3, 4), (1, 4, 2), (5, 6, 8), (5, 8, 7), (1, 2, 6), (1, 6, 5),
        (3, 7, 8), (3, 8, 4), (1, 5, 7), (1, 7, 3), (2, 4, 8), (2, 8, 6),
    ]]
)  # fmt: skip


def _toy(tmp_path: Path, **kw):
    path = tmp_path / "toy.urdf"
    path.write_text(_toy_urdf(**kw))
    (tmp_path / "cube.obj").write_text(CUBE_OBJ + "\n")
    return from_urdf(path, end_link="tool"), path


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    folder = tmp_path_factory.mktemp("toy")
    robot, path = _toy(folder)
    model = build_collision_model(robot, root=folder / "root", pair_samples=4000)
    return robot, path, model


# ----------------------------------------------------------------------------- samplers
def _origin(xyz=(0, 0, 0), rpy=(0, 0, 0)) -> np.ndarray:
    r, p, y = rpy
    return homogeneous(rot_z(y) @ rot_y(p) @ rot_x(r), xyz)


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def _box_points(size, n: int, rng) -> np.ndarray:
    """Uniform on the surface (faces by area) and inside a box centred at 0."""
    half = np.asarray(size, float) / 2
    inner = rng.uniform(-half, half, (n, 3))
    area = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    axis = rng.choice(3, n, p=area / area.sum())
    surf = rng.uniform(-half, half, (n, 3))
    surf[np.arange(n), axis] = rng.choice([-1, 1], n) * half[axis]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    return np.concatenate([inner, surf, corners])


def _cylinder_points(radius: float, length: float, n: int, rng) -> np.ndarray:
    a = rng.uniform(0, 2 * math.pi, n)
    side = np.column_stack(
        [radius * np.cos(a), radius * np.sin(a), rng.uniform(-length / 2, length / 2, n)]
    )
    rho = radius * np.sqrt(rng.random(n))
    b = rng.uniform(0, 2 * math.pi, n)
    caps = np.column_stack([rho * np.cos(b), rho * np.sin(b), rng.choice([-1, 1], n) * length / 2])
    rho = radius * np.sqrt(rng.random(n))
    inner = np.column_stack(
        [rho * np.cos(b), rho * np.sin(b), rng.uniform(-length / 2, length / 2, n)]
    )
    rim = np.column_stack(
        [radius * np.cos(a), radius * np.sin(a), np.sign(a - math.pi) * length / 2]
    )
    return np.concatenate([side, caps, inner, rim])


def _sphere_points(radius: float, n: int, rng) -> np.ndarray:
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.concatenate([radius * u, radius * rng.random((n, 1)) ** (1 / 3) * u])


def _inside_mesh(points: np.ndarray, tri: np.ndarray, rng) -> np.ndarray:
    """Parity of a ray in a random direction (Moller-Trumbore): an inside test of a closed mesh
    independent of the fitter's (z scan lines)."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = np.einsum("fi,fi->f", e1, h)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
    count = np.zeros(len(points), int)
    for s in range(0, len(points), 2000):
        p = points[s : s + 2000, None, :] - v0[None]
        u = np.einsum("nfi,fi->nf", p, h) * inv
        qv = np.cross(p, e1[None])
        v = np.einsum("i,nfi->nf", d, qv) * inv
        t = np.einsum("fi,nfi->nf", e2, qv) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        count[s : s + 2000] = hit.sum(1)
    return count % 2 == 1


def _mesh_points(geom, n: int, rng) -> np.ndarray:
    """Surface (trimesh's area sampling, its own seed), vertices and interior (uniform in the
    bounding box, kept by ray parity) of a mesh element, in its link frame."""
    import trimesh

    mesh = trimesh.load(geom.path, force="mesh")
    mesh.apply_scale(np.asarray(geom.scale, float))
    surf, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    lo, hi = mesh.bounds
    box = rng.uniform(lo, hi, (4 * n, 3))
    inner = box[_inside_mesh(box, np.asarray(mesh.triangles), rng)]
    assert len(inner) > n // 20  # the parity test finds an interior (it can fail)
    return _apply(geom.origin, np.concatenate([surf, np.asarray(mesh.vertices), inner]))


def _solid_points(geom, n: int, rng) -> np.ndarray:
    """Points on and inside one element (link frame), drawn independently of the fitter."""
    if geom.kind == "mesh":
        return _mesh_points(geom, n, rng)
    local = {
        "box": lambda: _box_points(geom.size, n, rng),
        "cylinder": lambda: _cylinder_points(*geom.size, n, rng),
        "sphere": lambda: _sphere_points(geom.size[0], n, rng),
    }[geom.kind]()
    return _apply(geom.origin, local)


def _assert_covered(model: CollisionModel, geoms: dict, rng, n: int = 4000) -> dict:
    """Every drawn point of every body within TOL of its spheres (in the carrier's frame);
    returns the worst distance per body."""
    worst = {}
    for i, name in enumerate(model.body_names):
        body = model.body(i)
        pts = np.concatenate([_solid_points(g, n, rng) for g in geoms[name]])
        d = union_distance(_apply(body.link_pose_m, pts), body.centers_m, body.radii_m)
        worst[name] = float(d.max())
        assert d.max() <= TOL, f"{name}: a point {d.max() * 1000:.2f} mm outside the spheres"
        # the check discriminates: spheres 3 tol smaller leave points out
        d_small = union_distance(
            _apply(body.link_pose_m, pts), body.centers_m, body.radii_m - 3 * TOL
        )
        assert d_small.max() > TOL, name
    return worst


# ----------------------------------------------------------------------------- fits
def test_capsule_spheres_cover_the_capsule_and_overshoot_at_most_tol():
    rng = np.random.default_rng(7)
    a, b, r = np.array([0.0, 0.1, 0.0]), np.array([0.3, 0.1, 0.4]), 0.07
    c, rad = capsule_spheres(a, b, r, TOL)
    axis = (b - a) / np.linalg.norm(b - a)
    # points in the capsule: a point on the segment plus a direction times up to r (surface: r)
    t = rng.random((20000, 1))
    u = rng.normal(size=(20000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    depth = np.concatenate([np.ones((10000, 1)), rng.random((10000, 1)) ** (1 / 3)])
    pts = a + t * (b - a) + r * depth * u
    assert union_distance(pts, c, rad).max() <= 1e-12
    # spacing at most r / 2; every sphere inside the capsule grown by tol
    assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() <= r / 2 + 1e-12
    assert np.all(rad <= r + TOL) and np.all(rad >= r)
    on_axis = np.clip((c - a) @ axis, 0, np.linalg.norm(b - a))
    assert np.allclose(np.linalg.norm(c - (a + on_axis[:, None] * axis), axis=1), 0, atol=1e-12)


def test_a_sphere_element_is_its_own_exact_sphere(tmp_path):
    geoms = link_geometries(_toy_urdf(), tmp_path / "toy.urdf")
    fit = fit_link(geoms["perch"])
    assert len(fit.radii_m) == 1
    assert fit.radii_m[0] == pytest.approx(0.03) and np.allclose(fit.centers_m, 0)


def test_toy_primitives_are_parsed_and_covered(toy):
    _, path, model = toy
    geoms = link_geometries(path.read_text(), path)
    assert [g.kind for g in geoms["l2"]] == ["box", "cylinder", "sphere"]
    assert np.allclose(geoms["l2"][0].origin, _origin((0, 0, 0.125), (0.3, 0.2, 0.1)))
    assert geoms["l2"][0].size == (0.06, 0.05, 0.25)
    assert geoms["l1"][0].size == (0.05, 0.3)
    worst = _assert_covered(model, geoms, np.random.default_rng(123))
    assert set(worst) == set(model.body_names)
    # tight enough to be of use: the reported excess is small next to the links
    for name, fit in model.info["bodies"].items():
        if "excess_mean_m" in fit:
            assert fit["excess_mean_m"] < 0.03, (name, fit)
            assert fit["volume_ratio"] >= 0.9, (
                name,
                fit,
            )  # a union smaller than the solid is a bug


@needs_trimesh
def test_a_scaled_mesh_element_is_covered(tmp_path):
    _, path = _toy(tmp_path, mesh=True)
    geoms = link_geometries(path.read_text(), path)
    mesh = geoms["l3"][1]
    assert (
        mesh.kind == "mesh" and mesh.scale == (2.0, 1.0, 0.5) and mesh.path == tmp_path / "cube.obj"
    )
    fit = fit_link(geoms["l3"], n_spheres=6, seed=3)
    pts = np.concatenate([_solid_points(g, 4000, np.random.default_rng(9)) for g in geoms["l3"]])
    assert union_distance(pts, fit.centers_m, fit.radii_m).max() <= TOL
    # the scale is applied: the scaled cube's corner (0.02, 0.01, 0.005) from its centre
    corner = _apply(mesh.origin, np.array([[0.02, 0.01, 0.005]]))
    assert union_distance(corner, fit.centers_m, fit.radii_m)[0] <= TOL
    assert fit.info["surface_samples"] > 0 and fit.info["interior_samples"] > 0


def test_a_mesh_outside_the_package_is_refused(tmp_path):
    urdf = tmp_path / "pkg" / "urdf" / "toy.urdf"
    urdf.parent.mkdir(parents=True)
    (tmp_path / "outside.obj").write_text(CUBE_OBJ + "\n")
    (tmp_path / "pkg" / "cube.obj").write_text(CUBE_OBJ + "\n")
    inside = link_geometries(_toy_urdf(mesh=True), urdf)  # found in the package folder
    assert inside["l3"][1].path == (tmp_path / "pkg" / "cube.obj").resolve()
    text = _toy_urdf(mesh=True).replace('filename="cube.obj"', 'filename="../../outside.obj"')
    with pytest.raises(ValueError, match="not a file inside"):
        link_geometries(text, urdf)


# ----------------------------------------------------------------------------- bodies, pairs
def test_toy_bodies_carriers_and_held_fingers(toy):
    robot, _, model = toy
    carrier = {b.name: b.carrier for b in model.bodies}
    assert carrier == {
        "base": "base", "l1": "l1", "l2": "l2", "l3": "l3", "tool_body": "tool",
        "finger_l": "l3", "finger_r": "l3", "cover": "l1", "perch": "base",
    }  # fmt: skip
    assert "side" in model.info["skipped_links"]  # on a revolute branch off link 1
    assert {b.name for b in model.bodies if b.world_exempt} == {"base", "perch"}
    assert model.info["held_joints"] == {"finger_l_joint": 0.01, "finger_r_joint": -0.01}
    # the finger rides 0.3 up link 3, held at its lower limit along y; the mimic opposite
    assert np.allclose(model.body("finger_l").link_pose_m[:3, 3], [0, 0.01, 0.3])
    assert np.allclose(model.body("finger_r").link_pose_m[:3, 3], [0, -0.01, 0.3])
    assert np.allclose(model.body("tool_body").link_pose_m, _origin((0, 0.01, 0), (0.4, 0, 0)))
    opened = build_collision_model(
        robot, finger_values={"finger_l_joint": 0.04}, cache=False, pair_samples=10
    )
    assert np.allclose(opened.body("finger_r").link_pose_m[:3, 3], [0, -0.04, 0.3])
    with pytest.raises(ValueError, match="not joints held"):
        build_collision_model(robot, finger_values={"j2": 0.1}, cache=False)
    with pytest.raises(ValueError, match="mimics"):
        build_collision_model(robot, finger_values={"finger_r_joint": -0.02}, cache=False)
    with pytest.raises(ValueError, match="outside the joint's limits"):
        build_collision_model(robot, finger_values={"finger_l_joint": 0.5}, cache=False)


def test_bounding_spheres_enclose_each_body(toy):
    _, _, model = toy
    for i in range(model.n_bodies):
        b = model.body(i)
        reach = np.linalg.norm(b.centers_m - model.bound_centers_m[i], axis=1) + b.radii_m
        assert reach.max() <= model.bound_radii_m[i] + 1e-12
        assert model.bound_radii_m[i] <= reach.max() + 1e-6  # and no larger than needed here
    assert model.carrier_of_body.shape == (model.n_bodies,)
    assert model.body_of_sphere.shape == (model.n_spheres,)
    assert np.all(np.diff(model.body_of_sphere) >= 0)  # grouped by body


def test_toy_pairs_by_rule(toy):
    robot, _, model = toy
    pairs = {frozenset(p) for p in model.pair_names()}
    rules = {frozenset(d[:2]): d[2] for d in model.info["disabled"]}
    n = model.n_bodies
    assert len(pairs) + len(rules) == n * (n - 1) // 2 == model.info["pairs"]["candidates"]
    assert not pairs & set(rules)
    counts = model.info["pairs"]
    assert sum(counts[k] for k in ("same_rigid_body", "adjacent", "srdf", "always", "never")) == (
        counts["candidates"] - counts["checked"]
    )
    # link 2 hangs off a mount without geometry: adjacent to link 1 across the fixed joint
    for a, b in [("l1", "base"), ("l2", "l1"), ("l3", "l2")]:
        assert rules[frozenset((a, b))] == "adjacent"
    # the tool body and the fingers ride link 3's rigid body, the cover link 1's, the perch the
    # base's (the first rule that applies is the one recorded)
    for a, b in [("tool_body", "l3"), ("finger_l", "l3"), ("cover", "l1")]:
        assert rules[frozenset((a, b))] == "same_rigid_body"
    assert rules[frozenset(("finger_l", "finger_r"))] == "same_rigid_body"
    assert rules[frozenset(("base", "perch"))] == "same_rigid_body"
    # no SRDF: the sampling pass. The ball round joint 2 and the cover always reach into the
    # base; nothing reaches the perch 0.6 m away
    assert model.info["srdf"] is None and model.info["pair_sampling"]["samples"] == 4000
    assert rules[frozenset(("base", "l2"))] == "always"
    assert rules[frozenset(("base", "cover"))] == "always"
    for other in ("l3", "tool_body", "finger_l", "finger_r"):
        assert rules[frozenset(("perch", other))] == "never"
    # link 3 folds back onto link 1: kept, and the sphere model sees both states
    assert frozenset(("l1", "l3")) in pairs
    k = model.pair_names().index(("l1", "l3"))
    q = torch.tensor([[0.0, 1.5, 2.8], [0.0, 0.0, 0.0]], dtype=torch.float64)
    d = model.pair_distances(robot, q)[:, k]
    assert d[0] < 0 < d[1]


def test_sphere_poses_follow_the_urdf_fk(toy):
    robot, path, model = toy
    full = pk.build_chain_from_urdf(path.read_bytes()).to(dtype=torch.float64)
    q = robot.sample_q(6, torch.Generator().manual_seed(4))
    s = model.sphere_poses(robot, q)
    assert s.shape == (6, model.n_spheres, 4) and s.dtype == torch.float64
    held = model.info["held_joints"]
    th = {"j1": q[:, 0], "j2": q[:, 1], "j3": q[:, 2], "side_joint": torch.zeros(6)}
    th.update({j: torch.full((6,), v, dtype=torch.float64) for j, v in held.items()})
    fk = full.forward_kinematics({k: v.to(torch.float64) for k, v in th.items()})
    for i, name in enumerate(model.body_names):
        b = model.body(i)
        local = _apply(np.linalg.inv(b.link_pose_m), b.centers_m)  # the fitted centres, link frame
        link = fk[name].get_matrix().expand(6, 4, 4)
        want = link[:, None, :3, :3] @ torch.as_tensor(local)[None, :, :, None]
        want = want[..., 0] + link[:, None, :3, 3]
        got = s[:, model.body_of_sphere == i]
        assert torch.allclose(got[..., :3], want, atol=1e-6), name
        assert torch.equal(got[0, :, 3], torch.as_tensor(b.radii_m))
    # the arm moves the distal spheres and not the base's
    s0 = model.sphere_poses(robot, torch.zeros(1, 3, dtype=torch.float64))
    base = model.body_of_sphere == model.body_names.index("base")
    l3 = model.body_of_sphere == model.body_names.index("l3")
    assert torch.allclose(s[:, base], s0[:, base].expand(6, -1, -1))
    assert (s[:, l3, :3] - s0[:, l3, :3]).norm(dim=-1).max() > 0.05


def test_sphere_poses_and_distances_are_differentiable(toy):
    robot, _, model = toy
    q = torch.tensor([[0.3, -0.7, 1.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: model.sphere_poses(robot, x), (q,))
    d = model.self_distances(
        robot, torch.tensor([[0.0, 1.5, 2.8]], dtype=torch.float64, requires_grad=True)
    )
    assert d.shape == (1,) and d.item() < 0
    pd = model.pair_distances(robot, q)
    pd[torch.isfinite(pd)].sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    # the smallest pair distance is the self distance
    assert torch.allclose(model.self_distances(robot, q), pd.amin(-1))


def test_another_robot_is_refused(toy, iiwa7):
    _, _, model = toy
    with pytest.raises(ValueError, match="built for robot"):
        model.sphere_poses(iiwa7, torch.zeros(1, 7, dtype=torch.float64))


# ----------------------------------------------------------------------------- the cache
def test_cache_is_hit_then_rebuilt_when_the_urdf_changes(tmp_path, monkeypatch, caplog):
    robot, path = _toy(tmp_path)
    root = tmp_path / "root"
    first = build_collision_model(robot, root=root, pair_samples=500)
    files = sorted((root / "checkpoints" / robot.name / "collision").glob("*.npz"))
    assert len(files) == 1 and first.info["path"] == str(files[0])
    # the file is data: plain arrays, loadable without pickles
    with np.load(files[0], allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
        assert json.loads(str(z["meta"][()]))["robot_hash"] == robot.hash

    def no_fit(*args, **kwargs):
        raise AssertionError("refitted")

    monkeypatch.setattr(cb, "fit_link", no_fit)
    again = build_collision_model(robot, root=root, pair_samples=500)
    for key in ("centers_m", "radii_m", "pairs", "link_poses_m", "bound_radii_m"):
        assert np.array_equal(getattr(again, key), getattr(first, key))
    assert again.body_names == first.body_names and again.info["key"] == first.info["key"]
    # another option is another key
    with pytest.raises(AssertionError, match="refitted"):
        build_collision_model(robot, root=root, pair_samples=500, tol_m=0.003)
    # the URDF changes (a taller base): the robot built again has a new sha, the model refits
    path.write_text(_toy_urdf(box_z=0.12))
    with pytest.raises(ValueError, match="changed since the robot was built"):
        build_collision_model(robot, root=root)
    changed = from_urdf(path, end_link="tool")
    with pytest.raises(AssertionError, match="refitted"):
        build_collision_model(changed, root=root, pair_samples=500)
    monkeypatch.undo()
    rebuilt = build_collision_model(changed, root=root, pair_samples=500)
    assert len(list(files[0].parent.glob("*.npz"))) == 2
    top = lambda m: (m.centers_m[m.body_of_sphere == 0, 2] + m.radii_m[m.body_of_sphere == 0]).max()  # noqa: E731
    assert top(rebuilt) > top(first) + 0.015
    # a damaged file is rebuilt, not trusted (the first URDF again: the first robot is valid)
    path.write_text(_toy_urdf())
    files[0].write_bytes(b"not a zip")
    with caplog.at_level("WARNING", logger="ikml.collision.build"):
        fixed = build_collision_model(robot, root=root, pair_samples=500)
    assert "unreadable" in caplog.text and np.array_equal(fixed.radii_m, first.radii_m)
    assert CollisionModel.load(files[0]).info["key"] == first.info["key"]


def test_save_and_load_round_trip(toy, tmp_path):
    _, _, model = toy
    path = model.save(tmp_path / "m.npz")
    back = CollisionModel.load(path)
    for key in cm._ARRAYS:
        assert np.array_equal(getattr(back, key), getattr(model, key)), key
    assert back.body_names == model.body_names and back.carriers == model.carriers
    assert back.info["pairs"] == model.info["pairs"]
    with pytest.raises(ValueError, match="not a collision model"):
        CollisionModel.load(tmp_path / "missing.npz")


# ----------------------------------------------------------------------------- the Panda
@pytest.fixture(scope="module")
def panda_model(tmp_path_factory):
    robot = load_robot("panda")
    return robot, build_collision_model(robot, root=tmp_path_factory.mktemp("panda"))


@needs_robots
@needs_trimesh
def test_panda_spheres_cover_every_collision_mesh(panda_model):
    robot, model = panda_model
    path = Path(robot.source["path"])
    geoms = link_geometries(path.read_text(), path)
    assert set(model.body_names) == {
        *(f"panda_link{i}" for i in range(8)),
        "panda_hand",
        "panda_leftfinger",
        "panda_rightfinger",
    }
    assert {b.name: b.carrier for b in model.bodies}["panda_hand"] == "panda_link8"
    assert model.info["held_joints"] == {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    _assert_covered(model, geoms, np.random.default_rng(2024), n=6000)
    for name, fit in model.info["bodies"].items():
        assert 2 <= fit["spheres"] <= 12, (name, fit)
        assert fit["excess_mean_m"] < 0.035 and fit["volume_ratio"] < 3.5, (name, fit)


@needs_robots
@needs_trimesh
def test_panda_pairs_exclude_adjacent_and_srdf_disabled(panda_model):
    _, model = panda_model
    srdf = Path(model.info["srdf"])
    assert srdf.name == "panda.srdf" and model.info["srdf_entries"] == 35
    entries = parse_srdf(srdf)
    disabled = {frozenset(e[:2]) for e in entries}
    pairs = {frozenset(p) for p in model.pair_names()}
    assert not pairs & disabled
    assert model.info["pair_sampling"] is None
    for i in range(7):
        assert frozenset((f"panda_link{i}", f"panda_link{i + 1}")) not in pairs
    assert frozenset(("panda_link7", "panda_hand")) not in pairs  # across the fixed link8
    assert frozenset(("panda_link0", "panda_hand")) in pairs  # the hand can reach the base
    assert model.info["pairs"]["srdf"] > 0
    c = model.info["pairs"]
    assert c["candidates"] == 55 and c["checked"] == len(model.pairs)
    # the world check skips the base alone
    assert [b.name for b in model.bodies if b.world_exempt] == ["panda_link0"]


@needs_robots
@needs_trimesh
def test_panda_without_srdf_samples_always_and_never(panda_model):
    robot, with_srdf = panda_model
    sampled = build_collision_model(robot, use_srdf=False, cache=False, pair_samples=3000)
    c = sampled.info["pairs"]
    assert sampled.info["srdf"] is None and c["srdf"] == 0 and c["never"] > 0
    assert c["candidates"] == c["checked"] + sum(
        c[k] for k in ("same_rigid_body", "adjacent", "always", "never")
    )
    rules = {frozenset(d[:2]): d[2] for d in sampled.info["disabled"]}
    assert rules[frozenset(("panda_link0", "panda_link2"))] == "never"  # the shoulder
    # a kept pair is seen both in and out of collision in a fresh sample; a "never" pair rarely
    q = robot.sample_q(3000, torch.Generator().manual_seed(11))
    with torch.no_grad():
        d = sampled.pair_distances(robot, q)
    assert (d < 0).any(0).sum() >= len(sampled.pairs) // 2
    assert np.array_equal(sampled.radii_m, with_srdf.radii_m)  # the same spheres either way


# ----------------------------------------------------------------------------- the iiwa7 (DH)
@pytest.mark.parametrize("name", ["iiwa7", "iiwa7_std"])
def test_iiwa_dh_spheres_cover_the_links_between_joint_origins(name, tmp_path):
    robot = load_robot(name)
    model = build_collision_model(robot, root=tmp_path)
    assert model.carriers[0] == "base" and [b.name for b in model.bodies if b.world_exempt] == [
        "base"
    ]
    assert np.all((model.radii_m >= 0.04) & (model.radii_m <= 0.11))
    q = robot.sample_q(64, torch.Generator().manual_seed(5))
    spheres = model.sphere_poses(robot, q).numpy()
    origins = robot.frames(q)[..., :3, 3].numpy()  # (64, 8, 3): joints 1-7, then the flange
    t = np.linspace(0, 1, 41)[:, None]
    depth = []
    for k in range(len(q)):
        seg = np.concatenate(
            [origins[k, j] + t * (origins[k, j + 1] - origins[k, j]) for j in range(7)]
        )
        depth.append(-union_distance(seg, spheres[k, :, :3], spheres[k, :, 3]))
    depth = np.array(depth).reshape(len(q), 7, len(t))
    # every point between joint origins 35 mm inside (conf/collision/iiwa7.yaml), the joint
    # centres (the elbow among them) 70 mm; the flange 10 mm
    assert depth[:, :6].min() >= 0.035 and depth[:, 6].min() >= 0.01
    assert depth[:, 1:6, 0].min() >= 0.07 - 1e-9
    # and it can fail: without the upper arm's capsule, its middle is not covered
    keep = model.body_of_sphere != model.body_names.index("link3")
    mid = 0.5 * (origins[:, 2] + origins[:, 3])  # shoulder (joint 3) to elbow (joint 4)
    gap = [
        union_distance(mid[k : k + 1], spheres[k, keep, :3], spheres[k, keep, 3])[0]
        for k in range(len(q))
    ]
    assert max(gap) > 0.05  # (in the paper's hanging arm the base may cover it at some q)
    c = model.info["pairs"]
    assert c["adjacent"] == 7 and c["checked"] == len(model.pairs) > 0
    assert frozenset(("link2", "link3")) not in {frozenset(p) for p in model.pair_names()}


def test_dh_config_for_another_table_is_refused(tmp_path):
    other = from_dh(
        "iiwa7", [-90, -90, -90, 90, -90, 90, 0], [0] * 7, [360, 0, 420, 0, 400, 0, 126],
        [[-170, 170]] * 7,
    )  # fmt: skip
    with pytest.raises(ValueError, match="sized for d_mm"):
        build_collision_model(other, root=tmp_path)
    with pytest.raises(ValueError, match="no collision config"):
        build_collision_model(
            from_dh("arm_x", [0] * 7, [0] * 7, [100] * 7, [[-90, 90]] * 7), root=tmp_path
        )
    block = {
        "bodies": {"link3": {"capsules": [{"a_mm": [0, 0, 0], "b_mm": [0, 0, 420], "r_mm": 60}]}}
    }
    model = build_collision_model(other, root=tmp_path, config=block, pair_samples=100)
    assert model.body_names == ("link3",) and model.info["config"] == "mapping"


@needs_robots
@needs_trimesh
def test_srdf_default_pairs_can_be_judged_by_sampling(panda_model):
    robot, _ = panda_model
    model = build_collision_model(robot, cache=False, pair_samples=2000,
                                  sample_srdf_defaults=True)  # fmt: skip
    entries = parse_srdf(Path(model.info["srdf"]))
    default = {frozenset(e[:2]) for e in entries if e[2] == "Default"}
    pairs = {frozenset(p) for p in model.pair_names()}
    # the wrist's link5 / link7 meet when it folds: the sampling pass keeps it checked
    assert frozenset(("panda_link5", "panda_link7")) in default & pairs
    assert 1 <= model.info["pair_sampling"]["pairs"] <= len(default)
    assert not pairs & {frozenset(e[:2]) for e in entries if e[2] != "Default"}
