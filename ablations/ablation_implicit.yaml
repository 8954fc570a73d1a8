# @package _global_
# Ablation row ablation_implicit: affordance=implicit, schedule=two_stage, pooling=topk_st.
# The mask loss trains the affordance head; its embedding does not condition the action head.
# Its rows in the paper's tables:
#   Ablation on affordance integration strategies (paper Tab. ablation_affordance_integration): (b) Implicit Internal Affordance (paper LIBERO avg 95.9)
#   Ablation on internal affordance generation and action alignment (paper Tab. ablation_affordance_integration1): (c) Internal Affordance w/o Action Condition (paper LIBERO avg 95.9)
# A row holds only the method's axes; its scale is the paper's (configs/scale/paper.yaml).
#   python -m affordvla.fit experiment=ablation_implicit dry_run=true     # paper scale: needs the weights and LIBERO
#   python -m affordvla.fit experiment=ablation_implicit scale=cpu        # the built-in task at the demo's settings
defaults:
  - override /scale: paper
  - override /affordance: implicit
  - override /schedule: two_stage
  - override /pooling: topk_st

name: ablation_implicit
