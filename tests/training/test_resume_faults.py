"""Killed runs leave nothing behind: stale temporary checkpoint files are removed on resume (and
never picked as a checkpoint), and the continued metrics.csv has each step's rows once."""
from __future__ import annotations

import csv
import logging
from collections import Counter
from pathlib import Path

import pytest
import torch

from affordvla.config.store import compose_config
from affordvla.training.fit import run
from affordvla.training.resume import remove_stale_checkpoint_temps
from tests.conftest import TEST_SCALE

BASE = [*TEST_SCALE, "experiment=synthetic_afford_vla", "trainer.val_check_interval=2", "trainer.limit_val_batches=1",
        "callbacks.checkpoint_every_n_steps=2", "trainer.max_steps=6", "trainer.deterministic=true"]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(fh)]


def _keyed(rows: list[dict]) -> Counter:
    return Counter((int(float(r["step"])), tuple(sorted(k for k in r if k not in ("step", "epoch")))) for r in rows)


def _losses(rows: list[dict]) -> list[tuple[int, float]]:
    return [(int(float(r["step"])), float(r["train/loss"])) for r in rows if "train/loss" in r]


def test_resuming_from_an_earlier_checkpoint_logs_each_step_once(tmp_path):
    """A run that went on past its checkpoint (to step 6) and died: resuming from step 4 drops the rows
    logged after that checkpoint and logs them again, once, with the straight run's values."""
    straight = tmp_path / "straight"
    run(compose_config([*BASE, f"run_dir={straight}"]), None)
    crashed = tmp_path / "crashed"
    run(compose_config([*BASE, f"run_dir={crashed}"]), None)
    ckpt = crashed / "checkpoints" / "step0000004.ckpt"
    assert ckpt.is_file()
    run(compose_config([*BASE, f"run_dir={crashed}", f"ckpt_path={ckpt}"]), None)
    got, want = _rows(crashed / "logs" / "metrics.csv"), _rows(straight / "logs" / "metrics.csv")
    counts = _keyed(got)
    assert all(n == 1 for n in counts.values()), [k for k, n in counts.items() if n > 1]
    assert counts == _keyed(want)
    assert _losses(got) == _losses(want)


def test_stale_temporary_checkpoints_are_removed_on_resume_and_never_picked(tmp_path, caplog):
    run_dir = tmp_path / "run"
    run(compose_config([*BASE, f"run_dir={run_dir}", "trainer.max_steps=2"]), None)
    ckpts = run_dir / "checkpoints"
    # what a kill during torch.save (AtomicCheckpointIO) and during a DeepSpeed save leave behind
    partial = ckpts / ".last.ckpt.k3j9x2.tmp"
    partial.write_bytes(b"\x80\x02partial pickle" * 1000)
    folder = ckpts / ".last.ckpt.tmp"
    (folder / "checkpoint").mkdir(parents=True)
    (folder / "checkpoint" / "mp_rank_00_model_states.pt").write_bytes(b"x" * 2048)
    newer = ckpts / ".step0000004.ckpt.zz.tmp"
    newer.write_bytes(b"y" * 10)
    with caplog.at_level(logging.WARNING, logger="affordvla"):
        result = run(compose_config([*BASE, f"run_dir={run_dir}", "trainer.max_steps=4", "resume=auto"]), None)
    assert not partial.exists() and not folder.exists() and not newer.exists()
    assert sum("left by a run killed while saving" in r.getMessage() for r in caplog.records) == 3
    assert result["checkpoint"] == str(ckpts / "last.ckpt")
    assert sorted(p.name for p in ckpts.iterdir()) == ["last.ckpt", "step0000002.ckpt", "step0000004.ckpt"]


def test_cleanup_touches_only_temporaries(tmp_path):
    keep = [tmp_path / n for n in ("last.ckpt", "step0000002.ckpt", ".hidden_notes", "last.ckpt.tmp.bak")]
    for p in keep:
        p.write_bytes(b"k")
    gone = tmp_path / ".last.ckpt.abc.tmp"
    gone.write_bytes(b"g" * 5)
    removed = remove_stale_checkpoint_temps(tmp_path)
    assert removed == [(gone, 5)] and all(p.exists() for p in keep)
    assert remove_stale_checkpoint_temps(tmp_path / "missing") == []


@pytest.mark.parametrize("keys, kept", [({"sim_eval/success_rate": "0.5"}, True),
                                        ({"train/loss": "0.1"}, False), ({"val/action_mse": "0.2"}, False)])
def test_rows_at_the_checkpoint_step_keep_only_its_own_evaluation(tmp_path, keys, kept):
    from affordvla.training.loggers import _ContinuingWriter

    w = object.__new__(_ContinuingWriter)
    w.keep_until_step = 4
    assert w._keep({"step": "3", "train/loss": "1"}) and not w._keep({"step": "5", "sim_eval/success_rate": "1"})
    assert w._keep({"step": "4", "epoch": "0", **keys}) is kept


def test_each_rank_draws_its_own_stream_and_gets_it_back_on_resume():
    """seed_everything seeds every rank alike: rank r > 0 re-seeds at train start (rank 0 keeps the
    shared stream, so one-process runs are unchanged); the checkpoint gathers every rank's stream
    and each rank continues its own after a resume."""
    from types import SimpleNamespace

    from affordvla.training.resume import ExactResume

    def trainer(rank, gathered=None):
        class Strategy:
            root_device = torch.device("cpu")

            @staticmethod
            def all_gather(t):
                return torch.stack([t if r == rank else gathered[r] for r in range(2)]) if gathered else torch.stack([t, t])

        return SimpleNamespace(world_size=2, global_rank=rank, strategy=Strategy(), global_step=7, loggers=[])

    draws = {}
    states = {}
    for rank in (0, 1):
        torch.manual_seed(1234)
        ExactResume().on_train_start(trainer(rank), None)
        states[rank] = torch.get_rng_state()
        draws[rank] = torch.randn(4)
    assert not torch.equal(draws[0], draws[1])
    torch.manual_seed(1234)
    assert torch.equal(torch.randn(4), draws[0])  # rank 0: the shared seed's stream, as in a one-process run

    torch.set_rng_state(states[1])
    ckpt = {}
    gathered = {0: states[0], 1: states[1]}
    ExactResume().on_save_checkpoint(trainer(1, gathered), None, ckpt)
    per_rank = ckpt["affordvla_rng"]["per_rank"]["torch"]
    assert per_rank.shape[0] == 2 and not torch.equal(per_rank[0], per_rank[1])
    torch.manual_seed(99)  # a resumed process starts elsewhere
    cb = ExactResume()
    cb.on_load_checkpoint(trainer(1), None, ckpt)
    cb.on_train_start(trainer(1), None)  # resuming: no re-seed
    cb.on_train_batch_start(trainer(1), None, None, 0)
    assert torch.equal(torch.randn(4), draws[1])  # rank 1 continues its own stream
