"""Damaged checkpoints are named errors (CheckpointError, exit 2 in every command), never a raw
torch / zip / pickle traceback or a policy that serves NaN."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from affordvla.errors import CheckpointError
from affordvla.inference.checkpoint import load_policy


def _edit(src: Path, dst: Path, fn) -> Path:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    fn(ckpt)
    torch.save(ckpt, dst)
    return dst


def _first_matrix(ckpt) -> str:
    return next(k for k, v in ckpt["state_dict"].items() if v.ndim == 2)


DAMAGE = {
    "truncated": (lambda src, dst: dst.write_bytes(src.read_bytes()[: src.stat().st_size // 2]), "cannot read checkpoint"),
    "empty file": (lambda src, dst: dst.write_bytes(b""), "0 bytes"),
    "a text file": (lambda src, dst: dst.write_text("not a checkpoint"), "or not a checkpoint"),
    "no affordvla metadata": (lambda src, dst: _edit(src, dst, lambda c: c.pop("affordvla")), "no 'affordvla' metadata"),
    "no weights": (lambda src, dst: _edit(src, dst, lambda c: c.pop("state_dict")), "no 'state_dict'"),
    "half the weights": (lambda src, dst: _edit(src, dst, lambda c: c.update(
        state_dict={k: v for i, (k, v) in enumerate(c["state_dict"].items()) if i % 2})), "state dict mismatch; missing"),
    "a weight of another shape": (lambda src, dst: _edit(src, dst, lambda c: c["state_dict"].update(
        {_first_matrix(c): c["state_dict"][_first_matrix(c)][:, :-1]})), "do not fit the model its config builds"),
    "NaN weights": (lambda src, dst: _edit(src, dst, lambda c: c["state_dict"].update(
        {_first_matrix(c): torch.full_like(c["state_dict"][_first_matrix(c)], float("nan"))})), "hold NaN/inf"),
    "no normalisation stats": (lambda src, dst: _edit(src, dst, lambda c: c["affordvla"].pop("norm_stats")),
                               "lacks ['norm_stats']"),
    "malformed stats": (lambda src, dst: _edit(src, dst, lambda c: c["affordvla"].update(norm_stats={"action": {"min": [0]}})),
                        "malformed norm_stats"),
}


@pytest.mark.parametrize("kind", sorted(DAMAGE))
def test_each_damaged_checkpoint_is_a_named_error(tiny_checkpoint, tmp_path, kind):
    make, needle = DAMAGE[kind]
    bad = tmp_path / "bad.ckpt"
    make(Path(tiny_checkpoint), bad)
    with pytest.raises(CheckpointError) as err:
        load_policy(bad)
    assert needle in str(err.value) and str(bad) in str(err.value), str(err.value)


@pytest.mark.parametrize("command", ["affordvla.serve", "affordvla.evaluate", "affordvla.export"])
def test_commands_exit_2_on_a_truncated_checkpoint(tiny_checkpoint, tmp_path, command):
    bad = tmp_path / "bad.ckpt"
    DAMAGE["truncated"][0](Path(tiny_checkpoint), bad)
    args = [f"checkpoint={bad}"] + ([f"out={tmp_path / 'out'}"] if command != "affordvla.serve" else [])
    r = subprocess.run([sys.executable, "-m", command, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "cannot read checkpoint" in r.stderr and "Traceback" not in r.stderr


def test_resuming_from_a_truncated_checkpoint_stops_before_any_work(tiny_checkpoint, tmp_path):
    bad = tmp_path / "bad.ckpt"
    DAMAGE["truncated"][0](Path(tiny_checkpoint), bad)
    run_dir = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "affordvla.fit", f"ckpt_path={bad}", f"run_dir={run_dir}"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "is not a readable checkpoint" in r.stderr and not run_dir.exists()
