"""Where the Hydra configs live, for entry points and for name lookups (`load_robot("iiwa7")`)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["conf_dir"]


def conf_dir() -> Path:
    """The `conf/` directory: ``$IKML_CONF`` if set, else the repository's (editable install)."""
    env = os.environ.get("IKML_CONF")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "conf"
