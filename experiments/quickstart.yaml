# @package _global_
# The main job on the embedded default, on CPU: record (or reuse) the built-in robosuite task's
# expert demos with ground-truth masks, train the full Afford-VLA (two-stage schedule, top-k ST
# pooling, internal affordance) with a tiny random-init Qwen3-VL, evaluate the final checkpoint
# in sim through the evaluation callback, and write a report (<run_dir>/report/index.html).
#   make demo   ==   python -m affordvla.fit experiment=quickstart
# CPU ablations (same data, seeds and evaluation):
#   python -m affordvla.fit experiment=quickstart pooling=hard
#   python -m affordvla.fit experiment=quickstart pooling=soft
#   python -m affordvla.fit experiment=quickstart_no_affordance   (affordance=none needs one stage)
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st
  - override /data: pick_cube
  - override /optim: cpu_fast
  - override /trainer: cpu

name: quickstart
record:
  enabled: true
  task: pick_cube
  episodes: 100
  workers: 2
  seed: 0
# The paper's stage 1 freezes a pretrained VLM; this VLM starts from random weights, so stage 1
# trains it with the affordance head on the mask loss (action head and W_aff still frozen).
schedule:
  stages:
    - name: affordance_warmup
      fraction: 0.2
      pool_with: gt
      freeze: [action_head, w_aff]
      act_loss_weight: 0.0
      aff_loss_weight: 1.0
    - name: joint
      pool_with: predicted
      act_loss_weight: 1.0
      aff_loss_weight: 0.5
pooling:
  k: 4
  # extension (paper: 0): the selection's centroid on the patch grid goes into W_aff with the
  # pooled feature; the tiny from-scratch model reads 'where to act' from it (README: extensions)
  position_frequencies: 4
  # ... weighted by the soft predicted mask, which places the cube inside a patch (extension)
  position_weights: mask
data:
  batch_size: 32   # 1.7x the samples/s of 16 on 2 cores
  cache: memory    # every frame decoded once at start-up (~300 MB): no video decoding per step
# twice optim=cpu_fast's LRs: the action head then reads the affordance tokens' content (README: demo)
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
