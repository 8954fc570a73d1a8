# @package _global_
# Integration (paper Tab. integration, appendix)
# Row: (d) Explicit Internal Affordance + Hard Pooling  (paper, LIBERO avg success: 91.3)
# Predicted masks condition the action head through non-differentiable hard pooling.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: hard

name: ablation_integration_d_internal_hard
