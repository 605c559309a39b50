"""Robot model: FK against independent oracles, Jacobians against autograd, dtypes, bad input."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from ikml.robot import Robot, from_dh, from_urdf, load_robot

URDF = Path(__file__).parent / "data" / "arm7.urdf"
DH_TABLES = {  # copied from the paper / KUKA by hand, not from conf/: an independent oracle
    "iiwa7": {
        "alpha": np.deg2rad([-90, -90, -90, 90, -90, 90, 0]),
        "a": np.zeros(7),
        "d": np.array([340, 0, 400, 0, 400, 0, 126]) / 1000.0,
    },
    "iiwa7_std": {
        "alpha": np.deg2rad([-90, 90, 90, -90, -90, 90, 0]),
        "a": np.zeros(7),
        "d": np.array([340, 0, 400, 0, 400, 0, 126]) / 1000.0,
    },
}
LIMITS_DEG = np.array([170, 120, 170, 120, 170, 120, 175], dtype=np.float64)


# ----------------------------------------------------------------------------- numpy oracles
def dh_fk_numpy(q: np.ndarray, alpha: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Standard DH, T_i = Rz(θ) Tz(d) Tx(a) Rx(α), written out element by element.

    q (N, n) -> (N, 4, 4), vectorised over N.
    """
    n_rows = q.shape[0]
    t = np.broadcast_to(np.eye(4), (n_rows, 4, 4)).copy()
    for i in range(q.shape[1]):
        ct, st = np.cos(q[:, i]), np.sin(q[:, i])
        ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
        a_i = np.zeros((n_rows, 4, 4))
        a_i[:, 0, 0], a_i[:, 0, 1], a_i[:, 0, 2], a_i[:, 0, 3] = ct, -st * ca, st * sa, a[i] * ct
        a_i[:, 1, 0], a_i[:, 1, 1], a_i[:, 1, 2], a_i[:, 1, 3] = st, ct * ca, -ct * sa, a[i] * st
        a_i[:, 2, 1], a_i[:, 2, 2], a_i[:, 2, 3] = sa, ca, d[i]
        a_i[:, 3, 3] = 1.0
        t = t @ a_i
    return t


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _axis_angle(axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rodrigues: (N,) angles about a unit axis -> (N, 3, 3)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def urdf_fk_numpy(path: Path, q: np.ndarray) -> np.ndarray:
    """FK of a serial URDF (joints listed root to tip) in float64: origin(xyz, rpy) · Rot(axis, q).

    q (N, n) -> (N, 4, 4)."""
    t = np.broadcast_to(np.eye(4), (q.shape[0], 4, 4)).copy()
    i = 0
    for joint in ET.parse(path).getroot().iter("joint"):
        origin = joint.find("origin")
        m = np.eye(4)
        m[:3, :3] = _rpy(*(float(v) for v in origin.get("rpy").split()))
        m[:3, 3] = [float(v) for v in origin.get("xyz").split()]
        t = t @ m
        if joint.get("type") == "revolute":
            axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
            rot = np.zeros((q.shape[0], 4, 4))
            rot[:, :3, :3] = _axis_angle(axis / np.linalg.norm(axis), q[:, i])
            rot[:, 3, 3] = 1.0
            t = t @ rot
            i += 1
    return t


def _q(robot: Robot, n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    return robot.sample_q(n, torch.Generator().manual_seed(seed), dtype=dtype)


# ----------------------------------------------------------------------------- FK oracles
def test_fk_matches_numpy_dh(robot):
    q = _q(robot, 300)
    expected = dh_fk_numpy(q.numpy(), **DH_TABLES[robot.name])
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(robot.fk(q).numpy(), expected[:, :3, 3], rtol=0, atol=1e-12)


def test_fk_matches_numpy_dh_large_batch(robot):
    q = _q(robot, robot.SMALL_N * 4 + 7)  # the batch-last column kernel
    expected = dh_fk_numpy(q.numpy(), **DH_TABLES[robot.name])
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), expected, rtol=0, atol=1e-12)


def test_hand_checked_poses(iiwa7, iiwa7_std):
    q0 = torch.zeros(1, 7, dtype=torch.float64)
    # paper twists: every link offset points down after the first, so z = d1 - d3 - d5 - d7
    pose = iiwa7.fk_pose(q0)[0]
    np.testing.assert_allclose(
        pose[:3, 3].numpy(), [0, 0, 0.340 - 0.400 - 0.400 - 0.126], atol=1e-12
    )
    # the twists sum to -180 deg about x (all x rotations commute at q = 0)
    np.testing.assert_allclose(pose[:3, :3].numpy(), np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    pose = iiwa7_std.fk_pose(q0)[0]
    np.testing.assert_allclose(
        pose[:3, 3].numpy(), [0, 0, 0.340 + 0.400 + 0.400 + 0.126], atol=1e-12
    )
    np.testing.assert_allclose(pose[:3, :3].numpy(), np.eye(3), atol=1e-12)
    # upright arm, shoulder pitched by +90 deg about the joint-2 axis (+y): straight out along +x
    q = torch.tensor([[0.0, math.pi / 2, 0, 0, 0, 0, 0]], dtype=torch.float64)
    np.testing.assert_allclose(iiwa7_std.fk(q)[0].numpy(), [0.926, 0.0, 0.340], atol=1e-12)


def test_workspace_geometry(robot):
    np.testing.assert_allclose(robot.shoulder_m.numpy(), [0, 0, 0.340], atol=1e-12)
    assert robot.reach_m == pytest.approx(0.400 + 0.400 + 0.126, abs=1e-12)
    np.testing.assert_allclose(
        robot.limits.numpy(), np.deg2rad(np.stack([-LIMITS_DEG, LIMITS_DEG], axis=1)), atol=1e-15
    )


@pytest.mark.parametrize("n", [1, 37, 512, 513, 3000])
def test_fast_path_equals_pytorch_kinematics(robot, n):
    q = _q(robot, n, seed=n)
    pk_pose = robot.fk_pk(q)
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), pk_pose.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(robot.fk(q).numpy(), pk_pose[:, :3, 3].numpy(), rtol=0, atol=1e-12)


def test_chunked_large_batch_equals_pytorch_kinematics(iiwa7, monkeypatch):
    # shrink the chunk on this instance so the chunk loop (and a ragged last chunk) runs cheaply
    monkeypatch.setattr(iiwa7, "CHUNK_N", 700)
    q = _q(iiwa7, 700 * 3 + 123, seed=5)
    pk_pose = iiwa7.fk_pk(q)
    np.testing.assert_allclose(iiwa7.fk_pose(q).numpy(), pk_pose.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(iiwa7.fk(q).numpy(), pk_pose[:, :3, 3].numpy(), rtol=0, atol=1e-12)
    jac_chunked = iiwa7.jacobian(q)
    monkeypatch.undo()
    torch.testing.assert_close(jac_chunked, iiwa7.jacobian(q), rtol=0, atol=1e-12)


def test_real_chunk_size_equals_pytorch_kinematics(iiwa7):
    q = _q(iiwa7, iiwa7.CHUNK_N + 1001, seed=9)
    idx = torch.randperm(q.shape[0], generator=torch.Generator().manual_seed(0))[:2000]
    idx = torch.cat([idx, torch.tensor([0, iiwa7.CHUNK_N - 1, iiwa7.CHUNK_N, q.shape[0] - 1])])
    np.testing.assert_allclose(
        iiwa7.fk(q)[idx].numpy(), iiwa7.fk_pk(q[idx])[:, :3, 3].numpy(), rtol=0, atol=1e-12
    )


@pytest.mark.parametrize("n", [5, 600])
def test_batched_equals_looped(robot, n):
    q = _q(robot, n, seed=3)
    batched_p, batched_t, batched_j = robot.fk(q), robot.fk_pose(q), robot.jacobian(q)
    for i in range(0, n, max(1, n // 25)):
        torch.testing.assert_close(robot.fk(q[i]), batched_p[i], rtol=0, atol=1e-13)
        torch.testing.assert_close(robot.fk_pose(q[i]), batched_t[i], rtol=0, atol=1e-13)
        torch.testing.assert_close(robot.jacobian(q[i]), batched_j[i], rtol=0, atol=1e-13)


def test_arbitrary_leading_batch_shape(iiwa7):
    q = _q(iiwa7, 24).reshape(2, 3, 4, 7)
    assert iiwa7.fk(q).shape == (2, 3, 4, 3)
    assert iiwa7.fk_pose(q).shape == (2, 3, 4, 4, 4)
    assert iiwa7.jacobian(q).shape == (2, 3, 4, 6, 7)
    assert iiwa7.jacobian(q, part="pos").shape == (2, 3, 4, 3, 7)
    torch.testing.assert_close(iiwa7.fk(q).reshape(-1, 3), iiwa7.fk(q.reshape(-1, 7)))


def test_unchecked_kernels_agree_with_public_api(iiwa7):
    for n in (40, 1500):
        q = _q(iiwa7, n, seed=n)
        torch.testing.assert_close(iiwa7.fk_unchecked(q), iiwa7.fk(q), rtol=0, atol=0)
        torch.testing.assert_close(iiwa7.fk_pose_unchecked(q), iiwa7.fk_pose(q), rtol=0, atol=0)
        pose, jac = iiwa7.fk_jacobian_unchecked(q)
        torch.testing.assert_close(pose, iiwa7.fk_pose(q), rtol=0, atol=1e-15)
        torch.testing.assert_close(jac, iiwa7.jacobian(q), rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------- Jacobians
def _omega_from_rotation_derivative(pose_fn, q: torch.Tensor) -> torch.Tensor:
    """Angular-velocity Jacobian (3, n) by autograd on the orientation: skew(ω_i) = (∂R/∂q_i) Rᵀ."""
    d_pose = torch.func.jacrev(pose_fn)(q)  # (4, 4, n)
    rot = pose_fn(q)[:3, :3]
    skew = torch.einsum("ijk,lj->kil", d_pose[:3, :3], rot)  # (n, 3, 3)
    return torch.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]])


@pytest.mark.parametrize("n", [6, 700])
def test_jacobian_equals_autograd(robot, n):
    q = _q(robot, n, seed=11)
    jac = robot.jacobian(q)
    for i in range(0, n, max(1, n // 6)):
        jv = torch.func.jacrev(robot.fk)(q[i])  # (3, n)
        torch.testing.assert_close(jac[i, :3], jv, rtol=0, atol=1e-12)
        jw = _omega_from_rotation_derivative(robot.fk_pose, q[i])
        torch.testing.assert_close(jac[i, 3:], jw, rtol=0, atol=1e-12)
    torch.testing.assert_close(robot.jacobian(q, part="pos"), jac[:, :3])
    torch.testing.assert_close(robot.jacobian(q, part="rot"), jac[:, 3:])


def test_jacobian_finite_difference(iiwa7):
    q = _q(iiwa7, 4, seed=2)
    h = 1e-6
    eye = torch.eye(7, dtype=torch.float64)
    fd = torch.stack(
        [(iiwa7.fk(q + h * eye[j]) - iiwa7.fk(q - h * eye[j])) / (2 * h) for j in range(7)], dim=-1
    )  # (4, 3, 7)
    torch.testing.assert_close(iiwa7.jacobian(q, part="pos"), fd, rtol=0, atol=1e-8)


def test_rotation_rows_are_unit_joint_axes(robot):
    jw = robot.jacobian(_q(robot, 50, seed=4), part="rot")
    torch.testing.assert_close(torch.linalg.norm(jw, dim=1), torch.ones(50, 7, dtype=torch.float64))


# ----------------------------------------------------------------------------- dtype, device
@pytest.mark.parametrize("n", [10, 1000])
def test_float32_in_float32_out(iiwa7, device, n):
    q64 = _q(iiwa7, n, seed=8).to(device)
    q32 = q64.float()
    p32, t32, j32 = iiwa7.fk(q32), iiwa7.fk_pose(q32), iiwa7.jacobian(q32)
    for out in (p32, t32, j32):
        assert out.dtype == torch.float32 and out.device == q32.device
    torch.testing.assert_close(p32.double(), iiwa7.fk(q64), rtol=0, atol=1e-5)
    torch.testing.assert_close(j32.double(), iiwa7.jacobian(q64), rtol=0, atol=1e-5)


def test_float64_on_device(iiwa7, device):
    q = _q(iiwa7, 20).to(device)
    out = iiwa7.fk(q)
    assert out.dtype == torch.float64 and out.device == q.device
    torch.testing.assert_close(out.cpu(), iiwa7.fk(q.cpu()), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- sampling, limits
def test_sample_q_within_limits_and_seeded(robot):
    q = _q(robot, 5000, seed=1)
    assert q.shape == (5000, 7) and q.dtype == torch.float64
    assert bool(robot.within_limits(q, tol_rad=0.0).all())
    torch.testing.assert_close(q, _q(robot, 5000, seed=1), rtol=0, atol=0)
    assert not torch.equal(q, _q(robot, 5000, seed=2))
    # each joint covers its range: min/max within 1 % of the limits
    span = robot.limits[:, 1] - robot.limits[:, 0]
    assert bool(((q.min(0).values - robot.limits[:, 0]) < 0.01 * span).all())
    assert bool(((robot.limits[:, 1] - q.max(0).values) < 0.01 * span).all())


def test_clamp_and_within_limits(iiwa7):
    q = torch.full((1, 7), 10.0, dtype=torch.float64)
    assert not bool(iiwa7.within_limits(q).any())
    clamped = iiwa7.clamp(q)
    torch.testing.assert_close(clamped[0], iiwa7.limits[:, 1])
    assert bool(iiwa7.within_limits(clamped).all())


# ----------------------------------------------------------------------------- URDF
def test_urdf_robot_matches_its_pk_chain():
    robot = from_urdf(URDF, "tool")
    # the default name: the URDF's robot name, root and end link (ikml.robot.urdf)
    assert robot.dof == 7 and robot.name == "arm7-base-tool"
    np.testing.assert_allclose(robot.limits[:, 1].numpy(), [2.9, 2.0, 2.9, 2.0, 2.9, 2.0, 3.0])
    for n in (20, 900):
        q = _q(robot, n, seed=n)
        np.testing.assert_allclose(
            robot.fk_pose(q).numpy(), robot.fk_pk(q).numpy(), rtol=0, atol=1e-12
        )


def test_urdf_robot_matches_numpy_urdf_fk_off_axis():
    robot = from_urdf(URDF, "tool")
    q = _q(robot, 200, seed=1)
    np.testing.assert_allclose(
        robot.fk_pose(q).numpy(), urdf_fk_numpy(URDF, q.numpy()), rtol=0, atol=1e-12
    )


def test_urdf_robot_matches_numpy_urdf_fk(tmp_path):
    # the same arm with every axis on a coordinate direction: exact in float32, so this isolates
    # the float64 handling of the rpy origins
    text = URDF.read_text().replace('xyz="1 2 3"', 'xyz="0 1 0"')
    text = text.replace('xyz="-0.3 0.7 0.2"', 'xyz="-1 0 0"')
    path = tmp_path / "arm7_axes.urdf"
    path.write_text(text)
    robot = from_urdf(path, "tool")
    q = _q(robot, 200, seed=1)
    np.testing.assert_allclose(
        robot.fk_pose(q).numpy(), urdf_fk_numpy(path, q.numpy()), rtol=0, atol=1e-12
    )


def test_urdf_jacobian_equals_autograd():
    robot = from_urdf(URDF, "tool")
    q = _q(robot, 3, seed=6)
    jac = robot.jacobian(q)
    for i in range(3):
        torch.testing.assert_close(
            jac[i, :3], torch.func.jacrev(robot.fk)(q[i]), rtol=0, atol=1e-12
        )
        torch.testing.assert_close(
            jac[i, 3:], _omega_from_rotation_derivative(robot.fk_pose, q[i]), rtol=0, atol=1e-12
        )


def test_urdf_via_config():
    # the classmethod spelling of older configs still builds
    robot = load_robot(
        {
            "_target_": "ikml.robot.from_urdf",
            "path": str(URDF),
            "end_link": "l7",
            "name": "arm7_l7",
        }
    )
    assert robot.name == "arm7_l7" and robot.dof == 7


# ----------------------------------------------------------------------------- identity
def test_hash_tracks_parameters(iiwa7, iiwa7_std):
    assert len(iiwa7.hash) == 16 and int(iiwa7.hash, 16) >= 0
    assert iiwa7.hash == load_robot("iiwa7").hash
    assert iiwa7.hash != iiwa7_std.hash
    cfg = dict(iiwa7.source)
    cfg.pop("kind")
    changed = from_dh("iiwa7", **{**cfg, "d_mm": [340, 0, 400, 0, 400, 0, 127]})
    assert changed.hash != iiwa7.hash


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("shape", [(5, 6), (7, 1), (3, 8)])
def test_wrong_shape_raises(iiwa7, shape):
    q = torch.zeros(shape, dtype=torch.float64)
    for fn in (iiwa7.fk, iiwa7.fk_pose, iiwa7.jacobian):
        with pytest.raises(ValueError, match=r"\(\.\.\., 7\).*" + str(shape[-1])):
            fn(q)


def test_scalar_raises(iiwa7):
    with pytest.raises(ValueError, match="shape"):
        iiwa7.fk(torch.tensor(0.0, dtype=torch.float64))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_raises(iiwa7, bad):
    q = torch.zeros(4, 7, dtype=torch.float64)
    q[2, 3] = bad
    with pytest.raises(ValueError, match=r"non-finite.*\[2, 3\]"):
        iiwa7.fk(q)


def test_integer_and_non_tensor_q_rejected(iiwa7):
    with pytest.raises(ValueError, match="int64"):
        iiwa7.fk(torch.zeros(2, 7, dtype=torch.int64))
    with pytest.raises(TypeError, match="ndarray"):
        iiwa7.fk(np.zeros((2, 7)))


def test_unknown_robot_name():
    with pytest.raises(ValueError, match=r"'iiwa8'.*iiwa7"):
        load_robot("iiwa8")


def test_missing_urdf(tmp_path):
    missing = tmp_path / "nope.urdf"
    with pytest.raises(ValueError, match=r"nope\.urdf"):
        from_urdf(missing, "tool")
    with pytest.raises(ValueError, match=r"nope\.urdf"):
        load_robot({"_target_": "ikml.robot.from_urdf", "path": str(missing), "end_link": "tool"})


def test_unknown_end_link():
    with pytest.raises(ValueError, match="'flange'"):
        from_urdf(URDF, "flange")


def test_dh_table_with_six_rows():
    six = [0, 0, 0, 0, 0, 0]
    with pytest.raises(ValueError, match="alpha_deg has 6 rows, expected 7"):
        from_dh("bad", alpha_deg=six, a_mm=[0] * 7, d_mm=[0] * 7, limits_deg=[[-1, 1]] * 7)
    with pytest.raises(ValueError, match="d_mm has 6 rows"):
        load_robot(
            {
                "_target_": "ikml.robot.from_dh",
                "name": "bad",
                "alpha_deg": [0] * 7,
                "a_mm": [0] * 7,
                "d_mm": six,
                "limits_deg": [[-1, 1]] * 7,
            }
        )


def test_bad_limits():
    with pytest.raises(ValueError, match="lower < upper"):
        from_dh("bad", alpha_deg=[0] * 7, a_mm=[0] * 7, d_mm=[0] * 7, limits_deg=[[1, -1]] * 7)


def test_bad_jacobian_part(iiwa7):
    with pytest.raises(ValueError, match="'vel'"):
        iiwa7.jacobian(torch.zeros(1, 7, dtype=torch.float64), part="vel")
