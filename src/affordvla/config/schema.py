"""Typed (structured) configuration: one dataclass per config group, composed by Hydra.

Every YAML under ``configs/`` merges into these dataclasses in struct mode, so an unknown key or a
value of the wrong type fails at composition time, naming the key. Choices among registered
components (pooling strategy, affordance source, ...) are checked in :mod:`affordvla.config.validate`
before any model is built.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING


@dataclass
class LoraConfig:
    enabled: bool = False
    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    target_modules: List[str] = field(default_factory=lambda: ["q_proj", "v_proj"])


@dataclass
class ImageConfig:
    """Qwen-VL image input. Paper: 224 px upsized by smart-resize to 256 -> 16x16 patches."""

    resize_to: List[int] = field(default_factory=lambda: [256, 256])
    mean: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    std: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])


@dataclass
class BackboneConfig:
    """Qwen3-VL. ``pretrained_path`` (a local folder) overrides the architecture fields."""

    preset: str = "tiny"
    pretrained_path: Optional[str] = None
    allow_random_init: bool = True
    tokenizer_vocab_size: int = 512
    text_hidden_size: int = 64
    text_intermediate_size: int = 128
    text_layers: int = 2
    text_heads: int = 4
    text_kv_heads: int = 2
    text_head_dim: int = 16
    mrope_section: List[int] = field(default_factory=lambda: [4, 2, 2])
    rope_theta: float = 10000.0
    max_position_embeddings: int = 4096
    tie_word_embeddings: bool = True
    vision_depth: int = 2
    vision_hidden_size: int = 32
    vision_intermediate_size: int = 64
    vision_heads: int = 4
    patch_size: int = 16
    spatial_merge_size: int = 2
    temporal_patch_size: int = 2
    num_position_embeddings: int = 64
    deepstack_visual_indexes: List[int] = field(default_factory=lambda: [1])
    image: ImageConfig = field(default_factory=ImageConfig)
    attn_implementation: str = "sdpa"
    #: one batched attention call for same-size images and a matmul patch embedding in the vision
    #: encoder (same weights and maths; affordvla.models.fused_vision); false: transformers' own
    fused_vision: bool = True
    dtype: str = "float32"
    gradient_checkpointing: bool = False
    freeze_vision_encoder: bool = False
    lora: LoraConfig = field(default_factory=LoraConfig)


@dataclass
class AffordanceHeadConfig:
    """The two-way query-patch decoder D_aff and the <AFF> queries (K per view)."""

    num_queries: int = 4
    dim: int = 256
    num_layers: int = 2
    num_heads: int = 8
    mlp_dim: int = 1024


@dataclass
class PoolingConfig:
    """Mask pooling: ``hard`` (region), ``soft`` (dense), ``topk_st`` (sparse top-k straight-through)."""

    name: str = "topk_st"
    k: int = 16
    tau: float = 1.0
    threshold: float = 0.5
    normalization: str = "sigmoid"
    #: extension (paper: 0): Fourier features of the selection's centroid on the patch grid are
    #: concatenated to the pooled feature before W_aff (affordvla.models.pooling.AffordanceEmbedder)
    position_frequencies: int = 0
    #: the centroid's weights: ``selection`` (the pooling's own) or ``mask`` (the soft mask, sigmoid(G)
    #: or the given coverage: sub-patch precise)
    position_weights: str = "selection"


@dataclass
class AffordanceConfig:
    """Where the affordance that conditions the action head comes from.

    ``none``: no <AFF> tokens, no head. ``implicit``: head trained by the mask loss, embedding not
    given to the action head. ``internal``: predicted logits -> pooling. ``external``: masks from an
    external segmenter (``mask_key`` in the batch) condition the action head. ``gt``: oracle masks.
    """

    source: str = "internal"
    mask_key: str = "external_masks"
    #: ``external`` only: a frozen segmenter (e.g. ``color_prompt``) that produces the masks from
    #: the images and instruction whenever the batch/observation lacks ``mask_key``
    segmenter: Optional[str] = None


@dataclass
class StageConfig:
    """One training stage. Length: ``steps`` or ``fraction`` of trainer.max_steps; a last stage with
    neither runs to the end. ``pool_with``: ``gt`` or ``predicted``. ``freeze``: parts not trained."""

    name: str = "main"
    steps: Optional[int] = None
    fraction: Optional[float] = None
    pool_with: str = "predicted"
    freeze: List[str] = field(default_factory=list)
    act_loss_weight: float = 1.0
    aff_loss_weight: float = 0.5
    # LR warmup of this stage; null: optim.warmup_steps / optim.warmup_ratio
    warmup_steps: Optional[int] = None


@dataclass
class ScheduleConfig:
    name: str = "two_stage"
    stages: List[StageConfig] = field(default_factory=lambda: [StageConfig()])


@dataclass
class ActionHeadConfig:
    """GR00T-style flow-matching DiT (paper: DiT-B, 16 layers). Chunk H and action dim D."""

    chunk_size: int = 8
    action_dim: int = 7
    state_dim: int = 8
    hidden_dim: int = 768
    num_layers: int = 16
    num_heads: int = 12
    output_dim: int = 1024
    num_future_tokens: int = 32
    num_inference_steps: int = 4
    repeated_diffusion_steps: int = 4
    noise_beta_alpha: float = 1.5
    noise_beta_beta: float = 1.0
    noise_s: float = 0.999
    num_timestep_buckets: int = 1000
    dropout: float = 0.0
    #: DiT block form: ``groot`` (GR00T's gate-free AdaLN on the attention norm, as the paper keeps
    #: it) or ``adaln_zero`` (the DiT paper's zero-initialised gated AdaLN on attention and MLP)
    block: str = "groot"


@dataclass
class NormalizationConfig:
    """Per-key normalisation: ``min_max`` (to [-1, 1]), ``mean_std``, ``identity``.
    ``*_identity_dims``: dims kept raw (reference: the gripper, last action dim)."""

    action: str = "min_max"
    state: str = "min_max"
    #: ``meta``: read meta/stats.json where it has the key (else compute); ``compute``: from the training frames
    stats: str = "meta"
    action_identity_dims: List[int] = field(default_factory=lambda: [-1])
    state_identity_dims: List[int] = field(default_factory=list)


@dataclass
class ModalityConfig:
    """Which dataset column is which modality (LeRobot datasets). ``cameras``: the camera feature
    key of each view in ``data.views``, in the same order. ``masks``: batch mask key -> parquet
    column prefix (``<prefix>.<view>`` holds mask PNG paths relative to the mask root)."""

    cameras: List[str] = field(default_factory=list)
    state: str = "observation.state"
    action: str = "action"
    masks: Dict[str, str] = field(default_factory=lambda: {"masks": "affordance_mask", "external_masks": "affordance_mask"})


@dataclass
class DatasetSourceConfig:
    """One LeRobot dataset of a mixture; ``weight`` is its share of the samples drawn."""

    root: str = MISSING
    weight: float = 1.0
    mask_root: Optional[str] = None  # default: <root>/affordance_masks


@dataclass
class DataConfig:
    name: str = "synthetic"
    views: List[str] = field(default_factory=lambda: ["primary", "wrist"])
    #: synthetic: render size; lerobot: frames and masks are resized to this square size (null: native)
    image_size: Optional[int] = 128
    sources: List[DatasetSourceConfig] = field(default_factory=list)
    modality: ModalityConfig = field(default_factory=ModalityConfig)
    #: fraction of episodes held out for validation (lerobot), seeded
    val_fraction: float = 0.1
    #: drop frames that fail validation (NaN/inf, bad mask) instead of failing; the count is logged
    skip_bad_frames: bool = False
    #: the start-up validation pass opens every mask PNG header and checks video frame counts
    check_files: bool = True
    num_train_samples: int = 512
    num_val_samples: int = 64
    num_objects: int = 3
    #: (min, max) object size as a fraction of the image side
    object_size: List[float] = field(default_factory=lambda: [0.2, 0.3])
    episode_end_prob: float = 0.1
    #: mask keys the data provides (subset of what the dataset can give; [] = no masks)
    mask_keys: List[str] = field(default_factory=lambda: ["masks", "external_masks"])
    batch_size: int = 8
    val_batch_size: int = 16
    num_workers: int = 0
    #: lerobot: ``memory`` decodes every frame (resized) and reads every mask once at start-up,
    #: episode by episode, through the same reader and checks, and serves samples from RAM;
    #: ``none`` decodes per sample. A dataset over ``cache_max_gb`` is not cached (logged).
    cache: str = "none"
    cache_max_gb: float = 4.0
    seed: int = 0
    normalization: NormalizationConfig = field(default_factory=NormalizationConfig)


@dataclass
class OptimConfig:
    """AdamW with three LR groups (paper: VLM 1e-5, action head 1e-4, rest 2.5e-5), cosine to
    ``min_lr`` after a linear warmup, restarted at each stage. Warmup: ``warmup_steps`` or
    ``warmup_ratio`` of each stage."""

    lr_vlm: float = 1.0e-5
    lr_action_head: float = 1.0e-4
    lr_rest: float = 2.5e-5
    min_lr: float = 1.0e-6
    betas: List[float] = field(default_factory=lambda: [0.9, 0.95])
    eps: float = 1.0e-8
    weight_decay: float = 1.0e-8
    warmup_steps: Optional[int] = None
    warmup_ratio: Optional[float] = 0.05


@dataclass
class DeepSpeedConfig:
    """ZeRO settings used when ``trainer.strategy=deepspeed`` (:mod:`affordvla.training.strategies`).
    Gradient accumulation and clipping come from the trainer keys, not from here."""

    stage: int = 2
    offload_optimizer: bool = False
    overlap_comm: bool = True
    contiguous_gradients: bool = True
    allgather_bucket_size: int = 200_000_000
    reduce_bucket_size: int = 200_000_000
    # consolidate the final sharded checkpoint into one file (checkpoints/last.consolidated.ckpt) at the end
    consolidate_at_end: bool = True


@dataclass
class TrainerConfig:
    accelerator: str = "cpu"
    devices: int = 1
    num_nodes: int = 1
    # auto | ddp | ddp_spawn | deepspeed (ZeRO, see trainer.deepspeed) | any Lightning strategy name
    strategy: str = "auto"
    deepspeed: DeepSpeedConfig = field(default_factory=DeepSpeedConfig)
    precision: str = "32-true"
    max_steps: int = 200
    fast_dev_run: int = 0
    log_every_n_steps: int = 5
    val_check_interval: Optional[int] = None
    limit_val_batches: float = 1.0
    num_sanity_val_steps: int = 0
    accumulate_grad_batches: int = 1
    gradient_clip_val: float = 1.0
    deterministic: bool = False
    enable_progress_bar: bool = True
    benchmark: bool = False


@dataclass
class LoggerConfig:
    """``csv``, ``tensorboard``, ``wandb`` (offline unless ``offline: false``) or ``none``."""

    name: str = "csv"
    project: str = "affordvla"
    # wandb: null = online when a login exists (WANDB_API_KEY or `wandb login`'s ~/.netrc), else offline;
    # true/false force it. Offline runs sync later with `wandb sync <run_dir>/wandb/offline-run-*`
    offline: Optional[bool] = None
    entity: Optional[str] = None
    group: Optional[str] = None
    tags: List[str] = field(default_factory=list)
    # log mask overlay images of the first validation batch every validation (wandb / tensorboard)
    log_images: bool = True


@dataclass
class SimEvalConfig:
    """Closed-loop sim evaluation during training (:mod:`affordvla.training.sim_eval`): every
    ``every_n_steps`` (and at the end with ``at_end``) a checkpoint file is evaluated by ``command``
    (default ``python -m affordvla.evaluate``) in a background process; results are logged as
    ``sim_eval/*`` at the checkpoint's step. ``overrides``: extra ``key=value`` evaluator arguments;
    ``env``: extra environment variables for it; ``weights_only``: eval checkpoints without optimizer state."""

    enabled: bool = False
    every_n_steps: int = 1000
    at_end: bool = True
    sim: str = "pick_cube"
    trials: int = 20
    workers: int = 2
    seed: int = 1_000_000  # the evaluator's default: scenes disjoint from those `affordvla.record` draws
    timeout_s: float = 1800.0
    max_concurrent: int = 1
    command: Optional[List[str]] = None
    overrides: List[str] = field(default_factory=list)
    env: Dict[str, str] = field(default_factory=dict)
    weights_only: bool = True


@dataclass
class CallbacksConfig:
    checkpoint_every_n_steps: Optional[int] = None
    save_last: bool = True
    save_top_k: int = -1
    lr_monitor: bool = True
    sim_eval: SimEvalConfig = field(default_factory=SimEvalConfig)


@dataclass
class RecordSectionConfig:
    """Record (or reuse) a built-in sim task's expert dataset before training and train on it
    (``affordvla.record.ensure_dataset``): the dataset is reused when its fingerprint matches these
    settings, re-recorded otherwise, and ``data.sources.0.root`` is pointed at it."""

    enabled: bool = False
    task: str = "pick_cube"
    episodes: int = 50
    out: str = ""  # default <project root>/data/<task>
    workers: int = 2
    seed: int = 0
    expert_noise: float = 0.0
    codec: str = "av1"
    spec: Dict[str, Any] = field(default_factory=dict)


@dataclass
class ReportConfig:
    """The run report (``<run_dir>/report``): results vs targets, loss curves, held-out masks,
    a rollout, the config and wall time per phase (affordvla.report)."""

    enabled: bool = False
    #: held-out frames drawn in masks.png
    mask_samples: int = 6
    #: targets printed beside the measured values (not asserted)
    targets: Dict[str, float] = field(default_factory=dict)


@dataclass
class FitConfig:
    name: str = "affordvla"
    seed: int = 0
    run_dir: str = "runs/default"
    # resume from this checkpoint (weights, optimizer, LR schedule, RNG, data position, stage, logger run id)
    ckpt_path: Optional[str] = None
    # never | auto: auto resumes from <run_dir>/checkpoints/last.ckpt, else from the newest last.ckpt
    # of an earlier run of the same name (runs/<name>/*/), else starts fresh
    resume: str = "never"
    # check everything that can be checked without training (config, data if present, the model's
    # shapes and parameter groups on the meta device, the strategy and batch plan), write
    # <run_dir>/dry_run.json, and exit
    dry_run: bool = False
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    affordance_head: AffordanceHeadConfig = field(default_factory=AffordanceHeadConfig)
    pooling: PoolingConfig = field(default_factory=PoolingConfig)
    affordance: AffordanceConfig = field(default_factory=AffordanceConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    action_head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    callbacks: CallbacksConfig = field(default_factory=CallbacksConfig)
    record: RecordSectionConfig = field(default_factory=RecordSectionConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
