# @package _global_
# Ablation row ablation_training_one_stage_gt: affordance=internal, schedule=one_stage_gt, pooling=topk_st.
# Top-k ST pooling of ground-truth masks throughout (no action-to-mask gradient; train/infer mismatch).
# Its rows in the paper's tables:
#   Ablation on training strategies for affordance conditioning (paper Tab. ablation_training_strategy): One-Stage w/ GT Pooling (paper LIBERO avg 94.4)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_training_one_stage_gt dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_training_one_stage_gt scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: internal
  - override /schedule: one_stage_gt
  - override /pooling: topk_st

name: ablation_training_one_stage_gt
