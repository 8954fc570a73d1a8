"""The fused vision encoder (one batched attention call, matmul patch embedding) computes what
transformers' own Qwen3-VL vision encoder computes, forward and backward, with the same weights."""

from __future__ import annotations

import copy

import pytest
import torch

from affordvla.models.build import build_backbone
from affordvla.config.store import compose_config
from affordvla.models.fused_vision import _reads_precomputed_grid_tensors, equal_size_images, fuse_vision_encoder, is_fused


def _backbones():
    cfg = compose_config(["backbone=tiny", "backbone.fused_vision=false", "backbone.image.resize_to=[64,96]"])
    torch.manual_seed(0)
    stock = build_backbone(cfg, num_aff_queries=4)
    fused = copy.deepcopy(stock)
    # every attention + the patch embed (+ the encoder's own forward, where transformers reads precomputed grid tensors)
    assert fuse_vision_encoder(fused.visual) == cfg.backbone.vision_depth + 1 + int(_reads_precomputed_grid_tensors())
    assert is_fused(fused.visual) and not is_fused(stock.visual)
    assert fuse_vision_encoder(fused.visual) == 0  # idempotent
    return stock, fused


def test_fused_vision_equals_transformers_forward_and_backward():
    stock, fused = _backbones()
    assert stock.state_dict().keys() == fused.state_dict().keys()
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (3, 2, 3, 64, 96), dtype=torch.uint8, generator=g)
    texts = ["pick up the red cube", "open the drawer", "push the green ball to the left"]
    outs = []
    for bb in (stock, fused):
        bb.zero_grad()
        out = bb(images, texts)
        loss = out.patch_features.square().mean() + out.hidden[out.hidden_mask].square().mean() + out.aff_states.sum()
        loss.backward()
        grads = {n: p.grad.clone() for n, p in bb.visual.named_parameters() if p.grad is not None}
        outs.append((out, grads))
    (a, ga), (b, gb) = outs
    torch.testing.assert_close(b.patch_features, a.patch_features, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b.hidden, a.hidden, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b.aff_states, a.aff_states, rtol=1e-5, atol=1e-5)
    assert ga.keys() == gb.keys() and "patch_embed.proj.weight" in ga
    for name in ga:
        # fp32 sums over thousands of patch rows in another order: compare at the gradient's scale
        scale = float(ga[name].abs().max())
        torch.testing.assert_close(gb[name], ga[name], rtol=1e-4, atol=1e-5 * scale, msg=lambda m: f"gradient of {name}: {m}")


def test_fused_attention_makes_one_sdpa_call_per_layer(monkeypatch):
    stock, fused = _backbones()
    calls = {"n": 0}
    real = torch.nn.functional.scaled_dot_product_attention

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", counting)
    images = torch.zeros(4, 2, 3, 64, 96, dtype=torch.uint8)
    with torch.no_grad():
        fused.visual(*_pixels(fused, images))
    assert calls["n"] == fused.model.config.vision_config.depth  # 8 images, one call per layer
    calls["n"] = 0
    with torch.no_grad():
        stock.visual(*_pixels(stock, images))
    assert calls["n"] == 8 * stock.model.config.vision_config.depth  # transformers: one per image


def _pixels(bb, images):
    return bb.pixel_values(images.flatten(0, 1))


def test_images_known_equal_on_the_host_read_nothing_back_from_the_device():
    """The backbone says its images are of one size (equal_size_images), so the fused attention
    does not check cu_seqlens: on a GPU that check is a device read per layer, and compiled, a
    graph break per vision block. Dynamo's trace of one block shows it: no break when told, a
    break when not."""
    from affordvla.models.fused_vision import equal_size_images

    _, fused = _backbones()
    images = torch.zeros(2, 2, 3, 64, 96, dtype=torch.uint8)
    pixels, grid = _pixels(fused, images)
    visual = fused.visual
    with torch.no_grad():
        reference = visual(pixels, grid_thw=grid).last_hidden_state
        with equal_size_images(visual, 4):
            told = visual(pixels, grid_thw=grid).last_hidden_state
        assert visual._affordvla_fused_state.equal_images is None  # reset on leaving the block
    torch.testing.assert_close(told, reference, rtol=0, atol=0)

    attn = visual.blocks[0].attn
    n = pixels.shape[0]
    hidden = torch.randn(n, attn.qkv.in_features)
    cu = torch.tensor([0, n // 4, n // 2, 3 * n // 4, n], dtype=torch.int32)
    head_dim = attn.qkv.out_features // 3 // attn.num_heads
    pos = (torch.ones(n, head_dim), torch.zeros(n, head_dim))

    def breaks() -> int:
        torch._dynamo.reset()
        return torch._dynamo.explain(attn)(hidden, cu, position_embeddings=pos).graph_break_count

    assert breaks() >= 1  # not told: the data-dependent check
    with equal_size_images(visual, 4):
        assert breaks() == 0
    torch._dynamo.reset()


def test_unequal_images_fall_back_to_transformers():
    stock, fused = _backbones()
    # two packed images of different sizes: the split path must be used, with the same result
    x = torch.randn(4 * 6 + 2 * 4, stock.visual.config.in_channels * 2 * 16 * 16)
    grid = torch.tensor([[1, 4, 6], [1, 2, 4]])
    with torch.no_grad():
        a = stock.visual(x, grid_thw=grid).last_hidden_state
        b = fused.visual(x, grid_thw=grid).last_hidden_state
    torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("fused_flag", [True, False])
def test_config_switch(fused_flag):
    cfg = compose_config(["backbone=tiny", f"backbone.fused_vision={str(fused_flag).lower()}"])
    assert is_fused(build_backbone(cfg, num_aff_queries=4).visual) is fused_flag


def test_grid_tensors_are_built_once_per_grid_with_transformers_values(monkeypatch):
    """Told the grid (as the backbone tells it), the encoder takes its interpolation taps, rotary
    position ids and cu_seqlens from a per-(count, grid, device) cache: built once by transformers'
    own functions, the same values every forward builds, so outputs and gradients are bit for bit
    those of an encoder that rebuilds them; another grid or count builds its own."""
    if not _reads_precomputed_grid_tensors():
        pytest.skip("this transformers' vision forward reads no precomputed grid tensors")
    from transformers.models.qwen3_vl import modeling_qwen3_vl as q

    _, fused = _backbones()
    visual = fused.visual
    images = torch.randint(0, 256, (3, 2, 3, 64, 96), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    pixels, grid = _pixels(fused, images)
    calls = {"n": 0}
    real = q.get_vision_position_ids

    def counting(*args, **kwargs):
        if (kwargs.get("kwargs") or {}).get("position_ids") is None:  # computed, not handed over
            calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(q, "get_vision_position_ids", counting)

    def run(**told):
        visual.zero_grad()
        x = pixels.clone().requires_grad_()
        if told:
            with equal_size_images(visual, **told):
                out = visual(x, grid_thw=grid).last_hidden_state
        else:
            out = visual(x, grid_thw=grid).last_hidden_state
        out.square().mean().backward()
        return out.detach(), x.grad, {n: p.grad.clone() for n, p in visual.named_parameters() if p.grad is not None}

    ref_out, ref_dx, ref_g = run()
    assert calls["n"] == 1 and not visual._affordvla_fused_state.precomputed  # not told: rebuilt in the forward
    for _ in range(2):
        out, dx, g = run(count=6, grid=fused.vision.grid)
        assert torch.equal(out, ref_out) and torch.equal(dx, ref_dx)
        assert g.keys() == ref_g.keys() and all(torch.equal(g[k], ref_g[k]) for k in g)
    assert calls["n"] == 2  # built once for both told forwards
    cached = visual._affordvla_fused_state.precomputed[(6, tuple(fused.vision.grid), pixels.device)]
    expected = q.get_vision_position_ids(grid, visual.spatial_merge_size)
    assert torch.equal(cached["position_ids"], expected)
    # another image count (a smaller last batch): its own entry, the same result as rebuilding
    four, grid4 = _pixels(fused, images[:2])
    with torch.no_grad():
        rebuilt = visual(four, grid_thw=grid4).last_hidden_state
        with equal_size_images(visual, 4, fused.vision.grid):
            reused = visual(four, grid_thw=grid4).last_hidden_state
    assert torch.equal(reused, rebuilt) and len(visual._affordvla_fused_state.precomputed) == 2
    assert visual._affordvla_fused_state.grid is None  # reset on leaving the block
