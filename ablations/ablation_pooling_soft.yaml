# @package _global_
# Pooling ablation (paper Tab. pooling), row "Dense Soft Mask Pooling" (LIBERO 96.0).
# Two-stage warmup; in stage 2 predicted masks are pooled with dense soft weights.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: soft

name: ablation_pooling_soft
