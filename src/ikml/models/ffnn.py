"""The FFNN as a `Predictor` (``conf/model/ffnn.yaml``): built, trained by a Lightning Trainer,
predicting (with a compiled forward pass for small batches), saved and loaded as data.

The pieces: the network (`ikml.models.net`), its losses (`ikml.models.losses`), the
LightningModule and DataModule (`ikml.models.training`). A checkpoint is a minimal Lightning
``.ckpt`` read with torch's weights-only unpickler; its layout and every tensor's shape are
validated before anything is allocated.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import Tensor, nn

from ikml.files import write_content_addressed
from ikml.models.base import (
    INPUT_KINDS,
    Normalizer,
    TrainData,
    bounded_int,
    check_input_kind,
    finite_float,
    input_features,
    model_file,
)
from ikml.models.losses import LOSSES
from ikml.models.net import ACTIVATIONS, activation_class, check_layout
from ikml.models.training import FFNNModule, RowsDataModule
from ikml.robot import Robot

__all__ = ["ACTIVATIONS", "FFNNPredictor"]

log = logging.getLogger(__name__)

_COMPILED_MAX_ROWS = 64  # below this, the compiled row-by-row forward beats torch's fixed costs
_HPARAM_KEYS = frozenset(
    {
        "hidden",
        "activation",
        "in_mean",
        "in_std",
        "out_mean",
        "out_std",
        "limits",
        "loss",
        "limit_weight",
    }
)
# keys added with pose inputs: checkpoints from before them have neither
_HPARAM_OPTIONAL = frozenset({"inputs", "rot_weight", "rot_warmup_epochs"})


class FFNNPredictor:
    """The FFNN as a `Predictor`: built from ``conf/model/ffnn.yaml``, trained by a Trainer.

    Args:
        name: config name (``"ffnn"``), used in checkpoint paths and tables.
        hidden: hidden widths (12 for the paper's 13 layers).
        activation: import path of the activation class.
        optimizer: ``_partial_`` optimizer; scheduler: ``_partial_`` scheduler or None.
        loss: ``"mse"`` (paper) or ``"fk"`` (position error through FK; pose nets: + the
            weighted geodesic rotation error).
        limit_weight: weight of the limit penalty of the ``fk`` loss.
        inputs: ``"position"`` (B, 3) [m] or ``"pose"`` (B, 4, 4), fed to the net as position +
            6-D rotation (`ikml.models.base.pose_features`).
        rot_weight: metres of ``fk`` loss per radian of rotation error (pose nets).
        rot_warmup_epochs: epochs over which that weight grows from 0 (pose nets; see
            `ikml.models.training.FFNNModule`).
        batch_size: rows per step.
        normalize_inputs / normalize_outputs: standardise positions / joint vectors.
        max_epochs: epochs (read by ``conf/trainer``; recorded in meta).
        kind: the family, ``"ffnn"``.
        predict_batch: rows per forward pass at inference.
    """

    def __init__(
        self,
        name: str,
        hidden: Sequence[int],
        activation: str = "torch.nn.SiLU",
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        loss: str = "mse",
        limit_weight: float = 1.0,
        batch_size: int = 1024,
        normalize_inputs: bool = True,
        normalize_outputs: bool = True,
        max_epochs: int | None = None,
        kind: str = "ffnn",
        predict_batch: int = 65536,
        inputs: str = "position",
        rot_weight: float = 0.5,
        rot_warmup_epochs: int = 0,
    ) -> None:
        if loss not in LOSSES:
            raise ValueError(f"unknown loss {loss!r}; choose one of {sorted(LOSSES)}")
        self.name, self.kind = str(name), str(kind)
        self.inputs = check_input_kind(inputs)
        self.rot_weight = finite_float(rot_weight, "rot_weight")
        if self.rot_weight < 0:
            raise ValueError(f"rot_weight must be >= 0, got {rot_weight}")
        self.rot_warmup_epochs = bounded_int(rot_warmup_epochs, "rot_warmup_epochs", 0, 1 << 20)
        self.hidden = check_layout(
            list(hidden) if not isinstance(hidden, str) else hidden, INPUT_KINDS[self.inputs]
        )
        self.activation = str(activation)
        activation_class(self.activation)
        self.optimizer, self.scheduler = optimizer, scheduler
        self.loss = loss
        self.limit_weight = finite_float(limit_weight, "limit_weight")
        if self.limit_weight < 0:
            raise ValueError(f"limit_weight must be >= 0, got {limit_weight}")
        self.batch_size = bounded_int(batch_size, "batch_size", 1, 1 << 24)
        self.normalize_inputs, self.normalize_outputs = (
            bool(normalize_inputs),
            bool(normalize_outputs),
        )
        self.max_epochs = max_epochs
        self.predict_batch = bounded_int(predict_batch, "predict_batch", 1, 1 << 24)
        self.module: FFNNModule | None = None
        self.meta: dict[str, Any] = {}
        self._compiled = None  # the small-batch compiled forward pass; False: not available

    def __repr__(self) -> str:
        return (
            f"FFNNPredictor(name={self.name!r}, layers={len(self.hidden) + 1}, loss={self.loss!r})"
        )

    def build(self, data: TrainData, robot: Robot) -> FFNNModule:
        """The untrained LightningModule, its normalisation fitted on the train split."""
        features = input_features(self.inputs, data.targets("train", self.inputs, robot))
        in_norm = Normalizer.fit(features, self.normalize_inputs)
        out_norm = Normalizer.fit(data.q_train, self.normalize_outputs)
        return FFNNModule(
            hidden=self.hidden,
            activation=self.activation,
            in_mean=in_norm.mean.tolist(),
            in_std=in_norm.std.tolist(),
            out_mean=out_norm.mean.tolist(),
            out_std=out_norm.std.tolist(),
            limits=robot.limits.tolist(),
            loss=self.loss,
            limit_weight=self.limit_weight,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            robot=robot,
            inputs=self.inputs,
            rot_weight=self.rot_weight,
            rot_warmup_epochs=self.rot_warmup_epochs,
        )

    def fit(
        self,
        data: TrainData,
        *,
        robot: Robot,
        trainer: L.Trainer | None = None,
        ckpt_path: str | None = None,
        seed: int = 0,
        **context: Any,
    ) -> dict[str, Any]:
        """Train with ``trainer`` (required); ``ckpt_path`` resumes ("last" or a file)."""
        if trainer is None:
            raise ValueError("FFNNPredictor.fit needs a lightning Trainer (conf/trainer)")
        self.module = self.build(data, robot)
        self._compiled = None
        dm = RowsDataModule(data, self.batch_size, seed=seed, inputs=self.inputs, robot=robot)
        log.info(
            "training %r (%d linear layers, loss=%s) on %d rows",
            self.name,
            self.module.net.n_linear,
            self.loss,
            data.pos_train.shape[0],
        )
        trainer.fit(self.module, datamodule=dm, ckpt_path=ckpt_path)
        self.module.eval()
        return {
            "n_linear_layers": self.module.net.n_linear,
            "epochs": int(trainer.current_epoch),
            "global_steps": int(trainer.global_step),
            "loss": self.loss,
            "n_parameters": sum(p.numel() for p in self.module.parameters()),
        }

    @torch.no_grad()
    def predict(self, targets: Tensor) -> Tensor:
        """targets -> q (B, n) [rad], float64 on the targets' device (unclamped): positions
        (B, 3) [m], or poses (B, 4, 4) for ``inputs="pose"``."""
        if self.module is None:
            raise ValueError(f"predictor {self.name!r} is not fitted")
        features = input_features(self.inputs, targets).detach()
        if features.device.type == "cpu" and features.shape[0] <= _COMPILED_MAX_ROWS:
            compiled = self._compiled_forward()
            if compiled is not None:
                return torch.from_numpy(compiled(features.to(torch.float64).numpy()))
        module = self.module.to(features.device).eval()
        x = features.to(torch.float32)
        out = [module(chunk) for chunk in x.split(self.predict_batch)]
        return torch.cat(out).to(torch.float64)

    def host_predict(self, x: np.ndarray) -> np.ndarray:
        """Positions x (B, 3) float64 [m] -> q (B, n) float64 [rad] on numpy arrays (the
        `ikml.solvers.base.host_path_of` protocol): the compiled forward pass for small
        batches, else `predict`."""
        if self.module is not None and self.inputs == "position":
            if x.shape[0] <= _COMPILED_MAX_ROWS:
                compiled = self._compiled_forward()
                if compiled is not None:
                    return compiled(x)
        return self.predict(torch.from_numpy(x)).numpy()

    def _compiled_forward(self):
        """The small-batch forward pass on the compiled MLP (`ikml.kernels.mlp`), or None where
        numba or the activation is not available. Built once per fitted module."""
        if self._compiled is not None:
            return self._compiled or None
        from ikml import kernels

        self._compiled = False
        if not kernels.available():
            return None
        from ikml.kernels.mlp import ACTIVATIONS, mlp_forward, pack

        act = ACTIVATIONS.get(self.activation)
        if act is None:
            return None
        m = self.module.cpu()
        layers = [
            (layer.weight.detach().numpy(), layer.bias.detach().numpy())
            for layer in m.net.layers
            if isinstance(layer, nn.Linear)
        ]
        params, dims = pack(layers)
        in_mean, in_std = m.in_mean.double().numpy(), m.in_std.double().numpy()
        out_mean, out_std = m.out_mean.double().numpy(), m.out_std.double().numpy()

        def forward(x: np.ndarray) -> np.ndarray:
            z = mlp_forward((x - in_mean) / in_std, params, dims, act)
            return z.astype(np.float64) * out_std + out_mean

        self._compiled = forward
        return forward

    def save(self, folder: Path) -> dict[str, Any]:
        if self.module is None:
            raise ValueError(f"predictor {self.name!r} is not fitted; nothing to save")
        # a minimal Lightning checkpoint (FFNNModule.load_from_checkpoint reads it as is)
        ckpt = {
            "state_dict": {k: v.detach().cpu() for k, v in self.module.state_dict().items()},
            "hyper_parameters": dict(self.module.hparams),
            "pytorch-lightning_version": L.__version__,
        }
        name, digest = write_content_addressed(
            folder, "model", ".ckpt", lambda tmp: torch.save(ckpt, tmp)
        )
        hp = self.module.hparams
        return {
            "file": name,
            "file_sha256": digest,
            "normalization": {
                "input": {"mean": hp.in_mean, "std": hp.in_std},
                "output": {"mean": hp.out_mean, "std": hp.out_std},
            },
            "init": {
                "name": self.name,
                "kind": self.kind,
                "hidden": self.hidden,
                "activation": self.activation,
                "loss": self.loss,
                "limit_weight": self.limit_weight,
                "batch_size": self.batch_size,
                "normalize_inputs": self.normalize_inputs,
                "normalize_outputs": self.normalize_outputs,
                "max_epochs": self.max_epochs,
                "inputs": self.inputs,
                "rot_weight": self.rot_weight,
                "rot_warmup_epochs": self.rot_warmup_epochs,
            },
        }

    @classmethod
    def load(cls, folder: Path, meta: dict[str, Any]) -> FFNNPredictor:
        """Restore from a checkpoint folder. The file is read with torch's weights-only
        unpickler, its layout is validated and matched against the stored tensors before the
        network is allocated.

        Raises:
            ValueError: naming the field that is out of bounds or inconsistent.
        """
        file = model_file(folder, meta)
        obj = cls(**meta["init"])
        ckpt = torch.load(file, map_location="cpu", weights_only=True)
        if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
            raise ValueError(f"corrupt checkpoint {folder}: {file.name} has no state_dict")
        hp = _checked_hparams(ckpt.get("hyper_parameters"), obj, meta.get("dof"))
        _check_state_dict(ckpt["state_dict"], hp)
        module = FFNNModule(**hp)
        module.load_state_dict(ckpt["state_dict"], strict=True)
        obj.module = module.eval()
        obj.meta = dict(meta)
        return obj


def _checked_hparams(hp: Any, predictor: FFNNPredictor, dof: Any) -> dict[str, Any]:
    """The FFNNModule arguments of a checkpoint, bounded and consistent with meta's init."""
    if not isinstance(hp, dict) or not _HPARAM_KEYS <= set(hp) <= _HPARAM_KEYS | _HPARAM_OPTIONAL:
        keys = sorted(hp) if isinstance(hp, dict) else hp
        raise ValueError(
            f"checkpoint hyper_parameters must have keys {sorted(_HPARAM_KEYS)} (and optionally "
            f"{sorted(_HPARAM_OPTIONAL)}), got {keys}"
        )
    inputs = check_input_kind(hp.get("inputs", "position"))
    if inputs != predictor.inputs:
        raise ValueError(
            f"checkpoint net takes {inputs} inputs, meta.json's init says {predictor.inputs}"
        )
    n_in = INPUT_KINDS[inputs]
    hidden = check_layout(hp["hidden"], n_in)
    if hidden != predictor.hidden or hp["activation"] != predictor.activation:
        raise ValueError(
            f"checkpoint layout {hidden}/{hp['activation']} differs from meta.json's "
            f"{predictor.hidden}/{predictor.activation}"
        )
    activation_class(hp["activation"])
    if hp["loss"] not in LOSSES:
        raise ValueError(f"checkpoint loss {hp['loss']!r} is not one of {sorted(LOSSES)}")
    n_out = len(hp["out_mean"]) if isinstance(hp["out_mean"], list) else -1
    if dof is not None and n_out != dof:
        raise ValueError(f"checkpoint predicts {n_out} joints, meta.json says dof={dof}")
    vectors = {"in_mean": n_in, "in_std": n_in, "out_mean": n_out, "out_std": n_out}
    for key, length in vectors.items():
        values = hp[key]
        if not isinstance(values, list) or len(values) != length or length < 1:
            raise ValueError(f"checkpoint {key} must be a list of {length} numbers")
        for v in values:
            finite_float(v, f"checkpoint {key}")
    limits = hp["limits"]
    if not isinstance(limits, list) or len(limits) != n_out:
        raise ValueError(f"checkpoint limits must be ({n_out}, 2)")
    for row in limits:
        if not isinstance(row, list) or len(row) != 2:
            raise ValueError(f"checkpoint limits must be ({n_out}, 2)")
        for v in row:
            finite_float(v, "checkpoint limits")
    finite_float(hp["limit_weight"], "checkpoint limit_weight")
    finite_float(hp.get("rot_weight", 0.5), "checkpoint rot_weight")
    bounded_int(hp.get("rot_warmup_epochs", 0), "checkpoint rot_warmup_epochs", 0, 1 << 20)
    return dict(hp)


def _check_state_dict(state: dict[str, Any], hp: dict[str, Any]) -> None:
    """Every stored tensor has exactly the shape the validated layout gives it."""
    n_in = INPUT_KINDS[hp.get("inputs", "position")]
    dims = [n_in, *hp["hidden"], len(hp["out_mean"])]
    expected: dict[str, tuple[int, ...]] = {}
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        expected[f"net.layers.{2 * i}.weight"] = (b, a)
        expected[f"net.layers.{2 * i}.bias"] = (b,)
    n = dims[-1]
    expected |= {
        "in_mean": (n_in,),
        "in_std": (n_in,),
        "out_mean": (n,),
        "out_std": (n,),
        "limits": (n, 2),
    }
    if set(state) != set(expected):
        extra, missing = sorted(set(state) - set(expected)), sorted(set(expected) - set(state))
        raise ValueError(
            f"checkpoint state_dict keys differ from the layout: extra {extra[:5]}, "
            f"missing {missing[:5]}"
        )
    for key, shape in expected.items():
        tensor = state[key]
        if not isinstance(tensor, Tensor) or tuple(tensor.shape) != shape:
            got = tuple(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
            raise ValueError(f"checkpoint tensor {key} is {got}, the layout needs {shape}")
