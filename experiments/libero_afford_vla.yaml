# @package _global_
# The paper's LIBERO run (Tab. benchmark_results): the full Afford-VLA at the paper's scale
# (configs/scale/paper.yaml: Qwen3-VL-4B-Instruct from a local folder, the two-way decoder, DiT-B,
# 144K steps on 4 GPUs with DeepSpeed ZeRO-2 in bf16, the four LIBERO suites trained jointly).
# The same configuration as the ablation row experiment=ablation_afford_vla, under its own name.
#
#   export AFFORDVLA_QWEN3VL_4B=/models/Qwen3-VL-4B-Instruct
#   export AFFORDVLA_LIBERO_DATA=/data/libero          # <suite>/ folders, LeRobot format + masks
#   python -m affordvla.fit experiment=libero_afford_vla dry_run=true    # check before you queue
#   python -m affordvla.fit experiment=libero_afford_vla                 # 4 GPUs on one node
#   (clusters: README "Clusters")
defaults:
  - override /scale: paper
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: libero_afford_vla
seed: 0
