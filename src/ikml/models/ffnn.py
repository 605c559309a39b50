"""The FFNN as a `Predictor` (``conf/model/ffnn.yaml``): built, trained by a Lightning Trainer,
predicting (with a compiled forward pass for small batches), saved and loaded as data.

The pieces: the network (`ikml.models.net`), its losses (`ikml.models.losses`), the
LightningModule and DataModule (`ikml.models.training`). A checkpoint is a minimal Lightning
``.ckpt`` read with torch's weights-only unpickler; its layout and every tensor's shape are
validated before anything is allocated, and every tensor's dtype (real floating) and values
(finite; normaliser scales > 0) before the net is built.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import Tensor, nn

from ikml import kernels
from ikml.files import write_content_addressed
from ikml.models.base import (
    INPUT_KINDS,
    Normalizer,
    PredictorBase,
    TrainData,
    check_input_kind,
    input_features,
    model_file,
)
from ikml.models.losses import LossOptions, self_collision_hinge
from ikml.models.net import ACTIVATIONS, activation_class, check_layout
from ikml.models.training import FFNNModule, RowsDataModule
from ikml.options import option_float, option_int
from ikml.robot import Robot
from ikml.rows import INPUT_COLUMNS, INPUT_WIDTHS, predictor_input

__all__ = ["ACTIVATIONS", "FFNNPredictor"]

log = logging.getLogger(__name__)

_COMPILED_MAX_ROWS = 64  # below this, the compiled row-by-row forward beats torch's fixed costs
# the layout and normalisation keys of a checkpoint's hyper-parameters; the loss options
# (`LossOptions`) beside them, of which checkpoints from before each option hold only some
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
# keys added with pose inputs and with refinement-aware training: checkpoints from before them
# have none (M = 1 hypothesis)
_HPARAM_OPTIONAL = frozenset({"inputs", "hypotheses", *LossOptions.names()}) - _HPARAM_KEYS
_MAX_HYPOTHESES = 256
_MAX_EPOCHS = 1 << 20
# the columns of the host rows that are the net's features: positions (B, 3); pose rows
# [R | p] (B, 3, 4) or (B, 4, 4) flattened row-major: p, then R's first two columns


class FFNNPredictor(PredictorBase):
    """The FFNN as a `Predictor`: built from ``conf/model/ffnn.yaml``, trained by a Trainer.

    Args:
        name: config name (``"ffnn"``), used in checkpoint paths and tables.
        hidden: hidden widths (12 for the paper's 13 layers).
        activation: import path of the activation class.
        optimizer: ``_partial_`` optimizer; scheduler: ``_partial_`` scheduler or None.
        batch_size: rows per step.
        normalize_inputs / normalize_outputs: standardise positions / joint vectors.
        max_epochs: epochs (read by ``conf/trainer``; recorded in meta), an integer >= 1 or
            None (the trainer decides).
        kind: the family, ``"ffnn"``.
        predict_batch: rows per forward pass at inference.
        inputs: ``"position"`` (B, 3) [m] or ``"pose"`` (B, 4, 4), fed to the net as position +
            6-D rotation (`ikml.models.base.pose_features`).
        hypotheses: M joint vectors per target (winner-takes-all training; needs the
            ``refined`` loss when M > 1). `predict` gives the first head, `predict_many` and
            `host_predict_many` all of them (unranked: a predictor solver ranks them).
        **loss_options: the loss and its weights, the fields of
            `ikml.models.losses.LossOptions` (``loss``, ``limit_weight``, ``rot_weight``,
            ``rot_warmup_epochs``, ``refine_steps``, ``seed_weight``, ``mean_weight``,
            ``refine_k``, ``refine_lambda_min``, ``self_collision_weight``,
            ``self_collision_margin_m``), validated there, kept in ``losses`` and readable as
            attributes (``predictor.rot_weight``). ``self_collision_weight`` > 0 also needs a
            robot with a collision model (`ikml.collision`).
    """

    def __init__(
        self,
        name: str,
        hidden: Sequence[int],
        activation: str = "torch.nn.SiLU",
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        batch_size: int = 1024,
        normalize_inputs: bool = True,
        normalize_outputs: bool = True,
        max_epochs: int | None = None,
        kind: str = "ffnn",
        predict_batch: int = 65536,
        inputs: str = "position",
        hypotheses: int = 1,
        **loss_options: Any,
    ) -> None:
        self.losses = LossOptions(**loss_options)
        self.name, self.kind = str(name), str(kind)
        self.hypotheses = option_int("hypotheses", hypotheses, 1, _MAX_HYPOTHESES)
        self.losses.check_heads(self.hypotheses)
        self.inputs = check_input_kind(inputs)
        self.hidden = check_layout(
            list(hidden) if not isinstance(hidden, str) else hidden, INPUT_KINDS[self.inputs]
        )
        self.activation = str(activation)
        activation_class(self.activation)
        self.optimizer, self.scheduler = optimizer, scheduler
        self.batch_size = option_int("batch_size", batch_size, 1, 1 << 24)
        self.normalize_inputs, self.normalize_outputs = (
            bool(normalize_inputs),
            bool(normalize_outputs),
        )
        # None: the trainer's own; a count below 1 is Lightning's "no limit" (trains forever)
        self.max_epochs = (
            None if max_epochs is None else option_int("max_epochs", max_epochs, 1, _MAX_EPOCHS)
        )
        self.predict_batch = option_int("predict_batch", predict_batch, 1, 1 << 24)
        self.module: FFNNModule | None = None
        self.meta: dict[str, Any] = {}
        self._compiled = None  # the compiled net (`ikml.kernels.mlp.MLP`); False: not available

    def __getattr__(self, name: str) -> Any:
        # the loss options read as attributes (predictor.rot_weight, .loss, .refine_steps)
        if name in LossOptions.names() and "losses" in self.__dict__:
            return getattr(self.__dict__["losses"], name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __repr__(self) -> str:
        return (
            f"FFNNPredictor(name={self.name!r}, layers={len(self.hidden) + 1}, loss={self.loss!r}, "
            f"hypotheses={self.hypotheses})"
        )

    def build(self, data: TrainData, robot: Robot) -> FFNNModule:
        """The untrained LightningModule, its normalisation fitted on the train split."""
        if self.self_collision_weight > 0:  # no collision model: refused before training
            hinge = self_collision_hinge(robot)
            if hinge.n_pairs == 0:
                log.warning("self_collision_weight=%g: robot %r's collision model has no "
                            "self-collision pairs; the term is 0", self.self_collision_weight,
                            robot.name)  # fmt: skip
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
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            robot=robot,
            inputs=self.inputs,
            hypotheses=self.hypotheses,
            **self.losses.as_dict(),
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
            "hypotheses": self.hypotheses,
            "refine_steps": self.refine_steps,
            "n_parameters": sum(p.numel() for p in self.module.parameters()),
        }

    @torch.no_grad()
    def predict(self, targets: Tensor) -> Tensor:
        """targets -> q (B, n) [rad], float64 on the targets' device (unclamped): positions
        (B, 3) [m], or poses (B, 4, 4) for ``inputs="pose"``. With M hypotheses, the first."""
        return self._heads(targets)[:, 0]

    @torch.no_grad()
    def predict_many(self, targets: Tensor, k: int) -> Tensor:
        """targets -> the first k of the M heads' q (B, k, n) [rad], float64 on the targets'
        device (unclamped, unranked: `ikml.solvers.predictor.PredictorSolver` ranks them);
        ValueError for k outside [1, M]."""
        k = option_int("k (hypotheses asked for)", k, 1, self.hypotheses)
        return self._heads(targets)[:, :k]

    def host_predict(self, x: np.ndarray) -> np.ndarray:
        """Positions x (B, 3) float64 [m] -> q (B, n) float64 [rad] on numpy arrays (the host
        form of `ikml.solvers.predictor.PredictorSolver`), the first head: the compiled forward
        pass for small batches, else `predict`."""
        if self.module is not None and self.inputs == "position":
            if x.shape[0] <= _COMPILED_MAX_ROWS:
                net = self._compiled_net()
                if net is not None:
                    return self._host_heads(x, net)[:, 0]
        return self.predict(torch.from_numpy(x)).numpy()

    def kernel_net(self):
        """The compiled net (`ikml.kernels.mlp.MLP`: every head, reading the columns of this
        kind's host rows), or None without numba or the activation's compiled form: a hybrid
        then predicts, ranks and refines in one compiled call (`ikml.solvers.pipeline.Pipeline`)
        at every batch size. (On its own, `host_predict_many` runs large batches on torch; inside
        the refiner's call the compiled forward pass beats that plus a separate ranking pass on
        small and mid-size batches and matches it on large ones; docs/performance.md has the
        figures.)"""
        if self.module is None:
            return None
        return self._compiled_net()

    def host_predict_many(self, x: np.ndarray, k: int | None = None) -> np.ndarray:
        """Every head on numpy arrays, compiled (`ikml.kernels.mlp`): x float64, (B, 3)
        positions [m] for a position net, pose rows [R | p] (B, 3, 4) (or (B, 4, 4), or
        (B, 12) flattened) for a pose net -> q (B, M, n) float64 [rad] (the first k heads
        (B, k, n) with k), unclamped, unranked. The same features and normalisation as
        `predict_many` (equal to float32 precision): small batches on the compiled net,
        larger ones on torch (its own thread count); `predict_many` where numba or the
        activation's compiled form is missing."""
        if k is not None:
            k = option_int("k (hypotheses asked for)", k, 1, self.hypotheses)
            return self._host_many(x)[:, :k]
        return self._host_many(x)

    def _host_rows(self, x: np.ndarray, who: str) -> np.ndarray:
        """A host entry's input x (B, ...) as rows (B, C), checked: ValueError naming ``who``."""
        if type(x) is not np.ndarray or x.ndim not in (2, 3):
            raise ValueError(f"{who} takes a numpy array (B, ...), got {type(x)}")
        rows = x.reshape(x.shape[0], math.prod(x.shape[1:]))
        if rows.shape[1] not in INPUT_WIDTHS[self.inputs]:
            shapes = "(B, 3) positions" if self.inputs == "position" else "(B, 3, 4) pose rows"
            raise ValueError(f"a {self.inputs} net takes {shapes}, got {x.shape}")
        return rows

    def _host_many(self, x: np.ndarray) -> np.ndarray:
        rows = self._host_rows(x, "host_predict_many")
        net = self._compiled
        if net and rows.shape[0] <= _COMPILED_MAX_ROWS:  # the one-target path: nothing more
            return self._split(self._mlp_predict(rows, net))[0]
        if self.module is None:
            raise ValueError(f"predictor {self.name!r} is not fitted")
        net = self._compiled_net()
        if net is None:
            t = predictor_input(rows, self.inputs)
            return self.predict_many(t, self.hypotheses).numpy()
        if rows.shape[0] <= _COMPILED_MAX_ROWS:  # (B, 16) rows too: the columns are the same
            return self._host_heads(rows, net)
        # a large batch: torch's matrix products beat the row-by-row loop several times. They
        # run in chunks on the kernels' thread pool, one torch thread each: torch's own
        # intra-op threads wait on each other at every op when another process holds a core
        # (far slower with one core busy), where a pool thread that shares its core just takes
        # fewer chunks
        cols = list(INPUT_COLUMNS[self.inputs])
        x = torch.from_numpy(np.ascontiguousarray(rows[:, cols], dtype=np.float32))
        module = self.module.cpu().eval()
        with torch.no_grad():
            n = module.forward_many(x[:1]).shape[2]
        out = np.empty((rows.shape[0], self.hypotheses, n))

        def part(lo: int, hi: int) -> None:
            with torch.no_grad():
                for start in range(lo, hi, self.predict_batch):
                    end = min(hi, start + self.predict_batch)
                    out[start:end] = module.forward_many(x[start:end]).to(torch.float64).numpy()

        with kernels.torch_threads(1):
            kernels.run_chunks(part, rows.shape[0], kernels.threads_for(rows.shape[0]))
        return out

    def _heads(self, targets: Tensor) -> Tensor:
        """targets -> all M heads (B, M, n) [rad], float64 on the targets' device."""
        return self._outputs(targets)[0]

    @torch.no_grad()
    def _outputs(self, targets: Tensor) -> tuple[Tensor, Tensor | None]:
        """targets -> (all M heads (B, M, n) [rad], the ranking head's scores (B, M) or None),
        float64 on the targets' device: the compiled net for small CPU batches, torch
        otherwise."""
        if self.module is None:
            raise ValueError(f"predictor {self.name!r} is not fitted")
        features = input_features(self.inputs, targets).detach()
        if features.device.type == "cpu" and features.shape[0] <= _COMPILED_MAX_ROWS:
            net = self._compiled_net()
            if net is not None:
                own = net.with_cols(np.arange(features.shape[1]))
                out = self._mlp_predict(features.to(torch.float64).numpy(), own)
                heads, scores = self._split(out)
                return (torch.from_numpy(heads),
                        None if scores is None else torch.from_numpy(scores))  # fmt: skip
        module = self.module.to(features.device).eval()
        x = features.to(torch.float32)
        z = torch.cat([module.net(module.in_norm.encode(c)) for c in x.split(self.predict_batch)])
        scores = module.rank_scores(z).to(torch.float64) if self.ranks else None
        return module.heads(z).to(torch.float64), scores

    def _host_heads(self, rows: np.ndarray, net) -> np.ndarray:
        """Rows (B, C) float64 -> (B, M, n) float64 through the compiled ``net``."""
        return self._split(self._mlp_predict(rows, net))[0]  # set with the net: no import

    def _split(self, out: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The compiled net's output (B, M n [+ M]) -> (heads (B, M, n), ranking scores (B, M)
        or None)."""
        m = self.hypotheses
        k = out.shape[1] - self.losses.rank_outputs(m)
        heads = out[:, :k].reshape(out.shape[0], m, -1)
        return heads, (out[:, k:] if k < out.shape[1] else None)

    @property
    def ranks(self) -> bool:
        """Whether the net has a ranking head (trained with ``rank_weight`` > 0)."""
        return self.losses.rank_weight > 0

    def predict_scored(self, targets: Tensor) -> tuple[Tensor, Tensor]:
        """targets -> (every head's q (B, M, n) [rad], the ranking head's scores (B, M),
        lower first), float64 on the targets' device; ValueError without a ranking head."""
        self._check_ranks()
        return self._outputs(targets)  # type: ignore[return-value]

    def host_predict_scored(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`host_predict_many`'s input -> (every head's q (B, M, n) float64 [rad], the ranking
        head's scores (B, M) float64, lower first): the compiled net for small batches, else
        `predict_scored`. ValueError without a ranking head."""
        self._check_ranks()
        rows = self._host_rows(x, "host_predict_scored")
        net = self._compiled_net() if self.module is not None else None
        if net is not None and rows.shape[0] <= _COMPILED_MAX_ROWS:
            return self._split(self._mlp_predict(rows, net))
        heads, scores = self.predict_scored(predictor_input(rows, self.inputs))
        return heads.numpy(), scores.numpy()

    def _check_ranks(self) -> None:
        if not self.ranks:
            raise ValueError(
                f"predictor {self.name!r} has no ranking head: train it with "
                "model.rank_weight > 0 (and model.hypotheses > 1)"
            )

    def _compiled_net(self):
        """The net packed for `ikml.kernels.mlp.mlp_predict` (input columns of this kind's
        host rows, both standardisations), or None where numba or the activation is not
        available. Built once per fitted module."""
        if self._compiled is not None:
            return self._compiled or None
        from ikml import kernels

        self._compiled = False
        if not kernels.available():
            return None
        from ikml.kernels.mlp import ACTIVATIONS, mlp_predict, pack_mlp

        act = ACTIVATIONS.get(self.activation)
        if act is None:
            return None
        m = self.module.cpu()
        layers = [
            (layer.weight.detach().numpy(), layer.bias.detach().numpy())
            for layer in m.net.layers
            if isinstance(layer, nn.Linear)
        ]
        heads = self.hypotheses
        n_rank = self.losses.rank_outputs(heads)  # the ranking head's outputs stay raw
        self._mlp_predict = mlp_predict
        self._compiled = pack_mlp(
            layers,
            act,
            np.asarray(INPUT_COLUMNS[self.inputs]),
            m.in_mean.double().numpy(),
            m.in_std.double().numpy(),
            np.concatenate([np.tile(m.out_mean.double().numpy(), heads), np.zeros(n_rank)]),
            np.concatenate([np.tile(m.out_std.double().numpy(), heads), np.ones(n_rank)]),
        )
        return self._compiled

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
                "batch_size": self.batch_size,
                "normalize_inputs": self.normalize_inputs,
                "normalize_outputs": self.normalize_outputs,
                "max_epochs": self.max_epochs,
                "inputs": self.inputs,
                "hypotheses": self.hypotheses,
                **self.losses.as_dict(),
            },
            "hypotheses": self.hypotheses,
            "refine_steps": self.refine_steps,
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
    n_out = len(hp["out_mean"]) if isinstance(hp["out_mean"], list) else -1
    if dof is not None and n_out != dof:
        raise ValueError(f"checkpoint predicts {n_out} joints, meta.json says dof={dof}")
    vectors = {"in_mean": n_in, "in_std": n_in, "out_mean": n_out, "out_std": n_out}
    for key, length in vectors.items():
        values = hp[key]
        if not isinstance(values, list) or len(values) != length or length < 1:
            raise ValueError(f"checkpoint {key} must be a list of {length} numbers")
        for v in values:
            # a scale of 0 divides by 0 (every prediction NaN), a negative one mirrors the net
            if key in _SCALES:
                option_float(f"checkpoint {key}", v, 0.0, low_open=True)
            else:
                option_float(f"checkpoint {key}", v)
    limits = hp["limits"]
    if not isinstance(limits, list) or len(limits) != n_out:
        raise ValueError(f"checkpoint limits must be ({n_out}, 2)")
    for row in limits:
        if not isinstance(row, list) or len(row) != 2:
            raise ValueError(f"checkpoint limits must be ({n_out}, 2)")
        for v in row:
            option_float("checkpoint limits", v)
    heads = option_int("checkpoint hypotheses", hp.get("hypotheses", 1), 1, _MAX_HYPOTHESES)
    if heads != predictor.hypotheses:
        raise ValueError(
            f"checkpoint net has {heads} hypotheses, meta.json's init says {predictor.hypotheses}"
        )
    try:
        LossOptions.pick(hp).check_heads(heads)
    except ValueError as exc:
        raise ValueError(f"checkpoint hyper_parameters: {exc}") from None
    return dict(hp)


def _check_state_dict(state: dict[str, Any], hp: dict[str, Any]) -> None:
    """Every stored tensor has exactly the shape the validated layout gives it."""
    n_in = INPUT_KINDS[hp.get("inputs", "position")]
    heads = hp.get("hypotheses", 1)
    n_rank = LossOptions.pick(hp).rank_outputs(heads)
    dims = [n_in, *hp["hidden"], heads * len(hp["out_mean"]) + n_rank]
    expected: dict[str, tuple[int, ...]] = {}
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        expected[f"net.layers.{2 * i}.weight"] = (b, a)
        expected[f"net.layers.{2 * i}.bias"] = (b,)
    n = len(hp["out_mean"])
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
        _check_values(key, tensor)


# the normaliser scales: dividing by them must give finite features
_SCALES = frozenset({"in_std", "out_std"})
_REAL_FLOATS = frozenset({torch.float16, torch.bfloat16, torch.float32, torch.float64})


def _check_values(key: str, tensor: Tensor) -> None:
    """ValueError naming ``key`` unless ``tensor`` is a dense real floating tensor whose values
    are finite in the net's float32 (a normaliser scale: > 0 too). The shapes alone let NaN
    weights or a zero scale through, and every prediction would be NaN."""
    if tensor.layout != torch.strided or tensor.dtype not in _REAL_FLOATS or tensor.is_meta:
        kind = tensor.dtype if tensor.layout == torch.strided else tensor.layout
        raise ValueError(
            f"checkpoint tensor {key} is {kind}{' on the meta device' if tensor.is_meta else ''}; "
            "only dense real floating tensors (float16/bfloat16/float32/float64) are read"
        )
    values = tensor.detach().to(torch.float32)  # what the net computes in: 1e300 is inf
    bad = ~torch.isfinite(values)
    if key in _SCALES:
        bad |= values <= 0
    if bool(bad.any()):
        at = tuple(int(i) for i in bad.nonzero()[0])
        what = "positive and finite (a normaliser scale)" if key in _SCALES else "finite"
        raise ValueError(
            f"checkpoint tensor {key} must be {what} in float32, got {float(values[at])!r} "
            f"at {at if len(at) > 1 else at[0]}"
        )
