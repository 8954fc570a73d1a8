# @package _global_
# Training strategy (paper Tab. training strategy)
# Row: One-Stage w/ GT Pooling  (paper, LIBERO avg success: 94.4)
# GT masks pooled throughout; no action-to-mask gradient.
defaults:
  - override /affordance: internal
  - override /schedule: one_stage_gt
  - override /pooling: topk_st

name: ablation_training_one_stage_gt
