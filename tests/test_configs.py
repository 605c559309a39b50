"""Every config in conf/ composes: each primary config, and each file of each group through a
primary config that uses the group. Cheap targets (robots, data specs, samplers) are built too.

The files are globbed at collection time, so configs added later are covered automatically."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import needs_robots
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict

from ikml.data import data_spec
from ikml.registry import conf_dir
from ikml.robot import Robot, load_robot

CONF = conf_dir()
URDF = Path(__file__).parent / "data" / "arm7.urdf"
#: the arm robot=package_urdf builds in these tests (example-robot-data, the [robots] extra)
PACKAGE_URDF = "ur_description/urdf/ur5_robot.urdf"
# groups a primary config does not list in its defaults, added with `+group=option` to this one
FALLBACK_PRIMARY = "solve"
# launcher presets extend plugins of the cluster extra; tests/test_distributed.py composes them
SKIP_SUBGROUPS = {"hydra/launcher"}


def _primaries() -> list[str]:
    return sorted(p.stem for p in CONF.glob("*.yaml"))


def _defaults(primary: str) -> list[str]:
    """The group names in a primary config's defaults list."""
    raw = yaml.safe_load((CONF / f"{primary}.yaml").read_text()) or {}
    groups = []
    for entry in raw.get("defaults", []):
        if isinstance(entry, dict):
            for key in entry:
                groups.append(str(key).replace("optional ", "").split("@")[0].strip())
    return groups


def _group_options() -> list[tuple[str, str]]:
    """(group, option) of every config file in a group; ``_base/`` templates are not options
    (they are composed through the options that extend them)."""
    out = []
    for path in sorted(CONF.rglob("*.yaml")):
        rel = path.relative_to(CONF)
        group = "/".join(rel.parts[:-1])
        if len(rel.parts) < 2 or any(part.startswith("_") for part in rel.parts):
            continue
        if group in SKIP_SUBGROUPS:
            continue
        out.append((group, path.stem))
    return out


def _compose(primary: str, overrides: list[str], hydra_cfg: bool = False) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose(primary, overrides=overrides, return_hydra_config=hydra_cfg)


def _resolve(cfg: DictConfig) -> dict:
    """Resolve every interpolation outside the hydra node (missing `???` values allowed)."""
    cfg = cfg.copy()
    if "hydra" in cfg:
        with open_dict(cfg):
            del cfg["hydra"]
    return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)


def _base_overrides(primary: str, tmp_path: Path) -> list[str]:
    # ${hydra:runtime.output_dir} only exists inside a Hydra run
    return [f"paths.output_dir={tmp_path}"] if "paths" in _defaults(primary) else []


def _primary_for(group: str) -> tuple[str, str]:
    """(primary, override prefix) to compose a group's options through."""
    for primary in _primaries():
        if group in _defaults(primary):
            return primary, ""
    return FALLBACK_PRIMARY, "+"


def test_there_is_something_to_test():
    assert {"generate", "solve"} <= set(_primaries())
    groups = {g for g, _ in _group_options()}
    assert {"robot", "data", "paths", "hydra"} <= groups


@pytest.mark.parametrize("primary", _primaries())
def test_primary_composes(primary, tmp_path):
    cfg = _compose(primary, _base_overrides(primary, tmp_path))
    _resolve(cfg)
    if "robot" in cfg:
        assert isinstance(load_robot(cfg.robot), Robot)
    if "data" in cfg:
        data_spec(cfg.data)


@pytest.mark.parametrize("primary", _primaries())
def test_primary_hydra_node_resolves(primary, tmp_path):
    cfg = _compose(primary, _base_overrides(primary, tmp_path), hydra_cfg=True)
    if "run" in cfg.hydra and "task_name" in cfg:
        run_dir = OmegaConf.to_container(cfg.hydra.run, resolve=True)["dir"]
        assert str(cfg.task_name) in run_dir


@pytest.mark.parametrize(
    ("group", "option"), _group_options(), ids=[f"{g}/{o}" for g, o in _group_options()]
)
def test_group_option_composes(group, option, tmp_path):
    primary, prefix = _primary_for(group)
    overrides = [*_base_overrides(primary, tmp_path), f"{prefix}{group}={option}"]
    if group == "robot" and option == "urdf":
        overrides += [f"robot.path={URDF}", "robot.end_link=tool"]
    if group == "robot" and option == "package_urdf":
        overrides += [
            f"robot.urdf={PACKAGE_URDF}", "robot.end_link=tool0", "robot.root_link=base_link"
        ]
    cfg = _compose(primary, overrides, hydra_cfg=group == "hydra")
    resolved = _resolve(cfg)
    tuning_solver = OmegaConf.select(cfg, "tuning.solver")
    if tuning_solver is not None:  # a sweep over one solver's keys: compose it with that solver
        cfg = _compose(primary, [*overrides, f"+solver={tuning_solver}"], hydra_cfg=True)
        resolved = _resolve(cfg)
        params = OmegaConf.select(cfg, "hydra.sweeper.params") or {}
        for key in params:
            path = str(key).lstrip("+~")
            assert OmegaConf.select(cfg, path) is not None, f"{group}/{option} sweeps {key!r}"
    assert resolved is not None
    if group == "data":
        spec = data_spec(cfg.data)
        assert spec["name"] == option  # the directory name matches the config name
    if group == "robot" and option != "urdf":
        try:
            robot = load_robot(cfg.robot)
        except ValueError as exc:
            if "ikml[robots]" not in str(exc):
                raise
            pytest.skip(f"robot {option}: {exc}")
        # package_urdf's name is derived: the URDF's robot name, root link and end link
        expected = "ur5-base_link-tool0" if option == "package_urdf" else option
        assert robot.name == expected and robot.dof in (6, 7)


def test_urdf_robot_config_instantiates(tmp_path):
    cfg = _compose(
        "generate",
        [f"paths.output_dir={tmp_path}", "robot=urdf", f"robot.path={URDF}", "robot.end_link=tool"],
    )
    robot = load_robot(cfg.robot)
    assert robot.dof == 7 and robot.name == "arm7-base-tool"  # name null: derived
    held = _compose(
        "generate",
        [f"paths.output_dir={tmp_path}", "robot=urdf", f"robot.path={URDF}", "robot.end_link=tool",
         "robot.root_link=l1", "robot.fixed_joints={j3: 0.25}", "robot.name=arm7_held"],
    )  # fmt: skip
    robot = load_robot(held.robot)
    assert robot.dof == 5 and robot.name == "arm7_held"
    assert robot.source["fixed_joints"] == {"j3": 0.25}


def test_urdf_config_name_is_derived_before_the_stages_use_it(tmp_path):
    from ikml.robot import robot_config_name

    base = [f"paths.output_dir={tmp_path}", "robot=urdf"]
    cfg = _compose("train", [*base, f"robot.path={URDF}", "robot.end_link=l7"])
    assert cfg.robot.name is None
    assert robot_config_name(cfg) == "arm7-base-l7"
    # written into the config: the checkpoint folder interpolates it
    assert cfg.robot.name == "arm7-base-l7" and "/arm7-base-l7/" in str(cfg.save_dir)
    assert load_robot(cfg.robot).name == "arm7-base-l7"
    with pytest.raises(ValueError, match=r"robot\.path .*robot\.end_link"):
        robot_config_name(_compose("train", base))
    named = _compose("train", [*base, f"robot.path={URDF}", "robot.end_link=l7", "robot.name=a7"])
    assert robot_config_name(named) == "a7"


@needs_robots
def test_package_urdf_config_takes_any_file_of_the_package(tmp_path):
    cfg = _compose(
        "generate",
        [f"paths.output_dir={tmp_path}", "robot=package_urdf",
         "robot.urdf=pr2_description/urdf/pr2.urdf", "robot.root_link=torso_lift_link",
         "robot.end_link=r_gripper_tool_frame"],
    )  # fmt: skip
    robot = load_robot(cfg.robot)
    assert robot.name == "pr2-torso_lift_link-r_gripper_tool_frame" and robot.dof == 7
    assert robot.source["urdf"] == "pr2_description/urdf/pr2.urdf"


def test_generate_sampler_instantiates(tmp_path):
    cfg = _compose("generate", [f"paths.output_dir={tmp_path}"])
    sampler = instantiate(cfg.sampler)
    assert sampler.name == "reachable"


def test_paper_data_config_is_the_paper(tmp_path):
    cfg = _compose("generate", [f"paths.output_dir={tmp_path}", "data=paper"])
    spec = data_spec(cfg.data)
    assert (spec["grid_per_joint"], spec["noise_rad"], spec["test_fraction"]) == (8, 0.1, 0.25)
    assert spec["max_rows"] is None
