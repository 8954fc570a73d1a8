"""The data issue end to end: a dataset written by the REAL LeRobot writer (committed fixture) is
annotated by ``affordvla.annotate`` with a segmentation model the project builds itself, trains
with ``affordvla.fit``, and (slow, side venv) still loads in LeRobot's own ``LeRobotDataset``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from affordvla.data.annotate import main as annotate
from affordvla.data.lerobot import LeRobotReader
from affordvla.segmenters.model import build_tiny_clipseg

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "lerobot" / "v30_lerobot"
SIDE_PY = ROOT / ".venv-lerobot" / "bin" / "python"


@pytest.fixture(scope="module")
def annotated(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("e2e")
    root = work / "dataset"
    shutil.copytree(FIXTURE, root)
    model = work / "clipseg"
    build_tiny_clipseg(model, seed=0)
    rc = annotate([f"dataset={root}", "segmenter=model", f"model_path={model}", "progress=false"])
    assert rc == 0
    return root


def test_annotated_fixture_has_mask_columns_and_files(annotated):
    reader = LeRobotReader(annotated)
    views = json.loads((annotated / "meta" / "affordance.json").read_text())["views"]
    assert set(views) == {"front", "wrist"}
    for view in views:
        col = reader.column(f"affordance_mask.{view}")
        assert len(col) == reader.num_frames and all(col)
        assert (annotated / "affordance_masks" / col[0]).is_file()


def test_annotated_fixture_trains_with_fit(compose, annotated, tmp_path):
    from affordvla.training.fit import run

    cfg = compose(
        "data=lerobot",
        f"data.sources=[{{root: '{annotated}'}}]",
        "data.views=[front,wrist]",
        "data.modality.cameras=[observation.images.front,observation.images.wrist]",
        "data.batch_size=2",
        "data.val_batch_size=2",
        "data.val_fraction=0.34",
        "data.image_size=64",
        "trainer.max_steps=3",
        "trainer.val_check_interval=3",
        "logger=none",
    )
    result = run(cfg, tmp_path)
    assert np.isfinite(result["metrics"]["train/loss_act"]) and np.isfinite(result["metrics"]["train/loss_aff"])
    assert 0.0 <= result["metrics"]["val/mask_iou"] <= 1.0


@pytest.mark.slow
@pytest.mark.skipif(not SIDE_PY.exists() and not os.environ.get("AFFORDVLA_LEROBOT_SETUP"), reason="no LeRobot side venv")
def test_annotated_fixture_still_loads_in_lerobot(annotated, tmp_path):
    if not SIDE_PY.exists():
        subprocess.run(["bash", str(ROOT / "tools" / "setup_lerobot_venv.sh")], check=True, timeout=1800)
    out = tmp_path / "dump.npz"
    subprocess.run([str(SIDE_PY), str(ROOT / "tools" / "lerobot_interop.py"), "dump", str(annotated), str(out)],
                   check=True, timeout=600, capture_output=True, text=True)
    dump = np.load(out)
    reader = LeRobotReader(annotated)
    for view in ("front", "wrist"):
        assert list(dump[f"affordance_mask.{view}"]) == list(reader.column(f"affordance_mask.{view}"))
    for key in reader.camera_keys:
        assert np.array_equal(dump[key], reader.frames(key, range(reader.num_frames)))
