"""Frames and margins at the API's edge (`ikml.frames`): targets in a world frame the base stands
in (``base_pose``), targets of a tool after the flange (``tool_offset``), limits kept away from
(``limit_margin_rad``, ``limit_margin_m``); the one default tolerance; full poses on arms of
fewer than 6 joints.

Every check re-derives what it asserts independently: FK of the returned q (`Robot.fk_pose`),
carried into the world or out to the tool by plain numpy.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import ikml
from ikml.frames import LowDofPoseWarning, limit_margins, margin_robot
from ikml.problem import DEFAULT_ROT_TOL_DEG, DEFAULT_TOL_MM, IKProblem
from ikml.registry import conf_dir
from ikml.robot import from_dh

TOL_M = 1e-3
ROT_TOL_RAD = 0.01


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _transform(rx: float, ry: float, rz: float, p: tuple[float, float, float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = _rot("z", rz) @ _rot("y", ry) @ _rot("x", rx)
    t[:3, 3] = p
    return t


def _random_transforms(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([
        _transform(*rng.uniform(-math.pi, math.pi, 3), tuple(rng.uniform(-2.0, 2.0, 3)))
        for _ in range(n)
    ])  # fmt: skip


def _angle(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """(B,) geodesic angle between rotations (B, 3, 3) [rad]."""
    cos = (np.einsum("bij,bij->b", ra, rb) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


@pytest.fixture(scope="module")
def arm():
    return ikml.load_robot("iiwa7")


@pytest.fixture(scope="module")
def q_true(arm):
    return arm.sample_q(64, torch.Generator().manual_seed(7))


BASE = _transform(0.3, -0.2, 1.1, (1.5, -0.4, 0.25))
TOOL = _transform(0.0, 0.6, 0.2, (0.02, -0.01, 0.12))  # a 12 cm tool, tilted


# ---------------------------------------------------------------------------- base_pose
@pytest.mark.parametrize("per_row", [False, True], ids=["one-base", "per-row"])
def test_base_pose_solves_world_poses_as_the_base_frame_ones(arm, q_true, per_row):
    """Poses given in the world with the base at ``base_pose``: the same success and q as the
    same poses carried into the base frame by hand, and the world error of each solution
    (FK, carried into the world by numpy) is the reported one and within the tolerances."""
    base = _random_transforms(len(q_true), 3) if per_row else BASE
    flange = arm.fk_pose(q_true).numpy()  # (B, 4, 4) in the base frame
    world = base @ flange
    by_hand = np.linalg.inv(base) @ world
    res = ikml.solve(torch.from_numpy(world), method="lm", base_pose=base)
    ref = ikml.solve(torch.from_numpy(by_hand), method="lm")
    assert res.success_rate >= 0.95
    assert torch.equal(res.success, ref.success)
    torch.testing.assert_close(res.q, ref.q, rtol=0, atol=1e-6)
    got = base @ arm.fk_pose(res.q).numpy()
    err_mm = np.linalg.norm(got[:, :3, 3] - world[:, :3, 3], axis=1) * 1000.0
    rot = _angle(got[:, :3, :3], world[:, :3, :3])
    ok = res.success.numpy()
    assert (err_mm[ok] < 1.0).all() and (rot[ok] < ROT_TOL_RAD).all()
    np.testing.assert_allclose(res.err_mm.numpy(), err_mm, rtol=0, atol=1e-6)


def test_base_pose_of_positions_and_axis_targets(arm, q_true):
    """Positions p_w = R p + t and axis targets (p_w, R d): solved, the FK of q carried into
    the world meets them (position and tool-axis direction), per call and per row."""
    flange = arm.fk_pose(q_true).numpy()
    bases = _random_transforms(len(q_true), 5)
    for base in (BASE, bases):
        world = base @ flange
        positions = world[:, :3, 3]
        res = ikml.solve(positions, method="lm", base_pose=base)
        got = base @ arm.fk_pose(res.q).numpy()
        ok = res.success.numpy()
        assert ok.mean() >= 0.95
        assert (np.linalg.norm(got[ok, :3, 3] - positions[ok], axis=1) < TOL_M).all()
        axis = np.concatenate([positions, world[:, :3, 2]], axis=1)  # the flange z, world
        res = ikml.solve(axis, method="lm", base_pose=base)
        got = base @ arm.fk_pose(res.q).numpy()
        ok = res.success.numpy()
        assert ok.mean() >= 0.95
        cos = np.einsum("bi,bi->b", got[:, :3, 2], world[:, :3, 2])
        assert (np.arccos(np.clip(cos[ok], -1, 1)) < ROT_TOL_RAD).all()
        assert (np.linalg.norm(got[ok, :3, 3] - positions[ok], axis=1) < TOL_M).all()


def test_ik_base_pose_per_instance_and_per_call(arm, q_true):
    """`ikml.IK`: a base pose bound at construction, replaced by a call's own (one per row);
    the same success and q as `ikml.solve` given the same base pose."""
    world = BASE @ arm.fk_pose(q_true).numpy()
    ik = ikml.IK("lm", robot="iiwa7", base_pose=BASE)
    out = ik(world)
    assert out.success.mean() >= 0.95
    got = BASE @ arm.fk_pose(torch.from_numpy(out.q)).numpy()
    assert (np.linalg.norm(got[out.success, :3, 3] - world[out.success, :3, 3], axis=1)
            < TOL_M).all()  # fmt: skip
    ref = ikml.solve(world, method="lm", base_pose=BASE)
    assert np.array_equal(out.success, ref.success.numpy())
    bases = _random_transforms(len(q_true), 11)
    world2 = bases @ arm.fk_pose(q_true).numpy()
    out2 = ik(world2, base_pose=bases)
    got2 = bases @ arm.fk_pose(torch.from_numpy(out2.q)).numpy()
    assert out2.success.mean() >= 0.95
    assert (np.linalg.norm(got2[out2.success, :3, 3] - world2[out2.success, :3, 3], axis=1)
            < TOL_M).all()  # fmt: skip
    # without a base pose the world targets are far from what the arm reaches from the origin
    plain = ikml.IK("lm", robot="iiwa7")(world2)
    assert plain.success.mean() < 0.5


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.eye(3), r"base_pose must be a rigid transform \(4, 4\) or \(B, 4, 4\) with B = 4"),
        (np.stack([np.eye(4)] * 3), r"base_pose has 3 rows .* 4 targets"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), r"base_pose is not a rigid transform: rotation block"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), r"base_pose is not a rigid transform: .*proper"),
        (np.array(np.eye(4) + np.eye(4, k=-3)), r"base_pose is not a rigid transform: bottom"),
        (np.full((4, 4), np.nan), r"base_pose has non-finite entries"),
        (np.stack([np.eye(4), np.eye(4), np.diag([2.0, 1, 1, 1]), np.eye(4)]),
         r"base_pose\[2\] is not a rigid transform"),
    ],
)  # fmt: skip
def test_base_pose_is_checked(arm, q_true, bad, match):
    with pytest.raises(ValueError, match=match):
        ikml.solve(arm.fk(q_true[:4]), method="lm", base_pose=bad)
    with pytest.raises(ValueError, match=match):
        ikml.IK("lm")(arm.fk(q_true[:4]).numpy(), base_pose=bad)


def test_frames_leave_the_callers_arrays_alone(arm, q_true):
    world = BASE @ arm.fk_pose(q_true[:4]).numpy()
    base, keep_world = BASE.copy(), world.copy()
    ikml.solve(world, method="lm", base_pose=base, tool_offset=TOOL)
    ikml.IK("lm")(world, base_pose=base, tool_offset=TOOL)
    assert np.array_equal(base, BASE) and np.array_equal(world, keep_world)


# ---------------------------------------------------------------------------- tool_offset
def test_tool_offset_pose_targets_reach_the_tool_pose(arm, q_true):
    """Poses of a 12 cm tool: the flange FK of q times the tool offset is the target, within
    the tolerances wherever success is reported, and the reported errors are the tool's."""
    target = arm.fk_pose(q_true).numpy() @ TOOL
    for name, out in (
        ("solve", ikml.solve(target, method="lm", tool_offset=TOOL)),
        ("IK", ikml.IK("lm", tool_offset=TOOL)(target)),
    ):
        q = out.q if isinstance(out.q, torch.Tensor) else torch.from_numpy(out.q)
        ok = np.asarray(out.success)
        got = arm.fk_pose(q).numpy() @ TOOL
        err_mm = np.linalg.norm(got[:, :3, 3] - target[:, :3, 3], axis=1) * 1000.0
        rot = _angle(got[:, :3, :3], target[:, :3, :3])
        assert ok.mean() >= 0.95, name
        assert (err_mm[ok] < 1.0).all() and (rot[ok] < ROT_TOL_RAD).all(), name
        np.testing.assert_allclose(np.asarray(out.err_mm), err_mm, rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.radians(np.asarray(out.rot_err_deg)), rot, atol=1e-6)
        # the flange itself is a tool length away from the target: the tool was solved for
        assert (np.linalg.norm(arm.fk(q).numpy() - target[:, :3, 3], axis=1) > 0.1).all()


def test_tool_offset_position_targets_solve_on_the_tool_arm(arm, q_true):
    """Positions of the tool point: solved on ``robot.with_tool`` (lm), the tool point of the
    FK of q meets them; with the base pose too."""
    target = BASE @ arm.fk_pose(q_true).numpy() @ TOOL
    pos = target[:, :3, 3]
    res = ikml.solve(pos, method="lm", tool_offset=TOOL, base_pose=BASE)
    out = ikml.IK("lm", tool_offset=TOOL, base_pose=BASE)(pos)
    for q, ok, err_mm in ((res.q, res.success.numpy(), res.err_mm.numpy()),
                          (torch.from_numpy(out.q), out.success, out.err_mm)):  # fmt: skip
        tip = (BASE @ arm.fk_pose(q).numpy() @ TOOL)[:, :3, 3]
        assert ok.mean() >= 0.95
        assert (np.linalg.norm(tip[ok] - pos[ok], axis=1) < TOL_M).all()
        np.testing.assert_allclose(err_mm, np.linalg.norm(tip - pos, axis=1) * 1000.0, atol=1e-6)


@pytest.fixture(scope="module")
def knn_root(arm, tmp_path_factory) -> Path:
    """An artefact root with a k-NN checkpoint of the bare iiwa7 (what ``knnlm`` loads), fitted
    on 3000 FK rows in-process: a learned method in a second."""
    from sklearn.neighbors import KNeighborsRegressor

    from ikml.models.base import TrainData, save_checkpoint
    from ikml.models.sklearn import SklearnPredictor

    root = tmp_path_factory.mktemp("frames_root")
    q = arm.sample_q(3000, torch.Generator().manual_seed(3))
    pos = arm.fk(q)
    model = SklearnPredictor(KNeighborsRegressor(n_neighbors=1), name="knn")
    model.fit(TrainData(pos[:2700], q[:2700], pos[2700:], q[2700:]), robot=arm)
    meta = {"name": "knn", "kind": model.kind, "robot": arm.name, "robot_hash": arm.hash,
            "dof": arm.dof,
            "class": f"{type(model).__module__}.{type(model).__qualname__}"}  # fmt: skip
    save_checkpoint(model, root / "checkpoints" / arm.name / "knn", meta)
    return root


def test_tool_offset_with_a_learned_method(arm, q_true, knn_root, monkeypatch):
    """A learned method (knnlm: its checkpoint fits the bare flange) solves a tool's poses
    through the flange, and refuses a tool's positions by a plain error naming the way out."""
    monkeypatch.setenv("IKML_ROOT", str(knn_root))
    target = arm.fk_pose(q_true).numpy() @ TOOL
    res = ikml.solve(target, method="knnlm", tool_offset=TOOL)
    assert res.success_rate >= 0.9
    refusal = r"tool_offset with position or axis targets .* learned predictor .* \(B, 4, 4\)"
    with pytest.raises(ValueError, match=refusal):
        ikml.solve(target[:, :3, 3], method="knnlm", tool_offset=TOOL)
    with pytest.raises(ValueError, match=refusal):
        ikml.IK("knnlm", tool_offset=TOOL)(target[:4, :3, 3])
    axis = np.concatenate([target[:, :3, 3], target[:, :3, 2]], axis=1)
    with pytest.raises(ValueError, match=refusal):
        ikml.solve(axis, method="knnlm", tool_offset=TOOL)
    # and a checkpoint of another arm is still refused as before
    with pytest.raises(ValueError, match="trained on robot 'iiwa7'"):
        ikml.get_solver("knnlm").solve(IKProblem(arm.with_tool(TOOL), torch.from_numpy(
            target[:, :3, 3])))  # fmt: skip


def test_tool_offset_is_checked(arm, q_true):
    bad = TOOL.copy()
    bad[:3, :3] *= 1.01
    with pytest.raises(ValueError, match="tool_offset is not a rigid transform"):
        ikml.solve(arm.fk(q_true[:2]), method="lm", tool_offset=bad)
    with pytest.raises(ValueError, match=r"tool_offset must be a rigid transform \(4, 4\)"):
        ikml.IK("lm", tool_offset=np.stack([TOOL, TOOL]))


# ---------------------------------------------------------------------------- limit margins
@pytest.mark.parametrize("margin", [0.0, 0.2])
def test_limit_margin_keeps_solutions_off_the_limits(arm, margin):
    """Every success lies within the limits shrunk by the margin, and the reported margin is
    each q's recomputed distance to the original limits; 0.0 reports without shrinking."""
    q = arm.sample_q(128, torch.Generator().manual_seed(21))
    poses = arm.fk_pose(q)
    lim = arm.limits.numpy()
    res = ikml.solve(poses, method="lm", limit_margin_rad=margin)
    out = ikml.IK("lm", limit_margin_rad=margin)(poses.numpy())
    for qs, ok, reported in (
        (res.q.numpy(), res.success.numpy(), res.limit_margin_rad.numpy()),
        (out.q, out.success, out.limit_margin_rad),
    ):
        assert ok.mean() >= 0.8
        inside = (qs >= lim[:, 0] + margin - 1e-9) & (qs <= lim[:, 1] - margin + 1e-9)
        assert inside[ok].all()
        recomputed = np.minimum(qs - lim[:, 0], lim[:, 1] - qs).min(axis=1)
        np.testing.assert_array_equal(reported, recomputed)
        assert (reported[ok] >= margin - 1e-9).all()
    assert np.isinf(res.limit_margin_m.numpy()).all()  # the iiwa has no prismatic joint
    assert np.isinf(out.limit_margin_m).all()
    if margin:
        # the random q reach every joint's range: some of them lie in the margin, and those
        # solved are solved elsewhere (within the margin no success is allowed)
        near = np.minimum(q.numpy() - lim[:, 0], lim[:, 1] - q.numpy()).min(axis=1) < margin
        assert near.any()
        assert (res.limit_margin_rad.numpy()[res.success.numpy()] >= margin - 1e-9).all()


def test_no_margin_asked_reports_none(arm, q_true):
    res = ikml.solve(arm.fk(q_true[:4]), method="lm")
    out = ikml.IK("lm")(arm.fk(q_true[:4]).numpy())
    assert res.limit_margin_rad is None and res.limit_margin_m is None
    assert out.limit_margin_rad is None and out.limit_margin_m is None


def test_limit_margin_seeds_in_the_margin_are_clamped_not_refused(arm):
    """A seed (the arm's current joints) inside the margin is legitimate: clamped into the
    shrunk limits; one outside the robot's own limits is still refused."""
    lim = arm.limits
    # joint 2 0.01 rad from its upper limit, margin 0.1; the bent elbow lets the others make
    # up for it
    seed = torch.tensor([[0.3, float(lim[1, 1]) - 0.01, 0.5, -1.0, 0.2, 0.8, 0.0]],
                        dtype=torch.float64)  # fmt: skip
    target = arm.fk(seed)
    res = ikml.solve(target, method="lm", limit_margin_rad=0.1, seeds=seed)
    assert bool(res.success.all()) and float(res.limit_margin_rad[0]) >= 0.1 - 1e-9
    out = ikml.IK("lm", limit_margin_rad=0.1)(target.numpy(), seeds=seed.numpy(),
                                                q_current=seed.numpy())  # fmt: skip
    assert out.success.all() and out.limit_margin_rad[0] >= 0.1 - 1e-9
    outside = seed.clone()
    outside[0, 1] = lim[1, 1] + 0.1
    with pytest.raises(ValueError, match="outside the joint limits"):
        ikml.solve(target, method="lm", limit_margin_rad=0.1, seeds=outside)


def test_limit_margin_too_large_names_the_joint(arm):
    # the iiwa's joints 2, 4, 6 span ±120°: 2.1 rad is past half of that, not of the others
    with pytest.raises(ValueError, match=r"limit_margin_rad=2.1 leaves joint 1 \('joint2'"):
        ikml.solve(arm.fk(arm.sample_q(2)), method="lm", limit_margin_rad=2.1)
    with pytest.raises(ValueError, match=r"limit_margin_rad must be a finite number >= 0"):
        ikml.IK("lm", limit_margin_rad=-0.1)
    with pytest.raises(ValueError, match=r"limit_margin_m must be a finite number >= 0"):
        ikml.solve(arm.fk(arm.sample_q(2)), method="lm", limit_margin_m=float("nan"))


def test_margin_robot_and_limit_margins(arm):
    shrunk = margin_robot(arm, 0.25)
    np.testing.assert_allclose(shrunk.limits.numpy(), arm.limits.numpy() + np.array([0.25, -0.25]))
    assert margin_robot(arm, 0.0) is arm and margin_robot(arm) is arm
    q = arm.limits[:, 0][None] + 0.3
    m_rad, m_m = limit_margins(arm, q)
    torch.testing.assert_close(m_rad, torch.tensor([0.3], dtype=torch.float64))
    assert math.isinf(float(m_m[0]))
    m_np, _ = limit_margins(arm, q.numpy())
    np.testing.assert_allclose(m_np, [0.3])


def test_limit_margin_with_a_learned_method(arm, knn_root, monkeypatch):
    """A learned method keeps its checkpoint under a margin (the same chain, shrunk limits)."""
    monkeypatch.setenv("IKML_ROOT", str(knn_root))
    q = arm.sample_q(64, torch.Generator().manual_seed(4))
    res = ikml.solve(arm.fk(q), method="knnlm", limit_margin_rad=0.1)
    assert res.success_rate >= 0.9 and bool((res.limit_margin_rad[res.success] >= 0.1 - 1e-9).all())


_PRISMATIC_URDF = """<robot name="slider">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/>
  <joint name="lift" type="prismatic"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.5" effort="10" velocity="1"/></joint>
  <joint name="turn" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/></joint>
  <joint name="reach" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="1"/></joint>
</robot>
"""


def test_limit_margin_m_on_prismatic_joints(tmp_path):
    """An arm with a prismatic joint: ``limit_margin_m`` [m] shrinks it, ``limit_margin_rad``
    the revolute ones, and each is reported over its own kind of joint."""
    from ikml.robot import from_urdf

    path = tmp_path / "slider.urdf"
    path.write_text(_PRISMATIC_URDF)
    try:
        robot = from_urdf(path, "l3", name="slider")
    except ValueError as exc:  # pragma: no cover - an ikml that refuses prismatic joints
        pytest.skip(f"prismatic joints not supported here: {exc}")
    assert robot.is_prismatic.tolist() == [True, False, False]
    q = robot.sample_q(64, torch.Generator().manual_seed(2))
    res = ikml.solve(robot.fk(q), method="lm", robot=robot, limit_margin_rad=0.1,
                     limit_margin_m=0.05)  # fmt: skip
    ok = res.success.numpy()
    assert ok.mean() >= 0.6
    qs, lim = res.q.numpy(), robot.limits.numpy()
    np.testing.assert_array_equal(
        res.limit_margin_m.numpy(), np.minimum(qs[:, 0] - lim[0, 0], lim[0, 1] - qs[:, 0])
    )
    np.testing.assert_array_equal(
        res.limit_margin_rad.numpy(),
        np.minimum(qs[:, 1:] - lim[1:, 0], lim[1:, 1] - qs[:, 1:]).min(axis=1),
    )
    assert (res.limit_margin_m.numpy()[ok] >= 0.05 - 1e-9).all()
    assert (res.limit_margin_rad.numpy()[ok] >= 0.1 - 1e-9).all()
    with pytest.raises(ValueError, match=r"limit_margin_m=0.3 leaves joint 0 \('lift'.* m\)"):
        ikml.solve(robot.fk(q), method="lm", robot=robot, limit_margin_m=0.3)


# ---------------------------------------------------------------------------- tolerances
def test_default_rotation_tolerance_is_0_01_rad(arm):
    """The default success threshold on orientation is 0.01 rad everywhere: a pose 0.8° off
    (the flange turned about its own z, a pose the arm reaches exactly) is not met by default,
    0.4° off is (judged by `IKProblem.result` on the exact q)."""
    assert DEFAULT_ROT_TOL_DEG == pytest.approx(math.degrees(0.01), rel=1e-15)
    assert DEFAULT_TOL_MM == 1.0
    q = arm.sample_q(8, torch.Generator().manual_seed(9))
    pose = arm.fk_pose(q)
    for deg, met in ((0.8, False), (0.4, True)):
        turn = torch.eye(4, dtype=torch.float64)
        turn[:3, :3] = torch.from_numpy(_rot("z", math.radians(deg)))
        res = IKProblem(arm, pose @ turn).result(q)
        assert bool((res.success == met).all()), deg
        # ikml.solve and ikml.IK from the exact q: a seed that meets the default tolerance
        # comes back as it is, with 0 iterations; one that does not is iterated on
        solved = ikml.solve(pose @ turn, method="lm", seeds=q)
        out = ikml.IK("lm")((pose @ turn).numpy(), seeds=q.numpy())
        for its in (solved.iterations.numpy(), out.iterations):
            assert ((its == 0) == met).all(), deg
        if met:
            assert torch.equal(solved.q, q) and np.array_equal(out.q, q.numpy())


def test_stage_configs_share_the_default_tolerances():
    for rel, key in (("batch.yaml", "batch"), ("view.yaml", "view"), ("eval/default.yaml", None)):
        cfg = yaml.safe_load((conf_dir() / rel).read_text())
        node = cfg if key is None else cfg[key]
        assert node["rot_tol_deg"] == DEFAULT_ROT_TOL_DEG, rel
        assert node["tol_mm"] == DEFAULT_TOL_MM, rel


# ---------------------------------------------------------------------------- low-DOF arms
def _five_dof(name: str, limit_deg: float = 170.0):
    """A 5-DOF arm; the limits make its hash (warnings are once per robot hash)."""
    return from_dh(name, alpha_deg=[-90, 0, 0, -90, 0], a_mm=[0, 300, 250, 0, 0],
                   d_mm=[200, 0, 0, 0, 80], limits_deg=[[-limit_deg, limit_deg]] * 5,
                   dof=5)  # fmt: skip


def test_full_poses_on_a_five_dof_arm_warn_once_and_can_refuse():
    robot = _five_dof("five_warn", 169.0)
    q = robot.sample_q(4, torch.Generator().manual_seed(0))
    pose = robot.fk_pose(q)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ikml.solve(pose, method="lm", robot=robot, max_iters=2, retries=[])
        ikml.solve(pose, method="lm", robot=robot, max_iters=2, retries=[])
        ikml.IK("lm", robot=robot, max_iters=2, retries=[])(pose.numpy())
    low = [w for w in caught if issubclass(w.category, LowDofPoseWarning)]
    assert len(low) == 1
    assert "5 joints" in str(low[0].message) and "(B, 6)" in str(low[0].message)
    assert low[0].filename == __file__  # it points at the caller's line
    # axis targets and positions fit the arm: no warning
    other = _five_dof("five_quiet", 168.0)
    axis = torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LowDofPoseWarning)
        ikml.solve(axis, method="lm", robot=other, max_iters=2, retries=[])
        ikml.solve(pose[:, :3, 3], method="lm", robot=other, max_iters=2, retries=[])
        ikml.solve(pose, method="lm", robot=other, pose_on_low_dof="ignore", max_iters=2)
    with pytest.raises(ValueError, match=r"5 joints.*axis targets \(B, 6\)"):
        ikml.solve(pose, method="lm", robot=other, pose_on_low_dof="error")
    with pytest.raises(ValueError, match=r"5 joints.*axis targets \(B, 6\)"):
        ikml.IK("lm", robot=other, pose_on_low_dof="error")(pose.numpy())
    with pytest.raises(ValueError, match="pose_on_low_dof must be one of"):
        ikml.IK("lm", robot=other, pose_on_low_dof="raise")


def test_axis_targets_solve_a_five_dof_arm():
    """What the warning points to: axis targets (position + tool direction) of a 5-DOF arm."""
    robot = _five_dof("five_axis")
    q = robot.sample_q(64, torch.Generator().manual_seed(1))
    pose = robot.fk_pose(q)
    axis = torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)
    res = ikml.solve(axis, method="lm", robot=robot)
    assert res.success_rate >= 0.9
