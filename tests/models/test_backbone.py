"""Tests for the Qwen3-VL backbone: image input / patch order, one-pass H_t, A_t, P_t, loading, LoRA."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from affordvla.models.build import build_backbone
from affordvla.config.store import compose_config
from affordvla.models.backbone import Qwen3VLBackbone, build_qwen3vl_config
from affordvla.models.tokenizer import AFF_TOKEN, IMAGE_PAD, build_offline_tokenizer, special_token_ids
from affordvla.models.vision_input import (
    VisionInputSpec,
    merge_window_to_raster,
    patchify,
    preprocess_images,
    raster_to_merge_window,
    unpatchify_raster,
)

# A non-square 4x6 patch grid (2x3 merge windows, 6 LLM tokens per view) catches height/width mix-ups and is fast.
RES = (64, 96)
BB_OVERRIDES = ["backbone=tiny", f"backbone.image.resize_to=[{RES[0]},{RES[1]}]"]
SHORT = "pick up the red cube"
OTHER = "open the drawer"
LONG = (
    "pick up the red cube and then place it into the blue bowl near the left drawer, "
    "then close the drawer and push the green ball to the right of the yellow plate"
)


def _pattern_image(h: int, w: int) -> torch.Tensor:
    """uint8 [3, h, w]: colour gradients plus a few solid squares (every patch is distinct)."""
    y = torch.linspace(0, 1, h)[:, None].expand(h, w)
    x = torch.linspace(0, 1, w)[None, :].expand(h, w)
    im = torch.stack([x, y, 0.5 * (x + y) * (1 - x)]).clone()
    im[:, 5:19, 37:55] = torch.tensor([1.0, 0.0, 0.0])[:, None, None]
    im[:, h // 2 : h // 2 + 13, 3:20] = torch.tensor([0.0, 1.0, 0.2])[:, None, None]
    im[:, h - 14 : h - 2, w - 20 : w - 6] = torch.tensor([0.1, 0.2, 1.0])[:, None, None]
    return (im * 255).round().to(torch.uint8)


def _images(b: int, v: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, v, 3, *RES), generator=g, dtype=torch.uint8)


def _valid_hidden(out, i: int) -> torch.Tensor:
    return out.hidden[i][out.hidden_mask[i]]


@pytest.fixture(scope="module")
def tiny_cfg():
    return compose_config(BB_OVERRIDES)


@pytest.fixture(scope="module")
def tiny_backbone(tiny_cfg):
    torch.manual_seed(0)
    bb = build_backbone(tiny_cfg, num_aff_queries=4)
    return bb.eval()


def _sibling(bb: Qwen3VLBackbone, k: int, seed: int = 1) -> Qwen3VLBackbone:
    """Another backbone around the very same Qwen3-VL model and tokenizer (own <AFF> parameters)."""
    torch.manual_seed(seed)
    return Qwen3VLBackbone(bb.model, bb.tokenizer, bb.vision, num_views=bb.num_views, num_aff_queries=k).eval()


# ---------------------------------------------------------------------------------------------
# 1. patch order
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(64, 64), (64, 128)])
def test_patchify_raster_roundtrip_pins_patch_order(size: tuple[int, int]) -> None:
    spec = VisionInputSpec(resize_to=size)
    img = _pattern_image(*size)
    pixels = preprocess_images(img[None], spec)
    # normalisation: (x / 255 - 0.5) / 0.5, no resize for an image already at resize_to
    expected = (img.float() / 255.0 - 0.5) / 0.5
    torch.testing.assert_close(pixels[0], expected, rtol=0, atol=1e-6)

    pixel_values, grid_thw = patchify(pixels, spec)
    gh, gw = spec.grid
    assert (gh, gw) == (size[0] // 16, size[1] // 16)
    assert pixel_values.shape == (gh * gw, 3 * 2 * 16 * 16)
    assert grid_thw.tolist() == [[1, gh, gw]]
    # the still image is repeated over the temporal patch axis
    frames = pixel_values.reshape(gh * gw, 3, 2, 16, 16)
    assert torch.equal(frames[:, :, 0], frames[:, :, 1])

    raster = merge_window_to_raster(pixel_values, (gh, gw), spec.merge_size)
    assert torch.equal(unpatchify_raster(raster, spec), pixels[0])
    # without the conversion the rows are in merge-window order and the rebuilt image is scrambled
    scrambled = unpatchify_raster(pixel_values, spec)
    assert not torch.allclose(scrambled, pixels[0])
    assert (scrambled - pixels[0]).abs().mean() > 0.05
    # inverse
    assert torch.equal(raster_to_merge_window(raster, (gh, gw), spec.merge_size), pixel_values)


def test_merge_window_order_explicit_and_inverse() -> None:
    # grid 2x4, merge 2: merge-window rows visit (0,0) (0,1) (1,0) (1,1) (0,2) (0,3) (1,2) (1,3)
    rows_as_raster_index = torch.tensor([0, 1, 4, 5, 2, 3, 6, 7], dtype=torch.float32)[:, None]
    assert merge_window_to_raster(rows_as_raster_index, (2, 4), 2)[:, 0].tolist() == list(range(8))
    assert raster_to_merge_window(torch.arange(8.0)[:, None], (2, 4), 2)[:, 0].tolist() == [0, 1, 4, 5, 2, 3, 6, 7]

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 6 * 8, 5, generator=g)  # leading dims are kept
    r = merge_window_to_raster(x, (6, 8), 2)
    assert not torch.equal(r, x)
    assert torch.equal(raster_to_merge_window(r, (6, 8), 2), x)
    assert torch.equal(merge_window_to_raster(raster_to_merge_window(x, (6, 8), 2), (6, 8), 2), x)

    with pytest.raises(ValueError, match="divisible"):
        merge_window_to_raster(torch.zeros(15, 2), (3, 5), 2)
    with pytest.raises(ValueError, match="expected 16 patches"):
        merge_window_to_raster(torch.zeros(12, 2), (4, 4), 2)


# ---------------------------------------------------------------------------------------------
# 2. torch patchify == transformers' Qwen2VLImageProcessor
# ---------------------------------------------------------------------------------------------


def test_build_image_processor_matches_the_torch_path() -> None:
    from affordvla.models.vision_input import build_image_processor

    spec = VisionInputSpec(resize_to=(64, 64))
    img = _pattern_image(64, 64)
    ref = build_image_processor(spec)(images=[img], return_tensors="pt")
    pixel_values, grid_thw = patchify(preprocess_images(img[None], spec), spec)
    assert grid_thw.tolist() == ref["image_grid_thw"].tolist()
    torch.testing.assert_close(pixel_values, ref["pixel_values"].float(), rtol=0, atol=1e-5)


def _qwen_processor(shortest: int, longest: int):
    from affordvla.models.vision_input import qwen_image_processor_class

    return qwen_image_processor_class()(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        size={"shortest_edge": shortest, "longest_edge": longest},
    )


def test_patchify_matches_qwen_image_processor_no_resize() -> None:
    proc = _qwen_processor(64 * 64, 64 * 64)
    imgs = [_pattern_image(64, 64), _pattern_image(64, 64).flip(-1)]  # two images: concatenation order too
    ref = proc(images=imgs, return_tensors="pt")
    spec = VisionInputSpec(resize_to=(64, 64))
    pixel_values, grid_thw = patchify(preprocess_images(torch.stack(imgs), spec), spec)
    assert ref["image_grid_thw"].tolist() == [[1, 4, 4], [1, 4, 4]]
    assert grid_thw.tolist() == ref["image_grid_thw"].tolist()
    assert pixel_values.shape == ref["pixel_values"].shape
    torch.testing.assert_close(pixel_values, ref["pixel_values"].float(), rtol=0, atol=1e-5)


def test_patchify_matches_qwen_image_processor_smart_resize_224_to_256() -> None:
    proc = _qwen_processor(65536, 1024 * 1024)
    img = _pattern_image(224, 224)
    ref = proc(images=[img], return_tensors="pt")
    assert ref["image_grid_thw"].tolist() == [[1, 16, 16]]
    spec = VisionInputSpec(resize_to=(256, 256))
    pixel_values, grid_thw = patchify(preprocess_images(img[None], spec), spec)
    assert grid_thw.tolist() == [[1, 16, 16]]
    assert pixel_values.shape == ref["pixel_values"].shape
    diff = (pixel_values - ref["pixel_values"].float()).abs()
    assert diff.mean() < 0.05, f"mean abs diff {diff.mean():.4f} (normalised units)"


# ---------------------------------------------------------------------------------------------
# 3. pre-merger patch features: same forward, raster order
# ---------------------------------------------------------------------------------------------


def test_patch_features_come_from_the_one_forward_in_raster_order(tiny_backbone) -> None:
    bb = tiny_backbone
    b, v = 2, 2
    images = _images(b, v, seed=3)
    calls: list[int] = []
    handle = bb.visual.register_forward_hook(lambda mod, args, out: calls.append(1))
    try:
        with torch.no_grad():
            out = bb(images, [SHORT, LONG])
    finally:
        handle.remove()
    assert len(calls) == 1, f"vision encoder ran {len(calls)} times in one backbone call"

    gh, gw = bb.vision.grid
    assert out.grid == (gh, gw) == (RES[0] // 16, RES[1] // 16)
    assert out.patch_features.shape == (b, v, gh * gw, bb.vis_dim)

    with torch.no_grad():
        pixels = preprocess_images(images.flatten(0, 1), bb.vision)
        pixel_values, grid_thw = patchify(pixels, bb.vision)
        ref = bb.visual(pixel_values, grid_thw=grid_thw).last_hidden_state
        ref = merge_window_to_raster(ref.reshape(b, v, gh * gw, bb.vis_dim), (gh, gw), bb.vision.merge_size)
        torch.testing.assert_close(out.patch_features, ref, rtol=1e-5, atol=1e-5)
        # each (sample, view) slot holds the features of its own image (encoder run per image)
        n = gh * gw
        for i in range(b * v):
            one = bb.visual(pixel_values[i * n : (i + 1) * n], grid_thw=grid_thw[i : i + 1]).last_hidden_state
            one = merge_window_to_raster(one, (gh, gw), bb.vision.merge_size)
            torch.testing.assert_close(out.patch_features[i // v, i % v], one, rtol=1e-5, atol=1e-5)


def test_patch_features_raster_index_of_a_changed_patch(tiny_backbone, monkeypatch) -> None:
    """With identity vision blocks each feature depends only on its own patch: changing the patch at
    raster (r, c) changes exactly feature r * gw + c."""
    bb = tiny_backbone
    for blk in bb.visual.blocks:
        monkeypatch.setattr(blk, "forward", lambda hidden_states, **kwargs: hidden_states)
    gh, gw = bb.vision.grid
    base = torch.full((1, 2, 3, *RES), 128, dtype=torch.uint8)
    for r, c in [(1, 4), (3, 0), (0, 5)]:
        changed = base.clone()
        changed[0, 1, :, r * 16 : (r + 1) * 16, c * 16 : (c + 1) * 16] = 255  # view 1 only
        with torch.no_grad():
            d = (bb(changed, [SHORT]).patch_features - bb(base, [SHORT]).patch_features).abs().amax(-1)
        assert d[0, 0].max() == 0
        moved = (d[0, 1] > 1e-6).nonzero().flatten().tolist()
        assert moved == [r * gw + c]


# ---------------------------------------------------------------------------------------------
# 4. H_t does not see the <AFF> tokens; A_t conditions on text and image
# ---------------------------------------------------------------------------------------------


def test_sequence_layout(tiny_backbone) -> None:
    bb = tiny_backbone
    ids, mask = bb.build_input_ids([SHORT, LONG], torch.device("cpu"))
    n_aff = bb.num_views * bb.num_aff_queries
    for i in range(2):
        row = ids[i][mask[i].bool()]
        assert int((row == bb.ids[IMAGE_PAD]).sum()) == bb.num_views * bb.vision.num_llm_tokens
        assert row[-n_aff:].tolist() == [bb.ids[AFF_TOKEN]] * n_aff  # <AFF> last, contiguous
        assert int((row == bb.ids[AFF_TOKEN]).sum()) == n_aff
    assert mask[0].sum() < mask[1].sum() and mask[0, -1] == 0  # right padding
    assert mask[0, : int(mask[0].sum())].all()


def test_hidden_states_do_not_depend_on_aff_tokens(tiny_backbone) -> None:
    bb4 = tiny_backbone
    bb0 = _sibling(bb4, k=0)
    images = _images(2, 2, seed=5)
    instr = [SHORT, LONG]
    with torch.no_grad():
        out4 = bb4(images, instr)
        out0 = bb0(images, instr)
    assert out0.aff_states is None
    assert out4.aff_states.shape == (2, 2, 4, bb4.llm_dim)
    assert out4.hidden.shape[1] > out0.hidden.shape[1]
    n_aff = bb4.num_views * bb4.num_aff_queries
    torch.testing.assert_close(out4.hidden_mask.sum(1), out0.hidden_mask.sum(1))
    torch.testing.assert_close(out4.hidden_mask.sum(1) + n_aff, bb4.build_input_ids(instr, torch.device("cpu"))[1].sum(1))
    for i in range(2):
        torch.testing.assert_close(_valid_hidden(out4, i), _valid_hidden(out0, i), rtol=0, atol=1e-5)
    # the patch features are the same too (shared encoder pass)
    torch.testing.assert_close(out4.patch_features, out0.patch_features, rtol=0, atol=1e-5)


def test_aff_states_condition_on_instruction_and_image(tiny_backbone) -> None:
    bb = tiny_backbone
    images = _images(1, 2, seed=7)
    other_images = images.clone()
    other_images[0, 0] = _images(1, 1, seed=8)[0, 0]  # change view 0 only
    with torch.no_grad():
        a = bb(images, [SHORT]).aff_states
        a_again = bb(images, [SHORT]).aff_states
        a_text = bb(images, [OTHER]).aff_states
        a_img = bb(other_images, [SHORT]).aff_states
    torch.testing.assert_close(a, a_again, rtol=0, atol=0)  # deterministic, so differences are real
    assert (a - a_text).abs().max() > 1e-4, "aff_states ignore the instruction"
    assert (a - a_img).abs().max() > 1e-4, "aff_states ignore the image"
    assert torch.isfinite(a).all()


# ---------------------------------------------------------------------------------------------
# 5. right padding
# ---------------------------------------------------------------------------------------------


def test_padding_does_not_change_a_samples_states(tiny_backbone) -> None:
    bb = tiny_backbone
    img_a, img_b = _images(1, 2, seed=11), _images(1, 2, seed=12)
    with torch.no_grad():
        alone = bb(img_a, [SHORT])
        first = bb(torch.cat([img_a, img_b]), [SHORT, LONG])
        second = bb(torch.cat([img_b, img_a]), [LONG, SHORT])
    n_alone = int(alone.hidden_mask[0].sum())
    assert torch.isfinite(first.hidden).all() and torch.isfinite(second.hidden).all()  # pad rows too
    for out, i in [(first, 0), (second, 1)]:
        assert out.hidden.shape[1] > alone.hidden.shape[1] + 10  # the sample really is padded
        assert int(out.hidden_mask[i].sum()) == n_alone
        torch.testing.assert_close(_valid_hidden(out, i), _valid_hidden(alone, 0), rtol=0, atol=1e-4)
        torch.testing.assert_close(out.aff_states[i], alone.aff_states[0], rtol=0, atol=1e-4)
        torch.testing.assert_close(out.patch_features[i], alone.patch_features[0], rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# 6. view-aware queries
# ---------------------------------------------------------------------------------------------


def test_view_embedding_makes_queries_view_aware(tiny_backbone) -> None:
    bb = _sibling(tiny_backbone, k=4, seed=2)
    torch.manual_seed(3)
    with torch.no_grad():
        bb.view_embed.copy_(torch.randn_like(bb.view_embed))
    one = _images(1, 1, seed=13)
    images = torch.cat([one, one], dim=1)  # the same image in both views

    captured: dict[str, torch.Tensor] = {}

    def grab(mod, args, kwargs):
        captured["embeds"] = kwargs["inputs_embeds"].detach().clone()

    handle = bb.language_model.register_forward_pre_hook(grab, with_kwargs=True)
    try:
        out = bb(images, [SHORT])
    finally:
        handle.remove()
    ids, _ = bb.build_input_ids([SHORT], torch.device("cpu"))
    aff_in = captured["embeds"][0][ids[0] == bb.ids[AFF_TOKEN]].reshape(2, 4, bb.llm_dim)
    expected = (bb.view_embed[:, None] + bb.aff_queries[None]).detach()
    torch.testing.assert_close(aff_in, expected, rtol=0, atol=1e-6)  # Q[k] + E[v], view-major

    a = out.aff_states
    assert (a[0, 0] - a[0, 1]).abs().max() > 1e-3

    # changing E[1] moves only view 1's queries (view 0's come first; causal) and never H_t
    with torch.no_grad():
        bb.view_embed[1] += 1.0
        moved = bb(images, [SHORT])
        bb.view_embed[1] -= 1.0
    torch.testing.assert_close(moved.aff_states[0, 0], a[0, 0].detach(), rtol=0, atol=1e-5)
    assert (moved.aff_states[0, 1] - a[0, 1].detach()).abs().max() > 1e-3
    torch.testing.assert_close(_valid_hidden(moved, 0), _valid_hidden(out, 0).detach(), rtol=0, atol=1e-5)

    w = torch.randn_like(a)
    (a * w).sum().backward()
    try:
        assert bb.aff_queries.grad is not None and bb.view_embed.grad is not None
        assert torch.isfinite(bb.aff_queries.grad).all() and torch.isfinite(bb.view_embed.grad).all()
        assert (bb.aff_queries.grad.abs().sum(-1) > 0).all()
        assert (bb.view_embed.grad.abs().sum(-1) > 0).all()  # both views
    finally:
        bb.model.zero_grad(set_to_none=True)


# ---------------------------------------------------------------------------------------------
# 7. loading from a local directory
# ---------------------------------------------------------------------------------------------


def test_local_directory_loading_roundtrip(tiny_backbone, tmp_path) -> None:
    src = tiny_backbone
    src.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").is_file() and (tmp_path / "preprocessor_config.json").is_file()

    cfg = compose_config(BB_OVERRIDES)
    cfg.backbone.pretrained_path = str(tmp_path)
    cfg.backbone.allow_random_init = False
    loaded = build_backbone(cfg, num_aff_queries=4).eval()
    assert loaded.model is not src.model
    with torch.no_grad():
        loaded.aff_queries.copy_(src.aff_queries)
        loaded.view_embed.copy_(src.view_embed)
    src_sd, new_sd = src.model.state_dict(), loaded.model.state_dict()
    assert set(src_sd) == set(new_sd)
    for k in src_sd:
        assert torch.equal(src_sd[k], new_sd[k]), k

    instr = [SHORT, LONG]
    cpu = torch.device("cpu")
    assert torch.equal(loaded.build_input_ids(instr, cpu)[0], src.build_input_ids(instr, cpu)[0])
    images = _images(2, 2, seed=17)
    with torch.no_grad():
        a, b = src(images, instr), loaded(images, instr)
    torch.testing.assert_close(b.hidden_mask, a.hidden_mask)
    for i in range(2):
        torch.testing.assert_close(_valid_hidden(b, i), _valid_hidden(a, i), rtol=0, atol=1e-5)
    torch.testing.assert_close(b.aff_states, a.aff_states, rtol=0, atol=1e-5)
    torch.testing.assert_close(b.patch_features, a.patch_features, rtol=0, atol=1e-5)


def test_local_directory_missing_raises(tiny_backbone, tmp_path) -> None:
    cfg = compose_config(BB_OVERRIDES)
    missing = tmp_path / "no_such_model"
    cfg.backbone.pretrained_path = str(missing)
    with pytest.raises(FileNotFoundError, match="no_such_model") as exc:
        build_backbone(cfg, num_aff_queries=4)
    assert str(missing) in str(exc.value)

    # a folder with a tokenizer but no model config
    only_tok = tmp_path / "tokenizer_only"
    tiny_backbone.tokenizer.save_pretrained(only_tok)
    cfg.backbone.pretrained_path = str(only_tok)
    with pytest.raises(FileNotFoundError, match="config.json") as exc:
        build_backbone(cfg, num_aff_queries=4)
    assert str(only_tok) in str(exc.value)


# ---------------------------------------------------------------------------------------------
# 8. the 4B preset is the real Qwen3-VL-4B architecture
# ---------------------------------------------------------------------------------------------


def test_qwen3vl_4b_preset_architecture_on_meta(monkeypatch) -> None:
    from transformers import Qwen3VLForConditionalGeneration

    monkeypatch.delenv("AFFORDVLA_QWEN3VL_4B", raising=False)
    bb = compose_config(["backbone=qwen3vl_4b", "backbone.allow_random_init=true"]).backbone
    arch = OmegaConf.to_container(bb, resolve=True)
    tok = build_offline_tokenizer(bb.tokenizer_vocab_size)
    qcfg = build_qwen3vl_config(arch, special_token_ids(tok), vocab_size=151936)
    with torch.device("meta"):
        model = Qwen3VLForConditionalGeneration(qcfg)
    t, v = model.config.text_config, model.config.vision_config
    assert (t.hidden_size, t.num_hidden_layers, t.intermediate_size) == (2560, 36, 9728)
    assert (t.num_attention_heads, t.num_key_value_heads, t.head_dim) == (32, 8, 128)
    assert t.vocab_size == 151936
    assert (v.hidden_size, v.depth, v.intermediate_size, v.num_heads) == (1024, 24, 4096, 16)
    assert v.out_hidden_size == 2560
    assert (v.patch_size, v.spatial_merge_size, v.temporal_patch_size) == (16, 2, 2)
    assert list(v.deepstack_visual_indexes) == [5, 11, 17]
    assert len(model.model.language_model.layers) == 36
    assert len(model.model.visual.blocks) == 24
    assert model.model.language_model.embed_tokens.weight.shape == (151936, 2560)
    assert model.lm_head.weight is model.model.language_model.embed_tokens.weight  # tied
    n = sum(p.numel() for p in model.parameters())
    assert 4.0e9 < n < 4.9e9, n


# ---------------------------------------------------------------------------------------------
# 9. LoRA
# ---------------------------------------------------------------------------------------------


def test_lora_on_language_model_only(tiny_cfg) -> None:
    cfg = compose_config([*BB_OVERRIDES, "backbone.lora.enabled=true"])
    torch.manual_seed(0)
    bb = build_backbone(cfg, num_aff_queries=4).eval()
    torch.manual_seed(0)
    plain = build_backbone(tiny_cfg, num_aff_queries=4).eval()

    named = dict(bb.named_parameters())
    lora = {n: p for n, p in named.items() if "lora_" in n}
    assert lora
    for i, layer in enumerate(bb.language_model.layers):
        for proj in ("q_proj", "v_proj"):
            mod_params = [n for n, _ in getattr(layer.self_attn, proj).named_parameters() if "lora_" in n]
            assert any("lora_A" in n for n in mod_params) and any("lora_B" in n for n in mod_params), (i, proj)
        for proj in ("k_proj", "o_proj"):
            assert not any("lora_" in n for n, _ in getattr(layer.self_attn, proj).named_parameters())
    assert all(".language_model." in n and (".q_proj." in n or ".v_proj." in n) for n in lora)
    assert not any("lora_" in n for n, _ in bb.visual.named_parameters())
    assert all(p.requires_grad for p in lora.values())
    assert all(id(p) not in bb.always_frozen_ids for p in lora.values())

    for n, p in bb.model.named_parameters():
        if "lora_" not in n:
            assert not p.requires_grad, n
            assert id(p) in bb.always_frozen_ids, n
    trainable = {n for n, p in named.items() if p.requires_grad}
    assert trainable == set(lora) | {"aff_queries", "view_embed"}

    # LoRA starts as a no-op (B = 0), and the loss reaches the adapters
    images = _images(1, 2, seed=19)
    out = bb(images, [SHORT])
    with torch.no_grad():
        ref = plain(images, [SHORT])
    torch.testing.assert_close(out.aff_states.detach(), ref.aff_states, rtol=0, atol=1e-5)
    out.aff_states.square().sum().backward()
    grads_b = [p.grad for n, p in lora.items() if "lora_B" in n]
    assert grads_b and all(g is not None and g.abs().sum() > 0 for g in grads_b)
    assert all(p.grad is None for n, p in bb.model.named_parameters() if "lora_" not in n)


# ---------------------------------------------------------------------------------------------
# 10. bad input
# ---------------------------------------------------------------------------------------------


def test_bad_input_raises(tiny_backbone) -> None:
    bb = tiny_backbone
    with pytest.raises(ValueError, match=r"V=2"):
        bb(_images(1, 3, seed=0), [SHORT])
    with pytest.raises(ValueError, match=r"V=2"):
        bb(_images(1, 2, seed=0)[:, 0], [SHORT])  # 4-D
    with pytest.raises(ValueError, match=r"3 instructions for a batch of 2"):
        bb(_images(2, 2, seed=0), [SHORT, SHORT, SHORT])
    with pytest.raises(ValueError, match=r"1 instructions for a batch of 2"):
        bb(_images(2, 2, seed=0), [SHORT])
    for bad in ["", "   "]:
        with pytest.raises(ValueError, match="non-empty string"):
            bb(_images(2, 2, seed=0), [SHORT, bad])
    with pytest.raises(ValueError, match=r"\[M, 3, H, W\]"):
        preprocess_images(torch.zeros(1, 4, 64, 64), VisionInputSpec(resize_to=(64, 64)))
    with pytest.raises(ValueError, match="multiples of patch_size\\*merge_size=32"):
        VisionInputSpec(resize_to=(48, 64))


def test_local_folder_with_a_mismatched_processor_is_rejected(tiny_backbone, tmp_path) -> None:
    import json

    tiny_backbone.save_pretrained(tmp_path)
    pre = json.loads((tmp_path / "preprocessor_config.json").read_text())
    pre["patch_size"] = 14
    (tmp_path / "preprocessor_config.json").write_text(json.dumps(pre))
    cfg = compose_config(BB_OVERRIDES)
    cfg.backbone.pretrained_path = str(tmp_path)
    with pytest.raises(ValueError, match="patch_size=14"):
        build_backbone(cfg, num_aff_queries=4)


def test_pre_merger_hook_captures_the_same_features_as_the_model_output(tiny_backbone) -> None:
    """Older transformers return no ``image_outputs``: the merger pre-hook is the fallback."""
    bb = tiny_backbone
    images = _images(1, 2, seed=5)
    with torch.no_grad():
        ref = bb(images, [SHORT])
        assert bb._captured is None  # consumed by forward
        captured = []
        h = bb.visual.merger.register_forward_pre_hook(lambda m, a: captured.append(a[0]))
        try:
            bb(images, [SHORT])
        finally:
            h.remove()
    gh, gw = bb.vision.grid
    from_hook = merge_window_to_raster(captured[0].reshape(1, 2, gh * gw, -1), (gh, gw), bb.vision.merge_size)
    torch.testing.assert_close(from_hook, ref.patch_features, rtol=0, atol=0)


def test_rope_positions_per_distinct_row_equal_transformers_per_sample():
    """The backbone computes M-RoPE positions once per distinct row and gathers them back: equal to
    transformers' get_rope_index over the whole batch (repeated, distinct and padded rows)."""
    cfg = compose_config(BB_OVERRIDES)
    bb = build_backbone(cfg, num_aff_queries=4)
    texts = [SHORT, OTHER, SHORT, LONG, OTHER, SHORT]
    ids, mask = bb.build_input_ids(texts, torch.device("cpu"))
    grid = torch.tensor([[1, *bb.vision.grid]] * (len(texts) * bb.num_views))
    types = (ids == bb.ids[IMAGE_PAD]).int()
    kw = dict(image_grid_thw=grid, attention_mask=mask)
    if bb._rope_takes_token_types:
        kw["mm_token_type_ids"] = types
    want, _ = bb.model.model.get_rope_index(ids, **kw)
    got = bb._rope_positions(ids, mask, types, grid, bb.num_views)
    assert torch.equal(got, want)
    assert bb._tokenize(SHORT) == bb.tokenizer(SHORT, add_special_tokens=False).input_ids
