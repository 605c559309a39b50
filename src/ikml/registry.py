"""Names -> config files: where robots, methods and the other config groups live, and the rule
for names that become paths. `ikml.api`, the stage entry points, `ikml.robot.load_robot` and the
CLI's option check all resolve names here.

- ``conf_dir()`` is ``$IKML_CONF`` if set, else the repository's ``conf/`` (editable install).
- A config group is a folder of ``conf/``; its options are its own ``*.yaml`` files. Templates
  that options extend live in the group's ``_base/`` folder (``conf/solver/_base/predictor.yaml``,
  ``conf/sweep/_base/tuning.yaml``): never options, and not matched by Hydra's ``glob(*)``.
- Methods are the options of ``solver/`` and ``hybrid/``; robots those of ``robot/``.
- A name becomes one path component (``conf/solver/<name>.yaml``,
  ``checkpoints/<robot>/<label>/``), so it must be a plain identifier (`valid_name`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

__all__ = [
    "METHOD_GROUPS",
    "available_methods",
    "available_robots",
    "check_name",
    "conf_dir",
    "config_file",
    "method_group",
    "options",
    "robot_config",
    "valid_name",
]

#: the config groups whose options are methods (`ikml.solve`'s ``method``)
METHOD_GROUPS = ("solver", "hybrid")

# no separator, no leading dot ("..", hidden files), not empty
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,99}")


def conf_dir() -> Path:
    """The `conf/` directory: ``$IKML_CONF`` if set, else the repository's (editable install)."""
    env = os.environ.get("IKML_CONF")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "conf"


def valid_name(name: object) -> bool:
    """Whether ``name`` is a plain identifier: letters, digits, ``_`` and ``-`` (not first),
    at most 100 characters."""
    return isinstance(name, str) and _NAME.fullmatch(name) is not None


def check_name(name: object, what: str) -> str:
    """``name`` if it is a `valid_name`, else ValueError naming ``what`` (``"method"``, ...)."""
    if not valid_name(name):
        raise ValueError(
            f"{what} name must be a plain identifier (letters, digits, '_', '-'; no path "
            f"separators or leading dot), got {name!r}"
        )
    return name  # type: ignore[return-value]


def options(group: str) -> list[str]:
    """The option names of config group ``group`` (its own YAML files; ``_base/`` templates are
    not options)."""
    return sorted(p.stem for p in (conf_dir() / group).glob("*.yaml"))


def config_file(group: str, name: object, what: str | None = None) -> Path:
    """``conf/<group>/<name>.yaml``; ValueError naming ``what`` (default: the group) when
    ``name`` is not a plain identifier or not one of the group's `options`."""
    what = what or group
    check_name(name, what)
    path = conf_dir() / group / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown {what} {name!r}; known: {options(group)}")
    return path


def available_methods() -> list[str]:
    """Every method name `ikml.solve` accepts (the options of ``solver/`` and ``hybrid/``)."""
    return sorted({name for group in METHOD_GROUPS for name in options(group)})


def method_group(method: object) -> str:
    """The group (``"solver"`` or ``"hybrid"``) that defines ``method``; ValueError naming it
    when it is not a plain identifier or not an available method."""
    check_name(method, "method")
    for group in METHOD_GROUPS:
        if method in options(group):
            return group
    raise ValueError(f"unknown method {method!r}; available: {available_methods()}")


def available_robots() -> list[str]:
    """The robot config names (``conf/robot/``)."""
    return options("robot")


def robot_config(name: object) -> Any:
    """The robot config ``conf/robot/<name>.yaml`` as an OmegaConf node (read, not built)."""
    from omegaconf import OmegaConf

    return OmegaConf.load(config_file("robot", name, "robot"))
