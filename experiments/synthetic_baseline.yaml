# @package _global_
# The no-affordance baseline on the same generated scenes and budget as synthetic_afford_vla.
defaults:
  - override /backbone: tiny
  - override /action_head: dit_tiny
  - override /affordance: none
  - override /schedule: one_stage_pred
  - override /data: synthetic
  - override /optim: cpu_fast
  - override /trainer: cpu

name: synthetic_baseline
trainer:
  max_steps: 300
  val_check_interval: 100
