"""The real arms of ``conf/robot/`` (panda, ur5, xarm7), from the URDFs that example-robot-data
ships (the ``[robots]`` extra): FK held to pytorch-kinematics parsing the same file on its own and
to roboticstoolbox's own Panda model, limits from the URDF, joints past the end link ignored, and a
clear error naming the extra when the package is missing."""

from __future__ import annotations

import importlib.metadata
import json
import logging
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from conftest import needs_robots

from ikml.robot import find_package_urdf, from_package_urdf, load_robot

ARMS = {  # config name -> (URDF in example-robot-data, end link, root link, dof)
    "panda": ("panda_description/urdf/panda.urdf", "panda_link8", "panda_link0", 7),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0", "base_link", 6),
    "xarm7": ("xarm_description/urdf/xarm7.urdf", "link_eef", "link_base", 7),
}



def _q(robot, n: int, seed: int) -> torch.Tensor:
    return robot.sample_q(n, torch.Generator().manual_seed(seed))


@needs_robots
@pytest.mark.parametrize("name", sorted(ARMS))
def test_arm_fk_matches_pytorch_kinematics_on_the_same_urdf(name):
    urdf, end, root, dof = ARMS[name]
    robot = load_robot(name)
    assert robot.name == name and robot.dof == dof
    path = find_package_urdf("example-robot-data", urdf)
    # pk's own parse (rpy through float32: ~1e-8 m), independent of ikml's float64 re-read
    oracle = pk.build_serial_chain_from_urdf(path.read_bytes(), end, root).to(dtype=torch.float64)
    q = _q(robot, 256, 0)
    ours = robot.fk_pose(q)
    theirs = oracle.forward_kinematics(q).get_matrix()
    torch.testing.assert_close(ours, theirs, atol=1e-6, rtol=0)
    # the compiled chain against ikml's own float64 pk chain: exact to rounding
    torch.testing.assert_close(ours, robot.fk_pk(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(robot.fk(q), ours[:, :3, 3], atol=1e-12, rtol=0)


@needs_robots
@pytest.mark.parametrize("name", sorted(ARMS))
def test_arm_limits_come_from_the_urdf(name):
    urdf, *_ = ARMS[name]
    robot = load_robot(name)
    root = ET.parse(find_package_urdf("example-robot-data", urdf)).getroot()
    limits = {
        j.get("name"): (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
        for j in root.iter("joint")
        if j.get("type") == "revolute"
    }
    names = robot.chain.get_joint_parameter_names()
    expected = torch.tensor([limits[n] for n in names], dtype=torch.float64)
    torch.testing.assert_close(robot.limits, expected, atol=0, rtol=0)
    q = _q(robot, 1000, 1)
    assert bool(robot.within_limits(q).all())


@needs_robots
def test_panda_matches_roboticstoolbox_panda_model():
    rtb = pytest.importorskip(
        "roboticstoolbox", reason="roboticstoolbox-python not installed: pip install -e '.[bench]'"
    )
    model = rtb.models.Panda()  # its own xacro (rtb-data), not example-robot-data's file
    q = _q(load_robot("panda"), 64, 2)
    for end_link in ("panda_link8", "panda_hand_tcp"):
        robot = load_robot({**_panda_cfg(), "end_link": end_link})
        ets = model.ets(end="panda_link8")
        ref = np.stack([ets.fkine(qi).A for qi in q.numpy()])
        if end_link == "panda_hand_tcp":
            # rtb's gripper frame: the hand (-45° about z) and 103.4 mm along its z
            c, s = math.cos(-math.pi / 4), math.sin(-math.pi / 4)
            tcp = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0.1034], [0, 0, 0, 1]])
            ref = ref @ tcp
        np.testing.assert_allclose(robot.fk_pose(q).numpy(), ref, atol=1e-9, rtol=0)


def _panda_cfg() -> dict:
    urdf, end, root, _ = ARMS["panda"]
    return {
        "_target_": "ikml.robot.from_package_urdf",
        "name": "panda",
        "package": "example-robot-data",
        "urdf": urdf,
        "end_link": end,
        "root_link": root,
    }


@needs_robots
def test_joints_past_the_end_link_are_ignored_and_a_finger_in_the_chain_flagged(caplog):
    hand = load_robot({**_panda_cfg(), "end_link": "panda_hand"})
    assert hand.dof == 7  # the two prismatic fingers hang off the hand
    flange = load_robot("panda")
    q = _q(flange, 8, 3)
    # the hand frame is the flange turned -45° about its z axis
    rz = torch.tensor(
        [[math.cos(-math.pi / 4), -math.sin(-math.pi / 4), 0.0],
         [math.sin(-math.pi / 4), math.cos(-math.pi / 4), 0.0],
         [0.0, 0.0, 1.0]], dtype=torch.float64)  # fmt: skip
    torch.testing.assert_close(hand.fk_pose(q)[:, :3, :3], flange.fk_pose(q)[:, :3, :3] @ rz)
    # a chain to a finger takes its prismatic joint, and says how to leave it out or hold it
    held = load_robot(
        {**_panda_cfg(), "end_link": "panda_leftfinger", "name": "panda_finger",
         "fixed_joints": {"panda_finger_joint1": 0.02}}
    )  # fmt: skip
    assert held.dof == 7 and not caplog.text
    with caplog.at_level(logging.WARNING, logger="ikml.robot.build"):
        finger = load_robot({**_panda_cfg(), "end_link": "panda_leftfinger", "name": "finger"})
    assert "'panda_finger_joint1'" in caplog.text and "robot.end_link=panda_hand" in caplog.text
    assert finger.dof == 8 and bool(finger.is_prismatic[7])  # the finger is a variable [m]
    q8 = torch.cat([q, torch.full((8, 1), 0.02, dtype=torch.float64)], dim=1)
    torch.testing.assert_close(finger.fk_pose(q8), held.fk_pose(q), atol=1e-12, rtol=0)


@needs_robots
def test_robot_hash_tells_the_arms_and_their_end_links_apart():
    hashes = {load_robot(n).hash for n in ARMS} | {
        load_robot({**_panda_cfg(), "end_link": "panda_hand_tcp"}).hash
    }
    assert len(hashes) == len(ARMS) + 1


@needs_robots
def test_package_urdf_path_must_stay_inside_the_package():
    for bad in ("../../etc/passwd.urdf", "/abs/arm.urdf", "panda_description/urdf/panda.xml"):
        with pytest.raises(ValueError, match="relative path"):
            find_package_urdf("example-robot-data", bad)
    with pytest.raises(ValueError, match=r"has no nothing/here\.urdf"):
        find_package_urdf("example-robot-data", "nothing/here.urdf")


def test_missing_package_names_the_extra(monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    with pytest.raises(ValueError, match=r"pip install 'ikml\[robots\]'"):
        from_package_urdf("example-robot-data", "panda_description/urdf/panda.urdf",
                          "panda_link8", "panda")  # fmt: skip
    # through the config name too, as every stage builds it
    with pytest.raises(ValueError, match=r"ikml\[robots\]"):
        load_robot("panda")
    with pytest.raises(ValueError, match="unknown URDF package"):
        find_package_urdf("nope", "a.urdf")


# ----------------------------------------------------------------------------- the stages
def _stage_cfg(primary: str, root, *overrides: str):
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    from ikml.registry import conf_dir

    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(primary, overrides=list(overrides))
    with open_dict(cfg):
        cfg.paths.root_dir = str(root)
        cfg.paths.output_dir = str(root / "run" / primary)
    return cfg


@needs_robots
@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_every_stage_runs_on_the_arm_and_names_it(name, tmp_path):
    import csv

    from ikml.eval import evaluate
    from ikml.generate import generate
    from ikml.report import build_report
    from ikml.train import train

    dof = ARMS[name][3]
    summary = generate(_stage_cfg("generate", tmp_path, f"robot={name}", "data=tiny",
                                  "figures=false"))  # fmt: skip
    assert summary["data/path"] == str(tmp_path / "datasets" / name / "tiny")
    meta = json.loads((tmp_path / "datasets" / name / "tiny" / "meta.json").read_text())
    assert meta["rows"] == 3**dof and meta["grid"]["full_rows"] == 3**dof
    assert meta["robot"]["name"] == name and meta["robot"]["dof"] == dof
    # the grid adapts to the limits: every row inside them, full-turn joints not repeated
    q = np.load(tmp_path / "datasets" / name / "tiny" / "q.npy")
    robot = load_robot(name)
    assert bool(robot.within_limits(torch.from_numpy(q)).all())
    for j in meta["grid"]["full_turn_joints"]:
        assert np.ptp(np.round(np.cos(q[:, j]), 1)) > 1.0  # the angles span the circle

    for model in ("knn", "knn_pose"):
        train(_stage_cfg("train", tmp_path, f"robot={name}", "data=tiny", f"model={model}",
                         "n_fitness_targets=200", "logger=none", "callbacks=none"))  # fmt: skip
        assert (tmp_path / "checkpoints" / name / model / "meta.json").is_file()
    common = ["eval.n_targets=6", "eval.batch=true"]
    evaluate(_stage_cfg("eval", tmp_path, f"robot={name}", "hybrid=knnlm", *common))
    evaluate(_stage_cfg("eval", tmp_path, f"robot={name}", "hybrid=knn_pose_lm",
                        "eval.targets=pose", *common))  # fmt: skip
    with (tmp_path / "outputs" / "table4.csv").open() as f:
        assert {(r["robot"], r["model"]) for r in csv.DictReader(f)} == {
            (name, "knn"),
            (name, "knn_pose"),
        }
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {(r["robot"], r["method"], r["targets"]) for r in rows} == {
        (name, "knnlm", "position"),
        (name, "knn_pose_lm", "pose"),
    }
    assert all(float(r["success_rate_reachable"]) >= 0.8 for r in rows)
    out = build_report(tmp_path / "outputs", tmp_path / "checkpoints", robot, tmp_path / "rep")
    page = (tmp_path / "rep" / "report.html").read_text()
    assert f"robot <b>{name}</b>" in page and "knn_pose_lm" in page and out["tables"]


def test_hybrid_refuses_a_checkpoint_of_another_robot(tiny_checkpoints, tmp_path, monkeypatch):
    """A checkpoint trained on one arm under another arm's folder, or a solver built for one arm
    asked about another: a ValueError naming both robots and their hashes, before any solve."""
    import shutil

    import ikml

    root = tmp_path / "root"
    shutil.copytree(tiny_checkpoints / "checkpoints" / "iiwa7" / "knn",
                    root / "checkpoints" / "iiwa7_std" / "knn")  # fmt: skip
    monkeypatch.setenv("IKML_ROOT", str(root))
    std = load_robot("iiwa7_std")
    targets = std.fk(_q(std, 4, 0))
    refusal = (r"trained on robot 'iiwa7' \(hash \w+, dof \d+\), not on "
               r"'iiwa7_std' \(hash \w+, dof \d+\).*robot=iiwa7_std model=knn")  # fmt: skip
    with pytest.raises(ValueError, match=refusal):
        ikml.solve(targets, method="knnlm", robot="iiwa7_std")
    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    solver = ikml.get_solver("knnlm", robot="iiwa7")
    from ikml.problem import IKProblem

    with pytest.raises(ValueError, match="not on 'iiwa7_std'"):
        solver.solve(IKProblem(std, targets))
