# @package _global_
# The paper's SimplerEnv WidowX/Bridge run (Tab. benchmark_results; Tab. compute_resources):
# the paper's scale (configs/scale/paper.yaml, as experiments/libero_afford_vla.yaml: Qwen3-VL-4B from a local folder, 2 views, 4 <AFF> queries
# per view, top-16 ST pooling, tau 1.0, DiT-B, AdamW 1e-5 / 1e-4 / 2.5e-5, bf16, ZeRO-2, batch 16
# per GPU), on BridgeData V2 with 8 GPUs and 4K + 200K steps.
#
#   export AFFORDVLA_QWEN3VL_4B=/models/Qwen3-VL-4B-Instruct AFFORDVLA_BRIDGE_ROOT=/data/bridge
#   python -m affordvla.fit experiment=bridge_afford_vla dry_run=true
#   python -m affordvla.fit experiment=bridge_afford_vla
#
# Stage 1 warms the LR up over 400 steps, stage 2 over 5K (the paper's 5K exceeds its 4K stage 1).
defaults:
  - override /scale: paper
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st
  - override /data: bridge

name: bridge_afford_vla
seed: 0
action_head:
  state_dim: 7                   # the paper's 7/7; must match your conversion's observation.state
data:
  sources:                       # data=bridge's dataset, not scale=paper's LIBERO suites
    - root: ${oc.env:AFFORDVLA_BRIDGE_ROOT,/data/bridge}
trainer:
  devices: 8
  max_steps: 204000
logger:
  group: bridge
