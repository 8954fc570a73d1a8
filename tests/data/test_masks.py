"""Masks are read as people write them: 0/255, 0/1, bool, palette, colour and 16-bit PNGs of one
mask give that mask, in the shared reader and in the training loader; a faint mask is reported."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from PIL import Image

from affordvla.data.datamodule import build_datamodule
from affordvla.data.lerobot import LeRobotReader
from affordvla.segmenters.base import probe_mask_png, read_mask_png
from affordvla.utils.masks import read_mask
from tests.data.test_lerobot_data import lerobot_overrides, write_dataset

H, W = 32, 32


def _truth() -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[5:14, 9:20] = True
    m[20, 3] = True  # a single pixel counts too
    return m


def _palette(m: np.ndarray) -> Image.Image:
    img = Image.fromarray(m.astype(np.uint8), mode="P")
    img.putpalette([0, 0, 0, 220, 20, 60] + [0, 0, 0] * 254)  # index 1: a dark red (luminance < 128)
    return img


WRITERS = {
    "L 0/255": lambda m: Image.fromarray(m.astype(np.uint8) * 255),
    "L 0/1": lambda m: Image.fromarray(m.astype(np.uint8)),
    "1 bool": lambda m: Image.fromarray(m),
    "P palette": _palette,
    "RGB white": lambda m: Image.fromarray(np.repeat(m[..., None].astype(np.uint8) * 255, 3, axis=2)),
    "RGB red": lambda m: Image.fromarray(np.stack([m.astype(np.uint8) * 200, np.zeros_like(m, np.uint8),
                                                   np.zeros_like(m, np.uint8)], axis=2)),
    "RGBA 0/1": lambda m: Image.fromarray(np.concatenate([np.repeat(m[..., None].astype(np.uint8), 3, axis=2),
                                                         np.full((H, W, 1), 255, np.uint8)], axis=2)),
    "LA 0/255": lambda m: Image.fromarray(np.stack([m.astype(np.uint8) * 255, np.full((H, W), 255, np.uint8)], axis=2), mode="LA"),
    "I;16 0/65535": lambda m: Image.fromarray(m.astype(np.uint16) * 65535),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_every_common_way_to_write_a_mask_reads_the_same(tmp_path, kind):
    path = tmp_path / "m.png"
    WRITERS[kind](_truth()).save(path)
    assert np.array_equal(read_mask(path), _truth()), kind
    assert np.array_equal(read_mask_png(path, (H, W)), _truth())


def test_empty_masks_stay_empty_and_probe_uses_the_same_rule(tmp_path):
    for kind in ("L 0/255", "L 0/1", "1 bool"):
        p = tmp_path / f"{kind.replace(' ', '_').replace('/', '')}.png"
        WRITERS[kind](np.zeros((H, W), bool)).save(p)
        assert not read_mask(p).any()
        assert probe_mask_png(p, (H, W)) is True
        WRITERS[kind](_truth()).save(p)
        assert probe_mask_png(p, (H, W)) is False  # a 0/1 mask is not empty (it used to read as empty)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_mask(tmp_path / "none.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError, match=r"mask file .*bad.png is unreadable"):
        read_mask(bad)
    WRITERS["L 0/255"](_truth()).save(bad)
    with pytest.raises(ValueError, match="is 32x32 but the frame is 16x16"):
        read_mask(bad, (16, 16))


@pytest.mark.parametrize("kind", ["L 0/1", "P palette", "1 bool"])
def test_the_training_loader_reads_rewritten_masks_as_the_originals(compose, tmp_path, kind):
    """Every mask file of a dataset rewritten in another encoding: the loader's masks do not change."""
    root = write_dataset(tmp_path / "ds")
    cfg = compose(*lerobot_overrides(root), "data.val_fraction=0", "data.image_size=null")
    before = [build_datamodule(cfg.data, cfg.action_head)._datasets()[0][0][i] for i in range(3)]
    n = 0
    for png in sorted((root / "affordance_masks").rglob("*.png")):
        m = np.asarray(Image.open(png)) > 127
        WRITERS[kind](m).save(png)
        n += 1
    assert n > 10
    after = [build_datamodule(cfg.data, cfg.action_head)._datasets()[0][0][i] for i in range(3)]
    for a, b in zip(before, after):
        assert torch.equal(a["masks"], b["masks"]) and a["masks"].sum() > 0


def test_a_faint_mask_is_reported_not_silently_empty(compose, tmp_path, caplog):
    root = write_dataset(tmp_path / "ds")
    cfg = compose(*lerobot_overrides(root), "data.val_fraction=0", "data.image_size=null")
    train = build_datamodule(cfg.data, cfg.action_head)._datasets()[0][0]
    row = int(train[0]["index"])
    rel = LeRobotReader(root).column("affordance_mask.primary")[row]
    path = root / "affordance_masks" / rel
    Image.fromarray(_truth().astype(np.uint8) * 100).save(path)  # marks, but none above 127
    with caplog.at_level(logging.WARNING, logger="affordvla.data"):
        item = train[0]
    assert item["masks"][0].sum() == 0
    assert any("reads as empty but has" in r.getMessage() and str(path) in r.getMessage() for r in caplog.records)
