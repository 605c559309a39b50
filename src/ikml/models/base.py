"""The `Predictor` protocol, input/output normalisation and self-describing checkpoints.

A checkpoint is a folder ``<ckpt_dir>/<robot>/<model>/`` holding ``meta.json`` (kind, class,
dataset id, robot hash, normalisation, metrics, format version) and the model file it names
(``model.skops`` for scikit-learn, ``model.ckpt`` for Lightning). `load_predictor` restores any
kind from the class recorded in ``meta.json``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from ikml.robot import Robot

__all__ = [
    "FORMAT_VERSION",
    "Normalizer",
    "Predictor",
    "TrainData",
    "load_predictor",
    "read_meta",
]

FORMAT_VERSION = 1
_ALLOWED_CLASS_PREFIX = "ikml.models."


@dataclass(frozen=True)
class TrainData:
    """The split a predictor learns from: positions [m] -> joint vectors [rad], float64.

    Attributes:
        pos_train: (M_train, 3) [m]. q_train: (M_train, n) [rad].
        pos_val: (M_val, 3) [m]. q_val: (M_val, n) [rad].
    """

    pos_train: Tensor
    q_train: Tensor
    pos_val: Tensor
    q_val: Tensor

    def __post_init__(self) -> None:
        for a, b, what in (
            (self.pos_train, self.q_train, "train"),
            (self.pos_val, self.q_val, "val"),
        ):
            if a.ndim != 2 or a.shape[1] != 3 or b.ndim != 2 or a.shape[0] != b.shape[0]:
                raise ValueError(
                    f"{what} split must be pos (M, 3) and q (M, n), got {tuple(a.shape)} and "
                    f"{tuple(b.shape)}"
                )
            if a.shape[0] == 0:
                raise ValueError(f"{what} split is empty")


@dataclass(frozen=True)
class Normalizer:
    """Per-column affine standardisation ``(x - mean) / std``; identity when disabled.

    Attributes:
        mean: (D,) column means. std: (D,) column standard deviations (never 0).
    """

    mean: Tensor
    std: Tensor

    @classmethod
    def fit(cls, x: Tensor, enabled: bool = True) -> Normalizer:
        """x (M, D) -> the statistics of its columns (float64), or the identity."""
        x = x.detach().to(torch.float64)
        if not enabled:
            return cls(
                torch.zeros(x.shape[1], dtype=torch.float64),
                torch.ones(x.shape[1], dtype=torch.float64),
            )
        std = x.std(dim=0)
        return cls(x.mean(dim=0), torch.where(std > 1e-12, std, torch.ones_like(std)))

    def encode(self, x: Tensor) -> Tensor:
        return (x - self.mean.to(x)) / self.std.to(x)

    def decode(self, z: Tensor) -> Tensor:
        return z * self.std.to(z) + self.mean.to(z)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        try:
            mean = torch.tensor(d["mean"], dtype=torch.float64)
            std = torch.tensor(d["std"], dtype=torch.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad normaliser record {d!r}: {exc}") from exc
        if mean.shape != std.shape or mean.ndim != 1:
            raise ValueError(f"bad normaliser record {d!r}: mean, std must be equal-length lists")
        return cls(mean, std)


@runtime_checkable
class Predictor(Protocol):
    """A learned map from flange positions to joint vectors.

    ``fit`` learns from a `TrainData` split and returns a dict of training facts (tree depth,
    epochs, ...); ``predict`` maps pos (B, 3) [m] -> q (B, n) [rad] in float64 on pos's device;
    ``save`` writes the model file(s) into a folder and returns the ``meta.json`` fields that
    describe them; the class method ``load(folder, meta)`` restores it.
    """

    kind: str
    meta: dict[str, Any]

    def fit(self, data: TrainData, *, robot: Robot, **context: Any) -> dict[str, Any]: ...

    def predict(self, pos: Tensor) -> Tensor: ...

    def save(self, folder: Path) -> dict[str, Any]: ...


# ---------------------------------------------------------------------------- loading
def _train_hint(folder: Path) -> str:
    return f"train it with `python -m ikml.train model={folder.name}`"


def read_meta(path: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    """The checkpoint folder and its parsed ``meta.json``; ValueError when missing or corrupt.

    ``path`` may be the folder or any file inside it.
    """
    p = Path(path)
    folder = p if p.is_dir() or not p.suffix else p.parent
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise ValueError(
            f"no checkpoint at {folder} (missing {meta_path.name}); {_train_hint(folder)}"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"corrupt checkpoint metadata {meta_path}: {exc}; {_train_hint(folder)}"
        ) from exc
    if not isinstance(meta, dict):
        raise ValueError(f"corrupt checkpoint metadata {meta_path}: not a JSON object")
    missing = [k for k in ("kind", "class", "format_version", "robot_hash") if k not in meta]
    if missing:
        raise ValueError(f"corrupt checkpoint metadata {meta_path}: missing keys {missing}")
    if meta["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {folder} has format_version {meta['format_version']}, this ikml reads "
            f"{FORMAT_VERSION}; {_train_hint(folder)}"
        )
    return folder, meta


def check_robot(meta: dict[str, Any], robot: Robot, where: str) -> None:
    """ValueError unless the checkpoint was trained on ``robot`` (same kinematic hash)."""
    if meta.get("robot_hash") != robot.hash:
        raise ValueError(
            f"checkpoint {where} was trained on robot {meta.get('robot')!r} "
            f"(hash {meta.get('robot_hash')}), not on {robot.name!r} (hash {robot.hash}); "
            f"train one for this robot with `python -m ikml.train robot={robot.name} "
            f"model={meta.get('name', meta.get('kind'))}`"
        )


def load_predictor(path: str | os.PathLike, robot: Robot | str | None = None) -> Predictor:
    """Restore a saved predictor of any kind.

    Args:
        path: the checkpoint folder (``checkpoints/<robot>/<model>``) or a file in it.
        robot: if given, the checkpoint must have been trained on this robot.

    Raises:
        ValueError: missing, corrupt, other-version or other-robot checkpoint.
    """
    from hydra.utils import get_class

    from ikml.robot import load_robot

    folder, meta = read_meta(path)
    if robot is not None:
        check_robot(meta, load_robot(robot), str(folder))
    cls_path = str(meta["class"])
    if not cls_path.startswith(_ALLOWED_CLASS_PREFIX):
        raise ValueError(
            f"checkpoint {folder}: refusing to load class {cls_path!r} "
            f"(only {_ALLOWED_CLASS_PREFIX}*)"
        )
    try:
        cls = get_class(cls_path)
    except Exception as exc:
        raise ValueError(f"checkpoint {folder}: unknown predictor class {cls_path!r}") from exc
    try:
        predictor = cls.load(folder, meta)
    except ValueError:
        raise
    except Exception as exc:  # a truncated zip, a bad state dict, ...: all "corrupt"
        raise ValueError(
            f"corrupt checkpoint {folder}: {type(exc).__name__}: {exc}; {_train_hint(folder)}"
        ) from exc
    return predictor
