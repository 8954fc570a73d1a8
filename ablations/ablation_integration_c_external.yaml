# @package _global_
# Integration (paper Tab. integration, appendix)
# Row: (c) Explicit External Affordance  (paper, LIBERO avg success: 96.5)
# A frozen external segmenter's masks (batch key external_masks) condition the action head.
defaults:
  - override /affordance: external
  - override /schedule: one_stage_pred
  - override /pooling: hard

name: ablation_integration_c_external
