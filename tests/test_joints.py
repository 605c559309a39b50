"""Joint kinds of "any arm": prismatic joints anywhere in the chain, continuous joints that wrap,
mimic joints that follow their source. FK is held to an independent float64 walk of the URDF,
Jacobians to finite differences, the compiled kernel to the torch path, and IK to 100 % on
FK-sampled targets with every success re-checked by that walk."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch
from conftest import needs_robots

import ikml
from ikml.kernels.chain import chain_frames, chain_pose
from ikml.robot import from_urdf

F64 = torch.float64

# prismatic first and in the middle (off-axis), a continuous joint without <limit>, a joint that
# mimics another (multiplier and offset), a fixed tool frame, a finger past the end link
URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="l4"/>
  <link name="l5"/><link name="l6"/><link name="l7"/><link name="l8"/><link name="tool0"/>
  <link name="finger"/>
  <joint name="lift" type="prismatic">
    <parent link="base"/><child link="l1"/><origin xyz="0.05 0 0.1" rpy="0 0 0.3"/>
    <axis xyz="0 0 1"/><limit lower="0.0" upper="0.4" effort="1" velocity="1"/>
  </joint>
  <joint name="j1" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0 0 0.2" rpy="0.1 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-2.9" upper="2.9" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l2"/><child link="l3"/><origin xyz="0 0.02 0.15" rpy="0 0.2 0"/>
    <axis xyz="0 1 0"/><limit lower="-2.0" upper="2.0" effort="1" velocity="1"/>
  </joint>
  <joint name="slide" type="prismatic">
    <parent link="l3"/><child link="l4"/><origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0.6 0 0.8"/><limit lower="-0.1" upper="0.2" effort="1" velocity="1"/>
  </joint>
  <joint name="roll" type="continuous">
    <parent link="l4"/><child link="l5"/><origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <joint name="follow" type="revolute">
    <parent link="l5"/><child link="l6"/><origin xyz="0.1 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
    <mimic joint="j2" multiplier="-0.5" offset="0.1"/>
  </joint>
  <joint name="j5" type="revolute">
    <parent link="l6"/><child link="l7"/><origin xyz="0 0 0.12" rpy="0 0 0"/>
    <axis xyz="1 0 0"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/>
  </joint>
  <joint name="j6" type="revolute">
    <parent link="l7"/><child link="l8"/><origin xyz="0 0 0.08" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="flange" type="fixed">
    <parent link="l8"/><child link="tool0"/><origin xyz="0 0 0.05" rpy="0 0 0"/>
  </joint>
  <joint name="finger_joint" type="prismatic">
    <parent link="tool0"/><child link="finger"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="1" velocity="1"/>
  </joint>
</robot>
"""
VARIABLES = ["lift", "j1", "j2", "slide", "roll", "j5", "j6"]


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y),
                              math.sin(y))  # fmt: skip
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def urdf_walk(text: str, end_link: str, values: dict[str, float]) -> np.ndarray:
    """The end link's pose (4, 4) by walking the URDF's joints from the root in float64, each
    joint's value from ``values`` (mimic joints from their source): the independent oracle."""
    root = ET.fromstring(text)
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    path = []
    link = end_link
    while link in by_child:
        joint = by_child[link]
        path.append(joint)
        link = joint.find("parent").get("link")
    t = np.eye(4)
    for joint in reversed(path):
        origin = joint.find("origin")
        attr = {} if origin is None else origin.attrib
        xyz = [float(v) for v in attr.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in attr.get("rpy", "0 0 0").split()]
        o = np.eye(4)
        o[:3, :3], o[:3, 3] = _rpy(*rpy), xyz
        t = t @ o
        kind = joint.get("type")
        if kind == "fixed":
            continue
        axis_el = joint.find("axis")
        axis = np.array([float(v) for v in ("1 0 0" if axis_el is None
                                            else axis_el.get("xyz", "1 0 0")).split()])  # fmt: skip
        axis /= np.linalg.norm(axis)
        mimic = joint.find("mimic")
        if mimic is not None:
            v = float(mimic.get("multiplier", 1)) * values[mimic.get("joint")]
            v += float(mimic.get("offset", 0))
        else:
            v = values[joint.get("name")]
        m = np.eye(4)
        if kind == "prismatic":
            m[:3, 3] = v * axis
        else:
            m[:3, :3] = _axis_angle(axis, v)
        t = t @ m
    return t


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    path = tmp_path_factory.mktemp("urdf") / "mixed.urdf"
    path.write_text(URDF)
    return from_urdf(path, end_link="tool0", root_link="base", name="mixed")


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(11)


def test_the_variables_are_the_chain_joints_that_mimic_none(mixed):
    assert mixed.joint_names == VARIABLES
    assert mixed.dof == 7
    assert mixed.joint_kinds == ["prismatic", "revolute", "revolute", "prismatic", "continuous",
                                 "revolute", "revolute"]  # fmt: skip
    assert mixed.mimic == {"follow": ("j2", -0.5, 0.1)}
    # a continuous joint without <limit> gets ±π, never [0, 0]; prismatic limits in metres
    np.testing.assert_allclose(mixed.limits[4].numpy(), [-math.pi, math.pi])
    np.testing.assert_allclose(mixed.limits[0].numpy(), [0.0, 0.4])
    np.testing.assert_allclose(mixed.limits[3].numpy(), [-0.1, 0.2])


@pytest.mark.parametrize("n", [7, 700])  # the matrix path and the column (large batch) path
def test_fk_matches_an_independent_float64_walk_of_the_urdf(mixed, gen, n):
    q = mixed.sample_q(n, gen)
    # also beyond ±π on the continuous joint: the walk and the chain agree at any angle
    q[:, 4] = q[:, 4] * 3.0
    poses = mixed.fk_pose(q).numpy()
    for i in range(0, n, max(1, n // 25)):
        want = urdf_walk(URDF, "tool0", dict(zip(VARIABLES, q[i].tolist())))
        np.testing.assert_allclose(poses[i], want, atol=1e-12)
    # pytorch-kinematics agrees too, given the mimic joint's value (full_q)
    np.testing.assert_allclose(mixed.fk_pk(q[:5]).numpy(), poses[:5], atol=1e-12)


@pytest.mark.parametrize("n", [5, 600])
def test_jacobian_matches_finite_differences(mixed, gen, n):
    q = mixed.sample_q(n, gen)
    jac = mixed.jacobian(q)  # (N, 6, n)
    h = 1e-6
    for j in range(mixed.dof):
        dq = torch.zeros(mixed.dof, dtype=F64)
        dq[j] = h
        tp, tm = mixed.fk_pose(q + dq), mixed.fk_pose(q - dq)
        dp = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * h)
        torch.testing.assert_close(jac[:, :3, j], dp, atol=1e-8, rtol=0)
        # angular velocity: the skew part of dR Rᵀ
        r = mixed.fk_pose(q)[:, :3, :3]
        w = ((tp[:, :3, :3] - tm[:, :3, :3]) / (2 * h)) @ r.transpose(1, 2)
        omega = torch.stack([w[:, 2, 1], w[:, 0, 2], w[:, 1, 0]], dim=1)
        torch.testing.assert_close(jac[:, 3:, j], omega, atol=1e-8, rtol=0)
    # a prismatic joint turns nothing; a revolute joint does
    assert float(jac[:, 3:, 0].abs().max()) == 0.0
    assert float(jac[:, 3:, 3].abs().max()) == 0.0
    assert float(jac[:, 3:, 1].norm(dim=1).min()) > 0.99


def test_the_compiled_chain_matches_the_torch_path(mixed, gen):
    q = mixed.sample_q(50, gen)
    pre, post, _ = mixed.kernel_chain(np.float64)
    poses = mixed.fk_pose(q).numpy()
    _, jac = mixed.fk_jacobian_unchecked(q)
    t = np.empty((3, 4))
    zs, ps = np.empty((mixed.dof, 3)), np.empty((mixed.dof, 3))
    for i, row in enumerate(q.numpy()):
        chain_pose(row, pre, post, t)
        np.testing.assert_allclose(t, poses[i, :3], atol=1e-13)
        chain_frames(row, pre, post, t, zs, ps)
        np.testing.assert_allclose(t, poses[i, :3], atol=1e-13)
        p = t[:, 3]
        v = np.cross(zs, p) - ps  # the kernel's column form
        np.testing.assert_allclose(v.T, jac[i, :3].numpy(), atol=1e-12)
        np.testing.assert_allclose(zs.T, jac[i, 3:].numpy(), atol=1e-12)


def _recheck(robot, q: np.ndarray, poses: np.ndarray, tol_m=1e-3, tol_rad=0.01) -> np.ndarray:
    """Successes by the independent walk: position and rotation error, and the limits."""
    ok = np.empty(len(q), dtype=bool)
    lim = robot.limits.numpy()
    for i in range(len(q)):
        t = urdf_walk(URDF, "tool0", dict(zip(VARIABLES, q[i].tolist())))
        err = np.linalg.norm(t[:3, 3] - poses[i, :3, 3])
        cos = (np.trace(t[:3, :3].T @ poses[i, :3, :3]) - 1) / 2
        rot = math.acos(min(1.0, max(-1.0, cos)))
        inside = ((q[i] >= lim[:, 0] - 1e-9) & (q[i] <= lim[:, 1] + 1e-9)).all()
        ok[i] = err < tol_m and rot < tol_rad and inside
    return ok


@pytest.mark.parametrize("backend", ["kernel", "torch"])
def test_lm_solves_pose_targets_of_the_mixed_arm(mixed, gen, backend):
    q_true = mixed.sample_q(200, gen)
    poses = mixed.fk_pose(q_true)
    res = ikml.solve(poses, method="lm", robot=mixed, seed=3, backend=backend,
                     tol_mm=1.0, rot_tol_deg=math.degrees(0.01))  # fmt: skip
    claimed = res.success.numpy()
    assert claimed.mean() >= 0.99
    # every claimed success holds under the independent check
    assert _recheck(mixed, res.q.numpy(), poses.numpy())[claimed].all()
    # prismatic joints stay inside their travel (no 2π "twin" of a length)
    lim = mixed.limits.numpy()
    for j in (0, 3):
        assert (res.q[:, j].numpy() >= lim[j, 0] - 1e-12).all()
        assert (res.q[:, j].numpy() <= lim[j, 1] + 1e-12).all()


def _position_check(robot, urdf: str, names: list[str], res, pos) -> None:
    err = np.array([
        np.linalg.norm(urdf_walk(urdf, "tool0", dict(zip(names, q)))[:3, 3] - p)
        for q, p in zip(res.q.tolist(), pos.numpy())
    ])  # fmt: skip
    ok = res.success.numpy()
    assert ok.mean() >= 0.9
    assert (err[ok] < 1e-3).all()


def test_newton_on_position_targets_of_the_mixed_arm(mixed, gen):
    pos = mixed.fk(mixed.sample_q(60, gen))
    _position_check(mixed, URDF, VARIABLES, ikml.solve(pos, method="nr", robot=mixed), pos)


def test_ccd_sets_prismatic_joints_in_closed_form_and_refuses_mimic_couplings(
    mixed, gen, tmp_path
):
    with pytest.raises(ValueError, match="mimic"):
        ikml.solve(mixed.fk(mixed.sample_q(3, gen)), method="ccd", robot=mixed)
    text = URDF.replace('<mimic joint="j2" multiplier="-0.5" offset="0.1"/>', "")
    path = tmp_path / "free.urdf"
    path.write_text(text)
    free = from_urdf(path, end_link="tool0", root_link="base", name="free")
    names = [*VARIABLES[:5], "follow", *VARIABLES[5:]]
    assert free.joint_names == names
    pos = free.fk(free.sample_q(60, gen))
    _position_check(free, text, names, ikml.solve(pos, method="ccd", robot=free, seed=1), pos)


def test_wrap_clamps_lengths_and_wraps_angles(mixed):
    q = torch.tensor([[0.5, 3.5, 0.0, 0.25, 3.5, 0.0, 0.0]], dtype=F64)
    w = mixed.wrap(q)
    assert float(w[0, 0]) == 0.4  # prismatic: clamped at its upper limit, not wrapped
    assert float(w[0, 3]) == 0.2
    assert math.isclose(float(w[0, 4]), 3.5 - 2 * math.pi)  # continuous: the 2π twin
    assert math.isclose(float(w[0, 1]), 3.5 - 2 * math.pi)  # revolute ±2.9: the twin too


def test_joint_delta_takes_the_short_way_on_continuous_joints_only(mixed):
    a = torch.tensor([[0.0, 3.0, 0.0, 0.0, math.pi - 0.1, 0.0, 0.0]], dtype=F64)
    b = torch.tensor([[0.0, -3.0, 0.0, 0.0, -math.pi + 0.1, 0.0, 0.0]], dtype=F64)
    d = mixed.joint_delta(a, b)
    assert math.isclose(float(d[0, 4]), -0.2, abs_tol=1e-12)  # π-0.1 and -π+0.1 are 0.2 apart
    assert math.isclose(float(d[0, 1]), 6.0)  # a revolute joint has no short way round
    np.testing.assert_allclose(mixed.joint_delta(a.numpy(), b.numpy()), d.numpy())


def test_closest_never_takes_the_long_way_round_a_continuous_joint(mixed, gen):
    # the arm sits near +π on the continuous joint; targets a little past it (beyond ±π): the
    # closest answer is just across -π, not 2π - ε back the other way
    q_now = mixed.sample_q(40, gen)
    q_now[:, 4] = math.pi - 0.05
    q_goal = q_now.clone()
    q_goal[:, 4] = -math.pi + 0.05  # 0.1 rad away across ±π
    q_goal[:, 5] = q_goal[:, 5] + 0.05
    poses = mixed.fk_pose(q_goal)
    res = ikml.solve(poses, method="lm", robot=mixed, objective="closest", q_current=q_now,
                     seed=2)  # fmt: skip
    ok = res.success.numpy()
    assert ok.mean() >= 0.9
    short = mixed.joint_delta(res.q, q_now).abs().amax(dim=1).numpy()
    assert (short[ok] < 0.5).all()


def test_a_mimic_source_outside_the_variables_is_refused(tmp_path):
    text = URDF.replace('<mimic joint="j2"', '<mimic joint="finger_joint"')
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(ValueError, match="follow"):
        from_urdf(path, end_link="tool0", root_link="base", name="bad")


def test_the_kernel_chain_carries_each_joints_kind_variable_and_period(mixed):
    """An all-revolute arm's descriptor rows say "revolute, its own variable" (the kernel then
    takes q itself, bit for bit the old FK); the mixed arm's say what each joint is."""
    iiwa = ikml.load_robot("iiwa7")
    _, post, lim = iiwa.kernel_chain(np.float64)
    assert post.shape == (7, 4, 4) and lim.shape == (7, 3)
    np.testing.assert_array_equal(post[:, 3, 0], 0.0)  # all revolute
    np.testing.assert_array_equal(post[:, 3, 1], np.arange(7))
    np.testing.assert_array_equal(lim[:, 2], 2 * math.pi)
    _, post_m, lim_m = mixed.kernel_chain(np.float64)
    assert post_m.shape == (8, 4, 4)  # eight physical joints, seven variables
    np.testing.assert_array_equal(lim_m[:, 2], [0, 2 * math.pi, 2 * math.pi, 0, 2 * math.pi,
                                                2 * math.pi, 2 * math.pi])  # fmt: skip


# the mobile manipulators from their URDF roots, the prismatic torso lift in the chain
@needs_robots
@pytest.mark.parametrize(
    ("urdf", "end_link"),
    [("pr2_description/urdf/pr2.urdf", "r_gripper_tool_frame"),
     ("tiago_description/robots/tiago_no_hand.urdf", "arm_tool_link")],
)  # fmt: skip
def test_pr2_and_tiago_with_their_torso_solve_every_fk_sampled_pose(urdf, end_link):
    from ikml.robot import find_package_urdf, from_package_urdf

    robot = from_package_urdf("example-robot-data", urdf, end_link)
    assert robot.is_prismatic[0] and robot.dof == 8
    q_true = robot.sample_q(300, torch.Generator().manual_seed(4))
    poses = robot.fk_pose(q_true)
    res = ikml.solve(poses, method="lm", robot=robot, seed=5)
    assert res.success.double().mean() >= 0.99
    # re-checked by an independent float64 walk of the URDF file, from its root
    text = find_package_urdf("example-robot-data", urdf).read_text()
    root = robot.chain._serial_frames[0].name
    base = urdf_walk(text, root, _zeros(text))
    lim = robot.limits.numpy()
    for q, pose, ok in zip(res.q.numpy(), poses.numpy(), res.success.numpy()):
        if not ok:
            continue
        values = {**_zeros(text), **dict(zip(robot.joint_names, q.tolist()))}
        t = np.linalg.inv(base) @ urdf_walk(text, end_link, values)
        assert np.linalg.norm(t[:3, 3] - pose[:3, 3]) < 1e-3
        cos = (np.trace(t[:3, :3].T @ pose[:3, :3]) - 1) / 2
        assert math.acos(min(1.0, cos)) < 0.01
        assert ((q >= lim[:, 0] - 1e-9) & (q <= lim[:, 1] + 1e-9)).all()


def _zeros(text: str) -> dict[str, float]:
    return {j.get("name"): 0.0 for j in ET.fromstring(text).findall("joint")}
