# @package _global_
# Ablation row ablation_afford_vla: affordance=internal, schedule=two_stage, pooling=topk_st.
# The full method: predicted logits condition the action head through differentiable top-k ST pooling,
# after a two-stage warmup.
# Its rows in the paper's tables:
#   Ablation on mask pooling designs (paper Tab. ablation_mask_pooling): Sparse Top-K ST Patch Pooling (paper LIBERO avg 97.4)
#   Ablation on training strategies for affordance conditioning (paper Tab. ablation_training_strategy): Two-Stage Warmup + Predicted Pooling (Ours) (paper LIBERO avg 97.4)
#   Ablation on affordance integration strategies (paper Tab. ablation_affordance_integration): (e) Explicit Internal Affordance (paper LIBERO avg 97.4)
#   Ablation on internal affordance generation and action alignment (paper Tab. ablation_affordance_integration1): (d) Internal Affordance w Action Aligned (ours) (paper LIBERO avg 97.4)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_afford_vla dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_afford_vla scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_afford_vla
