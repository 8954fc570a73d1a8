# @package _global_
# Ablation row ablation_pooling_soft: affordance=internal, schedule=two_stage, pooling=soft.
# Two-stage warmup; stage 2 pools predicted masks with dense soft weights.
# Its rows in the paper's tables:
#   Ablation on mask pooling designs (paper Tab. ablation_mask_pooling): Dense Soft Mask Pooling (paper LIBERO avg 96.0)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_pooling_soft dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_pooling_soft scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: soft

name: ablation_pooling_soft
