"""The composed policy: every affordance source end to end, padding, normalisation, inference."""

from __future__ import annotations

import pytest
import torch

from affordvla.models.build import build_policy
from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.data.normalize import KeyNormalizer


def _policy_and_batch(compose, *overrides):
    cfg = compose(*overrides)
    check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    return build_policy(cfg, dm.stats()), next(iter(dm.val_dataloader())), cfg


@pytest.mark.parametrize(
    "source, has_head, conditions",
    [("none", False, False), ("implicit", True, False), ("internal", True, True), ("external", False, True), ("gt", False, True)],
)
def test_each_affordance_source_trains_and_predicts(compose, source, has_head, conditions):
    schedule = "two_stage" if has_head else "one_stage_pred"
    policy, batch, cfg = _policy_and_batch(compose, f"affordance={source}", f"schedule={schedule}")
    assert (policy.affordance_head is not None) == has_head
    assert (policy.embedder is not None) == conditions
    assert hasattr(policy.backbone, "aff_queries") == has_head
    out = policy(batch, pool_with="predicted")
    assert torch.isfinite(out.loss_act)
    assert (out.loss_aff is not None) == has_head
    (out.loss_act + (out.loss_aff if out.loss_aff is not None else 0)).backward()
    pred = policy.predict_action(batch)
    b = batch["state"].shape[0]
    assert pred["actions"].shape == (b, cfg.action_head.chunk_size, cfg.action_head.action_dim)
    assert ("affordance_logits" in pred) == has_head
    assert ("selection" in pred) == conditions


def test_gt_source_needs_masks_at_inference(compose):
    policy, batch, _ = _policy_and_batch(compose, "affordance=gt", "schedule=one_stage_pred")
    obs = {k: batch[k] for k in ("images", "instruction", "state")}
    with pytest.raises(KeyError, match="masks"):
        policy.predict_action(obs)


def test_condition_tokens_change_the_action_head_input(compose):
    """r_t is appended to H_t: the internal source's condition is longer by V tokens than the baseline's."""
    policy, batch, cfg = _policy_and_batch(compose, "affordance=internal", "schedule=one_stage_pred")
    enc = policy.backbone(batch["images"], batch["instruction"])
    _, _, cond = policy._affordance(enc, batch, "predicted")
    z, z_mask = policy._action_condition(enc, cond)
    assert z.shape[1] == enc.hidden.shape[1] + len(cfg.data.views)
    assert z_mask[:, -len(cfg.data.views):].all()
    # AFF and padding positions are masked out of H_t
    is_aff = policy.backbone.build_input_ids(batch["instruction"], z.device)[0] == policy.backbone.ids["<AFF>"]
    assert not z_mask[:, : enc.hidden.shape[1]][is_aff].any()


def test_padding_in_a_batch_does_not_change_a_samples_actions(compose):
    """Right padding (a longer instruction beside it) must not change a sample's predicted chunk."""
    policy, batch, _ = _policy_and_batch(compose, "affordance=internal", "schedule=one_stage_pred")
    policy.eval()
    one = {"images": batch["images"][:1], "instruction": batch["instruction"][:1], "state": batch["state"][:1]}
    two = {
        "images": batch["images"][:2],
        "instruction": [batch["instruction"][0], batch["instruction"][1] + " and then place it on the left near the blue bowl"],
        "state": batch["state"][:2],
    }
    def velocity(obs):
        enc = policy.backbone(obs["images"], obs["instruction"])
        _, _, cond = policy._affordance(enc, obs, "predicted")
        z, z_mask = policy._action_condition(enc, cond)
        return policy.action_head.velocity(x_t[: len(obs["instruction"])], t[: len(obs["instruction"])], z, z_mask,
                                           policy.normalizer.state.normalize(obs["state"]))

    torch.manual_seed(0)
    with torch.no_grad():  # AdaLN gates start at zero (the head ignores Z_t): perturb so it listens
        for p in policy.action_head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x_t, t = torch.randn(2, 8, 7), torch.rand(2)
    with torch.no_grad():
        a, b = velocity(one)[0], velocity(two)[0]
        other = velocity({**one, "instruction": ["grasp the purple circle"]})[0]
    assert torch.allclose(a, b, atol=1e-4), (a - b).abs().max()
    assert not torch.allclose(a, other, atol=1e-3), "the condition does not reach the action head"


def test_predicted_actions_are_in_env_units(compose):
    """The action head works in normalised space; predict_action returns un-normalised actions."""
    policy, batch, _ = _policy_and_batch(compose, "affordance=none", "schedule=one_stage_pred")
    norm = policy.normalizer.action
    # with an action head that outputs exactly -1 everywhere, the result must be the per-dim min
    # on min-max dims and -1 on the raw gripper dim
    policy.action_head.sample = lambda *a, **k: -torch.ones(batch["state"].shape[0], 8, 7)  # type: ignore[method-assign]
    out = policy.predict_action(batch)["actions"]
    expected = norm.min.clone()
    expected[-1] = -1.0
    const = (norm.max - norm.min) < 1e-6
    expected[const] = norm.min[const] - 1.0
    assert torch.allclose(out[0, 0], expected, atol=1e-5)


def test_key_normalizer_round_trip_and_raw_dims():
    stats = {"min": [-2.0, 0.0, 5.0, -1.0], "max": [2.0, 10.0, 5.0, 1.0], "mean": [0.0] * 4, "std": [1.0] * 4}
    n = KeyNormalizer("action", "min_max", stats, identity_dims=[-1])
    x = torch.tensor([[-2.0, 10.0, 5.0, 0.3], [2.0, 0.0, 5.0, -0.7]])
    y = n.normalize(x)
    assert torch.allclose(y[:, :2], torch.tensor([[-1.0, 1.0], [1.0, -1.0]]))
    assert torch.allclose(y[:, 2], torch.zeros(2))  # a constant dim maps to 0, not to a blow-up
    assert torch.allclose(y[:, 3], x[:, 3])  # the gripper stays raw
    assert torch.allclose(n.unnormalize(y), x, atol=1e-6)
    with pytest.raises(ValueError, match="3 dims"):
        n.normalize(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="valid: min_max, mean_std, identity"):
        KeyNormalizer("action", "quantile", stats)


def test_external_source_with_a_frozen_segmenter_matches_data_masks(compose):
    """affordance.segmenter=color_prompt makes the external masks itself, equal to the data's."""
    policy, batch, _ = _policy_and_batch(compose, "affordance=external", "affordance.segmenter=color_prompt",
                                         "schedule=one_stage_pred", "data.mask_keys=[]")
    assert "external_masks" not in batch
    made = policy.source.provide_masks(batch)["external_masks"]
    _, full, _ = _policy_and_batch(compose, "affordance=external", "schedule=one_stage_pred")
    assert torch.equal(made, full["external_masks"])
    obs = {k: batch[k] for k in ("images", "instruction", "state")}
    assert policy.predict_action(obs)["selection"].shape[:2] == (batch["state"].shape[0], 2)


def test_bf16_backbone_meets_fp32_heads(compose):
    """A bf16 backbone (e.g. for inference) feeds the fp32 heads without dtype errors."""
    policy, batch, _ = _policy_and_batch(compose, "affordance=internal", "schedule=one_stage_pred")
    policy.backbone.model.to(torch.bfloat16)
    out = policy.predict_action(batch)
    assert out["actions"].dtype == torch.float32 and torch.isfinite(out["actions"]).all()


def test_training_bf16_vlm_weights_is_rejected(compose):
    from affordvla.errors import ConfigError

    with pytest.raises(ConfigError, match="no fp32 master copy"):
        check_fit_config(compose("backbone.dtype=bfloat16"))
    check_fit_config(compose("backbone.dtype=bfloat16", "backbone.lora.enabled=true"))  # LoRA adapters: allowed
