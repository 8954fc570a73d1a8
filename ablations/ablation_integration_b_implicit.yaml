# @package _global_
# Integration (paper Tab. integration, appendix)
# Row: (b) Implicit Internal Affordance  (paper, LIBERO avg success: 95.9)
# Mask loss trains the affordance head; its embedding does not condition the action head.
defaults:
  - override /affordance: implicit
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_integration_b_implicit
