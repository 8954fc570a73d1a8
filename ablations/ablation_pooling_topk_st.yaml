# @package _global_
# Pooling (paper Tab. mask pooling)
# Row: Sparse Top-K ST Patch Pooling (ours)  (paper, LIBERO avg success: 97.4)
# Two-stage warmup; stage 2 pools predicted logits with top-k straight-through.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_pooling_topk_st
