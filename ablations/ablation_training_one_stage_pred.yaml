# @package _global_
# Training strategy (paper Tab. training strategy)
# Row: One-Stage w/ Predicted Pooling  (paper, LIBERO avg success: 96.4)
# Predicted logits pooled (top-k ST) from step 0.
defaults:
  - override /affordance: internal
  - override /schedule: one_stage_pred
  - override /pooling: topk_st

name: ablation_training_one_stage_pred
