# @package _global_
# Ablation row ablation_pooling_hard: affordance=internal, schedule=two_stage, pooling=hard.
# Two-stage warmup; stage 2 pools the predicted mask's hard region (no gradient to the mask).
# Its rows in the paper's tables:
#   Ablation on mask pooling designs (paper Tab. ablation_mask_pooling): Hard Region Pooling (paper LIBERO avg 91.3)
#   Ablation on affordance integration strategies (paper Tab. ablation_affordance_integration): (d) Explicit Internal Affordance + Hard Pooling (paper LIBERO avg 91.3)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_pooling_hard dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_pooling_hard scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: hard

name: ablation_pooling_hard
