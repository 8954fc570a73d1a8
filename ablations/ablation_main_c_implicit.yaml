# @package _global_
# Main ablation (paper Tab. 'internal affordance and action alignment')
# Row: (c) Internal Affordance w/o Action Condition  (paper, LIBERO avg success: 95.9)
# Mask loss only; no affordance conditioning.
defaults:
  - override /affordance: implicit
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_main_c_implicit
