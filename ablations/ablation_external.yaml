# @package _global_
# Ablation row ablation_external: affordance=external, schedule=one_stage_pred, pooling=hard.
# A frozen external segmenter's masks (batch key external_masks) condition the action head.
# Its rows in the paper's tables:
#   Ablation on affordance integration strategies (paper Tab. ablation_affordance_integration): (c) Explicit External Affordance (paper LIBERO avg 96.5)
#   Ablation on internal affordance generation and action alignment (paper Tab. ablation_affordance_integration1): (b) External Affordance w Action Condition (paper LIBERO avg 96.5)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_external dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_external scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: external
  - override /schedule: one_stage_pred
  - override /pooling: hard

name: ablation_external
