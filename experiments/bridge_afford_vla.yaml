# @package _global_
# The paper's SimplerEnv WidowX/Bridge run (Tab. benchmark_results; Tab. compute_resources):
# as experiments/libero_afford_vla.yaml (Qwen3-VL-4B from a local folder, 2 views, 4 <AFF> queries
# per view, top-16 ST pooling, tau 1.0, DiT-B, AdamW 1e-5 / 1e-4 / 2.5e-5, bf16, ZeRO-2, batch 16
# per GPU), on BridgeData V2 with 8 GPUs and 4K + 200K steps.
#
#   export AFFORDVLA_QWEN3VL_4B=/models/Qwen3-VL-4B-Instruct AFFORDVLA_BRIDGE_ROOT=/data/bridge
#   python -m affordvla.fit experiment=bridge_afford_vla dry_run=true
#   python -m affordvla.fit experiment=bridge_afford_vla
#
# Stage 1 warms the LR up over 400 steps, stage 2 over 5K (the paper's 5K exceeds its 4K stage 1).
defaults:
  - override /backbone: qwen3vl_4b
  - override /affordance_head: two_way
  - override /action_head: dit_b
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st
  - override /data: bridge
  - override /optim: adamw
  - override /trainer: deepspeed_zero2
  - override /logger: wandb

name: bridge_afford_vla
seed: 0
backbone:
  dtype: float32
  attn_implementation: sdpa      # flash_attention_2 where flash-attn is installed (paper)
  gradient_checkpointing: true
pooling:
  name: topk_st
  k: 16
  tau: 1.0
affordance_head:
  num_queries: 4
action_head:
  chunk_size: 8
  action_dim: 7
  state_dim: 7                   # the paper's 7/7; must match your conversion's observation.state
  num_inference_steps: 4
  repeated_diffusion_steps: 4
optim:
  lr_vlm: 1.0e-5
  lr_action_head: 1.0e-4
  lr_rest: 2.5e-5
  min_lr: 1.0e-6
  warmup_steps: 5000
  warmup_ratio: null
schedule:
  stages:
    - name: affordance_warmup
      steps: 4000
      pool_with: gt
      freeze: [vlm, action_head, w_aff]
      act_loss_weight: 0.0
      aff_loss_weight: 1.0
      warmup_steps: 400
    - name: joint
      pool_with: predicted
      act_loss_weight: 1.0
      aff_loss_weight: 0.5
      warmup_steps: 5000
data:
  batch_size: 16
  val_batch_size: 16
  num_workers: 8
trainer:
  devices: 8
  max_steps: 204000
  precision: bf16-mixed
  val_check_interval: 5000
  limit_val_batches: 20
callbacks:
  checkpoint_every_n_steps: 10000
logger:
  group: bridge
