"""The segmenter interface: registry conformance, sim_gt recordings, local CLIPSeg / semantic models."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from affordvla.data.synthetic import SyntheticAffordanceDataset
from affordvla.segmenters import SEGMENTERS, ColorPrompt, FrameContext, Segmenter, build_segmenter
from affordvla.segmenters.base import mask_relpath, probe_mask_png, read_mask_png, write_mask_png
from affordvla.segmenters.color import ColorPromptSegmenter
from affordvla.segmenters.model import ModelSegmenter, build_tiny_clipseg, mean_iou, train_tiny_clipseg
from affordvla.segmenters.sim_gt import SimGTSegmenter, sim_mask_path, write_sim_mask

S = 64


@pytest.fixture(scope="module")
def ds() -> SyntheticAffordanceDataset:
    return SyntheticAffordanceDataset(num_samples=8, image_size=S, seed=11)


@pytest.fixture(scope="module")
def tiny_clipseg(tmp_path_factory):
    return build_tiny_clipseg(tmp_path_factory.mktemp("clipseg") / "tiny", seed=0)


@pytest.fixture(scope="module")
def tiny_segformer(tmp_path_factory):
    from transformers import SegformerConfig, SegformerForSemanticSegmentation, SegformerImageProcessor

    labels = {0: "background", 1: "table", 2: "target"}
    config = SegformerConfig(
        num_encoder_blocks=2, hidden_sizes=[8, 16], depths=[1, 1], num_attention_heads=[1, 1], sr_ratios=[2, 1],
        patch_sizes=[7, 3], strides=[4, 2], mlp_ratios=[2, 2], decoder_hidden_size=16,
        num_labels=3, id2label=labels, label2id={v: k for k, v in labels.items()},
    )
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("segformer") / "tiny"
    SegformerForSemanticSegmentation(config).save_pretrained(path)
    SegformerImageProcessor(size={"height": 32, "width": 32}).save_pretrained(path)
    return path


def _image(ds, i: int = 0, view: int = 0) -> np.ndarray:
    return ds[i]["images"][view].permute(1, 2, 0).numpy()


def _context(root, i: int = 0, view: str = "primary", key: str = "observation.images.image") -> FrameContext:
    return FrameContext(root=root, camera_key=key, view=view, episode=0, frame_index=i, row=i)


@pytest.fixture
def segmenter_for(tmp_path, ds, tiny_clipseg):
    """name -> (segmenter, frames, instructions, contexts) ready to run."""

    def make(name: str):
        frames = [_image(ds, i) for i in range(3)]
        texts = [ds[i]["instruction"] for i in range(3)]
        contexts = [_context(tmp_path, i) for i in range(3)]
        if name == "sim_gt":
            for i in range(3):
                write_sim_mask(tmp_path, "primary", 0, i, ds[i]["masks"][0].numpy())
        options = {"model_path": str(tiny_clipseg)} if name == "model" else {}
        return build_segmenter(name, **options), frames, texts, contexts

    return make


# ------------------------------------------------------------------------------ interface
def test_registry_keeps_color_prompt_and_lists_all():
    assert {"color_prompt", "sim_gt", "model"} <= set(SEGMENTERS.names())
    with pytest.raises(KeyError, match="color_prompt"):
        SEGMENTERS.get("colour_prompt")


@pytest.mark.parametrize("name", SEGMENTERS.names())
def test_interface_conformance(name, segmenter_for):
    cls = SEGMENTERS.get(name)
    assert issubclass(cls, Segmenter) and cls.name == name
    seg, frames, texts, contexts = segmenter_for(name)
    assert isinstance(seg, Segmenter) and isinstance(seg.prompted, bool)
    json.dumps(seg.config())  # recorded in affordance.json
    seg.preflight(contexts, texts)
    singles = [np.asarray(seg(f, t, context=c)) for f, t, c in zip(frames, texts, contexts)]
    batch = [np.asarray(m) for m in seg.segment_batch(np.stack(frames), texts, contexts)]
    for single, batched in zip(singles, batch):
        assert single.shape == (S, S) and batched.shape == (S, S)
        assert single.dtype == bool or np.issubdtype(single.dtype, np.floating)
        assert set(np.unique(single).tolist()) <= {0, 1}
        # batching may flip a model's pixels sitting exactly at the threshold (float noise)
        assert np.mean(single.astype(bool) != batched.astype(bool)) < 0.01
    with pytest.raises(ValueError, match="does not take no_such_option"):
        cls.from_options(no_such_option=1)


def test_mask_png_roundtrip(tmp_path):
    mask = np.zeros((5, 7), dtype=bool)
    mask[1:3, 2:6] = True
    path = tmp_path / mask_relpath("primary", 3, 12)
    assert path.as_posix().endswith("primary/episode_000003/frame_000012.png")
    write_mask_png(path, mask)
    from PIL import Image

    with Image.open(path) as img:
        assert img.mode == "L" and img.size == (7, 5)
        assert set(np.unique(np.asarray(img)).tolist()) == {0, 255}
    np.testing.assert_array_equal(read_mask_png(path, (5, 7)), mask)
    with pytest.raises(ValueError, match="5x7"):
        read_mask_png(path, (7, 5))
    assert not list(tmp_path.rglob("*.tmp"))
    assert probe_mask_png(path, (5, 7)) is False  # valid, not empty
    write_mask_png(tmp_path / "empty.png", np.zeros((5, 7)))
    assert probe_mask_png(tmp_path / "empty.png", (5, 7)) is True
    assert probe_mask_png(path, (7, 5)) is None  # wrong size
    (tmp_path / "bad.png").write_bytes(path.read_bytes()[:40])  # truncated
    assert probe_mask_png(tmp_path / "bad.png", (5, 7)) is None
    assert probe_mask_png(tmp_path / "missing.png", (5, 7)) is None


# --------------------------------------------------------------------------- color_prompt
def test_color_prompt_via_interface_equals_direct(ds):
    direct, wrapped = ColorPromptSegmenter(), SEGMENTERS.get("color_prompt")()
    assert isinstance(wrapped, ColorPromptSegmenter) and wrapped.prompted
    for i in range(4):
        for v in range(2):
            img, text = _image(ds, i, v), ds[i]["instruction"]
            np.testing.assert_array_equal(wrapped(img, text, context=None), direct(img, text))
            chw = ds[i]["images"][v]
            assert torch.equal(wrapped(chw, text), direct(chw, text))  # the external source passes tensors
        np.testing.assert_array_equal(np.stack(wrapped.segment_batch([_image(ds, i)], [ds[i]["instruction"]])),
                                      direct(_image(ds, i), ds[i]["instruction"])[None])
    assert build_segmenter("color_prompt", threshold=20.0).threshold == 20.0
    assert ColorPrompt().config() == {"threshold": 40.0, "palette": None}
    with pytest.raises(ValueError, match="names no known colour"):
        wrapped.preflight([], ["pick up the thing"])


# --------------------------------------------------------------------------------- sim_gt
def test_sim_gt_reads_recorded_masks(tmp_path, ds):
    seg = SimGTSegmenter()
    assert not seg.prompted
    gt = ds[0]["masks"][1].numpy()
    path = write_sim_mask(tmp_path, "wrist", 2, 7, gt)
    assert path == tmp_path / "sim_masks" / "wrist" / "episode_000002" / "frame_000007.png"
    ctx = FrameContext(tmp_path, "observation.images.wrist_image", "wrist", 2, 7, 17)
    np.testing.assert_array_equal(seg(_image(ds, 0, 1), "anything", context=ctx), gt > 0.5)
    # recorded under the camera key instead of the view name
    write_sim_mask(tmp_path, "observation.images.image", 0, 0, ds[1]["masks"][0].numpy())
    ctx = FrameContext(tmp_path, "observation.images.image", "primary", 0, 0, 0)
    np.testing.assert_array_equal(seg(_image(ds, 1), "x", context=ctx), ds[1]["masks"][0].numpy() > 0.5)


def test_sim_gt_missing_mask_names_the_path(tmp_path, ds):
    seg = SimGTSegmenter()
    ctx = FrameContext(tmp_path, "observation.images.image", "primary", 4, 9, 99)
    expected = sim_mask_path(tmp_path, "primary", 4, 9)
    with pytest.raises(FileNotFoundError, match=re.escape(str(expected))):
        seg(_image(ds), "x", context=ctx)
    with pytest.raises(FileNotFoundError, match=r"(?s)1 of 1 frames .*" + re.escape(str(expected))):
        seg.preflight([ctx], ["x"])
    with pytest.raises(ValueError, match="FrameContext"):
        seg(_image(ds), "x")
    write_sim_mask(tmp_path, "primary", 4, 9, np.ones((S // 2, S // 2)))
    with pytest.raises(ValueError, match="32x32 but the frame is 64x64"):
        seg(_image(ds), "x", context=ctx)


# ------------------------------------------------------------------------------ tiny CLIPSeg
def test_tiny_clipseg_builds_offline_and_loads_locally(tiny_clipseg, ds):
    for name in ("config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
        assert (tiny_clipseg / name).is_file(), name
    seg = ModelSegmenter(tiny_clipseg)
    assert seg.family == "clipseg" and seg.prompted and seg.config()["model_type"] == "clipseg"
    ids = seg._text_inputs(["pick up the red square"])["input_ids"][0].tolist()
    tcfg = seg.model.config.text_config
    assert ids[0] == tcfg.bos_token_id and ids[-1] == tcfg.eos_token_id and tcfg.eos_token_id != 2
    frame = _image(ds)
    assert seg(frame, "pick up the red square").shape == (S, S)
    odd = np.ascontiguousarray(np.concatenate([frame, frame[:, :16]], axis=1)[:48])  # 48 x 80, not square
    mask = seg(odd, "grasp the blue circle")
    assert mask.shape == (48, 80) and mask.dtype == bool
    # the prompt matters, even for the random model
    p_red, p_blue = seg.probabilities([frame, frame], ["pick up the red square", "move to the blue circle"])
    assert not torch.allclose(p_red, p_blue, atol=1e-4)
    # deterministic in the seed
    np.testing.assert_array_equal(ModelSegmenter(tiny_clipseg)(frame, "grasp the red square"),
                                  seg(frame, "grasp the red square"))


def test_model_segmenter_options_and_errors(tmp_path, tiny_clipseg):
    with pytest.raises(FileNotFoundError, match="not a directory"):
        build_segmenter("model", model_path=str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="needs model_path"):
        build_segmenter("model")
    with pytest.raises(ValueError, match="threshold"):
        ModelSegmenter(tiny_clipseg, threshold=1.5)
    with pytest.raises(ValueError, match="label_id applies"):
        ModelSegmenter(tiny_clipseg, label_id=1)
    assert ModelSegmenter(tiny_clipseg, threshold=0.3).config()["threshold"] == 0.3


def test_semantic_segmentation_model(tiny_segformer, ds):
    with pytest.raises(ValueError, match="2=target"):
        ModelSegmenter(tiny_segformer)  # 3 labels: which one?
    seg = ModelSegmenter(tiny_segformer, label_id="target", threshold=0.3)
    assert seg.family == "semantic" and not seg.prompted and seg.label_id == 2
    assert ModelSegmenter(tiny_segformer, label_id=2).label_id == 2
    with pytest.raises(ValueError, match="out of range"):
        ModelSegmenter(tiny_segformer, label_id=5)
    frame = _image(ds)
    mask = seg(frame, "pick up the red square")
    assert mask.shape == (S, S) and mask.dtype == bool
    np.testing.assert_array_equal(mask, seg(frame, "something else entirely"))  # unprompted
    odd = np.ascontiguousarray(frame[:40, :56])
    assert seg(odd, "x").shape == (40, 56)
    probs = seg.probabilities([frame], ["x"])
    assert probs.ndim == 3 and float(probs.min()) >= 0 and float(probs.max()) <= 1


def _train_and_score(path, steps: int, num_train: int, **train_kw) -> tuple[float, float]:
    train = SyntheticAffordanceDataset(num_samples=num_train, image_size=S, seed=7)
    val = SyntheticAffordanceDataset(num_samples=32, image_size=S, seed=1001)
    before = mean_iou(ModelSegmenter(path), val, range(len(val)))
    stats = train_tiny_clipseg(path, train, steps=steps, **train_kw)
    assert stats["loss_last"] < stats["loss_first"]
    after = mean_iou(ModelSegmenter(path), val, range(len(val)))
    print(f"tiny CLIPSeg IoU before {before:.3f}, after {after:.3f}, loss {stats['loss_first']:.3f} -> {stats['loss_last']:.3f}")
    return before, after


def test_train_tiny_clipseg_beats_chance(tmp_path):
    """300 steps (~10 s) make the tiny model (patch 8) clearly better than its random init (IoU ~0.02)."""
    before, after = _train_and_score(build_tiny_clipseg(tmp_path / "trained", seed=0), steps=300, num_train=96)
    assert after > max(3 * before, 0.07), (before, after)


@pytest.mark.slow
def test_train_tiny_clipseg_patch4_reaches_useful_iou(tmp_path):
    """A finer patch grid and more steps (~1-2 min on CPU) give a usable segmenter."""
    before, after = _train_and_score(build_tiny_clipseg(tmp_path / "trained", seed=0, patch_size=4), steps=600, num_train=256,
                                     lr=3e-3, batch_size=32)
    assert after > max(5 * before, 0.15), (before, after)
