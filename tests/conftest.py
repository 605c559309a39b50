"""Shared fixtures: the paper's arm and its upright twin (float64, CPU), devices, generators, and
tiny checkpoints of every learned model."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import pytest
import torch

from ikml.robot import Robot, load_robot

# a 13-layer net as narrow and short-trained as a test can afford
TINY_FFNN = [
    "model.hidden=[16,16,16,16,16,16,16,16,16,16,16,16]",
    "model.max_epochs=2",
    "model.batch_size=256",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
]
TINY_MODELS = {
    "linear": [],
    "poly": ["model.degree=3"],
    "tree": [],
    "knn": [],
    "ffnn": TINY_FFNN,
    "ffnn_fk": TINY_FFNN,
    "knn_pose": [],
    "ffnn_pose": TINY_FFNN,
}


def installed(dist: str) -> bool:
    """Whether a distribution is installed (found by its metadata; nothing is imported)."""
    try:
        importlib.metadata.distribution(dist)
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


needs_robots = pytest.mark.skipif(
    not installed("example-robot-data"),
    reason="example-robot-data is not installed (the real arms' URDFs): pip install -e '.[robots]'",
)


@pytest.fixture(scope="session")
def iiwa7() -> Robot:
    return load_robot("iiwa7")


@pytest.fixture(scope="session")
def iiwa7_std() -> Robot:
    return load_robot("iiwa7_std")


@pytest.fixture(params=["iiwa7", "iiwa7_std"], scope="session")
def robot(request) -> Robot:
    return load_robot(request.param)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture(params=["cpu", "cuda"])
def device(request) -> torch.device:
    if request.param == "cuda" and not torch.cuda.is_available():
        pytest.skip("CUDA not available")
    return torch.device(request.param)


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory) -> Path:
    """An artefact root (``$IKML_ROOT``) holding checkpoints of every model kind the predictor
    solvers and hybrids load, trained on data=tiny: seconds, not a model worth anything."""
    from hydra import compose, initialize_config_dir

    from ikml.registry import conf_dir
    from ikml.train import train

    root = tmp_path_factory.mktemp("tiny_checkpoints")
    for model, extra in TINY_MODELS.items():
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose(
                "train",
                overrides=[
                    f"model={model}",
                    "data=tiny",
                    f"paths.root_dir={root}",
                    f"paths.output_dir={root}/outputs/{model}",
                    "n_fitness_targets=200",
                    "logger=none",
                    "callbacks=none",
                    *extra,
                ],
            )
        train(cfg)
    return root


@pytest.fixture
def one_thread():
    """One torch intra-op thread for a test: many tiny tensor ops on a shared 2-core box, where
    extra threads only spin (opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
