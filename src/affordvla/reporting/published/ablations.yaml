# The paper's ablation tables (rows = ablations/<experiment>.yaml; libero = the paper's LIBERO average, %).
# properties: true = checkmark, false = cross, text as printed. Read by affordvla.reporting.tables
# (and so by affordvla.ablate, affordvla.sweep's files and affordvla.tables).
ablations:
  pooling:
    title: Ablation on mask pooling designs
    label: tab:ablation_mask_pooling
    first_column: Pooling Design
    properties: [Differentiable, Localized Focus]
    note: All variants use the two-stage warmup schedule; stage 2 pools predicted masks.
    rows:
    - key: hard
      experiment: ablation_pooling_hard
      label: Hard Region Pooling
      properties: [false, true]
      libero: 91.3
    - key: soft
      experiment: ablation_pooling_soft
      label: Dense Soft Mask Pooling
      properties: [true, false]
      libero: 96.0
    - key: topk_st
      experiment: ablation_afford_vla
      label: Sparse Top-K ST Patch Pooling
      properties: [true, true]
      libero: 97.4
      ours: true
  training_strategy:
    title: Ablation on training strategies for affordance conditioning
    label: tab:ablation_training_strategy
    first_column: Training Strategy
    properties: [Cond. Reliability, Action-to-Mask Feedback, Train-Infer Alignment]
    note: Pooling fixed to sparse top-K ST for all strategies.
    rows:
    - key: one_stage_gt
      experiment: ablation_training_one_stage_gt
      label: One-Stage w/ GT Pooling
      properties: [High, false, false]
      libero: 94.4
    - key: one_stage_pred
      experiment: ablation_training_one_stage_pred
      label: One-Stage w/ Predicted Pooling
      properties: [Low, true, true]
      libero: 96.4
    - key: two_stage
      experiment: ablation_afford_vla
      label: Two-Stage Warmup + Predicted Pooling (Ours)
      properties: [High, true, true]
      libero: 97.4
      ours: true
  integration:
    title: Ablation on affordance integration strategies
    label: tab:ablation_affordance_integration
    first_column: Integration Strategy
    properties: [Explicit Aff., Internal Head, Differentiable]
    note: ''
    rows:
    - key: a_baseline
      experiment: ablation_no_affordance
      label: (a) Baseline
      properties: [false, false, false]
      libero: 95.4
    - key: b_implicit
      experiment: ablation_implicit
      label: (b) Implicit Internal Affordance
      properties: [false, true, false]
      libero: 95.9
    - key: c_external
      experiment: ablation_external
      label: (c) Explicit External Affordance
      properties: [true, false, false]
      libero: 96.5
    - key: d_internal_hard
      experiment: ablation_pooling_hard
      label: (d) Explicit Internal Affordance + Hard Pooling
      properties: [true, true, false]
      libero: 91.3
    - key: e_internal_st
      experiment: ablation_afford_vla
      label: (e) Explicit Internal Affordance
      properties: [true, true, true]
      libero: 97.4
      ours: true
  integration_cpu:
    # derived: the integration table's rows that run on CPU (the external row needs a frozen external
    # segmenter's masks in sim too) plus dense soft pooling from the pooling table, ours last
    # one table for every CPU preset (pick_cube, LIBERO-Spatial, LIBERO-Object): the caption names the
    # preset and its sim
    title: Affordance integration at CPU scale
    label: tab:ablation_affordance_integration_cpu
    first_column: Integration Strategy
    properties: [Explicit Aff., Internal Head, Differentiable]
    note: The integration table's rows that run on CPU, plus dense soft pooling; paper numbers are LIBERO averages.
    rows:
    - from: integration.a_baseline
    - from: integration.b_implicit
    - from: integration.d_internal_hard
    - from: pooling.soft
      label: Explicit Internal + Dense Soft Pooling
      properties: [true, true, true]
    - from: integration.e_internal_st
      label: (e) Explicit Internal Affordance (top-k ST)
  main_ablation:
    title: Ablation on internal affordance generation and action alignment
    label: tab:ablation_affordance_integration1
    first_column: Integration Strategy
    properties: [Internalized Generation, Action Alignment]
    note: ''
    rows:
    - key: a_baseline
      experiment: ablation_no_affordance
      label: (a) Baseline (no affordance)
      properties: [false, false]
      libero: 95.4
    - key: b_external
      experiment: ablation_external
      label: (b) External Affordance w Action Condition
      properties: [false, true]
      libero: 96.5
    - key: c_implicit
      experiment: ablation_implicit
      label: (c) Internal Affordance w/o Action Condition
      properties: [true, false]
      libero: 95.9
    - key: d_ours
      experiment: ablation_afford_vla
      label: (d) Internal Affordance w Action Aligned (ours)
      properties: [true, true]
      libero: 97.4
      ours: true
