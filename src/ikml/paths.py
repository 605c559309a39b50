"""Where the Hydra configs live, for entry points and for name lookups (`load_robot("iiwa7")`),
and the rule for names that become paths (methods, robots, labels)."""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["check_name", "conf_dir", "valid_name"]

# a name becomes one path component (conf/solver/<name>.yaml, checkpoints/<robot>/<label>/), so
# it may not hold a separator, start with a dot ("..", hidden files) or be empty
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
