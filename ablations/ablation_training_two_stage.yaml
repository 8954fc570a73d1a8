# @package _global_
# Training strategy (paper Tab. training strategy)
# Row: Two-Stage Warmup + Predicted Pooling (ours)  (paper, LIBERO avg success: 97.4)
# Affordance warmup with GT pooling, then predicted pooling (top-k ST).
defaults:
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_training_two_stage
