"""Numerics of the orientation error and the time bound (issue #20 items 2, 3, 7): huge and
degenerate axis directions, poses rigid only to float32 precision, the rotation angle near zero,
and ``max_time_ms``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import ikml
from ikml.inputs import nearest_rotations
from ikml.problem import IKProblem
from ikml.robot import Robot, load_robot
from ikml.scoring import pose_errors
from ikml.solvers import LevenbergMarquardt, NewtonRaphson


def _arm(name: str) -> Robot:
    try:
        return load_robot(name)
    except ValueError as exc:  # the real arms need the [robots] extra
        pytest.skip(str(exc))


def _poses(robot: Robot, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    q = robot.sample_q(n, torch.Generator().manual_seed(seed))
    return q, robot.fk_pose(q)


def _angle_rad(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The geodesic angle between rotations (N, 3, 3), by scipy (its own orthonormalisation and
    quaternion log map): the independent reference."""
    return Rotation.from_matrix(np.swapaxes(r_target, 1, 2) @ r).magnitude()


# ------------------------------------------------------------------ item 2: axis directions
@pytest.mark.parametrize("scale", [1e200, 1e-200, 3.0])
def test_axis_directions_of_any_scale_are_normalised_without_overflow(iiwa7, scale):
    _, pose = _poses(iiwa7, 40, seed=1)
    z = pose[:, :3, 2]
    targets = torch.cat([pose[:, :3, 3], z * scale], dim=1)
    problem = IKProblem(iiwa7, targets)
    torch.testing.assert_close(problem.targets[:, 3:], z, atol=1e-15, rtol=0)
    res = ikml.solve(targets, method="lm", seed=0)
    fk = iiwa7.fk_pose(res.q)
    cos = (fk[:, :3, 2] * z).sum(dim=1).clamp(-1, 1)
    true_deg = torch.rad2deg(torch.acos(cos))
    assert res.success_rate >= 0.95
    assert bool((true_deg[res.success] < 1.0).all())
    torch.testing.assert_close(res.rot_err_deg, true_deg, atol=1e-5, rtol=0)


def test_zero_directions_are_refused_by_name(iiwa7):
    targets = torch.tensor(
        [[0.3, 0.1, 0.5, 0.0, 0.0, 1.0], [0.3, 0.1, 0.5, 0.0, 0.0, 0.0]], dtype=torch.float64
    )
    with pytest.raises(ValueError, match=r"rows \[1\] have a zero tool-axis direction"):
        IKProblem(iiwa7, targets)
    with pytest.raises(ValueError, match="zero tool-axis direction"):
        ikml.solve(targets, method="lm")
    with pytest.raises(ValueError, match="non-finite"):
        IKProblem(iiwa7, torch.tensor([[0.3, 0.1, 0.5, 0.0, math.inf, 1.0]]))


def test_degenerate_directions_never_succeed_on_either_path(iiwa7):
    """A direction that bypassed `IKProblem` (zero): every angle would pass as 0 before."""
    from ikml.kernels.chain import KIND_AXIS, check_rows
    from ikml.kernels.newton import solve_batch
    from ikml.lsq import columns, residual

    q = iiwa7.sample_q(4, torch.Generator().manual_seed(2))
    tgt = torch.cat([iiwa7.fk(q), torch.zeros(4, 3, dtype=torch.float64)], dim=1)
    pre, post, limits = iiwa7.kernel_chain(np.float64)
    axis = np.array([0.0, 0.0, 1.0])
    t_np = np.ascontiguousarray(tgt.numpy())
    fparams = np.array([1e-3, math.pi, 0.5, 1e-9, 0.1, 0.0, 16 * np.finfo(float).eps, 0.0])
    out = solve_batch(
        KIND_AXIS,
        t_np,
        axis,
        q.numpy()[:, None, :].copy(),
        1,
        pre,
        post,
        limits,
        np.arange(7),
        5,
        np.array([2], dtype=np.int64),
        fparams,
        0,
        False,
    )
    assert not out["success"].any()
    assert np.isfinite(out["q"]).all() and np.isfinite(out["err_m"]).all()
    # the compiled loop reads fparams without bounds checks: a short array is refused first
    with pytest.raises(ValueError, match="fparams"):
        solve_batch(KIND_AXIS, t_np, axis, q.numpy()[:, None, :].copy(), 1, pre, post, limits,
                    np.arange(7), 5, np.array([2]), fparams[:7], 0, False)  # fmt: skip
    _, rot, ok = check_rows(KIND_AXIS, q.numpy(), t_np, axis, pre, post, limits, 1e-3, math.pi)
    assert not ok.any() and not np.isfinite(rot).any()
    # torch: the one error function off the compiled path, and the least-squares residual
    _, rot_t = pose_errors(iiwa7, q.clone().requires_grad_(True), tgt)
    assert not bool(torch.isfinite(rot_t).any())
    flange, jac = iiwa7.fk_jacobian_cols(q.T.contiguous())
    _, _, _, rot_lsq = residual(flange, jac, columns(tgt), 0.5, torch.tensor([0.0, 0.0, 1.0]))
    assert not bool(torch.isfinite(rot_lsq).any())


# ------------------------------------------------------------------ item 3: float32 poses
def test_target_rotations_are_projected_onto_so3(iiwa7):
    _, pose = _poses(iiwa7, 200, seed=3)
    rounded = pose.float().double()  # rigid only to float32 precision
    r_in = rounded[:, :3, :3]
    gram = r_in.transpose(1, 2) @ r_in - torch.eye(3, dtype=torch.float64)
    assert float(gram.abs().max()) > 1e-8
    got = IKProblem(iiwa7, rounded).targets
    r = got[:, :3, :3]
    gram = r.transpose(1, 2) @ r - torch.eye(3, dtype=torch.float64)
    assert float(gram.abs().max()) < 1e-14
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(200, dtype=torch.float64))
    assert float((r - r_in).abs().max()) < 1e-6  # the nearest rotation: a float32 rounding away
    torch.testing.assert_close(got[:, :, 3], rounded[:, :, 3], rtol=0, atol=0)
    # an exact pose stays as it is
    torch.testing.assert_close(IKProblem(iiwa7, pose).targets, pose, rtol=0, atol=0)
    # the torch steps (other devices, autograd) give the compiled ones' rotations
    via_torch = nearest_rotations(rounded.clone().requires_grad_(True))
    torch.testing.assert_close(via_torch.detach(), got, atol=1e-15, rtol=0)
    assert nearest_rotations(pose.clone().requires_grad_(True)) is None


def _turned(pose: torch.Tensor, angles_rad: np.ndarray, seed: int) -> torch.Tensor:
    """Poses whose rotation is turned by the given angles about random axes."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(len(angles_rad), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    turn = Rotation.from_rotvec(axes * angles_rad[:, None]).as_matrix()
    out = pose.clone()
    out[:, :3, :3] = pose[:, :3, :3] @ torch.from_numpy(turn)
    return out


@pytest.mark.parametrize("path", ["kernel", "torch", "kernel_loop", "torch_loop"])
def test_reported_rotation_error_matches_an_independent_log_map(iiwa7, path):
    """Random angles and near-zero ones (1e-9..1e-4 rad), where acos((tr - 1) / 2) reports 0 or
    a rounding floor: held to scipy's angle of R_tᵀR."""
    rng = np.random.default_rng(4)
    angles = np.concatenate(
        [rng.uniform(1e-3, math.pi - 1e-3, 100), 10.0 ** rng.uniform(-9, -4, 100)]
    )
    q, pose = _poses(iiwa7, len(angles), seed=5)
    targets = _turned(pose, angles, seed=6)
    want = _angle_rad(targets[:, :3, :3].numpy(), pose[:, :3, :3].numpy())
    np.testing.assert_allclose(want, angles, rtol=1e-6, atol=0)  # the reference is sound
    if path == "kernel":
        _, rot = pose_errors(iiwa7, q, targets)
    elif path == "torch":
        _, rot = pose_errors(iiwa7, q.clone().requires_grad_(True), targets)
    else:  # the refiners' own error, at a seed that meets every tolerance as it is
        backend = path.split("_")[0]
        solver = LevenbergMarquardt(backend=backend, retries=[], max_iters=1)
        res = solver.solve(IKProblem(iiwa7, targets, tol_mm=1.0, rot_tol_deg=180.0), q[:, None])
        assert bool((res.iterations == 0).all())
        rot = torch.deg2rad(res.rot_err_deg)
    got = rot.detach().numpy()
    assert (got > 0).all()  # never 0 for a target not reached
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("name", ["iiwa7", "panda"])
def test_float32_rounded_poses_converge_at_tight_tolerances(name):
    """Poses computed in float32 (another library's FK) have RᵀR - I ~ 1e-7: solvable to
    0.001 deg and 1 µm like exact ones, and every success holds by an independent check."""
    robot = _arm(name)
    _, pose = _poses(robot, 1000, seed=7)
    rounded = pose.float().double()
    tol_mm, rot_tol_deg = 1e-3, 1e-3
    res = ikml.solve(
        rounded, method="lm", robot=name, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg, seed=0
    )
    ik = ikml.IK("lm", robot=name, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg)
    arrays = ik(rounded.numpy(), seed=0)  # the host path: no IKProblem on the way
    for q, success in ((res.q, res.success.numpy()), (torch.from_numpy(arrays.q), arrays.success)):
        assert success.mean() >= 0.999
        fk = robot.fk_pose(q)
        err_mm = (fk[:, :3, 3] - rounded[:, :3, 3]).norm(dim=1).numpy() * 1000
        rot_deg = np.degrees(_angle_rad(rounded[:, :3, :3].numpy(), fk[:, :3, :3].numpy()))
        assert (err_mm[success] < tol_mm).all() and (rot_deg[success] < rot_tol_deg).all()
    # the failures burned every iteration and restart before: as many as exact poses take now
    exact = ikml.solve(
        pose, method="lm", robot=name, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg, seed=0
    )
    assert float(res.iterations.double().mean()) < 1.2 * float(exact.iterations.double().mean())


# ------------------------------------------------------------------ item 7: max_time_ms
def _hard_batch(robot: Robot, n: int) -> torch.Tensor:
    """Pose targets, every other one unreachable (2 m up): those burn every iteration and
    restart round."""
    _, pose = _poses(robot, n, seed=8)
    pose[1::2, 2, 3] += 2.0
    return pose


def _fk_success(problem: IKProblem, q: torch.Tensor) -> torch.Tensor:
    err_m, rot = problem.errors(q)
    return problem.converged(err_m, rot) & problem.robot.within_limits(q)


@pytest.mark.parametrize("backend", ["kernel", "torch"])
@pytest.mark.parametrize("cls", [LevenbergMarquardt, NewtonRaphson])
def test_max_time_ms_stops_early_with_truthful_success(iiwa7, backend, cls):
    n = 40 if backend == "kernel" else 16
    problem = IKProblem(iiwa7, _hard_batch(iiwa7, n))
    free = cls(backend=backend).solve(problem, generator=torch.Generator().manual_seed(0))
    bounded = cls(backend=backend, max_time_ms=0.05).solve(
        problem, generator=torch.Generator().manual_seed(0)
    )
    assert int(bounded.iterations.sum()) < int(free.iterations.sum())
    assert torch.equal(bounded.success, _fk_success(problem, bounded.q))
    assert torch.equal(free.success, _fk_success(problem, free.q))
    err_m, _ = problem.errors(bounded.q)
    torch.testing.assert_close(bounded.err_mm, err_m * 1000, atol=1e-9, rtol=0)
    assert bool(iiwa7.within_limits(bounded.q, tol_rad=0.0).all())


def test_max_time_ms_through_the_api(iiwa7):
    pose = _hard_batch(iiwa7, 20)
    res = ikml.solve(pose, method="lm", max_time_ms=0.05, seed=0)
    free = ikml.solve(pose, method="lm", seed=0)
    assert int(res.iterations.sum()) < int(free.iterations.sum())
    assert torch.equal(res.success, _fk_success(IKProblem(iiwa7, pose), res.q))
    for method in ("lm", "nr"):
        out = ikml.IK(method, robot="iiwa7", max_time_ms=0.05)(pose.numpy(), seed=0)
        assert int(out.iterations.sum()) < int(free.iterations.sum())
        assert np.array_equal(
            out.success, _fk_success(IKProblem(iiwa7, pose), torch.from_numpy(out.q)).numpy()
        )
    # a generous bound changes nothing
    same = ikml.solve(pose[::2], method="lm", max_time_ms=60_000.0, seed=0)
    ref = ikml.solve(pose[::2], method="lm", seed=0)
    assert torch.equal(same.q, ref.q)


@pytest.mark.parametrize("value", [-1.0, 0.0, float("nan"), math.inf, "1", True])
def test_bad_max_time_ms_is_a_value_error_naming_it(value):
    with pytest.raises(ValueError, match="max_time_ms must be"):
        LevenbergMarquardt(max_time_ms=value)
    with pytest.raises(ValueError, match="max_time_ms must be"):
        ikml.get_solver("nr", max_time_ms=value)
    with pytest.raises(ValueError, match="max_time_ms must be"):
        ikml.IK("lm", max_time_ms=value)
