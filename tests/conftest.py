"""Shared fixtures: composing the real configs at test scale."""

from __future__ import annotations

import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest
import torch

# Small data and a 64 px image (4x4 patch grid) keep every Lightning run to seconds on 2 cores.
# TEST_SIZES shrinks whatever scale a config runs at; TEST_SCALE also selects scale=smoke (the tiny
# model on generated scenes), so an ablation row (paper scale by default) runs here in seconds.
TEST_SIZES = [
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
    # eager: compiling takes longer than these few-step runs (tests/training/test_ema_compile.py
    # checks the compiled path against the eager one)
    "trainer.compile=[]",
]
TEST_SCALE = ["scale=smoke", *TEST_SIZES]


@pytest.fixture(autouse=True)
def _single_thread():
    """Tiny ops on a shared 2-core machine run faster (and far steadier) on one thread."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


DIST_ENV = ("MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "LOCAL_RANK", "RANK", "WORLD_SIZE", "GROUP_RANK",
            "LOCAL_WORLD_SIZE", "TORCHELASTIC_RUN_ID")


@pytest.fixture(autouse=True)
def _no_distributed_env_leaks():
    """Lightning's cluster environments write MASTER_ADDR & co. into os.environ; a value leaked
    from one test (e.g. a fake SLURM node name) would make every later multi-process test hang
    connecting to it. Restore them after each test."""
    before = {k: os.environ.get(k) for k in DIST_ENV}
    yield
    for k, v in before.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture
def compose():
    from affordvla.config.store import compose_config

    def _compose(*overrides: str, scale: bool = True):
        return compose_config([*(TEST_SCALE if scale else []), *overrides])

    return _compose


def require_sim_python():
    """The sim venv's python (``make sim-venv``); a missing one fails under CI and skips elsewhere."""
    from affordvla.simulation.workers import sim_python

    try:
        return sim_python()
    except FileNotFoundError as exc:
        if os.environ.get("CI"):
            pytest.fail(f"CI needs the sim venv: {exc}")
        pytest.skip(str(exc))


def process_alive(pid: int) -> bool:
    """A process that runs (or sleeps); a zombie whose parent is gone is dead, just not yet reaped."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def processes_gone(*pids: int, within_s: float = 5.0) -> bool:
    """Every one of ``pids`` dead within ``within_s``: SIGKILL is delivered, not awaited, and on a
    loaded machine a killed process may take a moment to die."""
    deadline = time.monotonic() + within_s
    while any(map(process_alive, pids)) and time.monotonic() < deadline:
        time.sleep(0.02)
    return not any(map(process_alive, pids))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A real checkpoint of the tiny full model (2 steps on synthetic data, 8-dim state, 7-dim
    action: the built-in task's spaces), shared by the serving and evaluation tests."""
    from affordvla.config.store import compose_config
    from affordvla.training.fit import run

    run_dir = tmp_path_factory.mktemp("tiny_run")
    cfg = compose_config([*TEST_SCALE, "experiment=synthetic_afford_vla", "trainer.max_steps=2",
                          "trainer.val_check_interval=2", "trainer.limit_val_batches=1"])
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run(cfg, run_dir)
    finally:
        torch.set_num_threads(old)
    path = run_dir / "checkpoints" / "last.ckpt"
    assert path.is_file()
    return path
