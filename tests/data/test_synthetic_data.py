"""Tests for the synthetic affordance dataset, the colour-prompt segmenter and batch collation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from affordvla.data.batch import collate_batch
from affordvla.data.synthetic import GRIPPER_COLOR, MAX_STEP, SyntheticAffordanceDataset
from affordvla.segmenters.color import PALETTE, ColorPromptSegmenter

S = 64
KEYS = {"images", "instruction", "state", "actions", "action_mask", "masks", "external_masks", "mask_valid", "index"}


@pytest.fixture(scope="module")
def ds() -> SyntheticAffordanceDataset:
    return SyntheticAffordanceDataset(num_samples=200, image_size=S, seed=3)


@pytest.fixture(scope="module")
def samples(ds) -> list[dict]:
    return [ds[i] for i in range(100)]


def _named_color(instruction: str) -> str:
    return ColorPromptSegmenter().color_from_instruction(instruction)


def _marker_pixels(image_chw: torch.Tensor) -> np.ndarray:
    """Bool [S, S]: pixels painted with the gripper-marker colour."""
    hwc = image_chw.permute(1, 2, 0).numpy().astype(np.int32)
    return np.all(hwc == np.asarray(GRIPPER_COLOR), axis=-1)


def _centroid(mask: np.ndarray) -> tuple[float, float]:
    """Mask centroid (x right, y down) in [-1, 1] image coordinates of pixel centres."""
    rows, cols = np.nonzero(mask)
    size = mask.shape[0]
    return float(((cols + 0.5) / size * 2 - 1).mean()), float(((rows + 0.5) / size * 2 - 1).mean())


def test_determinism():
    a = SyntheticAffordanceDataset(num_samples=20, seed=5)
    b = SyntheticAffordanceDataset(num_samples=20, seed=5)
    later = b[7]
    _ = [b[i] for i in (3, 0, 19)]  # access order must not matter
    first = a[7]
    for key in KEYS - {"instruction"}:
        assert torch.equal(first[key], later[key]), key
        assert torch.equal(first[key], b[7][key]), key
    assert first["instruction"] == later["instruction"]
    assert not torch.equal(a[7]["images"], a[8]["images"])
    other_seed = SyntheticAffordanceDataset(num_samples=20, seed=6)
    assert not torch.equal(a[7]["images"], other_seed[7]["images"])
    # the scene is independent of the episode-end setting
    c = SyntheticAffordanceDataset(num_samples=20, seed=5, episode_end_prob=1.0)
    assert torch.equal(c[7]["images"], first["images"])
    assert torch.equal(c[7]["actions"][0], first["actions"][0])


def test_shapes_dtypes_keys(ds, samples):
    for item in samples[:50]:
        assert set(item) == KEYS
        assert item["images"].dtype == torch.uint8 and item["images"].shape == (2, 3, S, S)
        assert isinstance(item["instruction"], str)
        assert item["state"].dtype == torch.float32 and item["state"].shape == (8,)
        assert item["actions"].dtype == torch.float32 and item["actions"].shape == (8, 7)
        assert item["action_mask"].dtype == torch.bool and item["action_mask"].shape == (8,)
        for key in ("masks", "external_masks"):
            assert item[key].dtype == torch.float32 and item[key].shape == (2, S, S)
            assert set(torch.unique(item[key]).tolist()) <= {0.0, 1.0}
        assert item["mask_valid"].dtype == torch.bool and item["mask_valid"].shape == (2,) and item["mask_valid"].all()
        assert item["index"].dtype == torch.int64 and item["index"].ndim == 0
        assert item["masks"][0].sum() > 0
        assert item["actions"].abs().max() <= 1.0
        assert set(item["actions"][:, -1].tolist()) <= {-1.0, 1.0}
        assert torch.all(item["actions"][:, 3:-1] == 0)
        assert item["state"][3].item() in (0.0, 1.0) and torch.all(item["state"][4:] == 0)
        assert -1 <= item["state"][0] <= 1 and -1 <= item["state"][1] <= 1 and 0 <= item["state"][2] <= 1
    assert ds.has_masks is True
    assert ds.view_names == ("primary", "wrist")
    assert (ds.action_dim, ds.state_dim, ds.chunk_size) == (7, 8, 8)
    assert samples[-1]["index"].item() == 99


def test_other_configs_and_validation():
    d = SyntheticAffordanceDataset(num_samples=4, image_size=32, num_views=4, chunk_size=5, action_dim=4, state_dim=4, num_objects=6)
    item = d[-1]
    assert item["index"].item() == 3
    assert item["images"].shape == (4, 3, 32, 32) and item["masks"].shape == (4, 32, 32)
    assert item["actions"].shape == (5, 4) and item["state"].shape == (4,)
    assert d.view_names == ("primary", "wrist", "crop_x1.5", "crop_x2.25")
    with pytest.raises(IndexError):
        d[4]
    for bad in ({"state_dim": 3}, {"action_dim": 3}, {"num_views": 0}, {"num_objects": 0}):
        with pytest.raises(ValueError):
            SyntheticAffordanceDataset(num_samples=1, **bad)


def test_mask_matches_named_colour(samples):
    for item in samples[:50]:
        color = np.asarray(PALETTE[_named_color(item["instruction"])], dtype=np.float64)
        mask = item["masks"][0].numpy() > 0
        visible = mask & ~_marker_pixels(item["images"][0])
        assert visible.sum() >= 0.5 * mask.sum()
        pixels = item["images"][0].permute(1, 2, 0).numpy()[visible].astype(np.float64)
        assert np.linalg.norm(pixels.mean(0) - color) < 25.0, item["instruction"]
        # the named colour is the nearest palette entry to the masked pixels
        nearest = min(PALETTE, key=lambda n: np.linalg.norm(pixels.mean(0) - np.asarray(PALETTE[n])))
        assert nearest == _named_color(item["instruction"])
        # the wrist mask is the same object: where non-empty, its pixels have the same colour
        wrist = item["masks"][1].numpy() > 0
        if wrist.sum() > 0:
            wrist_px = item["images"][1].permute(1, 2, 0).numpy()[wrist].astype(np.float64)
            assert np.linalg.norm(wrist_px.mean(0) - color) < 25.0


def test_external_mask_superset(samples):
    strictly_larger = 0
    for item in samples[:50]:
        for v in range(2):
            gt = item["masks"][v].numpy() > 0
            ext = item["external_masks"][v].numpy() > 0
            missed = gt & ~ext
            # the segmenter only misses target pixels hidden under the gripper marker
            assert np.all(_marker_pixels(item["images"][v])[missed])
        gt0 = item["masks"][0].numpy() > 0
        ext0 = item["external_masks"][0].numpy() > 0
        strictly_larger += int((ext0 & ~gt0).sum() > 0)
    assert strictly_larger >= 25  # a same-colour distractor is in every 3-object scene


def test_segmenter_api():
    seg = ColorPromptSegmenter()
    image = np.zeros((4, 5, 3), dtype=np.uint8)
    image[1, 2] = PALETTE["blue"]
    image[3, 0] = PALETTE["red"]
    out = seg(image, "Grasp the BLUE circle")
    assert out.dtype == np.float32 and out.shape == (4, 5)
    assert out.sum() == 1 and out[1, 2] == 1
    out_t = seg(torch.from_numpy(image).permute(2, 0, 1), "pick up the red square")
    assert isinstance(out_t, torch.Tensor) and out_t.shape == (4, 5) and out_t[3, 0] == 1 and out_t.sum() == 1
    with pytest.raises(ValueError, match="the shiny thing"):
        seg(image, "pick up the shiny thing")


def test_actions_point_to_target(samples):
    agree = 0
    for item in samples:
        tx, ty = _centroid(item["masks"][0].numpy() > 0)
        gx, gy = item["state"][0].item(), item["state"][1].item()
        ax, ay = item["actions"][0, 0].item(), item["actions"][0, 1].item()
        agree += int(np.sign(ax) == np.sign(tx - gx) and np.sign(ay) == np.sign(ty - gy))
    assert agree >= 95


def test_actions_integrate_towards_target(samples):
    """Summing the (unnormalised) xy deltas of a long chunk lands near the target centroid."""
    d = SyntheticAffordanceDataset(num_samples=20, chunk_size=24, episode_end_prob=0.0, seed=3)
    for i in range(20):
        item = d[i]
        tx, ty = _centroid(item["masks"][0].numpy() > 0)
        end = item["state"][:2].numpy() + MAX_STEP * item["actions"][:, :2].sum(0).numpy()
        assert np.linalg.norm(end - np.array([tx, ty])) < 0.05
        assert item["actions"][-1, -1] == 1.0  # closed at the target


def test_episode_end_padding():
    d = SyntheticAffordanceDataset(num_samples=40, episode_end_prob=1.0, seed=1)
    for i in range(40):
        item = d[i]
        mask = item["action_mask"]
        valid = int(mask.sum())
        assert 1 <= valid <= 7
        assert mask[:valid].all() and not mask[valid:].any()
        assert torch.equal(item["actions"][valid:], item["actions"][valid - 1].expand(8 - valid, 7))
    full = SyntheticAffordanceDataset(num_samples=10, episode_end_prob=0.0)
    assert all(full[i]["action_mask"].all() for i in range(10))


def test_stats(ds):
    a, s = ds.action_stats(), ds.state_stats()
    for stats, dim in ((a, 7), (s, 8)):
        assert set(stats) == {"min", "max", "mean", "std"}
        for v in stats.values():
            assert isinstance(v, np.ndarray) and v.dtype == np.float32 and v.shape == (dim,)
        assert np.all(stats["min"] <= stats["mean"]) and np.all(stats["mean"] <= stats["max"])
    assert a["min"].min() >= -1 and a["max"].max() <= 1 and a["std"][0] > 0.1
    assert s["std"][0] > 0.3 and s["std"][4] == 0


def test_collate(samples):
    batch = collate_batch(samples[:4])
    assert batch["images"].shape == (4, 2, 3, S, S) and batch["images"].dtype == torch.uint8
    assert batch["masks"].shape == (4, 2, S, S)
    assert batch["actions"].shape == (4, 8, 7) and batch["action_mask"].shape == (4, 8)
    assert batch["index"].tolist() == [0, 1, 2, 3]
    assert batch["instruction"] == [s["instruction"] for s in samples[:4]]

    no_masks = [{k: v for k, v in s.items() if k not in ("masks", "external_masks")} for s in samples[:3]]
    assert "masks" not in collate_batch(no_masks)
    with pytest.raises(ValueError, match="masks"):
        collate_batch([samples[0], no_masks[1]])

    bad = dict(samples[1])
    bad["state"] = torch.zeros(9)
    with pytest.raises(ValueError, match=r"'state'.*\(9,\).*\(8,\)"):
        collate_batch([samples[0], bad])
    with pytest.raises(ValueError):
        collate_batch([])


def test_dataloader_workers_agree():
    d = SyntheticAffordanceDataset(num_samples=8, seed=2)
    loader = torch.utils.data.DataLoader(d, batch_size=4, num_workers=2, collate_fn=collate_batch)
    batches = list(loader)
    for b, batch in enumerate(batches):
        for j in range(4):
            assert torch.equal(batch["images"][j], d[4 * b + j]["images"])
