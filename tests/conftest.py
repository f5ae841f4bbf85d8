"""Shared fixtures: importing `unn` registers the envs; every test gets its own seeded generator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unn  # noqa: F401  (registers unn/Catcher-v1 with Gymnasium)
from unn.robots import PRESET_NAMES, ArmSpec, preset_arm


@pytest.fixture
def rng() -> np.random.Generator:
    """A generator with a fixed seed, so that every test is reproducible on its own."""
    return np.random.default_rng(12345)


@pytest.fixture(params=PRESET_NAMES)
def preset(request: pytest.FixtureRequest) -> ArmSpec:
    """Each shipped robot preset in turn (arm3 ... arm6)."""
    return preset_arm(request.param)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small networks train much faster on one thread (as the CLI runs them; the library leaves threads alone)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
