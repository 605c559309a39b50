"""`python -m ikml.train model=<name>`: train a learned predictor, evaluate it, save it.

Examples:
    python -m ikml.train model=tree                      # checkpoints/iiwa7/tree/
    python -m ikml.train model=ffnn model.loss=fk label=ffnn_fk
    python -m ikml.train model=ffnn ckpt_path=last       # resume from the last Lightning ckpt
    python -m ikml.train -m model=poly 'model.degree=range(4,11)' 'label=poly_d${model.degree}'
    python -m ikml.train model=ffnn_paper trainer=ddp trainer.devices=4   # data-parallel

The stage loads (or generates) the dataset, fits ``instantiate(cfg.model)`` (a `Predictor`; the
model decides how it trains), computes the Table 4 metrics on the validation split and on
``n_fitness_targets`` seeded reachable targets, writes ``<save_dir>/{model file, meta.json}``
and upserts the model's row of ``${paths.log_dir}/table4.csv``.
"""

from __future__ import annotations

import copy
import logging
import pickle
import resource
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from ikml import cli
from ikml.config import build, get_int
from ikml.files import upsert_csv, write_json_atomic
from ikml.models.base import (
    Predictor,
    TrainData,
    check_resume_checkpoint,
    input_kind,
    save_checkpoint,
)
from ikml.options import option_int
from ikml.registry import check_name, conf_dir
from ikml.robot import Robot, load_robot, robot_config_name
from ikml.tables.table4 import (
    TABLE4_COLUMNS,
    best_head,
    fitness_mm,
    fitness_targets,
    regression_metrics,
)

__all__ = ["main", "train", "trainer_counts", "upsert_table4", "validate"]

log = logging.getLogger(__name__)

# the metrics the command line prints after a run
_SUMMARY_KEYS = (
    "r2",
    "r2_angle",
    "mse_rad2",
    "fitness_mm",
    "fitness_mm_p50",
    "rot_fitness_deg",
    "train_time_s",
)


def upsert_table4(path: Path, row: dict[str, Any]) -> None:
    """Insert or replace the (robot, model) row of the CSV at ``path``, atomically."""
    upsert_csv(path, row, key=("robot", "model"), columns=TABLE4_COLUMNS)


# a callback entry marked with this key only runs beside a logger (Lightning's LR monitor
# refuses a Trainer without one): it is left out of logger=none runs
_NEEDS_LOGGER = "_needs_logger_"


def _instantiate_dict(node: DictConfig | None, what: str, have_logger: bool = True) -> list[Any]:
    """Every entry of a group like ``callbacks``/``logger`` that has a ``_target_``; without
    a logger, not the entries marked ``_needs_logger_: true``."""
    built = []
    for key, entry in (node or {}).items():
        if not (isinstance(entry, DictConfig) and "_target_" in entry):
            continue
        entry = copy.deepcopy(entry)  # keeps its parent: interpolations still resolve
        with open_dict(entry):
            needs_logger = entry.pop(_NEEDS_LOGGER, False)
        if needs_logger is not True and needs_logger is not False:
            raise ValueError(f"{what}.{key}.{_NEEDS_LOGGER} must be true or false")
        if have_logger or not needs_logger:
            built.append(build(entry, f"{what}.{key}"))
    return built


def _resume_files(cfg: DictConfig) -> list[Path]:
    """The files ``ckpt_path`` may resume from: the file it names, or for ``last`` every last
    checkpoint in the callbacks' ``dirpath`` folders (Lightning takes the newest)."""
    ckpt_path = OmegaConf.select(cfg, "ckpt_path", default=None)
    if ckpt_path is None:
        return []
    if not isinstance(ckpt_path, str) or not ckpt_path:
        raise ValueError(f"ckpt_path must be null, 'last' or a .ckpt file, got {ckpt_path!r}")
    if ckpt_path != "last":
        if not Path(ckpt_path).is_file():
            raise ValueError(f"ckpt_path={ckpt_path}: no such checkpoint file")
        return [Path(ckpt_path)]
    files = []
    for entry in (OmegaConf.select(cfg, "callbacks", default=None) or {}).values():
        if not isinstance(entry, DictConfig):
            continue
        try:
            dirpath = OmegaConf.select(entry, "dirpath", default=None)
        except Exception:  # resolves only inside the Hydra run, where train() checks again
            continue
        if isinstance(dirpath, str) and Path(dirpath).is_dir():
            # Lightning's rule for a last checkpoint: a .ckpt whose name starts with "last"
            found = (p for p in Path(dirpath).iterdir() if p.suffix == ".ckpt")
            files += sorted(p for p in found if p.stem.startswith("last"))
    return files


def _check_resume_files(cfg: DictConfig) -> None:
    """ValueError naming ``ckpt_path`` unless every file it may resume from is plain tensors."""
    for path in _resume_files(cfg):
        try:
            check_resume_checkpoint(path)
        except ValueError as exc:
            raise ValueError(f"ckpt_path={cfg.ckpt_path}: {exc}") from None


_MAX_EPOCHS = 1 << 20
_MAX_ROWS = 1 << 24
_MAX_STEPS = 1 << 40
_ABSENT = object()
# the count and size options of a run: dotted key -> (lowest, highest, null allowed). Lightning
# reads max_epochs=-1 as "no limit" (it trains forever) and asserts deep inside on a string or
# a fraction, so each is checked here first, naming the key; only keys the config has are read
_MODEL_COUNTS = {
    "model.max_epochs": (1, _MAX_EPOCHS, True),
    "model.batch_size": (1, _MAX_ROWS, False),
    "model.predict_batch": (1, _MAX_ROWS, False),
    "model.rot_warmup_epochs": (0, _MAX_EPOCHS, False),
}
_TRAINER_COUNTS = {
    "max_epochs": (1, _MAX_EPOCHS, False),
    "min_epochs": (0, _MAX_EPOCHS, True),
    "log_every_n_steps": (1, _MAX_STEPS, True),
    "check_val_every_n_epoch": (1, _MAX_EPOCHS, True),
    "num_nodes": (1, 1 << 16, False),
    "accumulate_grad_batches": (1, _MAX_ROWS, False),
}
# a callback's counts (EarlyStopping, ModelCheckpoint), wherever one sets them
_CALLBACK_COUNTS = {
    "patience": (0, _MAX_EPOCHS, False),
    "save_top_k": (-1, _MAX_EPOCHS, False),
    "every_n_epochs": (0, _MAX_EPOCHS, True),
    "every_n_train_steps": (0, _MAX_STEPS, True),
}


def _count(cfg: DictConfig, key: str, bounds: tuple[int, int, bool]) -> Any:
    """The integer at ``key`` within ``bounds`` (None where allowed; _ABSENT if the config has
    no such key); ValueError naming the key otherwise."""
    low, high, nullable = bounds
    try:
        value = OmegaConf.select(cfg, key, default=_ABSENT, throw_on_missing=True)
    except Exception as exc:  # a missing `???` or a broken interpolation
        raise ValueError(f"{key}: {' '.join(str(exc).split())}") from None
    if value is _ABSENT or (value is None and nullable):
        return value
    return option_int(key, value, low, high)


def trainer_counts(cfg: DictConfig) -> dict[str, int | None]:
    """The validated count options of a run's Trainer (``trainer.max_epochs``, ...) as plain
    ints, what `train` hands Lightning in place of the config's values (``1.0`` from a sweep
    would fail Lightning's isinstance asserts); first the model's own (``model.max_epochs``,
    ``model.batch_size``, ...) that they interpolate, so an error names the key the user set.

    Raises:
        ValueError: naming the first option that is not an integer within its bounds (a
            ``max_epochs`` below 1, ``-1`` included, or ``abc``, or ``1.5``).
    """
    for key, bounds in _MODEL_COUNTS.items():
        _count(cfg, key, bounds)
    counts = {}
    for key, bounds in _TRAINER_COUNTS.items():
        value = _count(cfg, f"trainer.{key}", bounds)
        if value is not _ABSENT:
            counts[key] = value
    max_steps = _count(cfg, "trainer.max_steps", (-1, _MAX_STEPS, False))
    if max_steps is not _ABSENT:
        if max_steps == 0:  # -1 is Lightning's "no limit" (max_epochs bounds the run)
            raise ValueError("trainer.max_steps must be -1 (no limit) or >= 1, got 0")
        counts["max_steps"] = max_steps
    fast = OmegaConf.select(cfg, "trainer.fast_dev_run", default=_ABSENT)
    if fast is not _ABSENT and not isinstance(fast, bool):
        counts["fast_dev_run"] = _count(cfg, "trainer.fast_dev_run", (0, _MAX_STEPS, False))
    callbacks = OmegaConf.select(cfg, "callbacks", default=None)
    for name, entry in (callbacks or {}).items():
        if isinstance(entry, DictConfig):
            for key, bounds in _CALLBACK_COUNTS.items():
                _count(cfg, f"callbacks.{name}.{key}", bounds)
    return counts


def validate(cfg: DictConfig) -> None:
    """The options naming paths and sizes, checked before anything runs (ValueError names it)."""
    from ikml.data import data_spec

    check_name(cfg.label, "label")
    check_name(robot_config_name(cfg), "robot")  # a URDF config's null name: derived
    data_spec(cfg.data)
    get_int(cfg, "n_fitness_targets", 1)
    get_int(cfg, "fitness_seed", 0)
    get_int(cfg, "seed", 0)
    if OmegaConf.select(cfg, "torch_threads", default=None) is not None:
        get_int(cfg, "torch_threads", 1)
    trainer_counts(cfg)
    _check_resume_files(cfg)


def _inference_time_s(predictor: Predictor, targets: torch.Tensor, repeats: int = 3) -> float:
    """Best-of-``repeats`` wall time of one prediction of ``targets`` (after a warm-up) [s]."""
    predictor.predict(targets[:16])
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        predictor.predict(targets)
        times.append(time.perf_counter() - start)
    return min(times)


def _ikml_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ikml")
    except PackageNotFoundError:  # run from a source tree, not installed
        return "unknown"


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def evaluate_predictor(
    predictor: Predictor, robot: Robot, data: TrainData, n_fitness_targets: int, fitness_seed: int
) -> dict[str, float]:
    """The Table 4 metrics: validation r² (plain, |r²|, angle-aware) and MSE [rad²]; fitness on
    ``n_fitness_targets`` seeded reachable targets [mm] (pose predictors: their poses, and the
    rotation error [deg]); inference time per 10^4 targets [s]."""
    inputs = input_kind(predictor)
    metrics = regression_metrics(predictor.predict(data.targets("val", inputs, robot)), data.q_val)
    targets = fitness_targets(robot, n_fitness_targets, fitness_seed, inputs)
    heads = predictor.hypotheses
    if heads > 1:  # scored as its solver ranks the heads
        q_fit = best_head(robot, predictor.predict_many(targets, heads), targets,
                          getattr(predictor, "rot_weight", 0.5))  # fmt: skip
    else:
        q_fit = predictor.predict(targets)
    metrics.update(fitness_mm(robot, q_fit, targets))
    metrics["infer_time_s_per_1e4"] = _inference_time_s(predictor, targets[:10_000])
    return metrics


def train(cfg: DictConfig) -> dict[str, Any]:
    """Train, evaluate and save the model of ``cfg``; returns the flat metric dict."""
    from ikml.data import ensure_dataset

    validate(cfg)
    robot = load_robot(cfg.robot)
    predictor: Predictor = build(cfg.model, "model", _convert_="partial")
    if not isinstance(predictor, Predictor):
        raise ValueError(f"model config built a {type(predictor).__name__}, not a Predictor")
    ds = ensure_dataset(robot, cfg.data, cfg.paths.data_dir)
    data = TrainData(ds.pos_train, ds.q_train, ds.pos_test, ds.q_test)

    loggers = _instantiate_dict(cfg.get("logger"), "logger")
    callbacks = _instantiate_dict(cfg.get("callbacks"), "callbacks", have_logger=bool(loggers))
    trainer = build(
        cfg.trainer, "trainer", callbacks=callbacks, logger=loggers or False, **trainer_counts(cfg)
    )

    save_dir = Path(cfg.save_dir)
    log.info(
        "training %s on %s (%d train / %d val rows)",
        cfg.label,
        ds.id,
        data.pos_train.shape[0],
        data.pos_val.shape[0],
    )
    start = time.perf_counter()
    try:
        facts = predictor.fit(
            data, robot=robot, trainer=trainer, ckpt_path=cfg.get("ckpt_path"), seed=int(cfg.seed)
        )
    except pickle.UnpicklingError:  # a file replaced after validate: Lightning refused it
        _check_resume_files(cfg)  # names it
        raise ValueError(f"ckpt_path={cfg.ckpt_path}: not a plain-tensor checkpoint") from None
    train_time_s = time.perf_counter() - start
    if not trainer.is_global_zero:
        return {}  # data-parallel runs evaluate and save once, on rank 0

    metrics: dict[str, Any] = evaluate_predictor(
        predictor, robot, data, int(cfg.n_fitness_targets), int(cfg.fitness_seed)
    )
    metrics["train_time_s"] = train_time_s
    metrics["peak_rss_mb"] = _peak_rss_mb()
    metrics.update({k: v for k, v in facts.items() if isinstance(v, int | float)})

    meta = {
        "ikml_version": _ikml_version(),
        "name": str(cfg.label),
        "kind": predictor.kind,
        "inputs": input_kind(predictor),
        "class": f"{type(predictor).__module__}.{type(predictor).__qualname__}",
        "robot": robot.name,
        "robot_hash": robot.hash,
        "dof": robot.dof,
        "dataset_id": ds.id,
        "dataset": {
            "name": str(cfg.data.name),
            "n_train": int(data.pos_train.shape[0]),
            "n_val": int(data.pos_val.shape[0]),
        },
        "fit": facts,
        "metrics": metrics,
        "fitness": {"n_targets": int(cfg.n_fitness_targets), "seed": int(cfg.fitness_seed)},
        "model_config": OmegaConf.to_container(cfg.model, resolve=True),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    # the previous checkpoint stays loadable until the new one is committed whole
    meta = save_checkpoint(predictor, save_dir, meta)
    log.info("saved %s to %s", cfg.label, save_dir)

    scalars = {f"table4/{k}": float(v) for k, v in metrics.items() if isinstance(v, int | float)}
    for lg in trainer.loggers:
        lg.log_metrics(scalars, step=max(int(trainer.global_step), 0))
        lg.save()
    row = {
        "robot": robot.name,
        "model": cfg.label,
        "kind": predictor.kind,
        "inputs": input_kind(predictor),
        "dataset_id": ds.id,
        "checkpoint": str(save_dir),
        "n_fitness_targets": int(cfg.n_fitness_targets),
        "updated_utc": meta["created_utc"],
        "tree_depth": facts.get("tree_depth", ""),
        "epochs": facts.get("epochs", ""),
        **{k: f"{v:.6g}" for k, v in metrics.items() if isinstance(v, float)},
    }
    upsert_table4(Path(cfg.paths.log_dir) / "table4.csv", row)
    output_dir = cfg.paths.get("output_dir")
    if output_dir:
        write_json_atomic(Path(output_dir) / "metrics.json", {"label": str(cfg.label), **metrics})
    return metrics


@hydra.main(config_path=str(conf_dir()), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    import lightning as L

    with cli.failures("train", cfg):  # bad config or data: one line, no traceback
        if cfg.get("torch_threads"):
            # per run, not per import: small nets on a shared CPU run faster on fewer threads
            torch.set_num_threads(get_int(cfg, "torch_threads", 1))
        # lightning announces the seed on stderr; it belongs in the run's log
        seed = L.seed_everything(get_int(cfg, "seed", 0), workers=True, verbose=False)
        log.info("seed set to %d", seed)
        metrics = train(cfg)
    print(
        f"{cfg.label}: " + ", ".join(f"{k}={metrics[k]:.4g}" for k in _SUMMARY_KEYS if k in metrics)
    )
    return float(metrics.get("fitness_mm", float("nan")))


if __name__ == "__main__":
    cli.run(main, "train", "train", validate)
