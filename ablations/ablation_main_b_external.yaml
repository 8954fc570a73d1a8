# @package _global_
# Main ablation (paper Tab. 'internal affordance and action alignment')
# Row: (b) External Affordance w Action Condition  (paper, LIBERO avg success: 96.5)
# External segmenter masks condition the action head.
defaults:
  - override /affordance: external
  - override /schedule: one_stage_pred
  - override /pooling: hard

name: ablation_main_b_external
