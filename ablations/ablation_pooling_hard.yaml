# @package _global_
# Pooling (paper Tab. mask pooling)
# Row: Hard Region Pooling  (paper, LIBERO avg success: 91.3)
# Two-stage warmup; stage 2 pools predicted masks (sigmoid(G) > 0.5), no gradient to the mask.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: hard

name: ablation_pooling_hard
