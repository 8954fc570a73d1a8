name: ablation_afford_vla
seed: 0
run_dir: runs/libero_spatial_two_stage_paper_fraction/seed0
ckpt_path: null
resume:
  mode: never
  allow_changes: []
dry_run: false
scale:
  name: cpu_libero
  description: LIBERO at CPU scale (tiny model, 128 px, 20 scripted episodes x 10
    tasks, 6000 steps with a weight EMA, 100 episodes on the official init states)
  fallback: ''
  stage1:
    steps: null
    fraction: 0.028
    freeze:
    - action_head
    - w_aff
    warmup_steps: null
backbone:
  preset: tiny
  pretrained_path: null
  allow_random_init: true
  tokenizer_vocab_size: 512
  embedding_rows: null
  text_hidden_size: 64
  text_intermediate_size: 128
  text_layers: 2
  text_heads: 4
  text_kv_heads: 2
  text_head_dim: 16
  mrope_section:
  - 4
  - 2
  - 2
  rope_theta: 10000.0
  max_position_embeddings: 4096
  tie_word_embeddings: true
  vision_depth: 2
  vision_hidden_size: 32
  vision_intermediate_size: 64
  vision_heads: 4
  patch_size: 16
  spatial_merge_size: 2
  temporal_patch_size: 2
  num_position_embeddings: 64
  deepstack_visual_indexes:
  - 1
  image:
    resize_to:
    - 128
    - 128
    mean:
    - 0.5
    - 0.5
    - 0.5
    std:
    - 0.5
    - 0.5
    - 0.5
  attn_implementation: sdpa
  fused_vision: true
  dtype: float32
  gradient_checkpointing: false
  freeze_vision_encoder: false
  lora:
    enabled: false
    r: 16
    alpha: 32
    dropout: 0.05
    target_modules:
    - q_proj
    - v_proj
affordance_head:
  num_queries: 4
  dim: 32
  num_layers: 2
  num_heads: 4
  mlp_dim: 64
pooling:
  name: topk_st
  k: 4
  tau: 1.0
  threshold: 0.5
  normalization: sigmoid
  position_frequencies: 4
  position_weights: mask
affordance:
  source: internal
  mask_key: external_masks
  segmenter: null
schedule:
  name: two_stage
  stages:
  - name: affordance_warmup
    steps: null
    fraction: 0.028
    pool_with: gt
    freeze:
    - action_head
    - w_aff
    act_loss_weight: 0.0
    aff_loss_weight: 1.0
    warmup_steps: null
  - name: joint
    steps: null
    fraction: null
    pool_with: predicted
    freeze: []
    act_loss_weight: 1.0
    aff_loss_weight: 0.5
    warmup_steps: null
action_head:
  chunk_size: 8
  action_dim: 7
  state_dim: 8
  hidden_dim: 64
  num_layers: 4
  num_heads: 4
  output_dim: 64
  num_future_tokens: 8
  num_inference_steps: 4
  noise_scale: 1.0
  repeated_diffusion_steps: 4
  noise_beta_alpha: 1.5
  noise_beta_beta: 1.0
  noise_s: 0.999
  num_timestep_buckets: 1000
  dropout: 0.0
  block: groot
data:
  name: lerobot
  views:
  - primary
  - wrist
  image_size: 128
  sources:
  - root: /work/main/data/libero_spatial
    weight: 1.0
    mask_root: null
  modality:
    cameras:
    - observation.images.image
    - observation.images.wrist_image
    state: observation.state
    action: action
    masks:
      masks: affordance_mask
      external_masks: affordance_mask
  val_fraction: 0.1
  skip_bad_frames: false
  max_bad_frames: 100
  check_files: true
  deep_check: false
  num_train_samples: 512
  num_val_samples: 64
  num_objects: 3
  object_size:
  - 0.2
  - 0.3
  episode_end_prob: 0.1
  mask_keys:
  - masks
  - external_masks
  batch_size: 32
  val_batch_size: 16
  num_workers: 0
  cache: memory
  cache_max_gb: 4.0
  seed: 0
  normalization:
    action: min_max
    state: min_max
    stats: meta
    action_identity_dims:
    - -1
    state_identity_dims: []
optim:
  lr_vlm: 0.0006
  lr_action_head: 0.002
  lr_rest: 0.002
  min_lr: 1.0e-05
  betas:
  - 0.9
  - 0.95
  eps: 1.0e-08
  weight_decay: 1.0e-08
  warmup_steps: null
  warmup_ratio: 0.05
  foreach: true
  fused: false
  ema:
    enabled: true
    decay: 0.999
    warmup: true
    start_step: 0
trainer:
  accelerator: cpu
  devices: 1
  num_nodes: 1
  strategy: auto
  deepspeed:
    stage: 2
    offload_optimizer: false
    overlap_comm: true
    contiguous_gradients: true
    allgather_bucket_size: 200000000
    reduce_bucket_size: 200000000
    consolidate_at_end: true
  precision: 32-true
  max_steps: 6000
  fast_dev_run: 0
  log_every_n_steps: 5
  val_check_interval: 2000
  limit_val_batches: 1.0
  num_sanity_val_steps: 0
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  deterministic: false
  enable_progress_bar: true
  benchmark: false
  compile:
  - action_head
  - language_model
  compile_mode: null
  skip_nonfinite_steps: 0
logger:
  name: csv
  project: affordvla
  offline: null
  entity: null
  group: null
  tags: []
  log_images: true
callbacks:
  checkpoint_every_n_steps: null
  save_last: true
  save_top_k: -1
  lr_monitor: true
  sim_eval:
    sim: libero
    trials: 10
    workers: 2
    seed: 1000000
    enabled: true
    every_n_steps: 1000000
    at_end: true
    timeout_s: 2400.0
    max_concurrent: 1
    command: null
    overrides:
    - suite=libero_spatial
    - spec.renderer=fast
    - spec.camera_size=128
    - videos=2
    env: {}
    weights_only: true
record:
  task: libero
  suite: libero_spatial
  tasks: null
  episodes: 20
  out: ''
  workers: 2
  seed: 0
  expert_noise: 0.0
  steps_after_success: 3
  keep_failed: false
  overwrite: false
  fps: null
  codec: av1
  episode_timeout_s: 300.0
  progress: true
  spec:
    renderer: fast
    camera_size: 128
  enabled: true
report:
  enabled: false
  targets: {}
