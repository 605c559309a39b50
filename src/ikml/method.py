"""The one method of a stage: ``hybrid=<name>`` or ``solver=<name>``, never both."""

from __future__ import annotations

from omegaconf import DictConfig

__all__ = ["pick_method"]


def pick_method(cfg: DictConfig, stage: str) -> tuple[str, DictConfig]:
    """The chosen group (``"hybrid"`` or ``"solver"``) and its config node.

    Raises:
        ValueError: when none or both are chosen; the message shows the command of ``stage``.
    """
    chosen = [g for g in ("hybrid", "solver") if cfg.get(g) is not None]
    if len(chosen) != 1:
        raise ValueError(
            f"pick exactly one method: `python -m ikml.{stage} hybrid=<name>` or "
            f"`solver=<name>` (got {chosen or 'none'})"
        )
    return chosen[0], cfg[chosen[0]]
