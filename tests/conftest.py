"""Shared fixtures: the paper's arm and its upright twin (float64, CPU), devices, generators."""

from __future__ import annotations

import pytest
import torch

from ikml.robot import Robot, load_robot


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
