"""Training the FFNN with Lightning: the LightningModule (network + normalisation + steps) and the
in-memory DataModule of (input features, joints) rows.

Units: positions [m] and joints [rad] in float32 (networks train in float32); the validation
position error is logged in millimetres (``val/pos_err_mm``), computed by
`ikml.scoring.pose_errors`, and a pose net's rotation error in degrees (``val/rot_err_deg``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler

from ikml.models.base import (
    INPUT_KINDS,
    Normalizer,
    TrainData,
    check_input_kind,
    input_features,
    pose_from_features,
)
from ikml.models.losses import LOSSES, LossOptions, self_collision_hinge
from ikml.models.net import FFNN
from ikml.options import option_int
from ikml.robot import Robot
from ikml.scoring import pose_errors

__all__ = ["FFNNModule", "RowsDataModule"]


class FFNNModule(L.LightningModule):
    """The network, its normalisation and its training step.

    Args:
        hidden, activation: the `FFNN` layout.
        in_mean, in_std: (D,) input standardisation (D = 3 positions [m], 9 pose features).
        out_mean, out_std: (n,) [rad].
        limits: (n, 2) joint limits [rad] (limit penalty, clamped validation error).
        optimizer: ``torch.optim`` class partial (``_partial_: true``), called with the params.
        scheduler: optional ``lr_scheduler`` partial, called with the optimizer (stepped per epoch).
        robot: the arm, needed for the ``fk`` loss and the validation position error.
        inputs: the input kind (`ikml.models.base.INPUT_KINDS`); D must be its width.
        hypotheses: M joint vectors per target (the last layer has M n outputs, M more with
            ``rank_weight`` > 0: the ranking head); M > 1 needs the ``refined`` loss (winner
            takes all).
        **loss_options: the fields of `ikml.models.losses.LossOptions` (``loss``,
            ``limit_weight``, ``rot_weight``, ...), validated there. ``rot_warmup_epochs``:
            pose nets: the rotation weight grows linearly from 0 to ``rot_weight`` over this
            many epochs. With the full weight from the first step the net settles on matching
            orientations and gives up on positions, with a small one the reverse; positions
            first, then orientations, gets both closer. With ``self_collision_weight`` > 0
            and the robot, validation also logs ``val/self_collision_pct``, the share of the
            heads (clamped) whose sphere models penetrate themselves.

    The hyper-parameters (``hparams``, what a checkpoint stores) hold the layout, the
    normalisation and every loss option by name.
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
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        robot: Robot | None = None,
        inputs: str = "position",
        hypotheses: int = 1,
        **loss_options: Any,
    ) -> None:
        super().__init__()
        options = LossOptions(**loss_options)
        self.hypotheses = option_int("hypotheses", hypotheses, 1)
        options.check_heads(self.hypotheses)
        self.inputs = check_input_kind(inputs)
        if len(in_mean) != INPUT_KINDS[self.inputs]:
            raise ValueError(
                f"a {self.inputs} net takes {INPUT_KINDS[self.inputs]} inputs, got "
                f"{len(in_mean)} normalisation means"
            )
        self.rot_weight = options.rot_weight  # the loss's current weight (see the warm-up)
        self.rot_warmup_epochs = options.rot_warmup_epochs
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
                "inputs": self.inputs,
                "hypotheses": self.hypotheses,
                **options.as_dict(),
            }
        )
        n = len(out_mean)
        self.n_joint_outputs = self.hypotheses * n
        out_dim = self.n_joint_outputs + options.rank_outputs(self.hypotheses)
        self.net = FFNN(hidden, activation, in_dim=len(in_mean), out_dim=out_dim)
        f32 = torch.float32
        self.register_buffer("in_mean", torch.tensor(list(in_mean), dtype=f32))
        self.register_buffer("in_std", torch.tensor(list(in_std), dtype=f32))
        self.register_buffer("out_mean", torch.tensor(list(out_mean), dtype=f32))
        self.register_buffer("out_std", torch.tensor(list(out_std), dtype=f32))
        self.register_buffer("limits", torch.tensor([list(r) for r in limits], dtype=f32))
        self.loss_fn = LOSSES[options.loss]
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.robot = robot

    @property
    def in_norm(self) -> Normalizer:
        """The input standardisation (views of the buffers, so it follows ``.to(device)``)."""
        return Normalizer(self.in_mean, self.in_std)

    @property
    def out_norm(self) -> Normalizer:
        """The output (joint) standardisation."""
        return Normalizer(self.out_mean, self.out_std)

    def encode_q(self, q: Tensor) -> Tensor:
        return self.out_norm.encode(q)

    def decode_q(self, z: Tensor) -> Tensor:
        return self.out_norm.decode(z)

    def heads(self, z: Tensor) -> Tensor:
        """The net's output z (B, M n [+ M]) -> the M joint vectors (B, M, n) [rad],
        unclamped."""
        z = z[:, : self.n_joint_outputs]
        return self.decode_q(z.reshape(z.shape[0], self.hypotheses, -1))

    def rank_scores(self, z: Tensor) -> Tensor:
        """The net's output z (B, M n + M) -> the ranking head's (B, M): each head's predicted
        log refined error (lower: better; `ikml.models.losses.rank_target`)."""
        if z.shape[1] == self.n_joint_outputs:
            raise ValueError("this net has no ranking head (trained with rank_weight = 0)")
        return z[:, self.n_joint_outputs :]

    def forward(self, x: Tensor) -> Tensor:
        """x (B, D) input features (positions [m] or pose features) -> q (B, n) [rad],
        unclamped: the first head (`forward_many` gives all)."""
        return self.forward_many(x)[:, 0]

    def forward_many(self, x: Tensor) -> Tensor:
        """x (B, D) input features -> the M heads' q (B, M, n) [rad], unclamped."""
        return self.heads(self.net(self.in_norm.encode(x)))

    def _step(self, batch: tuple[Tensor, Tensor], stage: str) -> Tensor:
        x, q = batch
        pos = x[:, :3]
        z = self.net(self.in_norm.encode(x))
        loss = self.loss_fn(self, z, q, x)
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
            q_pred = self.heads(z)[:, 0]
            self.log(
                "val/mse_rad2",
                torch.mean((q_pred - q) ** 2),
                batch_size=pos.shape[0],
                sync_dist=True,
            )
            if self.robot is not None:
                targets = pos if self.inputs == "position" else pose_from_features(x)
                err_m, rot_rad = self._best_head_errors(self.heads(z), targets)
                self.log(
                    "val/pos_err_mm",
                    err_m.mean() * 1e3,
                    prog_bar=True,
                    batch_size=pos.shape[0],
                    sync_dist=True,
                )
                if rot_rad is not None:
                    self.log(
                        "val/rot_err_deg",
                        torch.rad2deg(rot_rad).mean(),
                        prog_bar=True,
                        batch_size=pos.shape[0],
                        sync_dist=True,
                    )
                if self.hparams.self_collision_weight > 0:
                    q_all = self.robot.clamp(self.heads(z).reshape(-1, q.shape[-1]).double())
                    hit = self_collision_hinge(self.robot)(q_all, 0.0) > 0  # d_self < 0
                    self.log(
                        "val/self_collision_pct",
                        hit.float().mean() * 100.0,
                        batch_size=pos.shape[0],
                        sync_dist=True,
                    )
        return loss

    def _best_head_errors(self, q: Tensor, targets: Tensor) -> tuple[Tensor, Tensor | None]:
        """Errors (B,) [m] and [rad] (or None) of each target's best clamped head of q
        (B, M, n), the best by position error + rot_weight x rotation error."""
        b, m, n = q.shape
        rep = targets.repeat_interleave(m, dim=0) if m > 1 else targets
        err_m, rot = pose_errors(self.robot, self.robot.clamp(q.reshape(b * m, n)), rep)
        if m == 1:
            return err_m, rot
        err_m = err_m.reshape(b, m)
        rot = None if rot is None else rot.reshape(b, m)
        score = err_m if rot is None else err_m + float(self.hparams.rot_weight) * rot
        best = score.argmin(dim=1, keepdim=True)
        return err_m.gather(1, best)[:, 0], None if rot is None else rot.gather(1, best)[:, 0]

    def on_train_epoch_start(self) -> None:
        full = float(self.hparams.rot_weight)
        ramp = self.hparams.rot_warmup_epochs
        self.rot_weight = full if ramp <= 0 else full * min(1.0, self.current_epoch / ramp)

    def on_validation_epoch_start(self) -> None:
        # validation losses of every epoch are comparable: always at the full weight
        self._train_rot_weight, self.rot_weight = self.rot_weight, float(self.hparams.rot_weight)

    def on_validation_epoch_end(self) -> None:
        self.rot_weight = getattr(self, "_train_rot_weight", self.rot_weight)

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
    """Rows of (x, q) served a whole batch of indices at a time (no per-row collation)."""

    def __init__(self, x: Tensor, q: Tensor) -> None:
        self.x, self.q = x, q

    def __len__(self) -> int:
        return self.x.shape[0]

    def __getitem__(self, idx: list[int]) -> tuple[Tensor, Tensor]:
        idx_t = torch.as_tensor(idx)
        return self.x[idx_t], self.q[idx_t]


class RowsDataModule(L.LightningDataModule):
    """In-memory float32 (input features, q [rad]) train/val rows, shuffled batches for training.

    Args:
        data: the split. batch_size: rows per step. seed: the shuffling generator's seed.
        inputs: the input kind: positions [m] (D = 3), or pose features (D = 9) of the FK poses
            of the rows (`TrainData.targets`, which needs ``robot``).
        robot: the arm (pose inputs only).
    """

    def __init__(
        self,
        data: TrainData,
        batch_size: int,
        seed: int = 0,
        inputs: str = "position",
        robot: Robot | None = None,
    ) -> None:
        super().__init__()
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if inputs != "position" and robot is None:
            raise ValueError(f"{inputs} inputs need the robot (FK of the rows' joints)")
        f32 = torch.float32

        def rows(split: str, q: Tensor) -> _Rows:
            x = input_features(inputs, data.targets(split, inputs, robot))
            return _Rows(x.to(f32), q.to(f32))

        self.train_rows = rows("train", data.q_train)
        self.val_rows = rows("val", data.q_val)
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
