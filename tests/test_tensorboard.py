"""What TensorBoard shows: the event files of a train and an eval run, read back with
tensorboard's own reader, hold every tag the docs' table promises (docs/stages.md), with the
run's values."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from ikml.eval import evaluate
from ikml.registry import conf_dir
from ikml.train import train

STAGES_DOC = Path(__file__).resolve().parents[1] / "docs" / "stages.md"
_TAG = re.compile(r"`([A-Za-z0-9_]+(?:/[A-Za-z0-9_]+|-[A-Za-z]+))`")


def promised_tags() -> dict[str, set[str]]:
    """{run kind: tags} from the docs' "What TensorBoard shows" table."""
    section = STAGES_DOC.read_text().split("## What TensorBoard shows", 1)[1].split("\n## ", 1)[0]
    promised: dict[str, set[str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or cells[0] in ("run", "---"):
            continue
        tags = {t for t in _TAG.findall(cells[1] + " " + cells[2]) if "." not in t}
        promised.setdefault(cells[0], set()).update(tags)
    return promised


def events(run_dir: Path):
    """All event files under a run's tensorboard/ folder, merged: (scalars, images) by tag."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars, images = {}, {}
    files = sorted((run_dir / "tensorboard").rglob("events.out.tfevents.*"))
    assert files, f"no event files under {run_dir}"
    for path in files:
        acc = EventAccumulator(str(path), size_guidance={"scalars": 0, "images": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            scalars.setdefault(tag, []).extend(acc.Scalars(tag))
        for tag in acc.Tags()["images"]:
            images.setdefault(tag, []).extend(acc.Images(tag))
    return scalars, images


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("tb_root")

    def train_cfg(run: str, *overrides: str):
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            return compose(
                "train",
                overrides=[
                    "data=tiny",
                    f"paths.root_dir={root}",
                    f"paths.output_dir={root}/outputs/{run}",
                    "n_fitness_targets=1000",
                    *overrides,
                ],
            )

    ffnn = train(
        train_cfg(
            "ffnn",
            "model=ffnn",
            "model.max_epochs=2",
            "model.batch_size=256",
            "model.hidden=[16,16,16,16,16,16,16,16,16,16,16,16]",
            "trainer.log_every_n_steps=1",
            "trainer.enable_progress_bar=false",
            "trainer.enable_model_summary=false",
        )
    )
    linear = train(train_cfg("linear", "model=linear"))
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("eval", overrides=["solver=lm", "eval.n_targets=16", "eval.batch=true"])
    with open_dict(cfg):
        cfg.paths.root_dir = str(root)
        cfg.paths.output_dir = str(root / "outputs" / "eval")
    metrics = evaluate(cfg)
    out = root / "outputs"
    return {
        "ffnn": (out / "ffnn", ffnn),
        "linear": (out / "linear", linear),
        "eval": (out / "eval", metrics),
    }


def test_the_readme_promises_tags_for_every_kind_of_run():
    promised = promised_tags()
    assert set(promised) == {"train (net)", "train (any model)", "eval", "eval (image)"}
    assert {"val/loss", "lr-Adam"} <= promised["train (net)"]
    assert {"table4/fitness_mm", "table4/r2_angle"} <= promised["train (any model)"]
    assert {"eval/success_rate", "convergence/err_mm_mean_minus_sd"} <= promised["eval"]
    assert promised["eval (image)"] == {"convergence/band"}


def test_train_events_hold_the_promised_tags_and_values(runs):
    promised = promised_tags()
    net_dir, net = runs["ffnn"]
    scalars, _ = events(net_dir)
    missing = (promised["train (net)"] | promised["train (any model)"]) - set(scalars)
    assert not missing, f"the docs promise {sorted(missing)}; the net's run has {sorted(scalars)}"
    assert len(scalars["val/loss"]) == 2 and len(scalars["train/loss_epoch"]) == 2
    assert len(scalars["train/loss_step"]) == net["global_steps"]
    lr = [e.value for e in sorted(scalars["lr-Adam"], key=lambda e: e.step)]
    assert lr[0] == pytest.approx(1e-3) and lr[-1] < lr[0]  # the cosine schedule
    assert scalars["table4/fitness_mm"][0].value == pytest.approx(net["fitness_mm"], rel=1e-6)
    assert scalars["val/pos_err_mm"][-1].value > 0

    lin_dir, lin = runs["linear"]
    scalars, _ = events(lin_dir)
    missing = promised["train (any model)"] - set(scalars)
    assert not missing, f"the docs promise {sorted(missing)}; the linear run has {sorted(scalars)}"
    assert scalars["table4/r2"][0].value == pytest.approx(lin["r2"], rel=1e-6)
    assert "val/loss" not in scalars  # scikit-learn models log no training curves


def test_eval_events_hold_the_promised_tags_values_and_figure(runs):
    from PIL import Image

    promised = promised_tags()
    run_dir, metrics = runs["eval"]
    scalars, images = events(run_dir)
    missing = promised["eval"] - set(scalars)
    assert not missing, f"the docs promise {sorted(missing)}; the eval run has {sorted(scalars)}"
    assert promised["eval (image)"] <= set(images)
    for tag in ("eval/success_rate", "eval/err_mm_p50", "eval/iterations"):
        assert scalars[tag][0].value == pytest.approx(metrics[tag], rel=1e-6), tag
    curve = json.loads((run_dir / "convergence.json").read_text())
    mean = sorted(scalars["convergence/err_mm_mean"], key=lambda e: e.step)
    assert [e.step for e in mean] == curve["iteration"]
    assert [e.value for e in mean] == pytest.approx(curve["mean_mm"], rel=1e-6)
    band = images["convergence/band"][0]
    picture = Image.open(io.BytesIO(band.encoded_image_string))
    assert picture.width > 300 and picture.height > 200
