# @package _global_
# Full Afford-VLA (internal affordance, two-stage schedule, top-k ST pooling) with a tiny
# random-init Qwen3-VL on the generated table-top scenes. CPU, a few minutes.
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st
  - override /data: synthetic
  - override /optim: cpu_fast
  - override /trainer: cpu

name: synthetic_afford_vla
trainer:
  max_steps: 300
  val_check_interval: 100
pooling:
  k: 8
