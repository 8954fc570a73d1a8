# @package _global_
# scale=cpu: the demo's settings (experiment=quickstart is the full method at this scale). The tiny
# random-init Qwen3-VL trains 2,500 steps (batch 32, frames decoded once into memory) on 100
# recorded expert episodes of the built-in pick_cube task (data/pick_cube, recorded by the first
# run, reused by fingerprint), and its final checkpoint is evaluated on 50 held-out sim episodes.
# ~7 min per run on 2 cores (make demo from a fresh clone, set-up and recording included: ~10 min).
#   python -m affordvla.fit experiment=ablation_pooling_soft scale=cpu
#   python -m affordvla.ablate table=integration_cpu preset=cpu seeds=[0,1]    (make reproduce-cpu)
defaults:
  - override /backbone: tiny
  - override /affordance_head: tiny
  - override /action_head: dit_tiny
  - override /data: pick_cube
  - override /optim: cpu_fast
  - override /trainer: cpu

scale:
  name: cpu
  description: the demo's settings on CPU (tiny model, 100 pick_cube episodes, 2500 steps with a weight EMA, 50 sim episodes); ~7 min
  # The paper's stage 1 freezes a pretrained VLM; this VLM starts from random weights, so stage 1
  # trains it with the affordance head on the mask loss (action head and W_aff still frozen).
  stage1:
    # 400 of 2,500 steps, as 0.2 of 2,000 before: the 500 steps added went to stage 2 (issue 20);
    # a fraction, so that a shorter trainer.max_steps (a quick check) still has both stages
    fraction: 0.16
    freeze: [action_head, w_aff]
record:
  enabled: true
  task: pick_cube
  episodes: 100
  workers: 2
  seed: 0
pooling:
  k: 4
  # extension (paper: 0): the selection's centroid on the patch grid goes into W_aff with the
  # pooled feature; the tiny from-scratch model reads 'where to act' from it (README: extensions)
  position_frequencies: 4
  # ... weighted by the soft predicted mask, which places the cube inside a patch (extension)
  position_weights: mask
# sampling (issue 20): 8 Euler steps from noise at half the training temperature. Chosen on 50
# validation episodes per EMA checkpoint of the spread (mean 70.7% -> 83.3%, minimum 58% -> 72%;
# benchmarks/README.md "inference settings"); training is unchanged by either key
action_head:
  num_inference_steps: 8
  noise_scale: 0.5
data:
  batch_size: 32   # 1.7x the samples/s of 16 on 2 cores
  cache: memory    # every frame decoded once at start-up (~300 MB): no video decoding per step
# twice optim=cpu_fast's LRs: the action head then reads the affordance tokens' content (README: demo)
optim:
  lr_vlm: 6.0e-4
  lr_action_head: 2.0e-3
  lr_rest: 2.0e-3
  foreach: true          # one multi-tensor AdamW update instead of a loop over ~220 parameters
  # evaluate (and serve) the moving average of the weights, not the last step's (issue 20: the last
  # weights' success moved by 30 points with the CPU's rounding)
  ema:
    enabled: true
    decay: 0.999
trainer:
  # 2,500 steps (issue 20): the validation action loss still fell ~2.5x from step 1000 to 2000 on
  # every run of the 2,000-step spread; the compiled vision and affordance head pay for most of it
  max_steps: 2500
  # every trained part compiled for training (inductor's C++ kernels; ~1 min of compilation inside
  # the first steps, counted in the run's time)
  compile: [action_head, language_model, vision, affordance_head]
  val_check_interval: 1000
  num_sanity_val_steps: 0
callbacks:
  sim_eval:
    enabled: true
    at_end: true
    every_n_steps: 1000000   # only the final checkpoint
    sim: pick_cube
    trials: 50
    workers: 2
    timeout_s: 900
