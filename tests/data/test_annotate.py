"""``python -m affordvla.annotate``: mask PNGs, parquet columns, metadata, resumability, errors."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affordvla.data import annotate as annotate_mod
from affordvla.data.annotate import AnnotateConfig, annotate, main, parse_args
from affordvla.data.lerobot import LeRobotReader, LeRobotWriter
from affordvla.data.synthetic import SyntheticAffordanceDataset
from affordvla.segmenters import SEGMENTERS
from affordvla.segmenters.color import PALETTE, ColorPromptSegmenter
from affordvla.segmenters.sim_gt import write_sim_mask

S = 64
EPISODES, LENGTH = 2, 5
N = EPISODES * LENGTH
CAMERAS = {"primary": "observation.images.image", "wrist": "observation.images.wrist_image"}
ABSENT_EPISODE = 1  # its task names a colour that none of its frames shows


def _absent_color(ds: SyntheticAffordanceDataset, indices) -> str:
    present = {o.color for i in indices for o in ds.scene(i).objects}
    return next(c for c in PALETTE if c not in present)


def _write_dataset(root: Path) -> Path:
    ds = SyntheticAffordanceDataset(num_samples=N, image_size=S, seed=5)
    features = {
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        **{k: {"dtype": "video", "shape": [S, S, 3], "names": ["height", "width", "channels"]} for k in CAMERAS.values()},
    }
    writer = LeRobotWriter(root, fps=10, features=features, video_codec="h264")
    for e in range(EPISODES):
        rows = range(e * LENGTH, (e + 1) * LENGTH)
        task = ds[rows[0]]["instruction"]
        if e == ABSENT_EPISODE:
            task = f"pick up the {_absent_color(ds, rows)} square"
        for f, i in enumerate(rows):
            item = ds[i]
            frame = {"observation.state": item["state"].numpy(), "action": item["actions"][0].numpy(), "task": task}
            for v, (view, key) in enumerate(CAMERAS.items()):
                frame[key] = item["images"][v].permute(1, 2, 0).numpy()
                write_sim_mask(root, view, e, f, item["masks"][v].numpy())  # the simulator's recording
            writer.add_frame(frame)
        writer.save_episode()
    writer.finalize()
    return root


@pytest.fixture(scope="module")
def base_dataset(tmp_path_factory) -> Path:
    return _write_dataset(tmp_path_factory.mktemp("annotate") / "ds")


@pytest.fixture
def dataset(base_dataset, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(base_dataset, root)
    return root


def _run(root: Path, *args: str, capsys=None):
    cfg = parse_args([f"dataset={root}", *args, "progress=false"])
    return annotate(cfg)


def _expected_masks(root: Path) -> dict[str, list[np.ndarray]]:
    """ColorPromptSegmenter applied directly to the decoded frames."""
    reader, seg = LeRobotReader(root), ColorPromptSegmenter()
    out = {}
    for view, key in CAMERAS.items():
        frames = reader.frames(key, range(N))
        out[view] = [seg(frames[r], reader.task_of(r)) > 0.5 for r in range(N)]
    return out


def _mask_files(root: Path) -> list[Path]:
    return sorted((root / "affordance_masks").rglob("*.png"))


def _mtimes(paths) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in paths}


def _data_and_meta(root: Path) -> list[Path]:
    return sorted((root / "data").rglob("*.parquet")) + [root / "meta" / "info.json", root / "meta" / "affordance.json"]


# ---------------------------------------------------------------------------------- happy path
def test_color_prompt_writes_pngs_columns_and_metadata(dataset):
    summary = _run(dataset, "segmenter=color_prompt", "preset=libero")
    assert summary.written == 2 * N and summary.skipped == 0
    files = _mask_files(dataset)
    assert len(files) == 2 * N
    expected = _expected_masks(dataset)
    reader = LeRobotReader(dataset)
    for view in CAMERAS:
        col = reader.column(f"affordance_mask.{view}")
        assert list(col) == [f"{view}/episode_{r // LENGTH:06d}/frame_{r % LENGTH:06d}.png" for r in range(N)]
        for r, rel in enumerate(col):
            with Image.open(dataset / "affordance_masks" / rel) as img:
                assert img.mode == "L" and img.size == (S, S)
                arr = np.asarray(img)
            assert set(np.unique(arr).tolist()) <= {0, 255}
            np.testing.assert_array_equal(arr > 0, expected[view][r], err_msg=f"{view} row {r}")
    assert reader.features["affordance_mask.primary"]["dtype"] == "string"
    meta = json.loads((dataset / "meta" / "affordance.json").read_text())
    assert meta["mask_root"] == "affordance_masks" and meta["segmenter"] == "color_prompt"
    assert meta["segmenter_config"] == {"threshold": 40.0, "palette": None}
    assert meta["views"] == CAMERAS and meta["frames"] == N and meta["created"]
    assert meta["empty_masks"] == {v: int(sum(not m.any() for m in expected[v])) for v in CAMERAS}
    assert not list((dataset / "affordance_masks").rglob("*.tmp"))


def test_empty_mask_counts(dataset):
    summary = _run(dataset, "segmenter=color_prompt", "preset=libero")
    expected = _expected_masks(dataset)
    absent = range(ABSENT_EPISODE * LENGTH, (ABSENT_EPISODE + 1) * LENGTH)
    for view in CAMERAS:
        assert not any(expected[view][r].any() for r in absent)  # the absent colour gives empty masks
        n_empty = int(sum(not m.any() for m in expected[view]))
        assert n_empty >= LENGTH
        assert summary.views[view].empty == n_empty
    out = summary.table()
    for view in CAMERAS:
        e = summary.views[view].empty
        assert f"{e} ({100 * e / N:.1f}%)" in out
    # the empty masks are still written (all-zero PNGs) and referenced
    col = LeRobotReader(dataset).column("affordance_mask.primary")
    for r in absent:
        with Image.open(dataset / "affordance_masks" / col[r]) as img:
            assert not np.asarray(img).any()


def test_rerun_skips_everything(dataset, capsys):
    _run(dataset, "segmenter=color_prompt", "preset=libero")
    capsys.readouterr()
    before = _mtimes(_mask_files(dataset) + _data_and_meta(dataset))
    meta = (dataset / "meta" / "affordance.json").read_text()
    assert main([f"dataset={dataset}", "segmenter=color_prompt", "preset=libero", "progress=false"]) == 0
    out = capsys.readouterr().out
    assert f"skipped (already done): {2 * N}" in out and "masks written: 0" in out
    assert _mtimes(_mask_files(dataset) + _data_and_meta(dataset)) == before
    assert (dataset / "meta" / "affordance.json").read_text() == meta
    summary = _run(dataset, "segmenter=color_prompt", "preset=libero")
    assert summary.skipped == 2 * N and summary.written == 0
    assert not summary.columns_updated and not summary.metadata_updated


def test_deleted_pngs_are_redone_and_only_those(dataset):
    _run(dataset, "segmenter=color_prompt", "preset=libero")
    files = _mask_files(dataset)
    gone = [files[1], files[7], files[-1]]
    corrupt = files[4]
    for p in gone:
        p.unlink()
    corrupt.write_bytes(b"not a png")
    keep = _mtimes(p for p in files if p not in gone and p != corrupt)
    summary = _run(dataset, "segmenter=color_prompt", "preset=libero")
    assert summary.written == len(gone) + 1 and summary.skipped == 2 * N - len(gone) - 1
    assert all(p.is_file() for p in gone)
    assert _mtimes(keep) == keep
    expected = _expected_masks(dataset)
    for p in gone + [corrupt]:
        view, ep, fr = p.parts[-3], int(p.parts[-2][-6:]), int(p.stem[-6:])
        with Image.open(p) as img:
            np.testing.assert_array_equal(np.asarray(img) > 0, expected[view][ep * LENGTH + fr])


def test_killed_run_leaves_no_partial_png_and_resumes(dataset, monkeypatch):
    real_replace, calls = os.replace, {"n": 0}
    kill_after = 7

    def replace(src, dst, *a, **kw):  # the "kill" hits while a mask is being written
        if str(dst).endswith(".png"):
            if calls["n"] == kill_after:
                raise KeyboardInterrupt("killed")
            calls["n"] += 1
        return real_replace(src, dst, *a, **kw)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        _run(dataset, "segmenter=color_prompt", "preset=libero")
    monkeypatch.setattr(os, "replace", real_replace)
    files = _mask_files(dataset)
    assert len(files) == kill_after
    assert not list((dataset / "affordance_masks").rglob("*.tmp"))
    for p in files:
        with Image.open(p) as img:
            img.load()
            assert img.size == (S, S)
    assert "affordance_mask.primary" not in LeRobotReader(dataset).columns()  # columns only at the end
    assert not (dataset / "meta" / "affordance.json").exists()
    # a hard kill can leave a temporary file behind: the re-run removes it
    stale = files[0].parent / f".{files[0].name}.abc123.tmp"
    stale.write_bytes(b"partial")
    summary = _run(dataset, "segmenter=color_prompt", "preset=libero")
    assert summary.skipped == kill_after and summary.written == 2 * N - kill_after
    assert not stale.exists()
    assert len(_mask_files(dataset)) == 2 * N
    assert list(LeRobotReader(dataset).column("affordance_mask.wrist"))[0] == "wrist/episode_000000/frame_000000.png"


def test_overwrite_and_segmenter_change(dataset, capsys):
    _run(dataset, "segmenter=color_prompt", "preset=libero")
    # another segmenter over the same masks is refused (exit 2) ...
    assert main([f"dataset={dataset}", "segmenter=sim_gt", "preset=libero", "progress=false"]) == 2
    assert "overwrite=true" in capsys.readouterr().err
    # ... unless overwrite=true, which redoes every mask
    summary = _run(dataset, "segmenter=sim_gt", "preset=libero", "overwrite=true")
    assert summary.written == 2 * N and summary.skipped == 0
    meta = json.loads((dataset / "meta" / "affordance.json").read_text())
    assert meta["segmenter"] == "sim_gt"
    same = _run(dataset, "segmenter=color_prompt", "preset=libero", "threshold=40", "overwrite=true")
    assert same.written == 2 * N


# ----------------------------------------------------------------------- views and segmenters
def test_generic_views_and_view_selection(dataset):
    summary = _run(dataset, "segmenter=color_prompt", "views=image")
    assert list(summary.views) == ["image"] and summary.written == N
    assert {p.parts[-3] for p in _mask_files(dataset)} == {"image"}
    assert "affordance_mask.image" in LeRobotReader(dataset).columns()
    summary = _run(dataset, "segmenter=color_prompt", "views=wrist:observation.images.wrist_image", "mask_root=other_masks")
    assert (dataset / "other_masks" / "wrist" / "episode_000001" / "frame_000004.png").is_file()
    meta = json.loads((dataset / "meta" / "affordance.json").read_text())
    assert meta["mask_root"] == "other_masks" and meta["views"] == {"wrist": "observation.images.wrist_image"}
    assert annotate_mod.generic_views(list(CAMERAS.values())) == {"image": CAMERAS["primary"], "wrist_image": CAMERAS["wrist"]}


def test_sim_gt_end_to_end(dataset):
    summary = _run(dataset, "segmenter=sim_gt", "preset=libero")
    assert summary.written == 2 * N
    ds = SyntheticAffordanceDataset(num_samples=N, image_size=S, seed=5)
    reader = LeRobotReader(dataset)
    for v, view in enumerate(CAMERAS):
        for r, rel in enumerate(reader.column(f"affordance_mask.{view}")):
            with Image.open(dataset / "affordance_masks" / rel) as img:
                np.testing.assert_array_equal(np.asarray(img) > 0, ds[r]["masks"][v].numpy() > 0.5)


def test_sim_gt_missing_recording_fails_before_any_work(dataset, capsys):
    missing = dataset / "sim_masks" / "wrist" / "episode_000001" / "frame_000002.png"
    missing.unlink()
    assert main([f"dataset={dataset}", "segmenter=sim_gt", "preset=libero", "progress=false"]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err
    assert not _mask_files(dataset)


def test_model_segmenter_end_to_end(dataset, tmp_path):
    from affordvla.segmenters.model import ModelSegmenter, build_tiny_clipseg

    model = build_tiny_clipseg(tmp_path / "clipseg")
    summary = _run(dataset, "segmenter=model", f"model_path={model}", "preset=libero", "batch_size=3", "threshold=0.5")
    assert summary.written == 2 * N
    meta = json.loads((dataset / "meta" / "affordance.json").read_text())
    assert meta["segmenter"] == "model" and meta["segmenter_config"]["family"] == "clipseg"
    reader, seg = LeRobotReader(dataset), ModelSegmenter(model)
    frames = reader.frames(CAMERAS["primary"], range(N))
    probs = seg.probabilities(list(frames), [reader.task_of(r) for r in range(N)]).numpy()
    col = reader.column("affordance_mask.primary")
    for r in range(N):
        with Image.open(dataset / "affordance_masks" / col[r]) as img:
            got = np.asarray(img) > 0
        want = probs[r] > 0.5
        sure = np.abs(probs[r] - 0.5) > 1e-3  # batching may move values at the threshold by float noise
        np.testing.assert_array_equal(got[sure], want[sure])


# ------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["segmenter=color_prompt", "colour=red"], "unknown key 'colour'; valid keys: dataset, segmenter, views, preset"),
        (["segmenter=colour_prompt"], "segmenter='colour_prompt' is not a valid choice; valid choices: " + ", ".join(SEGMENTERS.names())),
        (["segmenter=color_prompt", "preset=droid"], "preset='droid' is not a valid choice; valid choices: libero"),
        (["segmenter=color_prompt", "views=primary"], "add preset=libero"),
        (["segmenter=color_prompt", "views=front:observation.images.front"], "observation.images.image, observation.images.wrist_image"),
        (["segmenter=color_prompt", "batch_size=zero"], "batch_size=zero: expected int"),
        (["segmenter=color_prompt", "model_path=/x"], "does not take model_path; it takes: threshold"),
        (["segmenter=model", "preset=libero"], "model_path"),
        (["segmenter=model", "model_path=/no/such/model"], "is not a directory"),
        (["segmenter=sim_gt", "threshold=0.3"], "does not take threshold"),
        (["segmenter"], "is not key=value"),
        ([], "segmenter is required"),
    ],
)
def test_bad_arguments_exit_2(dataset, capsys, args, message):
    assert main([f"dataset={dataset}", *args, "progress=false"]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not (dataset / "affordance_masks").exists()


def test_missing_dataset_exit_2(tmp_path, capsys):
    assert main([f"dataset={tmp_path / 'nope'}", "segmenter=color_prompt"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["segmenter=color_prompt"]) == 2
    assert "dataset is required" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main([f"dataset={tmp_path / 'empty'}", "segmenter=color_prompt"]) == 2
    assert "not a readable LeRobot dataset" in capsys.readouterr().err


def test_parse_args_types_and_help(capsys):
    cfg = parse_args(["dataset=/d", "segmenter=model", "threshold=0.25", "overwrite=true", "batch_size=4", "label_id=null"])
    assert cfg == AnnotateConfig(dataset="/d", segmenter="model", threshold=0.25, overwrite=True, batch_size=4)
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "overwrite" in out and "color_prompt" in out


def test_masks_load_through_the_lerobot_loader(dataset):
    """The training loader validates and reads what the annotator wrote."""
    from affordvla.config.schema import DatasetSourceConfig, ModalityConfig
    from affordvla.data.lerobot.samples import LeRobotChunkDataset, check_source

    _run(dataset, "segmenter=color_prompt", "preset=libero")
    reader = LeRobotReader(dataset)
    source = DatasetSourceConfig(root=str(dataset))
    modality = ModalityConfig(cameras=list(CAMERAS.values()), masks={"external_masks": "affordance_mask"})
    rep = check_source(reader, source, modality, list(CAMERAS), ["external_masks"], action_dim=7, state_dim=8)
    assert not rep.problems, [str(p) for p in rep.problems]
    data = LeRobotChunkDataset(reader, source, modality, list(CAMERAS), [0, 1], chunk_size=2, mask_keys=["external_masks"])
    expected = _expected_masks(dataset)
    for r in (0, 3, 7):
        item = data[r]
        assert item["mask_valid"].all()
        for v, view in enumerate(CAMERAS):
            np.testing.assert_array_equal(item["external_masks"][v].numpy() > 0.5, expected[view][r])
