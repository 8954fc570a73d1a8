# @package _global_
# scale=tiny: minutes on CPU. The tiny random-init model trains 120 steps on 24 recorded episodes of
# the built-in pick_cube task (data/pick_cube_ablate_tiny, recorded by the first run, reused by
# fingerprint) and its final checkpoint is evaluated on 10 sim episodes. A smoke test of the
# whole pipeline (record, train, evaluate), not a replication: expect success rates near 0.
#   python -m affordvla.ablate table=pooling preset=tiny
# Stage 1 of the two-stage rows keeps the paper's shape (frozen VLM), scaled to max_steps.
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /data: pick_cube
  - override /optim: cpu_fast
  - override /trainer: cpu

scale:
  name: tiny
  description: minutes on CPU (tiny model, 24 pick_cube episodes, 120 steps, 10 sim episodes); a pipeline check
record:
  enabled: true
  task: pick_cube
  episodes: 24
  workers: 2
  seed: 0
  out: data/pick_cube_ablate_tiny
data:
  batch_size: 16
pooling:
  k: 4
trainer:
  max_steps: 120
  val_check_interval: 120
  num_sanity_val_steps: 0
callbacks:
  sim_eval:
    enabled: true
    at_end: true
    every_n_steps: 1000000   # only the final checkpoint
    sim: pick_cube
    trials: 10
    workers: 2
