"""Optional dependencies: import them on use, with an error that names the extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingExtra", "require"]


class MissingExtra(ImportError):
    """An optional package is not installed; the message says which ``pip install`` fixes it."""


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import ``module`` or raise `MissingExtra` naming the ikml extra that provides it.

    Args:
        module: the import name (``"viser"``, ``"ray"``, ``"pyarrow.parquet"``).
        extra: the ikml extra that installs it (``"view"``, ``"cluster"``).
        what: the feature that needs it, for the message (``"ikml.view"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        raise MissingExtra(
            f"{what} needs the optional package {top!r}, which is not installed: "
            f"pip install 'ikml[{extra}]' (or pip install {top})"
        ) from exc
