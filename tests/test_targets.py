"""Target samplers: inside the sphere / the limits, the right radial law, seeded."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from scipy import stats

from ikml.targets import (
    PaperEq5Sampler,
    ReachableSampler,
    Sampler,
    SphereSampler,
    sample_ball,
    sample_paper_eq5,
    sample_reachable,
    sample_sphere,
)

N = 20_000


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _radius(robot, pts: torch.Tensor) -> np.ndarray:
    """r / R of each point."""
    return (torch.linalg.norm(pts - robot.shoulder_m, dim=-1) / robot.reach_m).numpy()


def test_sphere_inside_and_centred(robot):
    pts = sample_sphere(robot, N, _gen())
    assert pts.shape == (N, 3) and pts.dtype == torch.float64
    r = _radius(robot, pts)
    assert r.max() <= 1.0 + 1e-12
    # the shoulder, not the base, is the centre (paper eq. 4: (0, 0, d1))
    np.testing.assert_allclose(pts.mean(0).numpy(), [0.0, 0.0, 0.340], atol=0.02)


def test_sphere_is_uniform_in_volume(iiwa7):
    r = _radius(iiwa7, sample_sphere(iiwa7, N, _gen(1)))
    # uniform in the ball <=> P(r/R <= x) = x^3 <=> (r/R)^3 ~ U(0, 1)
    assert stats.kstest(r**3, "uniform").pvalue > 1e-3
    # and the directions are uniform: each coordinate of the unit direction ~ U(-1, 1)
    d = (sample_sphere(iiwa7, N, _gen(2)) - iiwa7.shoulder_m).numpy()
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    for k in range(3):
        assert stats.kstest(u[:, k], "uniform", args=(-1, 2)).pvalue > 1e-3


def test_uniformity_test_has_power(iiwa7):
    # the same KS test rejects the paper's eq. 5 and the naive radius law outright
    for pts in (sample_paper_eq5(iiwa7, N, _gen(1)), sample_ball(iiwa7, N, 1.0, _gen(1))):
        assert stats.kstest(_radius(iiwa7, pts) ** 3, "uniform").pvalue < 1e-10


def test_paper_eq5_radial_law(iiwa7):
    r = _radius(iiwa7, sample_paper_eq5(iiwa7, N, _gen(3)))
    assert r.max() <= 1.0 + 1e-12
    # r = sqrt(U R^2): (r/R)^2 ~ U(0, 1)
    assert stats.kstest(r**2, "uniform").pvalue > 1e-3


def test_reachable_targets_are_fk_of_in_limit_joints(robot):
    targets, q = sample_reachable(robot, 3000, _gen(4))
    assert targets.shape == (3000, 3) and q.shape == (3000, 7)
    assert bool(robot.within_limits(q, tol_rad=0.0).all())
    torch.testing.assert_close(targets, robot.fk(q), rtol=0, atol=0)
    assert _radius(robot, targets).max() <= 1.0 + 1e-12


@pytest.mark.parametrize(
    "fn", [sample_sphere, sample_paper_eq5, lambda *a, **k: sample_reachable(*a, **k)[0]]
)
def test_seeded_determinism(iiwa7, fn):
    a = fn(iiwa7, 500, _gen(7))
    torch.testing.assert_close(a, fn(iiwa7, 500, _gen(7)), rtol=0, atol=0)
    assert not torch.equal(a, fn(iiwa7, 500, _gen(8)))


def test_dtype_device_and_empty(iiwa7, device):
    gen = torch.Generator(device=device).manual_seed(0)
    pts = sample_sphere(iiwa7, 10, gen, dtype=torch.float32)
    assert pts.dtype == torch.float32 and pts.device.type == device.type
    targets, q = sample_reachable(iiwa7, 10, gen, dtype=torch.float32)
    assert targets.dtype == q.dtype == torch.float32 and targets.device.type == device.type
    assert sample_sphere(iiwa7, 0, _gen()).shape == (0, 3)
    assert sample_reachable(iiwa7, 0, _gen())[0].shape == (0, 3)


@pytest.mark.parametrize("n", [-1, 2.5, "10"])
def test_bad_n(iiwa7, n):
    with pytest.raises(ValueError, match=re.escape(repr(n))):
        sample_sphere(iiwa7, n, _gen())


def test_bad_exponent(iiwa7):
    with pytest.raises(ValueError, match=r"radius_exponent.*-0\.5"):
        sample_ball(iiwa7, 5, -0.5, _gen())


@pytest.mark.parametrize(
    ("target", "name"),
    [
        ("ikml.targets.SphereSampler", "sphere"),
        ("ikml.targets.ReachableSampler", "reachable"),
        ("ikml.targets.PaperEq5Sampler", "paper_eq5"),
    ],
)
def test_samplers_construct_from_config(iiwa7, target, name):
    sampler = instantiate({"_target_": target})
    assert isinstance(sampler, Sampler) and sampler.name == name
    pts = sampler.sample(iiwa7, 100, _gen(5))
    assert pts.shape == (100, 3)
    assert _radius(iiwa7, pts).max() <= 1.0 + 1e-12


def test_sampler_classes_match_functions(iiwa7):
    torch.testing.assert_close(
        SphereSampler().sample(iiwa7, 50, _gen(9)), sample_sphere(iiwa7, 50, _gen(9))
    )
    torch.testing.assert_close(
        PaperEq5Sampler().sample(iiwa7, 50, _gen(9)), sample_paper_eq5(iiwa7, 50, _gen(9))
    )
    torch.testing.assert_close(
        ReachableSampler().sample(iiwa7, 50, _gen(9)), sample_reachable(iiwa7, 50, _gen(9))[0]
    )


def test_reachable_differs_from_sphere(iiwa7):
    # the sphere is only an upper bound on the reachable set, so the two target distributions
    # are distinct (a sampler that silently returned sphere points would fail here)
    r_reach = _radius(iiwa7, sample_reachable(iiwa7, 5000, _gen(10))[0])
    r_sphere = _radius(iiwa7, sample_sphere(iiwa7, 5000, _gen(10)))
    assert stats.ks_2samp(r_reach, r_sphere).pvalue < 1e-6


def test_reachable_sampler_draws_every_target_kind_from_the_same_joints(iiwa7):
    from ikml.targets import ReachableSampler, SphereSampler, sample_reachable_kind

    out = {k: sample_reachable_kind(iiwa7, 50, k, _gen(9)) for k in ("position", "pose", "axis")}
    q = out["position"][1]
    for _, q_k in out.values():
        torch.testing.assert_close(q_k, q, rtol=0, atol=0)
    pose = out["pose"][0]
    assert pose.shape == (50, 4, 4)
    torch.testing.assert_close(pose, iiwa7.fk_pose(q), rtol=0, atol=1e-12)
    torch.testing.assert_close(pose[:, :3, 3], out["position"][0], rtol=0, atol=1e-12)
    axis = out["axis"][0]
    assert axis.shape == (50, 6)
    torch.testing.assert_close(axis[:, 3:], pose[:, :3, 2], rtol=0, atol=1e-12)  # the z column
    x_axis = ReachableSampler(kind="axis", tool_axis=(2.0, 0.0, 0.0)).sample(iiwa7, 50, _gen(9))
    torch.testing.assert_close(x_axis[:, 3:], pose[:, :3, 0], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="ReachableSampler"):
        SphereSampler(kind="pose")
    with pytest.raises(ValueError, match="not 'quaternion'"):
        ReachableSampler(kind="quaternion")
