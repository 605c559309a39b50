"""Every serial arm of example-robot-data 6.0.0 with >= 5 DOF between a root and an end link: the
arm table of ``bench_arms.py --suite erd`` (data only; read, not run).

One `Arm` per chain: the URDF (relative to the package's ``robots/`` folder), the root link and
the end link, nothing else (no held joints, no limit overrides), so a chain that does not load is
the loader's finding. The DOF and kind are what the chain should have (the suite reports what it
got): ``pose`` targets (B, 4, 4) for >= 6 DOF, ``axis`` targets (B, 6) (position + flange z
direction) for 5.

- single arms: from their base to their flange / tool frame;
- mobile manipulators (PR2, TIAGo, TIAGo dual, TIAGo Pro): from ``base_link``, so the
  prismatic torso lift is in the chain (8 DOF: 1 prismatic + 7 revolute / continuous);
- humanoids and legged robots with arms: each arm from the torso (or the legged base) to the
  wrist / gripper frame, left and right where both exist; the waist joints stay out (TALOS from
  ``torso_2_link``, Romeo from ``torso``, iCub from ``chest``, G1 from ``torso_link``), except
  the human model's clavicle (the arm's first joint).

Left out, with >= 5 DOF but no arm: legs (Alexander's 6-DOF legs, every humanoid's and
quadruped's, Centauro's wheeled legs), fingers (Allegro: 4 per finger; hands past a wrist), the
neck. Left out for < 5 DOF: a1, anymal, anymal_c, b1, bolt, go1, go2, hyq, laikago, solo,
solo12, quadruped (3-DOF legs), TwoDofs, the double pendulums, finger_edu, borinot's
2-DOF flying arm, hector and iris (no arm). ``ur3.urdf`` is listed although the file is empty
(a ``<robot>`` without links, in 6.0.0): its row says so.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["ARMS", "Arm"]


class Arm(NamedTuple):
    name: str  # the row's id (also the robot's name: one artefact folder per chain)
    urdf: str  # relative to example-robot-data's robots/ folder
    root: str
    end: str
    dof: int  # expected
    group: str  # "arm" | "mobile" | "humanoid" | "legged"


def _pair(name, urdf, root, left, right, dof, group) -> list[Arm]:
    return [
        Arm(f"{name}-left", urdf, root, left, dof, group),
        Arm(f"{name}-right", urdf, root, right, dof, group),
    ]


_UR = "ur_description/urdf/"
_TALOS = "talos_data/robots/"
_TIAGO = "tiago_description/robots/"

# fmt: off
ARMS: list[Arm] = [
    # ------------------------------------------------------------------ single arms
    Arm("panda", "panda_description/urdf/panda.urdf", "panda_link0", "panda_link8", 7, "arm"),
    Arm("panda_collision", "panda_description/urdf/panda_collision.urdf", "panda_link0",
        "panda_link8", 7, "arm"),
    Arm("ur3", _UR + "ur3.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur3_robot", _UR + "ur3_robot.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur3_joint_limited", _UR + "ur3_joint_limited_robot.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur3_gripper", _UR + "ur3_gripper.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur5_robot", _UR + "ur5_robot.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur5_joint_limited", _UR + "ur5_joint_limited_robot.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur5_gripper", _UR + "ur5_gripper.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur10_robot", _UR + "ur10_robot.urdf", "base_link", "tool0", 6, "arm"),
    Arm("ur10_joint_limited", _UR + "ur10_joint_limited_robot.urdf", "base_link", "tool0", 6,
        "arm"),
    Arm("xarm7", "xarm_description/urdf/xarm7.urdf", "link_base", "link_eef", 7, "arm"),
    # 3 of its 6 joints are continuous
    Arm("kinova", "kinova_description/robots/kinova.urdf", "j2s6s200_link_base",
        "j2s6s200_end_effector", 6, "arm"),
    # the 7th joint (gripperMover) is the gripper's
    Arm("z1", "z1_description/urdf/z1.urdf", "link00", "gripperStator", 6, "arm"),
    # 5 DOF: the jaw's joint is past the end link
    Arm("so100", "so_arm_description/urdf/so100.urdf", "base", "gripper", 5, "arm"),
    Arm("so101", "so_arm_description/urdf/so101.urdf", "base_link", "gripper_frame_link", 5,
        "arm"),
    # a 5-DOF arm under a hexacopter
    Arm("hextilt_flying_arm_5", "hextilt_description/urdf/hextilt_flying_arm_5.urdf",
        "hextilt__base_link", "flying_arm_5__gripper", 5, "arm"),
    # ------------------------------------------------------------------ mobile manipulators
    *_pair("pr2", "pr2_description/urdf/pr2.urdf", "base_link", "l_gripper_tool_frame",
           "r_gripper_tool_frame", 8, "mobile"),
    Arm("tiago", _TIAGO + "tiago.urdf", "base_link", "arm_tool_link", 8, "mobile"),
    Arm("tiago_no_hand", _TIAGO + "tiago_no_hand.urdf", "base_link", "arm_tool_link", 8, "mobile"),
    *_pair("tiago_dual", _TIAGO + "tiago_dual.urdf", "base_link", "arm_left_tool_link",
           "arm_right_tool_link", 8, "mobile"),
    *_pair("tiago_pro", "tiago_pro_description/robots/tiago_pro.urdf", "base_link",
           "arm_left_tool_link", "arm_right_tool_link", 8, "mobile"),
    # ------------------------------------------------------------------ humanoids
    *[
        arm
        for variant in ("talos_full_v2", "talos_full_v2_box", "talos_reduced",
                        "talos_reduced_box", "talos_reduced_corrected")
        for arm in _pair(variant, f"{_TALOS}{variant}.urdf", "torso_2_link",
                         "gripper_left_base_link", "gripper_right_base_link", 7, "humanoid")
    ],
    # the arm alone, from its first link: arm_left_1_joint is above the root
    Arm("talos_left_arm", _TALOS + "talos_left_arm.urdf", "arm_left_1_link",
        "gripper_left_base_link", 6, "humanoid"),
    *_pair("baxter", "baxter_description/urdf/baxter.urdf", "torso", "left_gripper",
           "right_gripper", 7, "humanoid"),
    *_pair("romeo", "romeo_description/urdf/romeo.urdf", "torso", "l_gripper", "r_gripper", 7,
           "humanoid"),
    *_pair("romeo_small", "romeo_description/urdf/romeo_small.urdf", "torso", "l_gripper",
           "r_gripper", 7, "humanoid"),
    # its l_gripper is past a gripper joint: the arm's effector frame
    *_pair("romeo_laas_small", "romeo_description/urdf/romeo_laas_small.urdf", "torso",
           "LArm_effector", "RArm_effector", 7, "humanoid"),
    *_pair("icub", "icub_description/robots/icub.urdf", "chest", "l_hand_dh_frame",
           "r_hand_dh_frame", 7, "humanoid"),
    *_pair("icub_reduced", "icub_description/robots/icub_reduced.urdf", "chest",
           "l_hand_dh_frame", "r_hand_dh_frame", 7, "humanoid"),
    *_pair("g1_29dof", "g1_description/urdf/g1_29dof_rev_1_0.urdf", "torso_link",
           "left_rubber_hand", "right_rubber_hand", 7, "humanoid"),
    *_pair("g1_29dof_with_hand", "g1_description/urdf/g1_29dof_with_hand_rev_1_0.urdf",
           "torso_link", "left_hand_palm_link", "right_hand_palm_link", 7, "humanoid"),
    *[
        arm
        for hands in ("nub", "psyonic", "sake")
        for arm in _pair(f"alex_{hands}_hands", f"alex_description/urdf/alex_{hands}_hands.urdf",
                         "Torso", "LeftGripperYawLink", "RightGripperYawLink", 7, "humanoid")
    ],
    *_pair("human", "human_description/robots/human.urdf", "middle_thorax", "left_hand",
           "right_hand", 8, "humanoid"),
    *_pair("simple_humanoid", "simple_humanoid_description/urdf/simple_humanoid.urdf", "torso",
           "l_wrist", "r_wrist", 7, "humanoid"),
    *_pair("simple_humanoid_classical",
           "simple_humanoid_description/urdf/simple_humanoid_classical.urdf", "torso", "l_wrist",
           "r_wrist", 7, "humanoid"),
    # ------------------------------------------------------------------ legged, with arms
    *_pair("centauro", "centauro_description/urdf/centauro.urdf", "torso_2", "arm1_8", "arm2_8",
           6, "legged"),
    Arm("anymal_kinova", "anymal_b_simple_description/robots/anymal-kinova.urdf", "base",
        "j2s6s200_end_effector", 6, "legged"),
    Arm("b1_z1", "b1_description/urdf/b1-z1.urdf", "base", "gripperStator", 6, "legged"),
]
# fmt: on
