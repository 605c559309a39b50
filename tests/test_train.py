"""The training stage: `train(cfg)` on data=tiny writes checkpoints, table4.csv and TensorBoard,
resumes Lightning runs, and its checkpoints serve `ikml.solve`."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import ikml
from ikml.models import load_predictor
from ikml.registry import conf_dir
from ikml.tables.table4 import TABLE4_COLUMNS, fitness_mm, fitness_targets
from ikml.train import train, upsert_table4

SMALL_FFNN = [
    "model.hidden=[16,16,16,16,16,16,16,16,16,16,16,16]",
    "model.batch_size=256",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """One root (datasets/, checkpoints/, outputs/) shared by the module: tiny is generated once."""
    return tmp_path_factory.mktemp("ikml_root")


def cfg_for(root: Path, overrides: list[str], run: str = "run"):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose(
            "train",
            overrides=[
                "data=tiny",
                f"paths.root_dir={root}",
                f"paths.output_dir={root}/outputs/{run}",
                "n_fitness_targets=2000",
                *overrides,
            ],
        )


def read_table4(root: Path) -> list[dict[str, str]]:
    with (root / "outputs" / "table4.csv").open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tree_metrics(root) -> dict:
    return train(cfg_for(root, ["model=tree"], run="tree"))


def test_train_writes_checkpoint_meta_and_metrics(tree_metrics, root, iiwa7):
    folder = root / "checkpoints" / "iiwa7" / "tree"
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["kind"] == "sklearn" and meta["name"] == "tree"
    assert meta["robot_hash"] == iiwa7.hash and meta["dataset_id"].startswith("iiwa7/tiny")
    assert meta["ikml_version"] == ikml.__version__
    assert set(meta["normalization"]) == {"input", "output"}
    assert meta["metrics"]["fitness_mm"] == pytest.approx(tree_metrics["fitness_mm"])
    assert meta["fit"]["tree_depth"] == tree_metrics["tree_depth"] > 3
    for key in (
        "r2",
        "r2_abs",
        "r2_angle",
        "mse_rad2",
        "fitness_mm",
        "train_time_s",
        "infer_time_s_per_1e4",
        "peak_rss_mb",
    ):
        assert key in tree_metrics
    assert (folder / meta["file"]).is_file() and meta["file"].endswith(".skops")
    run_metrics = json.loads((root / "outputs" / "tree" / "metrics.json").read_text())
    assert run_metrics["fitness_mm"] == pytest.approx(tree_metrics["fitness_mm"])


def test_metrics_are_recomputable_from_the_checkpoint(tree_metrics, root, iiwa7):
    predictor = load_predictor(root / "checkpoints" / "iiwa7" / "tree", robot=iiwa7)
    targets = fitness_targets(iiwa7, 2000, seed=2024)
    again = fitness_mm(iiwa7, predictor.predict(targets), targets)
    assert again["fitness_mm"] == pytest.approx(tree_metrics["fitness_mm"])


def test_tensorboard_gets_the_table4_scalars(tree_metrics, root):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list((root / "outputs" / "tree" / "tensorboard").rglob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"table4/fitness_mm", "table4/r2", "table4/mse_rad2"} <= tags
    assert acc.Scalars("table4/fitness_mm")[0].value == pytest.approx(
        tree_metrics["fitness_mm"], rel=1e-6
    )


def test_table4_has_one_row_per_model_upserted(tree_metrics, root):
    train(cfg_for(root, ["model=knn", "logger=none", "callbacks=none"], run="knn"))
    train(cfg_for(root, ["model=knn", "logger=none", "callbacks=none"], run="knn2"))
    rows = read_table4(root)
    models = [r["model"] for r in rows]
    assert sorted(models) == sorted(set(models)) and {"tree", "knn"} <= set(models)
    assert list(rows[0]) == TABLE4_COLUMNS
    tree = next(r for r in rows if r["model"] == "tree")
    assert float(tree["fitness_mm"]) == pytest.approx(tree_metrics["fitness_mm"], rel=1e-5)


def test_upsert_table4_replaces_only_the_same_robot_and_model(tmp_path):
    path = tmp_path / "t.csv"
    upsert_table4(path, {"robot": "a", "model": "tree", "fitness_mm": 1})
    upsert_table4(path, {"robot": "b", "model": "tree", "fitness_mm": 2})
    upsert_table4(path, {"robot": "a", "model": "tree", "fitness_mm": 3})
    with path.open(newline="") as f:
        rows = {(r["robot"], r["model"]): r["fitness_mm"] for r in csv.DictReader(f)}
    assert rows == {("a", "tree"): "3", ("b", "tree"): "2"}
    assert not list(tmp_path.glob("*.tmp"))


def test_solve_api_uses_the_trained_checkpoint(tree_metrics, root, iiwa7, monkeypatch):
    monkeypatch.setenv("IKML_ROOT", str(root))
    targets = fitness_targets(iiwa7, 100, seed=5)
    res = ikml.solve(targets, method="tree", robot="iiwa7")
    assert res.q.shape == (100, 7) and int(res.iterations.sum()) == 0
    predictor = load_predictor(root / "checkpoints" / "iiwa7" / "tree")
    assert torch.equal(res.q, iiwa7.clamp(predictor.predict(targets)))
    assert torch.allclose(
        res.err_mm.double(), torch.linalg.norm(iiwa7.fk(res.q) - targets, dim=-1) * 1e3
    )


def test_solve_api_without_a_checkpoint_says_how_to_train(tmp_path, iiwa7, monkeypatch):
    monkeypatch.setenv("IKML_ROOT", str(tmp_path))
    with pytest.raises(ValueError, match=r"python -m ikml.train model=knn"):
        ikml.solve(fitness_targets(iiwa7, 4, seed=1), method="knn")


def test_ffnn_fast_dev_run(root):
    cfg = cfg_for(
        root,
        ["model=ffnn", "trainer.fast_dev_run=true", "label=ffnn_dev", *SMALL_FFNN],
        run="ffnn_dev",
    )
    metrics = train(cfg)
    assert metrics["global_steps"] == 1
    predictor = load_predictor(root / "checkpoints" / "iiwa7" / "ffnn_dev")
    assert predictor.module.net.n_linear == 13
    assert torch.isfinite(predictor.predict(torch.zeros(3, 3, dtype=torch.float64))).all()


def test_ffnn_resumes_from_the_last_lightning_checkpoint(root):
    base = [
        "model=ffnn",
        "label=ffnn_resume",
        "model.max_epochs=1",
        "logger=none",
        "callbacks=checkpoint",
        *SMALL_FFNN,
    ]
    m1 = train(cfg_for(root, base, run="r1"))
    folder = root / "checkpoints" / "iiwa7" / "ffnn_resume"
    assert (folder / "lightning" / "last.ckpt").is_file()
    first = load_predictor(folder)
    x = torch.rand(20, 3, dtype=torch.float64)
    # the last checkpoint already finished epoch 1: resuming trains nothing, fresh training would
    metrics = train(cfg_for(root, [*base, "ckpt_path=last"], run="r2"))
    assert metrics["epochs"] == 1
    assert torch.equal(load_predictor(folder).predict(x), first.predict(x))
    # one more epoch continues from there
    metrics = train(
        cfg_for(
            root,
            [
                *base[:2],
                "model.max_epochs=2",
                "logger=none",
                "callbacks=checkpoint",
                *SMALL_FFNN,
                "ckpt_path=last",
            ],
            run="r3",
        )
    )
    assert metrics["epochs"] == 2
    assert metrics["global_steps"] == 2 * m1["global_steps"] > 0


# a training option Lightning would misread -> what the one line must say. Lightning reads
# max_epochs=-1 as "no limit" (it trained forever) and asserted on 'abc' or 1.5
BAD_TRAINING_OPTIONS = {
    "model.max_epochs=-1": "model.max_epochs must be an integer in [1, 1048576], got -1",
    "model.max_epochs=0": "model.max_epochs must be an integer in [1, 1048576], got 0",
    "model.max_epochs=abc": "model.max_epochs must be an integer in [1, 1048576], got 'abc'",
    "model.max_epochs=1.5": "model.max_epochs must be an integer in [1, 1048576], got 1.5",
    "model.max_epochs=inf": "model.max_epochs must be an integer in [1, 1048576], got inf",
    "model.max_epochs=null": "trainer.max_epochs must be an integer in [1, 1048576], got None",
    "trainer.max_epochs=-1": "trainer.max_epochs must be an integer in [1, 1048576], got -1",
    "model.batch_size=0": "model.batch_size must be an integer in [1, 16777216], got 0",
    "model.batch_size=2.5": "model.batch_size must be an integer in [1, 16777216], got 2.5",
    "+model.rot_warmup_epochs=-2": "model.rot_warmup_epochs must be an integer in [0, 1048576]",
    "trainer.log_every_n_steps=0": "trainer.log_every_n_steps must be an integer in [1, ",
    "trainer.check_val_every_n_epoch=abc": "trainer.check_val_every_n_epoch must be an integer",
    "+trainer.max_steps=0": "trainer.max_steps must be -1 (no limit) or >= 1, got 0",
    "+trainer.accumulate_grad_batches=0": "trainer.accumulate_grad_batches must be an integer",
    "trainer.fast_dev_run=-1": "trainer.fast_dev_run must be an integer in [0, ",
    "callbacks.model_checkpoint.save_top_k=-5": "callbacks.model_checkpoint.save_top_k must be",
    "+callbacks.model_checkpoint.every_n_epochs=x": "callbacks.model_checkpoint.every_n_epochs",
    "torch_threads=0": "torch_threads must be an integer >= 1, got 0",
}


@pytest.mark.parametrize("override", sorted(BAD_TRAINING_OPTIONS))
def test_bad_training_options_are_one_line_before_lightning_sees_them(
    override, tmp_path, monkeypatch, capsys
):
    from ikml import cli
    from ikml.train import validate

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("IKML_ROOT", str(tmp_path))

    def never():
        pytest.fail("the stage ran on a bad training option")

    with pytest.raises(SystemExit) as exit_info:
        cli.run(never, "train", "train", validate, argv=["model=ffnn", "data=tiny", override])
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ikml.train: "), lines
    assert BAD_TRAINING_OPTIONS[override] in lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing generated, nothing trained


def test_train_itself_refuses_a_bad_epoch_count_before_building_anything(tmp_path, monkeypatch):
    import ikml.data

    def unreachable(*args, **kwargs):  # past this point a -1 trained forever
        raise AssertionError("train() went on to load the data")

    monkeypatch.setattr(ikml.data, "ensure_dataset", unreachable)
    cfg = cfg_for(tmp_path, ["model=ffnn", "model.max_epochs=-1", *SMALL_FFNN])
    with pytest.raises(ValueError, match=r"model\.max_epochs must be an integer"):
        train(cfg)


def test_lightning_gets_the_counts_as_plain_ints(tmp_path):
    """A sweep's integral floats (``range`` over floats, ``2.0``) pass the check and reach
    the Trainer as ints: Lightning asserts isinstance(max_epochs, int) mid-run."""
    from ikml.train import trainer_counts

    cfg = cfg_for(tmp_path, ["model=ffnn", "model.max_epochs=2.0", "trainer.log_every_n_steps=5.0"])
    counts = trainer_counts(cfg)
    assert counts["max_epochs"] == 2 and type(counts["max_epochs"]) is int
    assert counts["log_every_n_steps"] == 5 and type(counts["log_every_n_steps"]) is int
    tree = trainer_counts(cfg_for(tmp_path, ["model=tree"]))  # no epochs of its own: one
    assert tree["max_epochs"] == 1


def run_train(root: Path, *overrides: str) -> subprocess.CompletedProcess:
    """``python -m ikml.train data=tiny <overrides>`` with ``root`` as $IKML_ROOT and cwd."""
    return subprocess.run(
        [sys.executable, "-m", "ikml.train", "data=tiny", *overrides],
        cwd=root,
        env={**os.environ, "IKML_ROOT": str(root)},
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_entry_point_runs_under_hydra(tmp_path):
    proc = run_train(
        tmp_path, "model=linear", "n_fitness_targets=500", "logger=none", "callbacks=none"
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "linear: r2=" in proc.stdout
    assert (tmp_path / "checkpoints" / "iiwa7" / "linear" / "meta.json").is_file()
    runs = list((tmp_path / "outputs" / "train" / "runs").glob("*/metrics.json"))
    assert len(runs) == 1


def test_ffnn_trains_from_the_command_line_without_a_logger(tmp_path):
    """`logger=none` with the default callbacks: the LR monitor, which refuses a Trainer
    without a logger, is left out; the checkpoint callback still runs."""
    # that command line, made small
    proc = run_train(
        tmp_path,
        "model=ffnn",
        "logger=none",
        "trainer.max_epochs=1",
        "model.hidden=[16,16]",
        "trainer.enable_progress_bar=false",
        "n_fitness_targets=200",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ffnn: r2=" in proc.stdout
    assert (tmp_path / "checkpoints" / "iiwa7" / "ffnn" / "lightning" / "last.ckpt").is_file()


def test_callbacks_that_need_a_logger_are_left_out_only_without_one(root):
    from omegaconf import OmegaConf

    from ikml.train import _instantiate_dict

    cfg = cfg_for(root, ["model=ffnn"])
    with_logger = _instantiate_dict(cfg.callbacks, "callbacks", have_logger=True)
    without = _instantiate_dict(cfg.callbacks, "callbacks", have_logger=False)
    assert sorted(type(c).__name__ for c in with_logger) == [
        "LearningRateMonitor",
        "ModelCheckpoint",
    ]
    assert [type(c).__name__ for c in without] == ["ModelCheckpoint"]
    assert "_needs_logger_" in cfg.callbacks.lr_monitor  # the config itself is left as it was
    OmegaConf.update(cfg, "callbacks.lr_monitor._needs_logger_", "yes", force_add=True)
    with pytest.raises(ValueError, match=r"callbacks\.lr_monitor\._needs_logger_"):
        _instantiate_dict(cfg.callbacks, "callbacks", have_logger=False)
