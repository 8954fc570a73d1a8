"""Tests for the flow-matching DiT action head (f_act)."""

from __future__ import annotations

import pytest
import torch

from affordvla.config.schema import ActionHeadConfig
from affordvla.models.action_head import FlowMatchingActionHead

B, L, COND_DIM, STATE_DIM, H, D = 4, 6, 24, 5, 4, 3


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Tiny tensors: intra-op threading only adds overhead (and thrashes on a busy 2-core box)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def make_head(cond_dim: int = COND_DIM, **overrides) -> FlowMatchingActionHead:
    """A small head; ``overrides``: ActionHeadConfig fields."""
    fields = dict(
        state_dim=STATE_DIM,
        action_dim=D,
        chunk_size=H,
        hidden_dim=32,
        num_layers=2,
        num_heads=4,
        output_dim=48,
        num_future_tokens=2,
        num_inference_steps=4,
        repeated_diffusion_steps=1,
    )
    fields.update(overrides)
    return FlowMatchingActionHead(ActionHeadConfig(**fields), cond_dim=cond_dim)


def perturb(head: torch.nn.Module, seed: int = 0, std: float = 0.1) -> None:
    """Add noise to all parameters so zero-initialised AdaLN gates become non-zero."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in head.parameters():
            p.add_(std * torch.randn(p.shape, generator=g))


def make_batch(seed: int = 0, batch: int = B):
    g = torch.Generator().manual_seed(seed)
    cond = torch.randn(batch, L, COND_DIM, generator=g)
    cond_mask = torch.ones(batch, L, dtype=torch.bool)
    cond_mask[0, 4:] = False
    if batch > 1:
        cond_mask[1, 2:] = False
    state = torch.randn(batch, STATE_DIM, generator=g)
    actions = torch.randn(batch, H, D, generator=g)
    return cond, cond_mask, state, actions


def gen(seed: int = 123) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_padded_condition_tokens_have_no_influence():
    torch.manual_seed(0)
    head = make_head(num_layers=4, repeated_diffusion_steps=2)
    perturb(head)
    head.eval()
    cond, cond_mask, state, actions = make_batch()
    x = torch.randn(B, H, D, generator=gen(1))
    t = torch.rand(B, generator=gen(2))

    garbage = cond.clone()
    pad = ~cond_mask
    garbage[pad] = 1e4 * torch.randn(int(pad.sum()), COND_DIM, generator=gen(3))

    v_ref = head.velocity(x, t, cond, cond_mask, state)
    v_pad = head.velocity(x, t, garbage, cond_mask, state)
    assert torch.allclose(v_ref, v_pad, atol=1e-6)

    loss_ref = head(cond, cond_mask, state, actions, generator=gen(7))
    loss_pad = head(garbage, cond_mask, state, actions, generator=gen(7))
    assert torch.allclose(loss_ref, loss_pad, atol=1e-6)

    # A valid token must matter (otherwise the checks above would be vacuous).
    changed = cond.clone()
    changed[0, 0] = torch.randn(COND_DIM, generator=gen(4))  # not a constant shift (LayerNorm-invariant)
    v_changed = head.velocity(x, t, changed, cond_mask, state)
    assert not torch.allclose(v_ref[0], v_changed[0], atol=1e-4)
    assert torch.allclose(v_ref[1:], v_changed[1:], atol=1e-6)  # other samples unaffected
    loss_changed = head(changed, cond_mask, state, actions, generator=gen(7))
    assert not torch.allclose(loss_ref, loss_changed, atol=1e-6)


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    head = make_head(repeated_diffusion_steps=4)
    batch = make_batch(seed=5, batch=8)
    cond, cond_mask, state, actions = batch
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    g = gen(11)
    losses = []
    head.train()
    for _ in range(150):
        loss = head(cond, cond_mask, state, actions, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    head.eval()
    return head, batch, losses


def test_flow_matching_loss_decreases(trained):
    _, _, losses = trained
    assert all(torch.isfinite(torch.tensor(losses)))
    first = sum(losses[:10]) / 10
    last = sum(losses[-10:]) / 10
    assert last < 0.5 * first, (first, last)


def test_sampling_after_training_beats_noise(trained):
    head, (cond, cond_mask, state, actions), _ = trained
    pred = head.sample(cond, cond_mask, state, num_steps=4, generator=gen(21))
    assert pred.shape == actions.shape
    noise = torch.randn(actions.shape, generator=gen(21))
    mse_pred = (pred - actions).square().mean()
    mse_noise = (noise - actions).square().mean()
    assert mse_pred < mse_noise, (mse_pred.item(), mse_noise.item())


def test_sample_calls_velocity_n_times(monkeypatch):
    torch.manual_seed(0)
    head = make_head(num_inference_steps=4)
    cond, cond_mask, state, _ = make_batch()
    calls, projections = [], []
    original, condition = head._velocity, head.condition

    def counting(noisy_actions, t, *args, **kwargs):
        calls.append(t.clone())
        return original(noisy_actions, t, *args, **kwargs)

    def counting_condition(*args):
        projections.append(1)
        return condition(*args)

    monkeypatch.setattr(head, "_velocity", counting)
    monkeypatch.setattr(head, "condition", counting_condition)
    out = head.sample(cond, cond_mask, state, generator=gen())
    assert out.shape == (B, H, D)
    assert len(calls) == 4
    assert len(projections) == 1, "the condition's projection is computed once per chunk, not once per step"
    assert torch.allclose(torch.stack(calls)[:, 0], torch.tensor([0.0, 0.25, 0.5, 0.75]))

    calls.clear()
    out = head.sample(cond, cond_mask, state, num_steps=7, generator=gen())
    assert out.shape == (B, H, D)
    assert len(calls) == 7


def test_sample_is_euler_integration():
    torch.manual_seed(0)
    head = make_head()
    perturb(head)
    head.eval()
    cond, cond_mask, state, _ = make_batch()
    out = head.sample(cond, cond_mask, state, num_steps=3, generator=gen(4))
    x = torch.randn(B, H, D, generator=gen(4))
    with torch.no_grad():
        for i in range(3):
            x = x + head.velocity(x, torch.full((B,), i / 3), cond, cond_mask, state) / 3
    assert torch.allclose(out, x, atol=1e-6)


def test_time_sampling_distribution():
    head = make_head()
    t = head.sample_time(20000, "cpu", generator=gen(0))
    assert t.shape == (20000,)
    assert t.min() >= 0.0 and t.max() <= 1.0
    s = head.config.noise_s
    expected = (s - 0.6) / s
    assert abs(t.mean().item() - expected) < 0.02
    # Biased towards t = 0 (noise).
    assert (t < 0.5).float().mean() > 0.5
    # Reproducible with the same generator.
    assert torch.equal(head.sample_time(50, "cpu", generator=gen(1)), head.sample_time(50, "cpu", generator=gen(1)))


def test_time_sampling_general_beta():
    head = make_head(noise_beta_alpha=2.0, noise_beta_beta=2.0)
    torch.manual_seed(0)
    t = head.sample_time(5000, "cpu", generator=gen(0))
    assert t.min() >= 0.0 and t.max() <= 1.0
    assert abs(t.mean().item() - (head.config.noise_s - 0.5) / head.config.noise_s) < 0.03


def test_action_mask_excludes_steps_and_dims():
    torch.manual_seed(0)
    head = make_head(repeated_diffusion_steps=2)
    perturb(head)
    cond, cond_mask, state, actions = make_batch()
    action_mask = torch.ones(B, H, dtype=torch.bool)
    action_mask[0, 2:] = False
    action_mask[2, 3] = False

    ref = head(cond, cond_mask, state, actions, action_mask=action_mask, generator=gen(5))
    junk = actions.clone()
    junk[~action_mask] = 1e3 * torch.randn(int((~action_mask).sum()), D, generator=gen(6))
    out = head(cond, cond_mask, state, junk, action_mask=action_mask, generator=gen(5))
    assert torch.allclose(ref, out, atol=1e-6)

    valid_change = actions.clone()
    valid_change[0, 0] += 2.0
    out = head(cond, cond_mask, state, valid_change, action_mask=action_mask, generator=gen(5))
    assert not torch.allclose(ref, out, atol=1e-6)

    # Padded action dims ([D] and [B, D] forms).
    dim_mask = torch.tensor([True, True, False])
    ref = head(cond, cond_mask, state, actions, action_dim_mask=dim_mask, generator=gen(5))
    junk = actions.clone()
    junk[..., 2] = 1e3
    out = head(cond, cond_mask, state, junk, action_dim_mask=dim_mask, generator=gen(5))
    assert torch.allclose(ref, out, atol=1e-6)
    out_b = head(cond, cond_mask, state, junk, action_dim_mask=dim_mask.expand(B, D), generator=gen(5))
    assert torch.allclose(ref, out_b, atol=1e-6)
    # Without the dim mask the junk dim counts.
    out_nomask = head(cond, cond_mask, state, junk, generator=gen(5))
    assert not torch.allclose(ref, out_nomask, atol=1e-3)


def test_loss_matches_manual_computation():
    torch.manual_seed(0)
    head = make_head(repeated_diffusion_steps=1)
    perturb(head)
    head.eval()
    cond, cond_mask, state, actions = make_batch()
    loss = head(cond, cond_mask, state, actions, generator=gen(9))
    g = gen(9)
    noise = torch.randn(B, H, D, generator=g)
    t = head.sample_time(B, "cpu", generator=g)
    x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * actions
    pred = head.velocity(x_t, t, cond, cond_mask, state)
    expected = (pred - (actions - noise)).square().mean()
    assert torch.allclose(loss, expected, atol=1e-6)


def test_repeated_diffusion_steps_expand_batch():
    torch.manual_seed(0)
    head = make_head(repeated_diffusion_steps=4)
    cond, cond_mask, state, actions = make_batch()
    seen = []
    handle = head.action_decoder.register_forward_hook(lambda m, inp, out: seen.append(inp[0].shape[0]))
    try:
        loss = head(cond, cond_mask, state, actions, generator=gen())
    finally:
        handle.remove()
    assert seen == [4 * B]
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()


def test_bad_inputs_raise():
    head = make_head()
    cond, cond_mask, state, actions = make_batch()
    x = torch.randn(B, H, D)
    t = torch.rand(B)

    with pytest.raises(ValueError, match="cond"):
        head.velocity(x, t, cond[..., :-1], cond_mask, state)
    with pytest.raises(ValueError, match="cond_mask"):
        head.velocity(x, t, cond, cond_mask[:, :-1], state)
    with pytest.raises(ValueError, match="cond_mask"):
        head.velocity(x, t, cond, cond_mask.float(), state)
    with pytest.raises(ValueError, match="state"):
        head.velocity(x, t, cond, cond_mask, state[:, :-1])
    with pytest.raises(ValueError, match="noisy_actions"):
        head.velocity(x[:, :-1], t, cond, cond_mask, state)
    with pytest.raises(ValueError, match="t must"):
        head.velocity(x, t[:-1], cond, cond_mask, state)
    with pytest.raises(ValueError, match="actions"):
        head(cond, cond_mask, state, actions[..., :-1])
    with pytest.raises(ValueError, match="action_mask"):
        head(cond, cond_mask, state, actions, action_mask=torch.ones(B, H + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="action_dim_mask"):
        head(cond, cond_mask, state, actions, action_dim_mask=torch.ones(D + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="num_steps"):
        head.sample(cond, cond_mask, state, num_steps=0)

    empty = cond_mask.clone()
    empty[2] = False
    with pytest.raises(ValueError, match="cond_mask"):
        head.velocity(x, t, cond, empty, state)
    with pytest.raises(ValueError, match="cond_mask"):
        head(cond, empty, state, actions)
    with pytest.raises(ValueError, match="cond_mask"):
        head.sample(cond, empty, state)

    with pytest.raises(ValueError, match="num_heads"):
        make_head(hidden_dim=30, num_heads=4)


def test_defaults_construct_and_run_small_batch():
    """Default (paper-size) hyper-parameters build; one velocity call on a tiny batch."""
    head = FlowMatchingActionHead(ActionHeadConfig(state_dim=STATE_DIM, action_dim=D, chunk_size=H, num_layers=2), cond_dim=COND_DIM)
    cond, cond_mask, state, _ = make_batch(batch=1)
    with torch.no_grad():
        v = head.velocity(torch.randn(1, H, D), torch.rand(1), cond, cond_mask, state)
    assert v.shape == (1, H, D)
    assert isinstance(head.blocks[0].cross_attention, bool)
    assert [blk.cross_attention for blk in head.blocks] == [True, False]


def test_groot_block_is_the_default_and_matches_its_definition():
    """GR00T's block: LN(x)(1+scale)+shift before attention (no gates), plain LN before the MLP,
    ungated residuals; the block's output is recomputed here from its parts."""
    from affordvla.models.action_head import _GrootBlock

    head = make_head()
    assert head.config.block == "groot" and all(isinstance(b, _GrootBlock) for b in head.blocks)
    blk = head.blocks[0]
    assert blk.adaln[1].out_features == 2 * 32 and not hasattr(blk, "gate")
    torch.manual_seed(0)
    x, temb, ctx = torch.randn(2, 5, 32), torch.randn(2, 32), torch.randn(2, 3, 32)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    scale, shift = blk.adaln(temb)[:, None].chunk(2, -1)
    ln = torch.nn.functional.layer_norm
    h = ln(x, (32,), eps=1e-5) * (1 + scale) + shift
    x1 = x + blk.attn(h, ctx, mask)
    want = x1 + blk.mlp(ln(x1, (32,), eps=1e-5))
    torch.testing.assert_close(blk(x, temb, ctx, mask), want)
    # the time embedding reaches the output from the first step (nothing is zero-initialised)
    cond, cond_mask, state, actions = make_batch()
    v0 = head.velocity(actions, torch.zeros(B), cond, cond_mask, state)
    v1 = head.velocity(actions, torch.ones(B) * 0.9, cond, cond_mask, state)
    assert not torch.allclose(v0, v1)


def test_adaln_zero_block_starts_as_identity_and_both_forms_train():
    from affordvla.models.action_head import _DiTBlock

    zero = make_head(block="adaln_zero")
    assert all(isinstance(b, _DiTBlock) for b in zero.blocks)
    x = torch.randn(2, 5, 32)
    assert torch.equal(zero.blocks[1](x, torch.randn(2, 32), x, torch.ones(2, 5, dtype=torch.bool)), x)
    cond, cond_mask, state, actions = make_batch()
    for block in ("groot", "adaln_zero"):
        torch.manual_seed(0)
        head = make_head(block=block)
        opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
        losses = []
        for _ in range(60):
            opt.zero_grad()
            loss = head(cond, cond_mask, state, actions, generator=gen(len(losses) % 4))
            loss.backward()
            opt.step()
            losses.append(float(loss))
        assert sum(losses[-10:]) < 0.5 * sum(losses[:10]), (block, losses[:3], losses[-3:])
    with pytest.raises(ValueError, match="valid"):
        make_head(block="gated")


def test_old_checkpoint_configs_rebuild_the_adaln_zero_block():
    from affordvla.inference.checkpoint import stored_config

    assert stored_config({"action_head": {"hidden_dim": 64}}).action_head.block == "adaln_zero"
    assert stored_config({"action_head": {"block": "groot"}}).action_head.block == "groot"


def test_sample_caches_the_condition_and_cross_kv_bit_for_bit():
    """The Euler loop projects Z_t and computes every cross-attention K/V once; the result is
    exactly the uncached loop's (fp32: the same operations on the same values)."""
    torch.manual_seed(0)
    head = make_head(num_layers=4)
    perturb(head)
    head.eval()
    cond, cond_mask, state, _ = make_batch()
    out = head.sample(cond, cond_mask, state, num_steps=4, generator=gen(5))
    x = torch.randn(B, H, D, generator=gen(5))
    with torch.no_grad():
        for i in range(4):
            x = x + 0.25 * head.velocity(x, torch.full((B,), i / 4), cond, cond_mask, state)
    assert torch.equal(out, x)
    # noise given explicitly is x_0 itself
    assert torch.equal(head.sample(cond, cond_mask, state, num_steps=4, noise=torch.randn(B, H, D, generator=gen(5))), out)
    kv = head.cross_kv(head.condition(cond, cond_mask))
    assert [k is not None for k in kv] == [True, False, True, False]


def test_noise_scale_starts_the_flow_from_scaled_noise():
    """``noise_scale`` s: x_0 = s * eps. The config's value is the default, a call's value wins, 0
    integrates from the noise's mean, and values outside [0, 1] are refused by name."""
    torch.manual_seed(0)
    head = make_head()
    perturb(head)
    head.eval()
    cond, cond_mask, state, _ = make_batch()
    eps = torch.randn(B, H, D, generator=gen(7))

    def euler(x0):
        x = x0.clone()
        with torch.no_grad():
            for i in range(4):
                x = x + 0.25 * head.velocity(x, torch.full((B,), i / 4), cond, cond_mask, state)
        return x

    half = head.sample(cond, cond_mask, state, noise=eps, noise_scale=0.5)
    assert torch.allclose(half, euler(0.5 * eps), atol=1e-6)
    assert not torch.allclose(half, head.sample(cond, cond_mask, state, noise=eps), atol=1e-3)
    zero = head.sample(cond, cond_mask, state, noise=eps, noise_scale=0.0)
    assert torch.allclose(zero, euler(torch.zeros_like(eps)), atol=1e-6)
    # deterministic at 0: any draw gives the same chunk
    assert torch.equal(zero, head.sample(cond, cond_mask, state, generator=gen(8), noise_scale=0.0))
    # the config's noise_scale is the default
    cold = make_head(noise_scale=0.5)
    cold.load_state_dict(head.state_dict())
    cold.eval()
    assert torch.equal(cold.sample(cond, cond_mask, state, noise=eps), half)
    assert torch.equal(cold.sample(cond, cond_mask, state, noise=eps, noise_scale=1.0),
                       head.sample(cond, cond_mask, state, noise=eps))
    with pytest.raises(ValueError, match="noise_scale=1.5: must be in"):
        head.sample(cond, cond_mask, state, noise=eps, noise_scale=1.5)
    with pytest.raises(Exception, match="action_head.noise_scale=-0.1: must be in"):
        make_head(noise_scale=-0.1)


def test_bf16_weights_train_and_sample_with_fp32_islands():
    """Under DeepSpeed bf16 / bf16-true every weight is bf16 while targets, state and time stay fp32:
    the head meets its weights in their dtype, the loss and the integrated chunk are fp32."""
    torch.manual_seed(0)
    head = make_head()
    perturb(head)
    ref = make_head()
    ref.load_state_dict(head.state_dict())
    head = head.to(torch.bfloat16)
    cond, cond_mask, state, actions = make_batch()
    loss = head(cond, cond_mask, state, actions, generator=gen(1))  # fp32 inputs, bf16 weights
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None and p.grad.dtype == torch.bfloat16 for p in head.parameters() if p.requires_grad)
    head.eval()
    out = head.sample(cond.bfloat16(), cond_mask, state, generator=gen(2))
    assert out.dtype == torch.float32
    ref_out = ref.eval().sample(cond, cond_mask, state, generator=gen(2))
    err = (out - ref_out).abs().max().item()
    assert err < 0.1 * ref_out.abs().max().item(), err  # bf16 agrees with fp32 to bf16's precision
    assert err > 0  # and really ran in bf16
    # the time sinusoids are an fp32 island: buckets 999 and 998 stay distinct embeddings
    from affordvla.models.action_head import sinusoidal_embedding

    emb = sinusoidal_embedding(torch.tensor([998.0, 999.0]), 32)
    assert emb.dtype == torch.float32 and not torch.equal(emb[0], emb[1])


def test_repeated_draws_project_the_condition_once_and_match_the_repeated_batch():
    """R noise draws per sample: the condition's projection and the cross-attention K/V run on B rows
    (not B x R), and the loss and every gradient equal those of the batch repeated R times."""
    torch.manual_seed(0)
    r = 4
    head = make_head(repeated_diffusion_steps=r)
    perturb(head)
    cond, cond_mask, state, actions = make_batch()
    rows = []
    handle = head.cond_proj.register_forward_hook(lambda m, inp, out: rows.append(inp[0].shape[0]))
    try:
        loss = head(cond, cond_mask, state, actions, generator=gen(3))
    finally:
        handle.remove()
    assert rows == [B]
    loss.backward()
    grads = {n: p.grad.clone() for n, p in head.named_parameters()}
    head.zero_grad(set_to_none=True)
    # the same draws on the explicitly repeated batch
    g = gen(3)
    n = B * r
    noise = torch.randn(n, H, D, generator=g)
    t = head.sample_time(n, "cpu", generator=g)
    rep = lambda x: x.repeat_interleave(r, dim=0)  # noqa: E731
    a = rep(actions)
    x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * a
    pred = head.velocity(x_t, t, rep(cond), rep(cond_mask), rep(state))
    expected = (pred - (a - noise)).square().mean()
    expected.backward()
    assert torch.allclose(loss, expected, rtol=1e-5, atol=1e-6)
    for name, p in head.named_parameters():
        assert torch.allclose(grads[name], p.grad, rtol=1e-4, atol=1e-6), name
