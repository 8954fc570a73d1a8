"""Shared fixtures: composing the real configs at test scale."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest
import torch

# Small data and a 64 px image (4x4 patch grid) keep every Lightning run to seconds on 2 cores.
TEST_SCALE = [
    "data.num_train_samples=16",
    "data.num_val_samples=4",
    "data.batch_size=2",
    "data.val_batch_size=2",
    "data.image_size=64",
    "backbone.image.resize_to=[64,64]",
    "pooling.k=4",
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
    "logger=csv",
]


@pytest.fixture(autouse=True)
def _single_thread():
    """Tiny ops on a shared 2-core machine run faster (and far steadier) on one thread."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def compose():
    from affordvla.fit import compose_config

    def _compose(*overrides: str, scale: bool = True):
        return compose_config([*(TEST_SCALE if scale else []), *overrides])

    return _compose
