"""`World`: obstacles from keywords, YAML files and Hydra's conf/world group; signed distances of
spheres to boxes, spheres and capsules; point clouds and meshes covered by spheres."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ikml.collision.world import World, voxel_spheres
from ikml.kernels.chain import _obstacle_distance

CONF = Path(__file__).resolve().parents[1] / "conf" / "world"


def _d(world, point, radius=0.0):
    c = torch.tensor([[point]], dtype=torch.float64)
    return world.distances(c, torch.tensor([radius], dtype=torch.float64))[0, 0]


def test_signed_distances_of_each_primitive():
    w = World(
        boxes=[{"center": (1.0, 0.0, 0.0), "size": (0.2, 0.4, 0.6), "rpy": (0, 0, math.pi / 2)}],
        spheres=[{"center": (0.0, 2.0, 0.0), "radius": 0.5}],
        capsules=[{"a": (0.0, 0.0, 3.0), "b": (1.0, 0.0, 3.0), "radius": 0.1}],
    )
    # the box turned 90° about z: its 0.4 m side now lies along x
    d = _d(w, (1.5, 0.0, 0.0)).tolist()
    assert math.isclose(d[0], 0.3, abs_tol=1e-12)
    assert math.isclose(_d(w, (1.0, 0.0, 0.0))[0].item(), -0.1, abs_tol=1e-12)  # inside: -0.1
    assert math.isclose(_d(w, (1.0, 0.0, 0.5))[0].item(), 0.2, abs_tol=1e-12)
    assert math.isclose(_d(w, (0.0, 2.0, 1.0), radius=0.1)[1].item(), 0.4, abs_tol=1e-12)
    assert math.isclose(_d(w, (0.5, 0.3, 3.0))[2].item(), 0.2, abs_tol=1e-12)
    assert math.isclose(_d(w, (-1.0, 0.0, 3.0))[2].item(), 0.9, abs_tol=1e-12)  # past the end


def test_the_kernel_distance_and_gradient_match_the_torch_twin():
    w = World.from_yaml(CONF / "table_shelf.yaml")
    tilted = {"center": (0.2, 0.1, 0.3), "size": (0.1, 0.2, 0.3), "rpy": (0.3, -0.2, 0.9)}
    w = World(boxes=[*w.boxes[:3], tilted],
              capsules=[{"a": (0.0, 0.0, 0.5), "b": (0.4, 0.2, 0.9), "radius": 0.05}],
              spheres=[{"center": (0.1, -0.3, 0.4), "radius": 0.1}])  # fmt: skip
    gen = np.random.default_rng(0)
    pts = gen.uniform(-0.5, 1.0, size=(200, 3))
    c = torch.tensor(pts[:, None, :], requires_grad=True)
    d = w.distances(c, torch.zeros(1, dtype=torch.float64))[:, 0]  # (N, K)
    for k in range(len(w)):
        grad = torch.autograd.grad(d[:, k].sum(), c, retain_graph=True)[0][:, 0].numpy()
        for i, p in enumerate(pts):
            dk, gx, gy, gz = _obstacle_distance(w.packed, k, *p)
            assert math.isclose(dk, float(d[i, k]), abs_tol=1e-12)
            np.testing.assert_allclose([gx, gy, gz], grad[i], atol=1e-9)


def test_yaml_scenes_and_their_mistakes(tmp_path):
    for name in ("table_shelf", "bins", "cage"):
        w = World.from_yaml(CONF / f"{name}.yaml")
        assert len(w) >= 3
    assert len(World.from_yaml(CONF / "none.yaml")) == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text("boxes:\n  - {center: [0, 0, 0], size: [1, 1]}\n")
    with pytest.raises(ValueError, match=r"boxes\[0\]\.size"):
        World.from_yaml(bad)
    bad.write_text("boxes:\n  - {centre: [0, 0, 0], size: [1, 1, 1]}\n")
    with pytest.raises(ValueError, match="centre"):
        World.from_yaml(bad)
    bad.write_text("spheres:\n  - {center: [400, 0, 0], radius: 50}\n")  # millimetres
    with pytest.raises(ValueError, match="metres"):
        World.from_yaml(bad)
    bad.write_text("tables: []\n")
    with pytest.raises(ValueError, match="tables"):
        World.from_yaml(bad)
    bad.write_text("boxes: !!python/object/apply:os.system ['true']\n")  # data, never code
    with pytest.raises(ValueError, match="YAML"):
        World.from_yaml(bad)


def test_point_clouds_are_covered_by_their_spheres():
    pts = np.random.default_rng(1).normal(size=(5000, 3)) * 0.2
    spheres = voxel_spheres(pts, 0.02)
    assert len(spheres) < len(pts)
    w = World(points=pts, point_radius_m=0.02)
    d = w.distances(torch.tensor(pts[:, None, :]), torch.zeros(1, dtype=torch.float64))
    assert float(d.amin(dim=-1).max()) <= 1e-12  # every point inside some sphere


def test_a_mesh_becomes_spheres_covering_its_surface():
    trimesh = pytest.importorskip("trimesh")
    box = trimesh.creation.box(extents=(0.3, 0.2, 0.1))
    pose = np.eye(4)
    pose[:3, 3] = (0.5, 0.0, 0.2)
    w = World(meshes=[{"vertices": box.vertices, "faces": box.faces, "pose": pose}],
              point_radius_m=0.02)  # fmt: skip
    samples, _ = trimesh.sample.sample_surface(box, 2000, seed=7)
    d = w.distances(torch.tensor(samples[:, None, :] + pose[:3, 3]),
                    torch.zeros(1, dtype=torch.float64))  # fmt: skip
    assert float(d.amin(dim=-1).max()) <= 1e-12
