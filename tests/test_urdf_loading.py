"""URDF loading without workarounds (`ikml.robot.urdf`, `ikml.robot.build.from_urdf`): simulator
elements tolerated, joints without origin or axis read as URDF says, zero axes of fixed joints
silent, root/end mistakes named before pytorch-kinematics (pk) sees them, continuous joints,
limits, held joints, gripper joints, derived robot names; then PR2 and TIAGo from
example-robot-data."""

from __future__ import annotations

import logging
import math
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from conftest import needs_robots

from ikml.registry import valid_name
from ikml.robot import Robot, find_package_urdf, from_package_urdf, from_urdf
from ikml.robot.urdf import (
    chain_between,
    default_robot_name,
    gripper_joints,
    parse_urdf,
    sanitize_for_pk,
)

LIMIT = '<limit lower="-2" upper="2" effort="1" velocity="1"/>'

# a 3-joint arm: j1 without <origin>, j3 without <origin> or <axis> (URDF: identity, x axis),
# j2 off-axis with an rpy origin, a fixed tool joint written with a zero axis, a side branch off l1
ARM = f"""<?xml version="1.0"?>
<robot name="toy">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="tool"/>
  <link name="side"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>{LIMIT}
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0.01 0.1 0.3" rpy="0.3 -0.2 0.1"/><axis xyz="1 2 3"/>{LIMIT}
  </joint>
  <joint name="j3" type="revolute">
    <parent link="l2"/><child link="l3"/>{LIMIT}
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="l3"/><child link="tool"/>
    <origin xyz="0 0.02 0.1" rpy="0.1 0.2 0.3"/><axis xyz="0 0 0"/>
  </joint>
  <joint name="side_joint" type="revolute">
    <parent link="l1"/><child link="side"/><origin xyz="0.2 0 0"/><axis xyz="0 0 1"/>{LIMIT}
  </joint>
</robot>
"""

# what robot descriptions carry for simulators and controllers: pk throws on PR2's transmissions
SIMULATOR = """
  <transmission name="wrist_trans" type="WristTransmission">
    <rightActuator mechanicalReduction="60.2" name="r_motor"/>
    <flexJoint mechanicalReduction="-1.0" name="j2"/>
  </transmission>
  <gazebo reference="l1"><material>Gazebo/Grey</material></gazebo>
  <ros2_control name="system" type="system">
    <hardware><plugin>mock_components/GenericSystem</plugin></hardware>
    <joint name="j1"><command_interface name="position"/></joint>
  </ros2_control>
"""


def _write(tmp_path: Path, text: str, name: str = "arm.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _with(text: str, extra: str) -> str:
    return text.replace("</robot>", f"{extra}</robot>")


def _q(robot: Robot, n: int, seed: int = 0) -> torch.Tensor:
    return robot.sample_q(n, torch.Generator().manual_seed(seed))


def _rot(axis: np.ndarray, a: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


def _fk_numpy(text: str, end_link: str, q_by_joint: dict[str, float]) -> np.ndarray:
    """(4, 4) FK of the URDF's root-to-``end_link`` chain, straight from the XML in float64, as
    the URDF spec reads it (missing origin: identity; missing axis: x)."""
    joints = {j.find("child").get("link"): j for j in ET.fromstring(text).findall("joint")}
    chain = []
    link = end_link
    while link in joints:
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    t = np.eye(4)
    for joint in reversed(chain):
        m = np.eye(4)
        origin = joint.find("origin")
        if origin is not None:
            r, p, y = (float(v) for v in origin.get("rpy", "0 0 0").split())
            m[:3, :3] = (
                _rot(np.array([0, 0, 1.0]), y)
                @ _rot(np.array([0, 1.0, 0]), p)
                @ _rot(np.array([1.0, 0, 0]), r)
            )
            m[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
        t = t @ m
        kind = joint.get("type")
        if kind == "fixed":
            continue
        axis_el = joint.find("axis")
        axis = np.array([float(v) for v in (axis_el.get("xyz") if axis_el is not None
                                            else "1 0 0").split()])  # fmt: skip
        axis = axis / np.linalg.norm(axis)
        motion = np.eye(4)
        q = q_by_joint[joint.get("name")]
        if kind == "prismatic":
            motion[:3, 3] = q * axis
        else:
            motion[:3, :3] = _rot(axis, q)
        t = t @ motion
    return t


# ----------------------------------------------------------------------------- parsing
def test_joint_table_reads_urdf_defaults():
    info = parse_urdf(ARM)
    assert info.name == "toy" and info.root == "base"
    assert list(info.joints) == ["j1", "j2", "j3", "tool_joint", "side_joint"]
    j1, j3, tool = info.joints["j1"], info.joints["j3"], info.joints["tool_joint"]
    assert j1.origin.dtype == np.float64
    np.testing.assert_array_equal(j1.origin, np.eye(4))  # no <origin>: identity
    np.testing.assert_array_equal(j3.axis, [1.0, 0.0, 0.0])  # no <axis>: x
    np.testing.assert_array_equal(tool.axis, [0.0, 0.0, 0.0])  # zero axis of a fixed joint
    np.testing.assert_allclose(np.linalg.norm(info.joints["j2"].axis), 1.0, rtol=0, atol=1e-15)
    assert (j1.limits, j1.mimic, j1.soft_limits) == ((-2.0, 2.0), None, None)
    assert (j1.parent, j1.child, j1.type, tool.type) == ("base", "l1", "revolute", "fixed")
    with pytest.raises(ValueError, match="not well-formed XML"):
        parse_urdf("<robot name='x'><link name='a'></robot>")


def test_mimic_soft_limits_and_continuous_joints_are_read():
    extra = f"""
      <link name="g1"/><link name="g2"/>
      <joint name="spin" type="continuous"><parent link="l3"/><child link="g1"/>
        <limit effort="1" velocity="1"/>
        <safety_controller k_velocity="1" soft_lower_limit="-1.5" soft_upper_limit="1.25"/>
      </joint>
      <joint name="follow" type="revolute"><parent link="g1"/><child link="g2"/>
        <mimic joint="spin" multiplier="-2" offset="0.5"/>{LIMIT}</joint>
    """
    text = _with(ARM, extra)
    info = parse_urdf(text)
    spin, follow = info.joints["spin"], info.joints["follow"]
    assert spin.type == "continuous" and spin.limits is None  # <limit> without bounds: none
    assert spin.soft_limits == (-1.5, 1.25)
    assert follow.mimic == ("spin", -2.0, 0.5)
    bare = parse_urdf(text.replace(' multiplier="-2" offset="0.5"', ""))
    assert bare.joints["follow"].mimic == ("spin", 1.0, 0.0)  # URDF's defaults


def test_zero_axis_on_a_movable_joint_is_named():
    text = ARM.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>', 1)
    with pytest.raises(ValueError, match=r"joint 'j1'.*zero <axis"):
        parse_urdf(text)


# ----------------------------------------------------------------------------- simulator data
def test_transmission_gazebo_and_ros2_control_are_tolerated(tmp_path, caplog):
    text = _with(ARM, SIMULATOR)
    with pytest.raises(Exception, match="transmission"):  # what the workaround was for
        pk.build_chain_from_urdf(text.encode())
    with caplog.at_level(logging.DEBUG, logger="ikml.robot.urdf"):
        clean = sanitize_for_pk(text)
    tags = {el.tag for el in ET.fromstring(clean).iter()}
    assert not tags & {"transmission", "gazebo", "ros2_control"}
    assert {"link", "joint", "origin"} <= tags
    assert "transmission wrist_trans" in caplog.text and "ros2_control" in caplog.text
    robot = from_urdf(_write(tmp_path, text), "tool")
    plain = from_urdf(_write(tmp_path, ARM, "plain.urdf"), "tool")
    assert robot.hash == plain.hash


def test_floating_joint_outside_the_chain_is_tolerated_and_inside_it_refused(tmp_path):
    text = ARM.replace('<link name="base"/>', '<link name="world"/><link name="base"/>')
    text = _with(text, """<joint name="float" type="floating">
      <parent link="world"/><child link="base"/></joint>""")  # fmt: skip
    path = _write(tmp_path, text)
    assert from_urdf(path, "tool", "base").dof == 3
    with pytest.raises(ValueError, match=r"'float'.*floating.*robot\.root_link=base"):
        from_urdf(path, "tool")


# ----------------------------------------------------------------------------- float64 FK
def test_joints_without_origin_or_axis_match_pk_and_the_urdf(tmp_path):
    path = _write(tmp_path, ARM)
    robot = from_urdf(path, "tool")
    assert robot.dof == 3
    table = parse_urdf(ARM).joints
    patched = [f.joint for f in robot.chain._serial_frames if f.joint.name in table]
    assert [j.name for j in patched] == ["j1", "j2", "j3", "tool_joint"]
    for joint in patched:  # j1 and j3 have no <origin>: patched too, never left float32
        assert joint.axis.dtype == torch.float64 and joint.offset.dtype == torch.float64
    q = _q(robot, 64, seed=1)
    torch.testing.assert_close(robot.fk_pose(q), robot.fk_pk(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(robot.fk(q), robot.fk_pk(q)[:, :3, 3], atol=1e-12, rtol=0)
    # the URDF as its spec reads it: j3 has no axis, so it turns about x (pk alone would use z)
    names = ("j1", "j2", "j3")
    ref = np.stack([_fk_numpy(ARM, "tool", dict(zip(names, row))) for row in q.tolist()])
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), ref, atol=1e-12, rtol=0)


def test_zero_axis_on_a_fixed_joint_is_silent(tmp_path):
    path = _write(tmp_path, ARM)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        robot = from_urdf(path, "tool")
        q = _q(robot, 8)
        assert bool(torch.isfinite(robot.fk_pk(q)).all())
        torch.testing.assert_close(robot.fk_pose(q), robot.fk_pk(q), atol=1e-12, rtol=0)


# ----------------------------------------------------------------------------- root and end
def test_swapped_links_are_named_before_pk(tmp_path):
    path = _write(tmp_path, ARM)
    with pytest.raises(ValueError, match=r"swapped") as err:
        from_urdf(path, end_link="l1", root_link="tool")
    message = str(err.value)
    assert "'l1'" in message and "'tool'" in message and "\n" not in message
    assert "['l2', 'l3']" in message  # the links between them
    assert "root_link=l1 end_link=tool" in message


def test_links_on_two_branches_are_named(tmp_path):
    path = _write(tmp_path, ARM)
    with pytest.raises(ValueError, match=r"not connected") as err:
        from_urdf(path, end_link="tool", root_link="side")
    message = str(err.value)
    for part in ("'side'", "'tool'", "common ancestor 'l1'", "['side']", "['l2', 'l3', 'tool']"):
        assert part in message, part


def test_unknown_link_lists_close_matches(tmp_path):
    path = _write(tmp_path, ARM)
    with pytest.raises(ValueError, match=r"end_link 'tol'.*close matches: \['tool'"):
        from_urdf(path, "tol")
    with pytest.raises(ValueError, match=r"root_link 'bse'.*'base'"):
        from_urdf(path, "tool", "bse")


def test_chain_between_runs_root_to_end():
    info = parse_urdf(ARM)
    names = [j.name for j in chain_between(info, "", "tool")]
    assert names == ["j1", "j2", "j3", "tool_joint"]
    assert [j.name for j in chain_between(info, "l1", "l3")] == ["j2", "j3"]


# ----------------------------------------------------------------------------- limits
def test_continuous_joint_without_limit_gets_one_turn(tmp_path):
    text = ARM.replace(f'<parent link="l2"/><child link="l3"/>{LIMIT}',
                       '<parent link="l2"/><child link="l3"/>')  # fmt: skip
    text = text.replace('<joint name="j3" type="revolute">', '<joint name="j3" type="continuous">')
    robot = from_urdf(_write(tmp_path, text), "tool")
    assert parse_urdf(text).joints["j3"].limits is None
    torch.testing.assert_close(
        robot.limits[2], torch.tensor([-math.pi, math.pi], dtype=torch.float64), atol=0, rtol=0
    )
    assert robot.is_continuous.tolist() == [False, False, True]


def test_revolute_joint_with_empty_range_is_named(tmp_path):
    text = ARM.replace(LIMIT, '<limit lower="1" upper="0.5" effort="1" velocity="1"/>', 2)
    with pytest.raises(ValueError, match=r"joint 'j1'.*lower=1\.0 upper=0\.5"):
        from_urdf(_write(tmp_path, text), "tool")
    text = ARM.replace(LIMIT, "", 1)
    with pytest.raises(ValueError, match=r"joint 'j1'.*no <limit>"):
        from_urdf(_write(tmp_path, text, "nolimit.urdf"), "tool")


def test_limits_override_is_in_degrees_and_millimetres(tmp_path):
    text = ARM.replace('<joint name="j1" type="revolute">', '<joint name="j1" type="prismatic">')
    path = _write(tmp_path, text)
    robot = from_urdf(path, "tool", limits_deg=[[0, 300], [-90, 90], [-45, 45]])
    expected = [[0.0, 0.3], [-math.pi / 2, math.pi / 2], [-math.pi / 4, math.pi / 4]]
    torch.testing.assert_close(robot.limits, torch.tensor(expected, dtype=torch.float64))
    assert robot.source["limits_deg"] == [[0, 300], [-90, 90], [-45, 45]]
    with pytest.raises(ValueError, match=r"limits_deg must be \(3, 2\).*'j1', 'j2', 'j3'"):
        from_urdf(path, "tool", limits_deg=[[0, 300], [-90, 90]])


# ----------------------------------------------------------------------------- names
def test_default_names_differ_per_chain_and_are_safe(tmp_path):
    path = _write(tmp_path, ARM)
    to_tool, to_l3 = from_urdf(path, "tool"), from_urdf(path, "l3")
    assert to_tool.name == "toy-base-tool" and to_l3.name == "toy-base-l3"
    assert to_tool.source["name"] == to_tool.name
    assert from_urdf(path, "tool", name="mine").name == "mine"
    hostile = [default_robot_name(n, "base", "tool") for n in ("../x", "a b/c", "a_b_c", "")]
    assert len(set(hostile)) == len(hostile)
    long = default_robot_name("r" * 300, "b" * 50, "e")
    for name in [*hostile, long]:
        assert valid_name(name) and "/" not in name and not name.startswith(".")
        assert len(name) <= 100
    assert default_robot_name("toy", "base", "tool") != default_robot_name("toy", "base", "l3")


# ----------------------------------------------------------------------------- held joints
def test_fixed_joint_value_is_folded_into_its_origin(tmp_path):
    # every joint with its <axis>: pk's reader turns an axis-less joint about z, not x
    text = ARM.replace('<child link="l3"/>', '<child link="l3"/><axis xyz="0 1 0"/>')
    path = _write(tmp_path, text)
    v = 0.7
    held = from_urdf(path, "tool", fixed_joints={"j2": v})
    assert held.dof == 2 and held.source["fixed_joints"] == {"j2": v}
    assert held.name == from_urdf(path, "tool").name  # the name is the caller's to change
    q = _q(held, 32, seed=2)
    q_full = torch.stack([q[:, 0], torch.full_like(q[:, 0], v), q[:, 1]], dim=1)
    # pk on the unmodified URDF (float32 rpy: ~1e-7) and the same arm without the hold (exact)
    oracle = pk.build_serial_chain_from_urdf(text.encode(), "tool").to(dtype=torch.float64)
    torch.testing.assert_close(
        held.fk_pose(q), oracle.forward_kinematics(q_full).get_matrix(), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(held.fk_pose(q), from_urdf(path, "tool").fk_pose(q_full),
                               atol=1e-12, rtol=0)  # fmt: skip


def test_fixed_prismatic_joint_is_a_translation(tmp_path):
    text = ARM.replace('<joint name="j2" type="revolute">', '<joint name="j2" type="prismatic">')
    text = text.replace(
        f'<axis xyz="1 2 3"/>{LIMIT}',
        '<axis xyz="1 2 3"/><limit lower="0" upper="0.5" effort="1" velocity="1"/>',
    )
    held = from_urdf(_write(tmp_path, text), "tool", fixed_joints={"j2": 0.3})
    q = _q(held, 16, seed=3)
    ref = np.stack([_fk_numpy(text, "tool", {"j1": a, "j2": 0.3, "j3": b}) for a, b in q.tolist()])
    np.testing.assert_allclose(held.fk_pose(q).numpy(), ref, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match=r"fixed_joints\['j2'\] = 0\.9.*\[0\.0, 0\.5\]"):
        from_urdf(_write(tmp_path, text, "b.urdf"), "tool", fixed_joints={"j2": 0.9})


def test_fixed_joints_must_be_movable_joints_of_the_chain(tmp_path):
    path = _write(tmp_path, ARM)
    for joint, what in (
        ("side_joint", "in the URDF but not in the chain"),
        ("tool_joint", "a fixed joint"),
        ("jj2", "not a joint of the URDF"),
    ):
        with pytest.raises(ValueError, match=rf"'{joint}', {what}.*\['j1', 'j2', 'j3'\]"):
            from_urdf(path, "tool", fixed_joints={joint: 0.0})
    with pytest.raises(ValueError, match="not joints of the URDF"):
        sanitize_for_pk(ARM, {"nope": 0.0})
    assert 'name="j2" type="fixed"' in sanitize_for_pk(ARM, {"j2": 0.1})


# ----------------------------------------------------------------------------- grippers, mimic
GRIPPER = f"""
  <link name="hand"/><link name="left"/><link name="right"/>
  <joint name="hand_joint" type="fixed"><parent link="tool"/><child link="hand"/></joint>
  <joint name="left_joint" type="revolute"><parent link="hand"/><child link="left"/>
    <axis xyz="0 1 0"/>{LIMIT}</joint>
  <joint name="right_joint" type="revolute"><parent link="hand"/><child link="right"/>
    <axis xyz="0 1 0"/><mimic joint="left_joint" multiplier="-1"/>{LIMIT}</joint>
"""


def test_gripper_joint_warns_with_both_fixes(tmp_path, caplog):
    path = _write(tmp_path, _with(ARM, GRIPPER))
    with caplog.at_level(logging.WARNING):
        robot = from_urdf(path, "left")
    assert robot.dof == 4
    warning = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warning) == 1 and "'left_joint'" in warning[0]
    assert "robot.end_link=hand" in warning[0]
    assert "robot.fixed_joints={left_joint: value}" in warning[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert from_urdf(path, "left", fixed_joints={"left_joint": 0.1}).dof == 3
        from_urdf(path, "hand")
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_gripper_joints_heuristics():
    info = parse_urdf(_with(ARM, GRIPPER))
    assert gripper_joints(info, chain_between(info, "", "tool")) == []
    assert gripper_joints(info, chain_between(info, "", "left")) == ["left_joint"]  # mimicked
    assert gripper_joints(info, chain_between(info, "", "right")) == ["right_joint"]  # mimics
    named = parse_urdf(ARM.replace('"j3"', '"finger_3"'))
    assert gripper_joints(named, chain_between(named, "", "tool")) == ["finger_3"]
    last = parse_urdf(ARM.replace('<joint name="j3" type="revolute">',
                                  '<joint name="j3" type="prismatic">'))  # fmt: skip
    assert gripper_joints(last, chain_between(last, "", "tool")) == ["j3"]
    first = parse_urdf(ARM.replace('<joint name="j1" type="revolute">',
                                   '<joint name="j1" type="prismatic">'))  # fmt: skip
    assert gripper_joints(first, chain_between(first, "", "tool")) == []  # a lift, not a finger


def test_mimic_of_a_joint_outside_the_chain_is_refused(tmp_path):
    path = _write(tmp_path, _with(ARM, GRIPPER))
    with pytest.raises(ValueError, match=r"'right_joint' mimics 'left_joint'.*fixed_joints"):
        from_urdf(path, "right")
    assert from_urdf(path, "right", fixed_joints={"right_joint": 0.2}).dof == 3


def test_mimic_joint_in_the_chain_follows_its_source(tmp_path):
    text = ARM.replace(f'<parent link="l2"/><child link="l3"/>{LIMIT}',
                       f'<parent link="l2"/><child link="l3"/>{LIMIT}'
                       '<mimic joint="j1" multiplier="2" offset="0.1"/>')  # fmt: skip
    robot = from_urdf(_write(tmp_path, text), "tool")
    assert robot.dof == 2 and robot.mimic == {"j3": ("j1", 2.0, 0.1)}
    q = _q(robot, 16, seed=4)
    ref = np.stack(
        [_fk_numpy(ARM, "tool", {"j1": a, "j2": b, "j3": 2 * a + 0.1}) for a, b in q.tolist()]
    )
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), ref, atol=1e-12, rtol=0)


# ----------------------------------------------------------------------------- config files
def test_urdf_configs_derive_the_name(tmp_path):
    from ikml.robot import load_robot

    path = _write(tmp_path, ARM)
    cfg = {"_target_": "ikml.robot.from_urdf", "name": None, "path": str(path),
           "end_link": "tool", "root_link": "", "fixed_joints": {"j2": 0.5}}  # fmt: skip
    robot = load_robot(cfg)
    assert robot.name == "toy-base-tool" and robot.dof == 2


# ----------------------------------------------------------------------------- real robots
PR2 = "pr2_description/urdf/pr2.urdf"
TIAGO = "tiago_description/robots/tiago_no_hand.urdf"


@needs_robots
def test_pr2_swapped_links_are_one_line_not_a_key_error():
    with pytest.raises(ValueError, match=r"'base_link'.*'r_wrist_roll_link'.*swapped"):
        from_package_urdf("example-robot-data", PR2, "base_link", root_link="r_wrist_roll_link")


@needs_robots
def test_pr2_arm_from_the_torso_loads_from_its_urdf():
    robot = from_package_urdf("example-robot-data", PR2, "r_gripper_tool_frame",
                              root_link="torso_lift_link")  # fmt: skip
    assert robot.name == "pr2-torso_lift_link-r_gripper_tool_frame" and robot.dof == 7
    # the forearm and wrist roll joints are continuous: one turn each
    assert robot.is_continuous.tolist() == [False, False, False, False, True, False, True]
    torch.testing.assert_close(robot.limits[4], torch.tensor([-math.pi, math.pi],
                               dtype=torch.float64))  # fmt: skip
    q = _q(robot, 64, seed=5)
    torch.testing.assert_close(robot.fk_pose(q), robot.fk_pk(q), atol=1e-12, rtol=0)
    # pk's own parse of the file pk can read (rpy through float32)
    text = sanitize_for_pk(find_package_urdf("example-robot-data", PR2).read_text())
    oracle = pk.build_serial_chain_from_urdf(text.encode(), "r_gripper_tool_frame",
                                             "torso_lift_link").to(dtype=torch.float64)  # fmt: skip
    torch.testing.assert_close(
        robot.fk_pose(q), oracle.forward_kinematics(q).get_matrix(), atol=1e-6, rtol=0
    )


@needs_robots
def test_pr2_with_its_prismatic_torso():
    robot = from_package_urdf("example-robot-data", PR2, "r_wrist_roll_link",
                              root_link="base_link")  # fmt: skip
    assert robot.dof == 8 and robot.joint_names[0] == "torso_lift_joint"
    assert robot.is_prismatic.tolist() == [True] + [False] * 7
    torch.testing.assert_close(robot.limits[0], torch.tensor([0.0, 0.31], dtype=torch.float64))
    q = _q(robot, 64, seed=6)
    torch.testing.assert_close(robot.fk_pose(q), robot.fk_pk(q), atol=1e-12, rtol=0)
    text = find_package_urdf("example-robot-data", PR2).read_text()
    names = robot.joint_names
    ref = np.stack([_fk_numpy(text, "r_wrist_roll_link", dict(zip(names, row)))
                    for row in q.tolist()])  # fmt: skip
    # _fk_numpy starts at the URDF's root, base_footprint: take base_link's pose out
    base = _fk_numpy(text, "base_link", {})
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), np.linalg.inv(base) @ ref,
                               atol=1e-12, rtol=0)  # fmt: skip


@needs_robots
def test_tiago_arm_loads_silently():
    path = find_package_urdf("example-robot-data", TIAGO)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its torso_fixed_joint has a zero axis
        robot = from_package_urdf("example-robot-data", TIAGO, "arm_tool_link",
                                  root_link="torso_lift_link")  # fmt: skip
    assert robot.dof == 7 and robot.name == "tiago-torso_lift_link-arm_tool_link"
    q = _q(robot, 64, seed=7)
    torch.testing.assert_close(robot.fk_pose(q), robot.fk_pk(q), atol=1e-12, rtol=0)
    text = path.read_text()
    names = [f"arm_{i}_joint" for i in range(1, 8)]
    base = _fk_numpy(text, "torso_lift_link", {"torso_lift_joint": 0.0})
    at = [{"torso_lift_joint": 0.0, **dict(zip(names, row))} for row in q.tolist()]
    ref = np.stack([np.linalg.inv(base) @ _fk_numpy(text, "arm_tool_link", qs) for qs in at])
    np.testing.assert_allclose(robot.fk_pose(q).numpy(), ref, atol=1e-12, rtol=0)


@needs_robots
def test_tiago_with_its_prismatic_torso():
    robot = from_package_urdf("example-robot-data", TIAGO, "arm_tool_link")
    assert robot.name == "tiago-base_footprint-arm_tool_link" and robot.dof == 8
    assert robot.joint_names[0] == "torso_lift_joint" and bool(robot.is_prismatic[0])
    torch.testing.assert_close(robot.limits[0], torch.tensor([0.0, 0.35], dtype=torch.float64))
    q = _q(robot, 64, seed=8)
    torch.testing.assert_close(robot.fk_pose(q), robot.fk_pk(q), atol=1e-12, rtol=0)
