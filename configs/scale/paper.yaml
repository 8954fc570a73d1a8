# @package _global_
# scale=paper (every ablation row's default): the paper's setting (Sec. 4, Tab. implementation
# details). Qwen3-VL-4B-Instruct from a local folder, 2 views (agent-view + wrist) at 224 px,
# 4 <AFF> queries per view, top-16 pooling (tau 1.0), the two-way affordance decoder, DiT-B
# flow-matching head (8-step chunks, 4 Euler steps), AdamW with LR groups 1e-5 / 1e-4 / 2.5e-5,
# cosine to 1e-6, batch 16 per GPU on 4 GPUs, DeepSpeed ZeRO-2 in bf16, 144K steps (two-stage
# rows: 4K affordance warmup + 140K joint), the four LIBERO suites in LeRobot format with
# affordance masks (python -m affordvla.annotate), logged to wandb.
#   export AFFORDVLA_QWEN3VL_4B=/models/Qwen3-VL-4B-Instruct
#   export AFFORDVLA_LIBERO_DATA=/data/libero          # <suite>/ folders, LeRobot format + masks
#   python -m affordvla.fit experiment=ablation_pooling_soft dry_run=true    # check before you queue
#   python -m affordvla.fit experiment=ablation_pooling_soft                 # 4 GPUs on one node
# Without the weights or the data, fit stops before any work and says so (scale=cpu runs the same
# row on the built-in task). One GPU without DeepSpeed: trainer=gpu trainer.devices=1.
#
# One deliberate difference: the paper warms the LR up over 5K steps, longer than its 4K stage 1,
# so its stage 1 never reaches the peak LR (SPEC.md). Here stage 1 warms up over 400 steps and
# stage 2 over 5K; set scale.stage1.warmup_steps=null to disable the fix (the validator will then
# refuse it, as it refuses every warmup longer than its stage).
defaults:
  - override /backbone: qwen3vl_4b
  - override /affordance_head: two_way
  - override /action_head: dit_b
  - override /data: libero
  - override /optim: adamw
  - override /trainer: deepspeed_zero2
  - override /logger: wandb

scale:
  name: paper
  description: the paper's setting (Qwen3-VL-4B, LIBERO, 144K steps, DeepSpeed ZeRO-2 on 4 GPUs); needs the weights and the data
  fallback: "or run it here on the built-in task: scale=cpu (the demo's settings, ~13 min), scale=tiny (minutes) or scale=smoke (seconds)"
  stage1:
    steps: 4000
    fraction: null
    freeze: [vlm, action_head, w_aff]
    warmup_steps: 400
backbone:
  dtype: float32                 # master weights; DeepSpeed's bf16 mode casts the working copy
  attn_implementation: sdpa      # flash_attention_2 where the flash-attn package is installed (paper)
  gradient_checkpointing: true
pooling:
  k: 16
  tau: 1.0
affordance_head:
  num_queries: 4
action_head:
  chunk_size: 8
  action_dim: 7
  state_dim: 8                   # LIBERO's LeRobot state (eef pos 3, axis-angle 3, gripper 2); the paper's table says 7
  num_inference_steps: 4
  repeated_diffusion_steps: 4
optim:
  lr_vlm: 1.0e-5
  lr_action_head: 1.0e-4
  lr_rest: 2.5e-5
  min_lr: 1.0e-6
  warmup_steps: 5000
  warmup_ratio: null
data:
  batch_size: 16
  val_batch_size: 16
  num_workers: 8
  image_size: 224
  sources:
    - root: ${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_spatial
    - root: ${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_object
    - root: ${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_goal
    - root: ${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_10
trainer:
  devices: 4
  max_steps: 144000
  precision: bf16-mixed
  accumulate_grad_batches: 1
  val_check_interval: 5000
  limit_val_batches: 20
callbacks:
  checkpoint_every_n_steps: 10000
  save_top_k: -1
logger:
  group: libero
