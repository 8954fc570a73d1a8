"""Fault injection on a recorded LeRobot dataset: every kind of damage gives an error naming the
file (and the episode / frame where there is one) before any model is built, or, with
data.skip_bad_frames=true, a counted skip; no good frame is lost or altered."""
from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from affordvla.data.datamodule import build_datamodule
from affordvla.data.lerobot import DatasetFormatError, DatasetFrameError, LeRobotReader
from tests.data.test_lerobot_data import lerobot_overrides, write_dataset

LENGTHS = (5, 7, 4)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("clean") / "ds", lengths=LENGTHS)


@pytest.fixture
def damaged(clean, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(clean, root)
    return root


def _validate(compose, root: Path, *extra: str):
    cfg = compose(*lerobot_overrides(root), *extra)
    dm = build_datamodule(cfg.data, cfg.action_head)
    dm.check_data()
    return dm


def _expect(compose, root: Path, *needles: str, extra=()) -> str:
    with pytest.raises(DatasetFormatError) as err:
        _validate(compose, root, *extra)
    msg = str(err.value)
    for n in needles:
        assert n in msg, msg
    return msg


def _rewrite_parquet(path: Path, column: str, fn) -> None:
    table = pq.read_table(path)
    i = table.column_names.index(column)
    table = table.set_column(i, column, fn(table.column(column)))
    pq.write_table(table, path)


def _data_file(root: Path) -> Path:
    return sorted((root / "data").rglob("*.parquet"))[0]


# ---- parquet data and metadata ------------------------------------------------------------------
def test_action_width_disagreeing_with_info_json(compose, damaged):
    f = _data_file(damaged)
    _rewrite_parquet(f, "action", lambda c: pa.array([row[:6] for row in c.to_pylist()], pa.list_(pa.float32())))
    _expect(compose, damaged, str(f), "column 'action'", "width [6]", "declares shape [7]")


def test_one_ragged_action_row_names_its_episode_and_frame(compose, damaged):
    f = _data_file(damaged)
    rows = pq.read_table(f).column("action").to_pylist()
    rows[6] = rows[6][:5]  # episode 1, frame 1
    _rewrite_parquet(f, "action", lambda c: pa.array(rows, pa.list_(pa.float32())))
    _expect(compose, damaged, "1 row(s) of width [5]", "row 6", "episode_index 1", "frame_index 1")


def test_state_written_as_scalars(compose, damaged):
    f = _data_file(damaged)
    _rewrite_parquet(f, "observation.state", lambda c: pa.array([r[0] for r in c.to_pylist()], pa.float32()))
    _expect(compose, damaged, "column 'observation.state' holds scalars", "declares shape [8]")


@pytest.mark.parametrize("which, needle", [
    ("data", "cannot read data parquet"),
    ("episodes", "cannot read episode metadata"),
    ("tasks", "cannot read the task table"),
])
def test_truncated_parquet_files_are_named(compose, damaged, which, needle):
    path = {"data": _data_file(damaged), "episodes": sorted((damaged / "meta" / "episodes").rglob("*.parquet"))[0],
            "tasks": damaged / "meta" / "tasks.parquet"}[which]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _expect(compose, damaged, needle, str(path), "truncated or damaged")


def test_garbage_info_json_is_named(compose, damaged):
    (damaged / "meta" / "info.json").write_text('{"codebase_version": "v3.0", "fps": ')
    _expect(compose, damaged, "info.json")


def test_missing_info_json_is_named(compose, damaged):
    (damaged / "meta" / "info.json").unlink()
    _expect(compose, damaged, "info.json")


def test_total_frames_disagreeing_with_the_data(compose, damaged):
    info = json.loads((damaged / "meta" / "info.json").read_text())
    info["total_frames"] = 99
    (damaged / "meta" / "info.json").write_text(json.dumps(info))
    _expect(compose, damaged, "total_frames=99", "16 rows")


def test_episode_length_disagreeing_with_its_rows(compose, damaged):
    f = sorted((damaged / "meta" / "episodes").rglob("*.parquet"))[0]
    _rewrite_parquet(f, "length", lambda c: pa.array([n + (1 if i == 2 else 0) for i, n in enumerate(c.to_pylist())], c.type))
    _expect(compose, damaged, "episode 2", "says length 5", "hold 4 rows")


def test_damaged_stats_json_is_named(compose, damaged):
    (damaged / "meta" / "stats.json").write_text("{not json")
    with pytest.raises(DatasetFormatError) as err:
        _validate(compose, damaged).stats()
    assert "stats.json" in str(err.value)


def test_nan_action_is_named_with_episode_and_frame(compose, damaged):
    f = _data_file(damaged)
    rows = pq.read_table(f).column("action").to_pylist()
    rows[9][2] = float("nan")  # episode 1, frame 4
    _rewrite_parquet(f, "action", lambda c: pa.array(rows, pa.list_(pa.float32())))
    _expect(compose, damaged, "action has NaN/inf", "episode 1", "frame 4")


# ---- videos -------------------------------------------------------------------------------------
def _flip(path: Path, start: int, n: int = 64) -> None:
    b = bytearray(path.read_bytes())
    for off in range(start, min(len(b), start + n)):
        b[off] ^= 0xA5
    path.write_bytes(bytes(b))


def _frame_failures(root: Path, cam: str) -> list[int]:
    r = LeRobotReader(root)
    bad = []
    for row in range(r.num_frames):
        try:
            r.frames(cam, [row])
        except DatasetFrameError:
            bad.append(row)
    return bad


@pytest.fixture(scope="module")
def flipped(clean, tmp_path_factory):
    """A copy of the dataset whose primary video has some bytes flipped inside the sample data,
    at the first offset (scanned, so codec versions do not matter) where a few frames, not all,
    fail to decode. Returns (root, camera, bad rows)."""
    cam = LeRobotReader(clean).camera_keys[0]
    video = LeRobotReader(clean).video_path(cam, 0)
    data = video.read_bytes()
    mdat = data.find(b"mdat")
    for start in range(mdat + 8, len(data) - 64, 40):
        root = tmp_path_factory.mktemp("flip") / "ds"
        shutil.copytree(clean, root)
        _flip(root / video.relative_to(clean), start)
        try:
            bad = _frame_failures(root, cam)
        except DatasetFormatError:
            continue
        if 0 < len(bad) < LeRobotReader(root).num_frames // 2:
            return root, cam, bad
    pytest.fail("no byte flip inside the video's samples made a frame undecodable")


def test_flipped_bytes_pass_the_fast_check_and_the_deep_check_names_every_bad_frame(compose, flipped):
    root, cam, bad = flipped
    _validate(compose, root)  # packets are indexed, not decoded: the default stays fast
    msg = _expect(compose, root, "cannot decode the frame", "episode", extra=("data.deep_check=true",))
    reader = LeRobotReader(root)
    for row in bad:
        ep = reader.episode_of(row)
        assert f"episode {ep.index}, frame_index {row - ep.start}" in msg


def test_a_bad_frame_at_training_time_is_a_named_error(compose, flipped):
    root, cam, bad = flipped
    dm = _validate(compose, root, "data.val_fraction=0", "data.image_size=null")
    train = dm._datasets()[0][0]
    i = int(np.flatnonzero(train.rows == bad[0])[0])
    with pytest.raises(DatasetFrameError) as err:
        train[i]
    assert "cannot decode the frame" in str(err.value) and str(LeRobotReader(root).video_path(cam, bad[0])) in str(err.value)
    assert "data.skip_bad_frames=true" in str(err.value)


def test_skip_bad_frames_counts_skips_and_alters_no_good_frame(compose, flipped, clean, caplog):
    root, cam, bad = flipped
    args = ("data.val_fraction=0", "data.image_size=null")
    ref = _validate(compose, clean, *args)._datasets()[0][0]
    dm = _validate(compose, root, *args, "data.skip_bad_frames=true")
    train = dm._datasets()[0][0]
    assert list(train.rows) == list(ref.rows)
    with caplog.at_level(logging.WARNING, logger="affordvla.data"):
        items = [train[i] for i in range(len(train))]
    good = [i for i, r in enumerate(train.rows) if int(r) not in bad]
    for i in range(len(train)):
        j = i if i in good else next(k for k in good if k > i)  # a bad frame serves the next good sample
        assert torch.equal(items[i]["images"], ref[j]["images"]), f"item {i}"
        assert int(items[i]["index"]) == int(ref[j]["index"])
    assert dm.bad_frames_skipped() == train.bad_frames_skipped >= len(bad)
    assert sum("skipped a frame that failed to decode" in r.getMessage() for r in caplog.records) >= len(bad)


def test_past_max_bad_frames_the_run_stops_and_says_why(compose, flipped):
    root, cam, bad = flipped
    dm = _validate(compose, root, "data.val_fraction=0", "data.skip_bad_frames=true", "data.max_bad_frames=0")
    train = dm._datasets()[0][0]
    i = int(np.flatnonzero(train.rows == bad[0])[0])
    with pytest.raises(DatasetFormatError, match=r"more than data.max_bad_frames=0"):
        train[i]


def test_deep_check_with_skip_drops_the_bad_frames_up_front(compose, flipped):
    root, cam, bad = flipped
    dm = _validate(compose, root, "data.val_fraction=0", "data.deep_check=true", "data.skip_bad_frames=true")
    assert set(bad) <= dm.reports[0].bad_rows
    train = dm._datasets()[0][0]
    assert not set(bad) & set(int(r) for r in train.rows)
    [train[i] for i in range(len(train))]
    assert dm.bad_frames_skipped() == 0


def test_a_damaged_video_header_is_named(compose, damaged):
    cam = LeRobotReader(damaged).camera_keys[0]
    video = LeRobotReader(damaged).video_path(cam, 0)
    _flip(video, 0)
    _expect(compose, damaged, "cannot open video", str(video))


def test_a_missing_video_is_named(compose, damaged):
    cam = LeRobotReader(damaged).camera_keys[1]
    video = LeRobotReader(damaged).video_path(cam, 0)
    video.unlink()
    _expect(compose, damaged, str(video), "is missing", "episode 0")


def test_a_truncated_video_is_named(compose, damaged):
    cam = LeRobotReader(damaged).camera_keys[0]
    video = LeRobotReader(damaged).video_path(cam, 0)
    video.write_bytes(video.read_bytes()[:600])
    _expect(compose, damaged, str(video))


# ---- masks --------------------------------------------------------------------------------------
def test_masks_that_read_empty_against_the_annotation_are_reported_by_the_deep_check(compose, damaged):
    from PIL import Image

    from affordvla.utils.masks import read_mask

    pngs = {v: sorted((damaged / "affordance_masks" / v).rglob("*.png")) for v in ("primary", "wrist")}
    empty = {v: sum(not read_mask(p).any() for p in ps) for v, ps in pngs.items()}  # as annotate counts them
    (damaged / "meta" / "affordance.json").write_text(json.dumps({"empty_masks": empty}))
    _validate(compose, damaged, "data.deep_check=true")  # as annotated: fine
    full = [p for p in pngs["primary"] if read_mask(p).any()][:3]
    for png in full:
        m = np.asarray(Image.open(png)) > 127
        Image.fromarray(m.astype(np.uint8) * 90).save(png)  # marks, but none the loader reads as foreground
    _expect(compose, damaged, f"affordance_mask.primary: {empty['primary'] + 3} masks read as empty",
            f"recorded {empty['primary']}", extra=("data.deep_check=true",))


def test_validate_cli_deep_mode_exits_2_naming_the_frame(flipped):
    root, cam, bad = flipped
    args = [sys.executable, "-m", "affordvla.validate", *lerobot_overrides(root), "data.deep_check=true"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "cannot decode the frame" in r.stderr and "Traceback" not in r.stderr


# ---- the declared rate against the timestamps ----------------------------------------------------
def _declare_fps(root: Path, fps: int) -> int:
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    recorded = info["fps"]
    info["fps"] = fps
    for ft in info["features"].values():
        if "video.fps" in (ft.get("info") or {}):
            ft["info"]["video.fps"] = fps
    info_path.write_text(json.dumps(info))
    return recorded


def test_fps_disagreeing_with_the_timestamps_is_named(compose, damaged):
    """10 Hz data declared as 30 (the timestamps step by 0.1 s): LeRobot's loader refuses it, and so
    does ours, naming the episode, the step it found and the rate info.json claims."""
    recorded = _declare_fps(damaged, 30)
    assert recorded == 10
    _expect(compose, damaged, "episode 0", "step by 0.100000 s", "= 10 Hz", "fps=30", "info.json",
            "set fps in meta/info.json to the rate the data was recorded at")


def test_one_dropped_frame_is_named_with_its_frame_index(compose, damaged):
    f = _data_file(damaged)
    ts = pq.read_table(f).column("timestamp").to_pylist()
    ts[LENGTHS[0] + 3:LENGTHS[0] + LENGTHS[1]] = [t + 0.1 for t in ts[LENGTHS[0] + 3:LENGTHS[0] + LENGTHS[1]]]
    _rewrite_parquet(f, "timestamp", lambda c: pa.array(ts, pa.float32()))
    _expect(compose, damaged, "episode 1", "step by 0.200000 s at frame_index 3", "1 of 6 steps off")


def test_fps_mismatch_stops_validate_and_fit_before_training(damaged, tmp_path):
    _declare_fps(damaged, 30)
    for cmd in ("affordvla.validate", "affordvla.fit"):
        args = [sys.executable, "-m", cmd, "scale=smoke", *lerobot_overrides(damaged), f"run_dir={tmp_path / 'run'}",
                "trainer.max_steps=2", "trainer.enable_progress_bar=false"]
        r = subprocess.run(args, capture_output=True, text=True, timeout=300)
        assert r.returncode == 2, (cmd, r.stdout[-1500:], r.stderr[-3000:])
        assert "fps=30" in r.stderr and "Traceback" not in r.stderr, (cmd, r.stderr[-3000:])
    assert not (tmp_path / "run" / "checkpoints").exists()
