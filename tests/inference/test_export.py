"""Exported policy folders (safetensors + JSON metadata): no pickle, same actions as the checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

from affordvla.inference.checkpoint import checkpoint_summary, export_policy, is_checkpoint, load_policy

ROOT = Path(__file__).resolve().parents[2]


def _obs(cfg, n=2):
    g = torch.Generator().manual_seed(0)
    size = cfg.data.image_size
    return {"images": torch.rand(n, len(cfg.data.views), 3, size, size, generator=g),
            "state": torch.rand(n, cfg.action_head.state_dim, generator=g) * 2 - 1,
            "instruction": ["pick up the red cube"] * n}


def test_exported_folder_gives_the_same_actions_and_loads_without_pickle(tiny_checkpoint, tmp_path):
    out = export_policy(tiny_checkpoint, tmp_path / "policy")
    assert sorted(p.name for p in out.iterdir()) == ["affordvla.json", "model.safetensors"]
    meta = json.loads((out / "affordvla.json").read_text())
    assert meta["norm_stats"]["action"]["min"] and meta["config"]["name"] and meta["global_step"] > 0
    a_policy, a_cfg = load_policy(tiny_checkpoint)
    b_policy, b_cfg = load_policy(out)
    obs = _obs(a_cfg)
    a = a_policy.predict_action(obs, generator=torch.Generator().manual_seed(1))["actions"]
    b = b_policy.predict_action(obs, generator=torch.Generator().manual_seed(1))["actions"]
    assert torch.equal(a, b)
    assert checkpoint_summary(out) == checkpoint_summary(tiny_checkpoint)
    assert is_checkpoint(out) and is_checkpoint(tiny_checkpoint) and not is_checkpoint(tmp_path)


def test_tied_weights_are_stored_once(tiny_checkpoint, tmp_path):
    from safetensors import safe_open

    out = export_policy(tiny_checkpoint, tmp_path / "p")
    meta = json.loads((out / "affordvla.json").read_text())
    with safe_open(str(out / "model.safetensors"), "pt") as f:
        stored = set(f.keys())
    assert meta["tied"], "the tiny Qwen3-VL ties its LM head to the token embeddings"
    assert not (set(meta["tied"]) & stored)
    assert all(orig in stored for orig in meta["tied"].values())


def test_export_cli(tiny_checkpoint, tmp_path):
    ok = subprocess.run([sys.executable, "-m", "affordvla.export", f"checkpoint={tiny_checkpoint}", f"out={tmp_path / 'x'}"],
                        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "parameters" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "affordvla.export", f"checkpoint={tmp_path / 'none.ckpt'}", "out=y"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "does not exist" in bad.stderr
