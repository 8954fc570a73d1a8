# @package _global_
# Main ablation (paper Tab. 'internal affordance and action alignment')
# Row: (a) Baseline (no affordance)  (paper, LIBERO avg success: 95.4)
# No <AFF> tokens, no affordance head.
defaults:
  - override /affordance: none
  - override /schedule: one_stage_pred
  - override /pooling: topk_st

name: ablation_main_a_baseline
