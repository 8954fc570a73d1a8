# @package _global_
# Pooling (paper Tab. mask pooling)
# Row: Dense Soft Mask Pooling  (paper, LIBERO avg success: 96.0)
# Two-stage warmup; stage 2 pools predicted masks with dense soft weights.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: soft

name: ablation_pooling_soft
