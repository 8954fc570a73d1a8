"""LeRobot datasets as training data: chunks, splits, mixtures, masks, stats, validation, fit."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from affordvla.errors import ConfigError
from affordvla.training.checks import check_fit_config
from affordvla.data.batch import Collated, collate_batch
from affordvla.data.datamodule import build_datamodule
from affordvla.data.lerobot import DatasetFormatError, LeRobotReader, LeRobotWriter, add_string_columns
from affordvla.data.lerobot.samples import split_episodes
from affordvla.data.synthetic_lerobot import LIBERO_CAMERAS as CAMERAS, write_synthetic_lerobot

ROOT = Path(__file__).resolve().parents[2]
LENGTHS = (5, 7, 4)
S = 32


def write_dataset(root: Path, lengths=LENGTHS, seed: int = 0, masks: bool = True, task_prefix: str = "") -> Path:
    return write_synthetic_lerobot(root, episode_lengths=lengths, image_size=S, seed=seed, masks=masks, task_prefix=task_prefix)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("lerobot") / "ds")


def lerobot_overrides(*roots: Path, weights=None) -> list[str]:
    srcs = ", ".join(f"{{root: '{r}', weight: {w}}}" for r, w in zip(roots, weights or [1.0] * len(roots)))
    return [
        "data=lerobot",
        f"data.sources=[{srcs}]",
        f"data.modality.cameras=[{CAMERAS['primary']},{CAMERAS['wrist']}]",
        "data.batch_size=2",
        "data.val_batch_size=2",
        "data.val_fraction=0.34",
        "data.image_size=64",
    ]


def test_chunks_stop_at_the_episode_end(compose, dataset):
    cfg = compose(*lerobot_overrides(dataset), "data.val_fraction=0")
    check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    dm.check_data()
    train, _ = dm._datasets()
    ds = train[0]
    reader = LeRobotReader(dataset)
    actions = reader.column("action")
    last0 = LENGTHS[0] - 1  # last row of episode 0
    item = ds[int(np.flatnonzero(ds.rows == last0)[0])]
    assert item["action_mask"].tolist() == [True] + [False] * 7
    assert torch.allclose(item["actions"], torch.from_numpy(actions[last0]).expand(8, 7))  # padded with the last valid
    assert not torch.allclose(item["actions"][1], torch.from_numpy(actions[LENGTHS[0]]))  # not the next episode's
    first1 = LENGTHS[0]
    item = ds[int(np.flatnonzero(ds.rows == first1)[0])]
    assert item["action_mask"].sum() == min(LENGTHS[1], 8)
    assert torch.allclose(item["actions"][: LENGTHS[1]], torch.from_numpy(actions[first1 : first1 + LENGTHS[1]]))
    assert item["images"].shape == (2, 3, 64, 64) and item["images"].dtype == torch.uint8
    assert item["masks"].shape == (2, 64, 64) and set(item["masks"].unique().tolist()) <= {0.0, 1.0}
    assert item["instruction"] == reader.task_of(first1)


def test_masks_come_back_with_their_frames(compose, dataset):
    cfg = compose(*lerobot_overrides(dataset), "data.val_fraction=0", "data.image_size=null")
    dm = build_datamodule(cfg.data, cfg.action_head)
    train, _ = dm._datasets()
    item = train[0][3]
    row = int(item["index"])
    rel = LeRobotReader(dataset).column("affordance_mask.wrist")[row]
    png = np.asarray(Image.open(dataset / "affordance_masks" / rel)) > 127
    assert torch.equal(item["masks"][1].bool(), torch.from_numpy(png))
    assert item["mask_valid"].all()


def test_split_is_by_episode_seeded_and_disjoint():
    train, val = split_episodes(range(10), 0.2, seed=3)
    assert len(val) == 2 and not set(train) & set(val) and sorted(train + val) == list(range(10))
    assert split_episodes(range(10), 0.2, seed=3) == (train, val)
    assert split_episodes(range(10), 0.2, seed=4) != (train, val)
    assert split_episodes([0], 0.5, seed=0) == ([0], [])


def test_mixture_draws_by_weight(compose, dataset, tmp_path):
    other = write_dataset(tmp_path / "other", lengths=(6, 6), seed=1, task_prefix="B: ")
    cfg = compose(*lerobot_overrides(dataset, other, weights=[1.0, 3.0]), "data.val_fraction=0", "data.batch_size=8")
    dm = build_datamodule(cfg.data, cfg.action_head)
    texts = []
    for _ in range(12):
        for batch in dm.train_dataloader():
            texts += batch["instruction"]
    share_b = np.mean([t.startswith("B: ") for t in texts])
    assert 0.65 < share_b < 0.85, share_b  # weight 3 of 4


def test_stats_from_meta_or_computed(compose, dataset):
    cfg = compose(*lerobot_overrides(dataset), "data.val_fraction=0", "data.normalization.stats=compute")
    dm = build_datamodule(cfg.data, cfg.action_head)
    state = LeRobotReader(dataset).column("observation.state")
    computed = dm.stats()["state"]
    assert np.allclose(computed["min"], state.min(0), atol=1e-6) and np.allclose(computed["max"], state.max(0), atol=1e-6)
    meta = json.loads((dataset / "meta" / "stats.json").read_text())["observation.state"]
    cfg = compose(*lerobot_overrides(dataset), "data.val_fraction=0", "data.normalization.stats=meta")
    from_meta = build_datamodule(cfg.data, cfg.action_head).stats()["state"]
    assert np.allclose(from_meta["min"], np.ravel(meta["min"])) and np.allclose(from_meta["max"], np.ravel(meta["max"]))


def test_fit_trains_on_a_lerobot_dataset(compose, dataset, tmp_path):
    from affordvla.inference.checkpoint import read_checkpoint
    from affordvla.training.fit import run

    cfg = compose(*lerobot_overrides(dataset), "trainer.max_steps=3", "trainer.val_check_interval=3", "logger=none")
    result = run(cfg, tmp_path)
    assert np.isfinite(result["metrics"]["train/loss_act"]) and np.isfinite(result["metrics"]["val/loss_aff"])
    meta = read_checkpoint(result["checkpoint"])["affordvla"]
    assert meta["config"]["data"]["sources"][0]["root"] == str(dataset)
    assert len(meta["norm_stats"]["action"]["min"]) == 7


# ------------------------------------------------------------------------------------ bad input


def _expect(compose, root: Path, needle: str, *extra: str):
    cfg = compose(*lerobot_overrides(root), *extra)
    dm = build_datamodule(cfg.data, cfg.action_head)
    with pytest.raises(DatasetFormatError) as err:
        dm.check_data()
    assert needle in str(err.value), str(err.value)
    return str(err.value)


def test_missing_mask_column_points_to_annotate(compose, tmp_path):
    root = write_dataset(tmp_path / "nomask", masks=False)
    msg = _expect(compose, root, "mask column 'affordance_mask.primary'")
    assert "python -m affordvla.annotate" in msg


def test_missing_and_wrong_size_masks_name_file_episode_frame(compose, tmp_path):
    root = write_dataset(tmp_path / "bad")
    (root / "affordance_masks" / "primary" / "episode_000001" / "frame_000002.png").unlink()
    Image.fromarray(np.zeros((10, 12), np.uint8)).save(root / "affordance_masks" / "wrist" / "episode_000002" / "frame_000000.png")
    (root / "affordance_masks" / "primary" / "episode_000000" / "frame_000001.png").write_bytes(b"not a png")
    msg = _expect(compose, root, "mask file is missing")
    assert "episode_000001/frame_000002.png" in msg and "episode 1, frame 2" in msg
    assert "mask file is unreadable" in msg and "episode 0, frame 1" in msg
    assert "mask is 10x12 but the frame is 32x32" in msg and "episode 2, frame 0" in msg


def test_nan_state_is_reported_and_can_be_skipped(compose, tmp_path, caplog):
    import pyarrow.parquet as pq

    root = write_dataset(tmp_path / "nan")
    files = sorted((root / "data").rglob("*.parquet"))
    table = pq.read_table(files[0])
    states = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float32)
    states[6, 2] = np.nan  # episode 1, frame 1
    import pyarrow as pa

    col = pa.array(list(states), type=table.schema.field("observation.state").type)
    pq.write_table(table.set_column(table.schema.get_field_index("observation.state"), "observation.state", col), files[0])
    msg = _expect(compose, root, "observation.state has NaN/inf")
    assert "episode 1, frame 1" in msg and "data.skip_bad_frames=true" in msg
    cfg = compose(*lerobot_overrides(root), "data.skip_bad_frames=true", "data.val_fraction=0")
    dm = build_datamodule(cfg.data, cfg.action_head)
    with caplog.at_level(logging.WARNING, logger="affordvla.data"):
        dm.check_data()
    assert "skipping 1 bad frames" in caplog.text
    assert len(dm._datasets()[0][0]) == sum(LENGTHS) - 1


def test_dims_that_disagree_with_the_config_are_reported(compose, dataset):
    _expect(compose, dataset, "'action' has 7 dims but action_head.action_dim=6", "action_head.action_dim=6")


def test_missing_state_column_is_reported(compose, dataset):
    _expect(compose, dataset, "column 'observation.joints' is missing", "data.modality.state=observation.joints")


def test_unknown_camera_is_reported(compose, dataset):
    _expect(compose, dataset, "camera 'observation.images.top' (view 'wrist') is not in the dataset",
            "data.modality.cameras=[observation.images.image,observation.images.top]")


def test_config_level_checks(compose, dataset, tmp_path):
    cfg = compose("data=lerobot")
    with pytest.raises(ConfigError, match="needs data.sources"):
        check_fit_config(cfg)
    cfg = compose(*lerobot_overrides(tmp_path / "nowhere"))
    with pytest.raises(ConfigError, match="is not a directory"):
        check_fit_config(cfg)
    cfg = compose(*lerobot_overrides(dataset), "data.modality.cameras=[observation.images.image]")
    with pytest.raises(ConfigError, match="must list one camera feature key per view"):
        check_fit_config(cfg)


def test_validate_cli(dataset, tmp_path):
    args = [sys.executable, "-m", "affordvla.validate", *lerobot_overrides(dataset)]
    ok = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert ok.returncode == 0, ok.stderr
    assert "data ok" in ok.stdout and "3 episodes" in ok.stdout
    bad = subprocess.run(args + ["action_head.action_dim=5"], capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert bad.returncode == 2 and "action_head.action_dim=5" in bad.stderr


# ------------------------------------------------------------------------------------ convert


def test_convert_episode_folders(tmp_path):
    import h5py

    from affordvla.data.convert import main

    src = tmp_path / "raw"
    rng = np.random.default_rng(0)
    for e, n in enumerate((4, 6)):
        ep = src / f"ep{e}"
        ep.mkdir(parents=True)
        with h5py.File(ep / "data.hdf5", "w") as f:
            f["state"] = rng.normal(size=(n, 8)).astype(np.float32)
            f["action"] = rng.normal(size=(n, 7)).astype(np.float32)
            f.attrs["language_instruction"] = f"task {e}"
        for cam in ("agentview", "wrist"):
            (ep / "images" / cam).mkdir(parents=True)
            for t in range(n):
                Image.fromarray(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)).save(ep / "images" / cam / f"{t:04d}.png")
    assert main([f"src={src}", f"out={tmp_path / 'out'}", "codec=h264"]) == 0
    reader = LeRobotReader(tmp_path / "out")
    assert reader.num_episodes == 2 and reader.num_frames == 10
    assert sorted(reader.camera_keys) == ["observation.images.agentview", "observation.images.wrist"]
    with h5py.File(src / "ep1" / "data.hdf5") as f:
        assert np.allclose(reader.column("action")[4:], f["action"][()])
    assert reader.task_of(5) == "task 1"
    assert main([f"src={src}", f"out={tmp_path / 'out'}"]) == 2  # exists, no overwrite
    (src / "ep1" / "images" / "wrist" / "0003.png").unlink()
    assert main([f"src={src}", f"out={tmp_path / 'out2'}"]) == 2
    assert not (tmp_path / "out2").exists()  # nothing written on a bad input


def test_video_shorter_than_its_frame_table_is_reported(compose, tmp_path):
    from affordvla.data.lerobot import encode_video

    root = write_dataset(tmp_path / "short")
    reader = LeRobotReader(root)
    key = CAMERAS["wrist"]
    path = reader.video_path(key, 0)
    frames = reader.frames(key, range(reader.num_frames))
    reader.close()
    encode_video(frames[:-3], path, fps=10, codec="h264")  # the last episode loses 3 frames
    msg = _expect(compose, root, "3 of 4 frames have no video frame")
    assert "episode 2" in msg and str(path) in msg


def test_skipped_bad_action_frames_end_the_chunks_before_them(compose, tmp_path):
    """With skip_bad_frames, no sample's chunk may reach a NaN action of a skipped frame."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = write_dataset(tmp_path / "nan_action")
    f = sorted((root / "data").rglob("*.parquet"))[0]
    table = pq.read_table(f)
    actions = np.stack(table.column("action").to_numpy(zero_copy_only=False)).astype(np.float32)
    actions[7, 0] = np.nan  # episode 1, frame 2
    col = pa.array(list(actions), type=table.schema.field("action").type)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", col), f)
    cfg = compose(*lerobot_overrides(root), "data.skip_bad_frames=true", "data.val_fraction=0")
    dm = build_datamodule(cfg.data, cfg.action_head)
    ds = dm._datasets()[0][0]
    for i in range(len(ds)):
        item = ds[i]
        assert torch.isfinite(item["actions"][item["action_mask"]]).all(), int(item["index"])
    item = ds[int(np.flatnonzero(ds.rows == 6)[0])]  # the frame just before the bad one
    assert item["action_mask"].tolist() == [True] + [False] * 7


def test_masks_and_images_stay_aligned_when_resized(compose, dataset):
    """nearest-exact mask resizing keeps the mask's centroid on the object in the resized image."""
    cfg = compose(*lerobot_overrides(dataset), "data.val_fraction=0", "data.image_size=72")
    ds = build_datamodule(cfg.data, cfg.action_head)._datasets()[0][0]
    item = ds[0]
    m = item["masks"][0]
    ys, xs = torch.nonzero(m, as_tuple=True)
    assert len(ys) > 0
    pix = item["images"][0].float()[:, ys, xs].mean(1)  # colour under the mask: the object's, not the table's
    ring = item["images"][0].float().mean((1, 2))
    assert (pix - ring).abs().max() > 20


def test_empty_episodes_are_refused_when_written_and_reported_when_read(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    writer = LeRobotWriter(tmp_path / "w", fps=10, features={"action": {"dtype": "float32", "shape": [2], "names": None}})
    with pytest.raises(DatasetFormatError, match="without frames"):
        writer.save_episode()
    root = write_dataset(tmp_path / "empty", masks=False)
    f = sorted((root / "meta" / "episodes").rglob("*.parquet"))[0]
    t = pq.read_table(f)
    lengths = t.column("length").to_pylist()
    lengths[1] = 0
    t = t.set_column(t.schema.get_field_index("length"), "length", pa.array(lengths, type=t.schema.field("length").type))
    pq.write_table(t, f)
    with pytest.raises(DatasetFormatError, match="episode 1: .* says length 0"):
        LeRobotReader(root)


def _all_items(ds):
    return [ds[i] for i in range(len(ds))]


def _assert_items_equal(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), (k, int(x["index"]))
            else:
                assert x[k] == y[k], k


@pytest.mark.parametrize("image_size", ["64", "null"])
def test_memory_cache_serves_exactly_the_decoded_items(compose, dataset, image_size, caplog):
    """data.cache=memory: every item of both splits (frames, masks, validity, chunks) equals the
    uncached path's, with a frame excluded by skip_bad_frames still excluded."""
    base = [*lerobot_overrides(dataset), f"data.image_size={image_size}"]
    plain = build_datamodule(compose(*base).data, compose(*base).action_head)
    cached_cfg = compose(*base, "data.cache=memory")
    cached = build_datamodule(cached_cfg.data, cached_cfg.action_head)
    with caplog.at_level(logging.INFO, logger="affordvla.data"):
        (ptr, pva), (ctr, cva) = plain._datasets(), cached._datasets()
    assert "data.cache=memory" in caplog.text and cached.cache_info["frames"] == sum(LENGTHS)
    assert all(ds.cached for ds in ctr + cva) and not any(ds.cached for ds in ptr + pva)
    for p, c in zip(ptr + pva, ctr + cva):
        _assert_items_equal(_all_items(p), _all_items(c))
    # the loader's batches are the same too (same sampler order), every key: the cached loader
    # gathers each batch whole (__getitems__), the plain one collates the samples one by one
    n = 0
    for bp, bc in zip(plain.train_dataloader(), cached.train_dataloader()):
        _assert_items_equal([bp], [bc])
        n += 1
    assert n == len(plain.train_dataloader()) > 0


@pytest.mark.parametrize("chunk", [1, 4, 30])
def test_cached_batches_gathered_whole_equal_the_collated_samples(compose, dataset, chunk):
    """__getitems__ on the cache: any indices (repeats, episode ends whose chunks are padded with
    the last action, a chunk longer than an episode) give exactly the collated samples' batch."""
    cfg = compose(*lerobot_overrides(dataset), "data.cache=memory", f"action_head.chunk_size={chunk}")
    dm = build_datamodule(cfg.data, cfg.action_head)
    ds = dm._datasets()[0][0]
    assert ds.cached
    ends = [i for i in range(len(ds)) if ds.episode_end[i] - ds.rows[i] <= chunk]  # chunks that are padded
    indices = [0, len(ds) - 1, *ends[:5], 3, 3, *np.random.default_rng(0).permutation(len(ds))[:7].tolist()]
    got = ds.__getitems__(indices)
    assert len(got) == 1 and isinstance(got[0], Collated)
    _assert_items_equal([collate_batch(got)], [collate_batch([ds[i] for i in indices])])
    assert bool((~collate_batch(got)["action_mask"]).any()) == (chunk > 1)
    # in torch's own 64-byte-aligned memory, as stacked samples are (a GEMM may round differently on
    # a differently aligned input: numpy-backed tensors changed the training run's weights)
    assert all(t.data_ptr() % 64 == 0 for t in got[0].values() if isinstance(t, torch.Tensor))
    with pytest.raises(IndexError, match="out of range"):
        ds.__getitems__([0, len(ds)])
    # uncached: the samples one by one, collated as before
    plain = build_datamodule(compose(*lerobot_overrides(dataset)).data, cfg.action_head)._datasets()[0][0]
    assert not plain.cached and len(plain.__getitems__([0, 1])) == 2


def test_memory_cache_over_budget_decodes_per_sample(compose, dataset, caplog):
    cfg = compose(*lerobot_overrides(dataset), "data.cache=memory", "data.cache_max_gb=0.000001")
    dm = build_datamodule(cfg.data, cfg.action_head)
    with caplog.at_level(logging.WARNING, logger="affordvla.data"):
        train, _ = dm._datasets()
    assert "data.cache_max_gb" in caplog.text and not train[0].cached
    assert train[0][0]["images"].shape == (2, 3, 64, 64)


def test_memory_cache_keeps_skipped_frames_out(compose, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = write_dataset(tmp_path / "nan")
    f = sorted((root / "data").rglob("*.parquet"))[0]
    table = pq.read_table(f)
    states = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float32)
    states[6, 2] = np.nan
    col = pa.array(list(states), type=table.schema.field("observation.state").type)
    pq.write_table(table.set_column(table.schema.get_field_index("observation.state"), "observation.state", col), f)
    over = [*lerobot_overrides(root), "data.skip_bad_frames=true", "data.val_fraction=0"]
    plain = build_datamodule(compose(*over).data, compose(*over).action_head)
    cached = build_datamodule(compose(*over, "data.cache=memory").data, compose(*over).action_head)
    plain.check_data()
    cached.check_data()
    p, c = plain._datasets()[0][0], cached._datasets()[0][0]
    assert len(c) == sum(LENGTHS) - 1 and 6 not in c.rows.tolist()
    _assert_items_equal(_all_items(p), _all_items(c))


def test_cache_option_is_checked(compose, dataset):
    with pytest.raises(ConfigError, match="data.cache"):
        check_fit_config(compose(*lerobot_overrides(dataset), "data.cache=disk"))
