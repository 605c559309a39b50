"""The `Predictor` protocol, input/output normalisation and self-describing checkpoints.

A checkpoint is a folder ``<ckpt_dir>/<robot>/<model>/`` holding ``meta.json`` (kind, class,
dataset id, robot hash, normalisation, metrics, format version) and the model file it names
(``model.<hash>.skops`` for scikit-learn, ``model.<hash>.ckpt`` for Lightning). `load_predictor`
restores any kind from the class recorded in ``meta.json``.

Checkpoints are data, never code (see the README's trust model): the class comes from a closed
registry, the model file must be a plain name inside the folder, its SHA-256 and a hash of the
fields a load reads (``content_sha256``) must match, and each kind parses its file with an
allowlist of exact types and bounded sizes. ``meta.json`` is the commit point: a new model file is
written under its own content-addressed name first, then ``meta.json`` is replaced atomically, so
an interrupted retrain leaves the previous checkpoint loadable.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from ikml.files import file_lock, file_sha256, write_json_atomic
from ikml.frames import parent_hash
from ikml.robot import Robot
from ikml.rows import predictor_input

__all__ = [
    "FORMAT_VERSION",
    "INPUT_KINDS",
    "PREDICTOR_CLASSES",
    "Normalizer",
    "Predictor",
    "PredictorBase",
    "RobotMismatchError",
    "TrainData",
    "check_input_kind",
    "check_resume_checkpoint",
    "content_sha256",
    "input_features",
    "input_kind",
    "load_predictor",
    "model_file",
    "pose_features",
    "pose_from_features",
    "read_meta",
    "save_checkpoint",
]

FORMAT_VERSION = 2
# the only classes a meta.json may name (module, class): nothing else is ever imported
PREDICTOR_CLASSES = {
    "ikml.models.sklearn.SklearnPredictor": ("ikml.models.sklearn", "SklearnPredictor"),
    "ikml.models.sklearn.PolynomialPredictor": ("ikml.models.sklearn", "PolynomialPredictor"),
    "ikml.models.ffnn.FFNNPredictor": ("ikml.models.ffnn", "FFNNPredictor"),
}
# the meta.json fields that decide what a load builds; content_sha256 covers them
_LOAD_FIELDS = (
    "format_version",
    "kind",
    "class",
    "robot_hash",
    "dof",
    "file",
    "file_sha256",
    "init",
    "normalization",
)
_MODEL_FILE = re.compile(r"model(\.[0-9a-f]{12})?\.(skops|ckpt)")


#: what a predictor maps to joints (its ``inputs``) -> the width of the feature vector it learns
#: from: ``position`` (B, 3) flange positions; ``pose`` (B, 4, 4) flange poses, as position and the
#: first two columns of the rotation (`pose_features`)
INPUT_KINDS = {"position": 3, "pose": 9}
#: the target shapes of each input kind, for messages
_INPUT_SHAPES = {"position": "(B, 3) positions [m]", "pose": "(B, 4, 4) poses"}


def check_input_kind(inputs: Any) -> str:
    """``inputs`` if it is one of `INPUT_KINDS`, else ValueError naming it."""
    if inputs not in INPUT_KINDS:
        raise ValueError(f"inputs must be one of {sorted(INPUT_KINDS)}, got {inputs!r}")
    return inputs


def input_kind(predictor: Any) -> str:
    """What a predictor's ``predict`` takes: its ``inputs`` attribute, ``"position"`` for
    predictors (and checkpoints) from before pose inputs existed."""
    return predictor.inputs


def pose_features(poses: Tensor, rot_scale_m: float = 1.0) -> Tensor:
    """Poses (B, 4, 4) -> features (B, 9): position [m], then the first two columns of the
    rotation, the continuous 6-D rotation representation (Zhou et al., CVPR 2019): unlike Euler
    angles or quaternions it has no jump anywhere in SO(3), so a regressor sees nearby
    orientations as nearby inputs.

    ``rot_scale_m`` multiplies the rotation columns: the metres a unit of them is worth in a
    Euclidean metric on the features (nearest neighbours; standardised inputs cancel it). A
    rotation by θ moves the two columns by about θ·√(2..4) in all.
    """
    cols = torch.cat([poses[:, :3, 0], poses[:, :3, 1]], dim=1)
    return torch.cat([poses[:, :3, 3], cols if rot_scale_m == 1.0 else cols * rot_scale_m], dim=1)


def pose_from_features(x: Tensor) -> Tensor:
    """The inverse of `pose_features`: (B, 9) -> (B, 4, 4), the two columns orthonormalised
    (Gram-Schmidt) and the third their cross product. Differentiable."""
    a, b = x[:, 3:6], x[:, 6:9]
    c0 = a / a.norm(dim=1, keepdim=True).clamp_min(1e-12)
    b = b - (c0 * b).sum(dim=1, keepdim=True) * c0
    c1 = b / b.norm(dim=1, keepdim=True).clamp_min(1e-12)
    c2 = torch.linalg.cross(c0, c1, dim=1)
    top = torch.cat([torch.stack([c0, c1, c2], dim=2), x[:, :3, None]], dim=2)  # (B, 3, 4)
    bottom = torch.zeros_like(top[:, :1])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=1)


def input_features(inputs: str, targets: Tensor, rot_scale_m: float = 1.0) -> Tensor:
    """The feature rows (B, `INPUT_KINDS`[inputs]) of targets of a predictor's input kind:
    positions (B, 3) as they are, poses (B, 4, 4) by `pose_features` (with ``rot_scale_m``);
    ValueError naming the expected shape otherwise."""
    check_input_kind(inputs)
    ok = (
        targets.ndim == 2 and targets.shape[1] == 3
        if inputs == "position"
        else (targets.ndim == 3 and targets.shape[1:] == (4, 4))
    )
    if not ok:
        raise ValueError(
            f"a {inputs} predictor takes {_INPUT_SHAPES[inputs]}, got {tuple(targets.shape)}"
        )
    return targets if inputs == "position" else pose_features(targets, rot_scale_m)


@dataclass(frozen=True)
class TrainData:
    """The split a predictor learns from: positions [m] -> joint vectors [rad], float64.

    Pose predictors learn from the flange poses of the same rows, FK of their joints
    (`targets`): the dataset stores positions only, and a pose is exact from q.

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

    def targets(self, split: str, inputs: str, robot: Robot) -> Tensor:
        """The targets of a split (``"train"`` or ``"val"``) as a predictor of input kind
        ``inputs`` takes them: positions (M, 3) [m], or poses (M, 4, 4) = float64 FK of q."""
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        if check_input_kind(inputs) == "position":
            return self.pos_train if split == "train" else self.pos_val
        q = self.q_train if split == "train" else self.q_val
        return robot.fk_pose(q.to(torch.float64))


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
    def from_dict(cls, d: dict[str, Any], dim: int | None = None) -> Normalizer:
        """From ``to_dict``'s record; ``dim``: the required length (ValueError otherwise)."""
        try:
            mean = torch.tensor(d["mean"], dtype=torch.float64)
            std = torch.tensor(d["std"], dtype=torch.float64)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"bad normaliser record {d!r}: {exc}") from exc
        if mean.shape != std.shape or mean.ndim != 1:
            raise ValueError(f"bad normaliser record {d!r}: mean, std must be equal-length lists")
        if dim is not None and mean.shape[0] != dim:
            raise ValueError(f"bad normaliser record: {mean.shape[0]} columns, expected {dim}")
        if not (bool(torch.isfinite(mean).all()) and bool((torch.isfinite(std) & (std > 0)).all())):
            raise ValueError(f"bad normaliser record {d!r}: needs finite means and stds > 0")
        return cls(mean, std)


@runtime_checkable
class Predictor(Protocol):
    """A learned map from flange targets to joint vectors: every entry point a solver uses.

    - ``fit`` learns from a `TrainData` split and returns a dict of training facts (tree
      depth, epochs, ...); ``save`` writes the model file(s) into a folder and returns the
      ``meta.json`` fields that describe them; the class method ``load(folder, meta)``
      restores it.
    - ``inputs`` (`INPUT_KINDS`): ``"position"`` maps positions (B, 3) [m], ``"pose"`` poses
      (B, 4, 4); ``hypotheses``: how many a net's heads propose per target (1 otherwise).
    - ``predict(targets)``: q (B, n) [rad] in float64 on the targets' device;
      ``predict_many(targets, k)``: k hypotheses per target (B, k, n) (a net's heads, a k-NN
      model's nearest rows; ValueError for a model of one prediction).
    - ``host_predict_many(x, k)``: the same on float64 numpy rows (positions (B, 3), or pose
      rows [R | p] (B, 3, 4)) -> (B, k, n) (k = None: the model's own count), what a
      one-target call runs; ``host_predict(x)``: positions (B, 3) -> the prediction (B, n);
    - ``kernel_net()``: the compiled net (`ikml.kernels.mlp.MLP`) a refiner runs inside its
      own compiled call, or None.
    - ``ranks``: whether it ranks its own hypotheses (a net's ranking head);
      ``predict_scored(targets)`` / ``host_predict_scored(x)``: every hypothesis and its score
      ((B, M, n), (B, M); lower first), ValueError where it does not rank.

    `PredictorBase` gives every entry point beyond ``predict`` a default; ikml's predictors
    inherit it, and so can one's own.
    """

    kind: str
    meta: dict[str, Any] | None
    inputs: str
    hypotheses: int

    def fit(self, data: TrainData, *, robot: Robot, **context: Any) -> dict[str, Any]: ...

    def predict(self, targets: Tensor) -> Tensor: ...

    def predict_many(self, targets: Tensor, k: int) -> Tensor: ...

    def host_predict(self, x: np.ndarray) -> np.ndarray: ...

    def host_predict_many(self, x: np.ndarray, k: int | None = None) -> np.ndarray: ...

    def kernel_net(self) -> Any: ...

    @property
    def ranks(self) -> bool: ...

    def predict_scored(self, targets: Tensor) -> tuple[Tensor, Tensor]: ...

    def host_predict_scored(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def save(self, folder: Path) -> dict[str, Any]: ...


class PredictorBase:
    """The defaults of the `Predictor` entry points beyond ``predict``: one hypothesis per
    target, predicted on torch, no compiled net. A subclass overrides what it does better."""

    kind: str = "predictor"
    name: str = "predictor"
    meta: dict[str, Any] | None = None
    inputs: str = "position"
    hypotheses: int = 1

    def predict(self, targets: Tensor) -> Tensor:
        raise NotImplementedError

    def predict_many(self, targets: Tensor, k: int) -> Tensor:
        """k = 1: the prediction (B, 1, n); more: ValueError (one prediction per target)."""
        if k != 1:
            raise ValueError(
                f"predictor {self.name!r} ({type(self).__name__}) makes one prediction per "
                f"target, not k={k}; more candidates come from jitter (n_samples with "
                "jitter_rad > 0)"
            )
        return self.predict(targets)[:, None]

    def host_predict_many(self, x: np.ndarray, k: int | None = None) -> np.ndarray:
        """`predict_many` on numpy rows (positions (B, 3), pose rows (B, 3, 4), (B, 4, 4) or
        (B, 12)), through torch."""
        t = predictor_input(x, self.inputs)
        return self.predict_many(t, 1 if k is None else k).numpy()

    def host_predict(self, x: np.ndarray) -> np.ndarray:
        """Positions (B, 3) float64 [m] -> q (B, n) float64 [rad] (`host_predict_many`'s one)."""
        return self.host_predict_many(x, 1)[:, 0]

    def kernel_net(self) -> Any:
        """The compiled net, or None (the default: none)."""
        return None

    @property
    def ranks(self) -> bool:
        """Whether it scores its own hypotheses (the default: no)."""
        return False

    def predict_scored(self, targets: Tensor) -> tuple[Tensor, Tensor]:
        """Every hypothesis and its score; the default: ValueError (no own ranking)."""
        raise ValueError(
            f"predictor {self.name!r} ({type(self).__name__}) does not rank its hypotheses; "
            "rank them by FK (rank: fk)"
        )

    def host_predict_scored(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`predict_scored` on numpy rows; the default: ValueError (no own ranking)."""
        return self.predict_scored(predictor_input(x, self.inputs))  # raises by default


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
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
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
    missing = [k for k in ("file", "file_sha256", "content_sha256", "init") if k not in meta]
    if missing:
        raise ValueError(f"corrupt checkpoint metadata {meta_path}: missing keys {missing}")
    return folder, meta


def content_sha256(meta: dict[str, Any]) -> str:
    """Hex SHA-256 of the load fields of a checkpoint meta (canonical JSON)."""
    fields = {k: meta[k] for k in _LOAD_FIELDS if k in meta}
    # the hash must survive the JSON round trip of meta.json: hash what JSON will give back
    fields = json.loads(json.dumps(fields, default=str))
    blob = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def model_file(folder: str | os.PathLike, meta: dict[str, Any]) -> Path:
    """The model file ``meta["file"]`` names, confined to ``folder``; ValueError for anything
    else (a path, a link out of the folder, a missing file)."""
    folder = Path(folder)
    name = meta.get("file")
    if not isinstance(name, str) or _MODEL_FILE.fullmatch(name) is None:
        raise ValueError(
            f"checkpoint {folder}: meta.json names model file {name!r}; only a plain "
            "'model.<hash>.skops' or 'model.<hash>.ckpt' inside the folder is read"
        )
    path = folder / name
    if not path.is_file():
        raise ValueError(
            f"checkpoint {folder} has meta.json but no {name}; retrain it "
            f"with `python -m ikml.train model={meta.get('name', folder.name)}`"
        )
    if path.resolve().parent != folder.resolve():
        raise ValueError(f"checkpoint {folder}: {name} links outside its folder; refusing it")
    return path


def _check_integrity(folder: Path, meta: dict[str, Any]) -> Path:
    """ValueError unless meta's load fields and its model file are the ones saved together."""
    if meta.get("content_sha256") != content_sha256(meta):
        raise ValueError(
            f"corrupt checkpoint {folder}: meta.json's load fields (normalization, init, file, "
            f"...) do not match its content_sha256 (edited by hand?); {_train_hint(folder)}"
        )
    path = model_file(folder, meta)
    digest = file_sha256(path)
    if digest != meta.get("file_sha256"):
        raise ValueError(
            f"corrupt checkpoint {folder}: {path.name} has sha256 {digest[:12]}..., meta.json "
            f"records {str(meta.get('file_sha256'))[:12]}... (replaced or damaged); "
            f"{_train_hint(folder)}"
        )
    return path


class RobotMismatchError(ValueError):
    """A checkpoint asked to predict for a robot it was not trained on (`check_robot`)."""


def check_robot(meta: dict[str, Any], robot: Robot, where: str) -> None:
    """`RobotMismatchError` (a ValueError) unless the checkpoint was trained on ``robot`` (same
    kinematic hash and, when recorded, the same number of joints). A robot whose limits a
    margin shrank (`ikml.frames.margin_robot`) has the chain of the one it came from, whose
    checkpoints it takes."""
    have = meta.get("robot_hash")
    same = have == robot.hash or (have is not None and have == parent_hash(robot))
    if not same or meta.get("dof", robot.dof) != robot.dof:
        raise RobotMismatchError(
            f"checkpoint {where} was trained on robot {meta.get('robot')!r} "
            f"(hash {meta.get('robot_hash')}, dof {meta.get('dof')}), not on {robot.name!r} "
            f"(hash {robot.hash}, dof {robot.dof}); "
            f"train one for this robot with `python -m ikml.train robot={robot.name} "
            f"model={meta.get('name', meta.get('kind'))}`"
        )


def _predictor_class(folder: Path, cls_path: Any) -> type:
    import importlib

    if cls_path not in PREDICTOR_CLASSES:
        raise ValueError(
            f"checkpoint {folder}: refusing to load class {cls_path!r} "
            f"(known: {sorted(PREDICTOR_CLASSES)})"
        )
    module, name = PREDICTOR_CLASSES[cls_path]
    return getattr(importlib.import_module(module), name)


def load_predictor(path: str | os.PathLike, robot: Robot | str | None = None) -> Predictor:
    """Restore a saved predictor of any kind. Loading never runs code from the checkpoint.

    Args:
        path: the checkpoint folder (``checkpoints/<robot>/<model>``) or a file in it.
        robot: if given, the checkpoint must have been trained on this robot.

    Raises:
        ValueError: missing, corrupt, edited, other-version, other-robot or untrusted checkpoint.
    """
    from ikml.robot import load_robot

    folder, meta = read_meta(path)
    cls = _predictor_class(folder, meta["class"])
    _check_integrity(folder, meta)
    if robot is not None:
        check_robot(meta, load_robot(robot), str(folder))
    if not isinstance(meta["init"], dict):
        raise ValueError(f"corrupt checkpoint {folder}: meta.json 'init' is not an object")
    try:
        predictor = cls.load(folder, meta)
    except ValueError:
        raise
    except Exception as exc:  # a truncated zip, a bad state dict, ...: all "corrupt"
        raise ValueError(
            f"corrupt checkpoint {folder}: {type(exc).__name__}: {exc}; {_train_hint(folder)}"
        ) from exc
    return predictor


def check_resume_checkpoint(path: str | os.PathLike) -> None:
    """ValueError unless the Lightning checkpoint at ``path`` loads with torch's weights-only
    unpickler (tensors, numbers, strings and containers only: a resumed run reads it whole,
    and a pickle that names a function would otherwise be code) and its ``state_dict`` holds
    finite real floating tensors only."""
    path = Path(path)
    try:
        with warnings.catch_warnings():
            # torch warns about the pickle protocol of any non-torch pickle; the refusal says it
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message is a paragraph; its cause is the line after "WeightsUnpickler error:"
        why = str(exc).partition("WeightsUnpickler error:")[2].strip().split("\n")[0]
        raise ValueError(
            f"{path} is not a plain-tensor checkpoint (torch's weights-only unpickler: "
            f"{why or 'refused'}); refusing to resume from it"
        ) from None
    except Exception as exc:  # unreadable, truncated, not a zip: none is resumed from
        msg = " ".join(str(exc).split())[:200]
        raise ValueError(f"{path} is not a readable checkpoint: {msg}") from None
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"{path} has no state_dict; refusing to resume from it")
    for key, tensor in state.items():
        if not isinstance(tensor, Tensor):
            continue
        # the weights training goes on from: NaN or inf ones would only train NaN further
        dense = tensor.layout == torch.strided and not tensor.is_meta
        if not dense or tensor.is_complex() or not bool(torch.isfinite(tensor).all()):
            what = tensor.dtype if dense else tensor.layout
            raise ValueError(
                f"{path}: state_dict tensor {key} ({what}) is not a dense, real, finite tensor; "
                "refusing to resume from it"
            )


# ---------------------------------------------------------------------------- saving
def save_checkpoint(predictor: Predictor, folder: str | os.PathLike, meta: dict[str, Any]) -> dict:
    """Save ``predictor`` into ``folder`` with ``meta`` (its descriptive fields) and commit it.

    The model file gets a new content-addressed name, then ``meta.json`` (with the file's hash
    and ``content_sha256``) replaces the old one atomically; files of older versions are pruned
    except the one the previous ``meta.json`` named (a reader that read it may still open it).

    Returns the full meta written.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {**meta, "format_version": FORMAT_VERSION}
    meta.update(predictor.save(folder))
    meta["content_sha256"] = content_sha256(meta)
    meta_path = folder / "meta.json"
    with file_lock(meta_path):
        previous = None
        try:
            previous = json.loads(meta_path.read_text()).get("file")
        except (OSError, ValueError, AttributeError):
            pass
        write_json_atomic(meta_path, meta)
        keep = {meta["file"], previous}
        for stale in folder.iterdir():
            if stale.is_file() and _MODEL_FILE.fullmatch(stale.name) and stale.name not in keep:
                stale.unlink(missing_ok=True)
    return meta
