# @package _global_
# Ablation row ablation_no_affordance: affordance=none, schedule=one_stage_pred, pooling=topk_st.
# No <AFF> tokens, no affordance head, no mask loss; the action head sees H_t only (pooling has no
# effect; one stage, as there is no affordance pathway to warm up).
# Its rows in the paper's tables:
#   Ablation on affordance integration strategies (paper Tab. ablation_affordance_integration): (a) Baseline (paper LIBERO avg 95.4)
#   Ablation on internal affordance generation and action alignment (paper Tab. ablation_affordance_integration1): (a) Baseline (no affordance) (paper LIBERO avg 95.4)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_no_affordance dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_no_affordance scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: none
  - override /schedule: one_stage_pred
  - override /pooling: topk_st

name: ablation_no_affordance
