# @package _global_
# scale=cpu_libero: LIBERO at CPU scale. The tiny random-init Qwen3-VL (128 px) trains multi-task
# on the suite's 10 tasks from 20 scripted-expert episodes per task (recorded by the first run in
# LIBERO's own envs, reused by fingerprint; ~42 min for LIBERO-Spatial on 2 cores), and its final
# checkpoint is evaluated by LIBERO's own success predicates on the suite's official init states
# (10 per task: 100 episodes) with the paper's protocol (configs/sim/libero.yaml: 10 wait steps,
# max steps per suite, 8-action chunks, gripper binarised).
# The recording and the evaluation render with spec.renderer=fast at 128 px (both sides alike;
# python -m affordvla.evaluate refuses a checkpoint whose recording rendered otherwise).
#   python -m affordvla.fit experiment=libero_spatial_cpu
#   python -m affordvla.fit experiment=ablation_no_affordance scale=cpu_libero
#   python -m affordvla.fit experiment=ablation_pooling_soft scale=cpu_libero_object    (LIBERO-Object)
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /data: libero_spatial_scripted
  - override /optim: cpu_fast
  - override /trainer: cpu

scale:
  name: cpu_libero
  description: LIBERO at CPU scale (tiny model, 128 px, 20 scripted episodes x 10 tasks, 6000 steps with a weight EMA, 100 episodes on the official init states)
  stage1:
    fraction: 0.2
    freeze: [action_head, w_aff]
record:
  enabled: true
  task: libero
  suite: libero_spatial
  episodes: 20             # per task
  workers: 2
  seed: 0                  # placement seeds 0..199: LIBERO's samplers, never its official init states
  spec:
    renderer: fast
    camera_size: 128
pooling:
  k: 4
  position_frequencies: 4
  position_weights: mask
data:
  batch_size: 32
  cache: memory            # ~22k frames x 2 views at 128 px decoded once (~2.2 GB)
optim:
  lr_vlm: 6.0e-4
  lr_action_head: 2.0e-3
  lr_rest: 2.0e-3
  foreach: true
  ema:
    enabled: true
    decay: 0.999
trainer:
  max_steps: 6000
  compile: [action_head, language_model]
  val_check_interval: 2000
  num_sanity_val_steps: 0
callbacks:
  sim_eval:
    enabled: true
    at_end: true
    every_n_steps: 1000000   # only the final checkpoint
    sim: libero
    trials: 10               # per task: the official init states 0..9
    workers: 2
    timeout_s: 2400
    overrides: [suite=libero_spatial, spec.renderer=fast, spec.camera_size=128, videos=2]
