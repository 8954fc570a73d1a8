# @package _global_
# Integration (paper Tab. integration, appendix)
# Row: (a) Baseline  (paper, LIBERO avg success: 95.4)
# No <AFF> tokens, no affordance head; the action head sees H_t only.
defaults:
  - override /affordance: none
  - override /schedule: one_stage_pred
  - override /pooling: topk_st

name: ablation_integration_a_baseline
