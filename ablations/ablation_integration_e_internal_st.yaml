# @package _global_
# Integration (paper Tab. integration, appendix)
# Row: (e) Explicit Internal Affordance (ours)  (paper, LIBERO avg success: 97.4)
# Predicted logits condition the action head through differentiable top-k ST pooling.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_integration_e_internal_st
