"""Shared fixtures for the policy tests: a tiny network that runs in milliseconds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from hett_uav.citynav.navmap import NavFrame
from hett_uav.policy.model import HettConfig, HettModel
from hett_uav.policy.text import Vocabulary

INSTRUCTIONS = [
    "fly to the red car parked beside the tall white building",
    "the target is the grey roof next to the parking lot",
    "go north past the church and stop at the small car",
]


def tiny_config(**overrides) -> HettConfig:
    base = dict(darknet_width=0.125, darknet_depth=(0, 0, 1, 1, 0), visual_channels=32, d_model=32, n_head=2,
                n_layer=1, text_dim=32, text_buckets=512, landmark_px=32, max_tokens=32)
    return HettConfig(**{**base, **overrides})


@dataclass
class Obs:
    rgb: np.ndarray
    depth_m: np.ndarray


def make_obs(seed: int) -> Obs:
    rng = np.random.default_rng(seed)
    return Obs(rng.integers(0, 256, (224, 224, 3), dtype=np.uint8), (rng.random((256, 256)) * 60).astype(np.float32))


@pytest.fixture
def vocab() -> Vocabulary:
    return Vocabulary.build(INSTRUCTIONS)


@pytest.fixture
def model(vocab) -> HettModel:
    torch.manual_seed(0)
    return HettModel(tiny_config(), vocab).eval()


@pytest.fixture
def frame() -> NavFrame:
    return NavFrame(x_min=-100.0, y_max=300.0, ground_level_m=10.0)
