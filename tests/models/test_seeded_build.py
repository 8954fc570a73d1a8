"""Seeded builds give the same tensors as before the components took their config sections.

``seeded_state_reference.json`` holds, per state_dict key, the shape, sum and absolute sum of seeded
builds computed with the old keyword-argument constructors (``FlowMatchingActionHead(cond_dim=...,
hidden_dim=..., ...)``, ``TwoWayAffordanceDecoder(query_dim=..., dim=..., ...)``,
``AffordanceEmbedder(pooling=build_pooling(...), position_frequencies=...)``, and
:func:`affordvla.models.build.build_policy` copying the sections field by field): the same keys,
the same initialisation, whichever way the parts are built now.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from affordvla.config.schema import ActionHeadConfig, AffordanceHeadConfig, PoolingConfig
from affordvla.models.action_head import FlowMatchingActionHead
from affordvla.models.affordance_head import TwoWayAffordanceDecoder
from affordvla.models.pooling import AffordanceEmbedder

REFERENCE = json.loads((Path(__file__).with_name("seeded_state_reference.json")).read_text())

#: the policies of the reference: overrides over conftest's TEST_SCALE
POLICIES = {
    "internal_topk": ["affordance=internal", "schedule=one_stage_pred"],
    "internal_soft_pos": ["affordance=internal", "schedule=one_stage_pred", "pooling=soft",
                          "pooling.position_frequencies=2", "action_head.block=adaln_zero"],
}


def _digest(state: dict[str, torch.Tensor]) -> dict[str, list]:
    return {k: [list(v.shape), float(v.double().sum()), float(v.double().abs().sum())] for k, v in state.items()}


def _assert_matches(got: dict[str, list], want: dict[str, list]) -> None:
    assert sorted(got) == sorted(want), (sorted(set(got) ^ set(want)))
    bad = [k for k in want if got[k][0] != want[k][0]
           or not all(math.isclose(g, w, rel_tol=1e-9, abs_tol=1e-5) for g, w in zip(got[k][1:], want[k][1:]))]
    assert not bad, {k: (got[k], want[k]) for k in bad[:5]}


@pytest.mark.parametrize("block", ["groot", "adaln_zero"])
def test_action_head_from_its_section_matches_the_reference(block):
    torch.manual_seed(0)
    head = FlowMatchingActionHead(ActionHeadConfig(state_dim=5, action_dim=3, chunk_size=4, hidden_dim=32, num_layers=2,
                                                   num_heads=4, output_dim=48, num_future_tokens=2, block=block),
                                  cond_dim=24)
    _assert_matches(_digest(head.state_dict()), REFERENCE["direct"][f"action_head_{block}"])


def test_affordance_head_and_embedder_from_their_sections_match_the_reference():
    torch.manual_seed(0)
    dec = TwoWayAffordanceDecoder(AffordanceHeadConfig(dim=32, num_layers=2, num_heads=2, mlp_dim=64), query_dim=12, patch_dim=10)
    _assert_matches(_digest(dec.state_dict()), REFERENCE["direct"]["decoder"])
    torch.manual_seed(0)
    emb = AffordanceEmbedder(PoolingConfig(name="topk_st", k=1, position_frequencies=2), vis_dim=4, llm_dim=6, grid=(2, 3))
    _assert_matches(_digest(emb.state_dict()), REFERENCE["direct"]["embedder"])


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_seeded_policy_build_matches_the_reference(compose, name):
    from affordvla.data.datamodule import build_datamodule
    from affordvla.models.build import build_policy

    cfg = compose(*POLICIES[name])
    stats = build_datamodule(cfg.data, cfg.action_head).stats()
    torch.manual_seed(0)
    state = build_policy(cfg, stats).state_dict()
    want = REFERENCE["policy"][name]
    assert len(state) == want["n_keys"]
    parts = {k: v for k, v in state.items() if k.split(".")[0] in ("action_head", "affordance_head", "embedder")}
    _assert_matches(_digest(parts), want["parts"])
    backbone = sum(float(v.double().sum()) for k, v in state.items() if k.startswith("backbone."))
    assert math.isclose(backbone, want["backbone_sum"], abs_tol=1e-3), backbone
