# @package _global_
# scale=smoke (fit's default): the tiny random-init model on generated table-top scenes at 64 px
# (a 4x4 patch grid), 16 training samples, 20 steps. Seconds on CPU: for tests and first checks,
# not for results.
#   python -m affordvla.fit experiment=ablation_pooling_soft scale=smoke
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /data: synthetic
  - override /optim: cpu_fast
  - override /trainer: cpu

scale:
  name: smoke
  description: seconds on CPU (tiny model, generated 64 px scenes, 20 steps); for tests, not results
data:
  num_train_samples: 16
  num_val_samples: 4
  batch_size: 2
  val_batch_size: 2
  image_size: 64
backbone:
  image:
    resize_to: [64, 64]
pooling:
  k: 4
trainer:
  max_steps: 20
  val_check_interval: 20
