"""The paper's feed-forward network (3 inputs, 7 outputs, 13 linear layers), trained with Lightning.

Two training losses (``model.loss``):

- ``mse``: joint-space mean squared error of the standardised joint vector, the paper's choice.
  For a redundant arm one position has a continuum of joint solutions, so the MSE optimum is their
  mean, which is generally not a solution at all.
- ``fk``: the flange position error of FK(predicted q) [m], differentiated through the robot's
  batched FK in float32, plus a penalty for leaving the joint limits. Any one solution is optimal,
  so the net is free to pick a consistent branch instead of averaging branches.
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
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler

from ikml.files import write_content_addressed
from ikml.models.base import Normalizer, TrainData, bounded_int, finite_float, model_file
from ikml.robot import Robot

__all__ = ["ACTIVATIONS", "FFNN", "LOSSES", "FFNNModule", "FFNNPredictor", "RowsDataModule"]

log = logging.getLogger(__name__)

_COMPILED_MAX_ROWS = 64  # below this, the compiled row-by-row forward beats torch's fixed costs
# the closed set of activations a config or a checkpoint may name: nothing else is imported
ACTIVATIONS: dict[str, type[nn.Module]] = {
    f"torch.nn.{cls.__name__}": cls
    for cls in (
        nn.SiLU,
        nn.ReLU,
        nn.GELU,
        nn.Tanh,
        nn.ELU,
        nn.LeakyReLU,
        nn.Sigmoid,
        nn.Softplus,
        nn.Mish,
    )
}
# bounds on a layout, checked before anything is allocated (the paper's net: 12 x <= 128)
_MAX_WIDTH = 8192
_MAX_HIDDEN_LAYERS = 64
_MAX_PARAMETERS = 50_000_000  # 200 MB of float32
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


def _activation_class(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {name!r}")
    return ACTIVATIONS[name]


def check_layout(hidden: Sequence[Any], in_dim: int = 3, out_dim: int = 7) -> list[int]:
    """Validated hidden widths: integers in [1, 8192], at most 64 layers, at most 5e7
    parameters in all; ValueError naming the bound otherwise."""
    if isinstance(hidden, str | bytes) or not isinstance(hidden, Sequence):
        raise ValueError(f"hidden must be a list of layer widths, got {hidden!r}")
    if not 1 <= len(hidden) <= _MAX_HIDDEN_LAYERS:
        raise ValueError(f"hidden must have 1 to {_MAX_HIDDEN_LAYERS} widths, got {len(hidden)}")
    widths = [bounded_int(h, "hidden width", 1, _MAX_WIDTH) for h in hidden]
    dims = [in_dim, *widths, out_dim]
    n_params = sum((a + 1) * b for a, b in itertools.pairwise(dims))
    if n_params > _MAX_PARAMETERS:
        raise ValueError(
            f"hidden={widths} has {n_params:,} parameters, more than {_MAX_PARAMETERS:,}"
        )
    return widths


class FFNN(nn.Module):
    """A plain MLP: ``len(hidden) + 1`` linear layers with an activation between them.

    Args:
        hidden: widths of the hidden layers (12 widths give the paper's 13 layers).
        activation: a key of `ACTIVATIONS` (``"torch.nn.SiLU"``).
        in_dim: inputs (3: x, y, z). out_dim: outputs (7 joints).

    Shapes: x (B, in_dim) -> (B, out_dim).
    """

    def __init__(
        self,
        hidden: Sequence[int],
        activation: str = "torch.nn.SiLU",
        in_dim: int = 3,
        out_dim: int = 7,
    ) -> None:
        super().__init__()
        widths = [int(in_dim), *check_layout(hidden, int(in_dim), int(out_dim)), int(out_dim)]
        if any(w < 1 for w in widths):
            raise ValueError(f"layer widths must be positive, got {widths}")
        act = _activation_class(activation)
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(act())
        self.layers = nn.Sequential(*layers)

    @property
    def n_linear(self) -> int:
        return sum(isinstance(m, nn.Linear) for m in self.layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


# ---------------------------------------------------------------------------- losses
def _limit_penalty(q: Tensor, limits: Tensor) -> Tensor:
    """Mean squared excursion outside the limits [rad^2]; q (B, n), limits (n, 2)."""
    over = torch.relu(q - limits[:, 1]) + torch.relu(limits[:, 0] - q)
    return (over**2).sum(dim=-1).mean()


def mse_loss(module: FFNNModule, z_pred: Tensor, q_true: Tensor, pos: Tensor) -> Tensor:
    """Joint-space MSE in standardised units (the paper's loss)."""
    return torch.mean((z_pred - module.encode_q(q_true)) ** 2)


def fk_loss(module: FFNNModule, z_pred: Tensor, q_true: Tensor, pos: Tensor) -> Tensor:
    """Mean flange position error of FK(q_pred) [m] + limit_weight * limit excursion [rad^2]."""
    if module.robot is None:
        raise ValueError("model.loss=fk needs the robot; pass robot= to FFNNModule")
    q_pred = module.decode_q(z_pred)
    pos_pred = module.robot.fk_unchecked(q_pred)
    # sqrt of a small floor keeps the gradient finite where the error is exactly 0
    err_m = torch.sqrt(((pos_pred - pos) ** 2).sum(dim=-1) + 1e-12)
    return err_m.mean() + module.hparams.limit_weight * _limit_penalty(q_pred, module.limits)


LOSSES: dict[str, Callable[..., Tensor]] = {"mse": mse_loss, "fk": fk_loss}


# ---------------------------------------------------------------------------- Lightning
class FFNNModule(L.LightningModule):
    """The network, its normalisation and its training step.

    Args:
        hidden, activation: the `FFNN` layout.
        in_mean, in_std: (3,) input standardisation [m]. out_mean, out_std: (n,) [rad].
        limits: (n, 2) joint limits [rad] (limit penalty, clamped validation error).
        loss: a key of `LOSSES` (``"mse"`` or ``"fk"``).
        limit_weight: weight of the limit penalty of the ``fk`` loss [1/rad^2 in m].
        optimizer: ``torch.optim`` class partial (``_partial_: true``), called with the params.
        scheduler: optional ``lr_scheduler`` partial, called with the optimizer (stepped per epoch).
        robot: the arm, needed for the ``fk`` loss and the validation position error.
    """

    def __init__(
        self,
        hidden: Sequence[int],
        activation: str,
        in_mean: Sequence[float],
        in_std: Sequence[float],
        out_mean: Sequence[float],
        out_std: Sequence[float],
        limits: Sequence[Sequence[float]],
        loss: str = "mse",
        limit_weight: float = 1.0,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        robot: Robot | None = None,
    ) -> None:
        super().__init__()
        if loss not in LOSSES:
            raise ValueError(f"unknown loss {loss!r}; choose one of {sorted(LOSSES)}")
        hidden = [int(h) for h in hidden]
        self.save_hyperparameters(
            {
                "hidden": hidden,
                "activation": str(activation),
                "in_mean": list(in_mean),
                "in_std": list(in_std),
                "out_mean": list(out_mean),
                "out_std": list(out_std),
                "limits": [list(row) for row in limits],
                "loss": loss,
                "limit_weight": float(limit_weight),
            }
        )
        self.net = FFNN(hidden, activation, in_dim=len(in_mean), out_dim=len(out_mean))
        f32 = torch.float32
        self.register_buffer("in_mean", torch.tensor(list(in_mean), dtype=f32))
        self.register_buffer("in_std", torch.tensor(list(in_std), dtype=f32))
        self.register_buffer("out_mean", torch.tensor(list(out_mean), dtype=f32))
        self.register_buffer("out_std", torch.tensor(list(out_std), dtype=f32))
        self.register_buffer("limits", torch.tensor([list(r) for r in limits], dtype=f32))
        self.loss_fn = LOSSES[loss]
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.robot = robot

    def encode_q(self, q: Tensor) -> Tensor:
        return (q - self.out_mean) / self.out_std

    def decode_q(self, z: Tensor) -> Tensor:
        return z * self.out_std + self.out_mean

    def forward(self, pos: Tensor) -> Tensor:
        """pos (B, 3) [m] -> q (B, n) [rad], unclamped."""
        return self.decode_q(self.net((pos - self.in_mean) / self.in_std))

    def _step(self, batch: tuple[Tensor, Tensor], stage: str) -> Tensor:
        pos, q = batch
        z = self.net((pos - self.in_mean) / self.in_std)
        loss = self.loss_fn(self, z, q, pos)
        self.log(
            f"{stage}/loss",
            loss,
            prog_bar=True,
            on_step=stage == "train",
            on_epoch=True,
            batch_size=pos.shape[0],
            sync_dist=stage != "train",
        )
        if stage == "val":
            q_pred = self.decode_q(z)
            q_clamped = torch.maximum(torch.minimum(q_pred, self.limits[:, 1]), self.limits[:, 0])
            self.log(
                "val/mse_rad2",
                torch.mean((q_pred - q) ** 2),
                batch_size=pos.shape[0],
                sync_dist=True,
            )
            if self.robot is not None:
                err_mm = torch.linalg.norm(self.robot.fk_unchecked(q_clamped) - pos, dim=-1) * 1e3
                self.log(
                    "val/pos_err_mm",
                    err_mm.mean(),
                    prog_bar=True,
                    batch_size=pos.shape[0],
                    sync_dist=True,
                )
        return loss

    def training_step(self, batch: tuple[Tensor, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: tuple[Tensor, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "val")

    def configure_optimizers(self):
        factory = self.optimizer_factory or torch.optim.Adam
        opt = factory(params=self.parameters())
        if self.scheduler_factory is None:
            return opt
        return {
            "optimizer": opt,
            "lr_scheduler": {
                "scheduler": self.scheduler_factory(optimizer=opt),
                "interval": "epoch",
            },
        }


class _Rows(Dataset):
    """Rows of (pos, q) served a whole batch of indices at a time (no per-row collation)."""

    def __init__(self, pos: Tensor, q: Tensor) -> None:
        self.pos, self.q = pos, q

    def __len__(self) -> int:
        return self.pos.shape[0]

    def __getitem__(self, idx: list[int]) -> tuple[Tensor, Tensor]:
        idx_t = torch.as_tensor(idx)
        return self.pos[idx_t], self.q[idx_t]


class RowsDataModule(L.LightningDataModule):
    """In-memory float32 (pos [m], q [rad]) train/val rows, shuffled batches for training.

    Args:
        data: the split. batch_size: rows per step. seed: the shuffling generator's seed.
    """

    def __init__(self, data: TrainData, batch_size: int, seed: int = 0) -> None:
        super().__init__()
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        f32 = torch.float32
        self.train_rows = _Rows(data.pos_train.to(f32), data.q_train.to(f32))
        self.val_rows = _Rows(data.pos_val.to(f32), data.q_val.to(f32))
        self.batch_size = int(batch_size)
        self.seed = int(seed)

    def _loader(self, rows: _Rows, shuffle: bool) -> DataLoader:
        base = (
            RandomSampler(rows, generator=torch.Generator().manual_seed(self.seed))
            if shuffle
            else SequentialSampler(rows)
        )
        return DataLoader(
            rows, sampler=BatchSampler(base, self.batch_size, drop_last=False), batch_size=None
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_rows, True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_rows, False)


class FFNNPredictor:
    """The FFNN as a `Predictor`: built from ``conf/model/ffnn.yaml``, trained by a Trainer.

    Args:
        name: config name (``"ffnn"``), used in checkpoint paths and tables.
        hidden: hidden widths (12 for the paper's 13 layers).
        activation: import path of the activation class.
        optimizer: ``_partial_`` optimizer; scheduler: ``_partial_`` scheduler or None.
        loss: ``"mse"`` (paper) or ``"fk"`` (position error through FK).
        limit_weight: weight of the limit penalty of the ``fk`` loss.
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
    ) -> None:
        if loss not in LOSSES:
            raise ValueError(f"unknown loss {loss!r}; choose one of {sorted(LOSSES)}")
        self.name, self.kind = str(name), str(kind)
        self.hidden = check_layout(list(hidden) if not isinstance(hidden, str) else hidden)
        self.activation = str(activation)
        _activation_class(self.activation)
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
        in_norm = Normalizer.fit(data.pos_train, self.normalize_inputs)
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
        dm = RowsDataModule(data, self.batch_size, seed=seed)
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
    def predict(self, pos: Tensor) -> Tensor:
        """pos (B, 3) [m] -> q (B, n) [rad], float64 on pos's device (unclamped)."""
        if self.module is None:
            raise ValueError(f"predictor {self.name!r} is not fitted")
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"pos must be (B, 3) [m], got {tuple(pos.shape)}")
        if pos.device.type == "cpu" and pos.shape[0] <= _COMPILED_MAX_ROWS:
            compiled = self._compiled_forward()
            if compiled is not None:
                return torch.from_numpy(compiled(pos.detach().to(torch.float64).numpy()))
        module = self.module.to(pos.device).eval()
        x = pos.detach().to(torch.float32)
        out = [module(chunk) for chunk in x.split(self.predict_batch)]
        return torch.cat(out).to(torch.float64)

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

        def forward(pos: np.ndarray) -> np.ndarray:
            z = mlp_forward((pos - in_mean) / in_std, params, dims, act)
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
    if not isinstance(hp, dict) or set(hp) != _HPARAM_KEYS:
        keys = sorted(hp) if isinstance(hp, dict) else hp
        raise ValueError(
            f"checkpoint hyper_parameters must have keys {sorted(_HPARAM_KEYS)}, got {keys}"
        )
    hidden = check_layout(hp["hidden"])
    if hidden != predictor.hidden or hp["activation"] != predictor.activation:
        raise ValueError(
            f"checkpoint layout {hidden}/{hp['activation']} differs from meta.json's "
            f"{predictor.hidden}/{predictor.activation}"
        )
    _activation_class(hp["activation"])
    if hp["loss"] not in LOSSES:
        raise ValueError(f"checkpoint loss {hp['loss']!r} is not one of {sorted(LOSSES)}")
    n_out = len(hp["out_mean"]) if isinstance(hp["out_mean"], list) else -1
    if dof is not None and n_out != dof:
        raise ValueError(f"checkpoint predicts {n_out} joints, meta.json says dof={dof}")
    vectors = {"in_mean": 3, "in_std": 3, "out_mean": n_out, "out_std": n_out}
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
    return dict(hp)


def _check_state_dict(state: dict[str, Any], hp: dict[str, Any]) -> None:
    """Every stored tensor has exactly the shape the validated layout gives it."""
    dims = [3, *hp["hidden"], len(hp["out_mean"])]
    expected: dict[str, tuple[int, ...]] = {}
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        expected[f"net.layers.{2 * i}.weight"] = (b, a)
        expected[f"net.layers.{2 * i}.bias"] = (b,)
    n = dims[-1]
    expected |= {
        "in_mean": (3,),
        "in_std": (3,),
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
