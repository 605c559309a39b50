"""Reading configs as untrusted input: typed options that name their key, and construction
errors that surface as ``ValueError`` naming the option instead of Hydra's wrapper."""

from __future__ import annotations

from typing import Any

from ikml.options import option_float, option_int

__all__ = ["build", "get_float", "get_int"]


def build(node: Any, what: str, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate(node, **kwargs)``; a constructor's ValueError or TypeError
    becomes a ValueError ``"<what>: <the constructor's message>"`` (it names the option)."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as exc:
        cause = exc.__cause__
        while isinstance(cause, InstantiationException) and cause.__cause__ is not None:
            cause = cause.__cause__
        if isinstance(cause, ValueError | TypeError):
            raise ValueError(f"{what}: {cause}") from exc
        # no constructor error behind it: an unknown _target_ or a bad _partial_ node
        raise ValueError(f"{what}: {' '.join(str(exc).split())}") from exc


def _select(cfg: Any, key: str) -> Any:
    from omegaconf import OmegaConf

    try:
        return OmegaConf.select(cfg, key, throw_on_missing=True)
    except Exception as exc:  # a missing `???` or a broken interpolation
        raise ValueError(f"{key}: {' '.join(str(exc).split())}") from exc


def get_int(cfg: Any, key: str, minimum: int | None = None) -> int:
    """The integer at dotted ``key`` of ``cfg``; ValueError naming the key otherwise."""
    return option_int(key, _select(cfg, key), minimum)


def get_float(cfg: Any, key: str, positive: bool = False) -> float:
    """The finite number at dotted ``key`` of ``cfg`` (``positive``: > 0); ValueError naming
    the key otherwise."""
    return option_float(key, _select(cfg, key), 0.0 if positive else None, low_open=positive)
