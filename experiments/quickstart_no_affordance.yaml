# @package _global_
# The quickstart's "no affordance" row: the same task, data, seeds, steps, batch and evaluation as
# experiment=quickstart, with affordance.source=none (no <AFF> tokens, no head, no mask loss) and,
# as there is no affordance pathway to warm up, one stage over all steps.
#   python -m affordvla.fit experiment=quickstart_no_affordance
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /affordance: none
  - override /schedule: one_stage_pred
  - override /pooling: topk_st
  - override /data: pick_cube
  - override /optim: cpu_fast
  - override /trainer: cpu

name: quickstart_no_affordance
record:
  enabled: true
  task: pick_cube
  episodes: 100
  workers: 2
  seed: 0
schedule:
  stages:
    - name: main
      pool_with: predicted
      act_loss_weight: 1.0
      aff_loss_weight: 0.0
pooling:
  k: 4
  # extension (paper: 0): the selection's centroid on the patch grid goes into W_aff with the
  # pooled feature; the tiny from-scratch model reads 'where to act' from it (README: extensions)
  position_frequencies: 4
  position_weights: mask
data:
  batch_size: 32   # 1.7x the samples/s of 16 on 2 cores
  cache: memory
optim:
  lr_vlm: 6.0e-4
  lr_action_head: 2.0e-3
  lr_rest: 2.0e-3
trainer:
  max_steps: 2000
  val_check_interval: 1000
  enable_progress_bar: true
  num_sanity_val_steps: 0
callbacks:
  sim_eval:
    enabled: true
    every_n_steps: 1000000   # only the final checkpoint (at_end)
    at_end: true
    trials: 50
    workers: 2
    timeout_s: 900
report:
  enabled: true
  targets:
    success_rate: 0.6
    mask_iou: 0.6
