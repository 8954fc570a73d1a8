# @package _global_
# Main ablation (paper Tab. 'internal affordance and action alignment')
# Row: (d) Internal Affordance w Action Aligned (ours)  (paper, LIBERO avg success: 97.4)
# Full Afford-VLA: two-stage, top-k ST pooling.
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_main_d_ours
