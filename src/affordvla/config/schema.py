"""Typed (structured) configuration: one dataclass per config group, composed by Hydra.

Every YAML under ``configs/`` merges into these dataclasses in struct mode, so an unknown key or a
value of the wrong type fails at composition time, naming the key.

Each fixed list of valid values is declared here once, as a tuple constant beside the field that
takes it (``option(..., choices=...)``, so ``--help`` shows it); everything else imports it. The values
are checked by :mod:`affordvla.config.checks` (the config's own invariants) and, for choices among
registered components (pooling strategy, affordance source, ...), by
:func:`affordvla.training.checks.check_fit_config` before any model is built.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional

from omegaconf import MISSING

from affordvla.config.options import choice, option, typed_section
from affordvla.errors import ConfigError


@dataclass
class LoraConfig:
    #: LoRA adapters on the VLM's text layers (peft)
    enabled: bool = False
    #: LoRA rank
    r: int = 16
    #: LoRA alpha (scale alpha/r)
    alpha: int = 32
    #: LoRA dropout
    dropout: float = 0.05
    #: module names LoRA wraps
    target_modules: List[str] = field(default_factory=lambda: ["q_proj", "v_proj"])


@dataclass
class ImageConfig:
    """Qwen-VL image input. Paper: 224 px upsized by smart-resize to 256 -> 16x16 patches."""

    #: [H, W] the images are resized to before patching (multiples of patch_size * spatial_merge_size)
    resize_to: List[int] = field(default_factory=lambda: [256, 256])
    #: per-channel normalisation mean
    mean: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    #: per-channel normalisation std
    std: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])


#: attention kernels backbone.attn_implementation takes
ATTN_IMPLEMENTATIONS = ("eager", "sdpa", "flash_attention_2")
#: parameter dtypes backbone.dtype takes (torch dtypes of the same name)
BACKBONE_DTYPES = ("float32", "bfloat16", "float16")


@dataclass
class BackboneConfig:
    """Qwen3-VL. ``pretrained_path`` (a local folder) overrides the architecture fields."""

    #: name of this architecture preset (configs/backbone/<preset>.yaml)
    preset: str = "tiny"
    #: local Qwen3-VL folder (config.json, weights, tokenizer); null: random init from the fields below
    pretrained_path: Optional[str] = None
    #: allow training from random weights when pretrained_path is null (false: refuse)
    allow_random_init: bool = True
    #: vocabulary of the built-in tokenizer (random init only)
    tokenizer_vocab_size: int = 512
    #: rows of the input/output embedding of a random-init model (null: the tokenizer's vocabulary);
    #: the 4B preset sets Qwen3-VL's 151,936 so that dry runs, memory estimates and GPU benchmarks
    #: count the real embedding (the extra rows are never indexed)
    embedding_rows: Optional[int] = None
    #: LLM hidden size
    text_hidden_size: int = 64
    #: LLM MLP size
    text_intermediate_size: int = 128
    #: LLM decoder layers
    text_layers: int = 2
    #: LLM attention heads
    text_heads: int = 4
    #: LLM key/value heads (GQA)
    text_kv_heads: int = 2
    #: LLM head dim
    text_head_dim: int = 16
    #: M-RoPE split of the rotary dims over (t, h, w)
    mrope_section: List[int] = field(default_factory=lambda: [4, 2, 2])
    #: rotary base
    rope_theta: float = 10000.0
    #: longest sequence
    max_position_embeddings: int = 4096
    #: share input and output embeddings
    tie_word_embeddings: bool = True
    #: vision encoder blocks
    vision_depth: int = 2
    #: vision encoder width
    vision_hidden_size: int = 32
    #: vision encoder MLP size
    vision_intermediate_size: int = 64
    #: vision encoder attention heads
    vision_heads: int = 4
    #: vision patch side in pixels
    patch_size: int = 16
    #: patches merged per side into one visual token
    spatial_merge_size: int = 2
    #: frames per temporal patch (images are repeated)
    temporal_patch_size: int = 2
    #: learned vision position embeddings (a square grid)
    num_position_embeddings: int = 64
    #: vision blocks whose features are injected into early LLM layers (DeepStack)
    deepstack_visual_indexes: List[int] = field(default_factory=lambda: [1])
    image: ImageConfig = field(default_factory=ImageConfig)
    #: attention kernel
    attn_implementation: str = option("sdpa", choices=ATTN_IMPLEMENTATIONS)
    #: one batched attention call for same-size images, a matmul patch embedding and grid tensors
    #: built once per image size in the vision encoder (same weights and maths;
    #: affordvla.models.fused_vision); false: transformers' own
    fused_vision: bool = True
    #: parameter dtype of the backbone
    dtype: str = option("float32", choices=BACKBONE_DTYPES)
    #: recompute activations in backward (memory for time)
    gradient_checkpointing: bool = False
    #: train the vision encoder or not
    freeze_vision_encoder: bool = False
    lora: LoraConfig = field(default_factory=LoraConfig)


@dataclass
class AffordanceHeadConfig:
    """The two-way query-patch decoder D_aff and the <AFF> queries (K per view)."""

    #: <AFF> query tokens per view (K)
    num_queries: int = 4
    #: decoder width
    dim: int = 256
    #: two-way decoder layers
    num_layers: int = 2
    #: decoder attention heads
    num_heads: int = 8
    #: decoder MLP size
    mlp_dim: int = 1024


#: mask logits -> weights of ``pooling=soft`` (pooling.normalization)
POOLING_NORMALIZATIONS = ("sigmoid", "softmax")
#: what the position features' centroid averages (pooling.position_weights)
POSITION_WEIGHTS = ("selection", "mask")
#: pooling.position_frequencies lies in [0, this]
MAX_POSITION_FREQUENCIES = 16


# Mask pooling: one config class per strategy (its own keys and their checks), chosen by
# ``pooling.name`` (POOLING_CONFIGS); the strategy (affordvla.models.pooling.POOLING) is built from
# its class alone. The composed ``pooling`` node (PoolingConfig) is derived from them: every
# strategy's keys plus the name and the embedder's position keys, so one YAML or a scale preset
# may set a key for every row of a table (``scale=cpu`` sets ``pooling.k``). Adding a strategy:
# its class here and in POOLING_CONFIGS, its module in affordvla.models.pooling, one YAML.

def _temperature() -> Any:
    return option(1.0, "softmax temperature: soft's weights with normalization=softmax; topk_st's straight-through surrogate")


@dataclass
class TopKPoolingConfig:
    """``pooling=topk_st`` (the paper's): the mean of the k highest-scoring patches forward, the
    gradient through ``q = k * softmax(G / tau)``."""

    k: int = option(16, "patches kept by topk_st")
    tau: float = _temperature()

    def check(self, key: str) -> None:
        if int(self.k) != self.k or self.k < 1:
            raise ConfigError(f"{key}.k={self.k} must be a positive integer")
        if self.tau <= 0:
            raise ConfigError(f"{key}.tau={self.tau} must be > 0")


@dataclass
class HardPoolingConfig:
    """``pooling=hard``: the mean of the patches with ``sigmoid(G) > threshold``; no gradient to G."""

    threshold: float = option(0.5, "hard pooling: mask probability above which a patch is in the region")

    def check(self, key: str) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"{key}.threshold={self.threshold} must lie in (0, 1)")


@dataclass
class SoftPoolingConfig:
    """``pooling=soft``: a dense weighted mean over every patch, differentiable in G."""

    tau: float = _temperature()
    normalization: str = option("sigmoid", "soft pooling: mask logits -> weights", choices=POOLING_NORMALIZATIONS)

    def check(self, key: str) -> None:
        choice(f"{key}.normalization", self.normalization, POOLING_NORMALIZATIONS)
        if self.tau <= 0:
            raise ConfigError(f"{key}.tau={self.tau} must be > 0")


#: each pooling strategy's config class, by ``pooling.name`` (the registry affordvla.models.pooling.POOLING
#: holds the same names; it checks so at import)
POOLING_CONFIGS: Dict[str, type] = {"topk_st": TopKPoolingConfig, "hard": HardPoolingConfig, "soft": SoftPoolingConfig}


@dataclass
class _PoolingName:
    name: str = option("topk_st", "mask pooling strategy (affordvla.models.pooling.POOLING)")


@dataclass
class EmbedderConfig:
    """The keys of the embedder every strategy feeds (affordvla.models.pooling.AffordanceEmbedder)."""

    position_frequencies: int = option(0, "extension (paper: 0): Fourier features of the selection's centroid on the "
                                          "patch grid, concatenated to the pooled feature before W_aff")
    position_weights: str = option("selection", "the centroid's weights: selection (the pooling's own) or mask (the soft "
                                                "mask, sigmoid(G) or the given coverage: sub-patch precise)",
                                   choices=POSITION_WEIGHTS)

    def check(self, key: str) -> None:
        choice(f"{key}.position_weights", self.position_weights, POSITION_WEIGHTS)
        if not 0 <= self.position_frequencies <= MAX_POSITION_FREQUENCIES:
            raise ConfigError(f"{key}.position_frequencies={self.position_frequencies} must lie in "
                              f"[0, {MAX_POSITION_FREQUENCIES}] (0: the paper's embedder)")


def _shared_keys_agree(classes: tuple) -> None:
    """A key two strategies share (``tau``) must mean the same in both: one type, one default."""
    seen: Dict[str, Any] = {}
    for cls in classes:
        for f in fields(cls):
            if f.name in seen and (seen[f.name].type, seen[f.name].default) != (f.type, f.default):
                raise TypeError(f"pooling key {f.name!r}: {cls.__name__} declares it unlike another strategy")
            seen.setdefault(f.name, f)


def strategy_config(section: Any) -> Any:
    """The chosen strategy's own config (an instance of ``POOLING_CONFIGS[section.name]``) from the
    ``pooling`` section (a :class:`PoolingConfig`, the composed node, a dict, or a strategy's own config)."""
    if type(section) in POOLING_CONFIGS.values():
        return section
    name = section["name"] if isinstance(section, dict) else section.name
    if name not in POOLING_CONFIGS:
        raise ConfigError(f"pooling.name={name!r} is not a valid choice; valid choices: {', '.join(POOLING_CONFIGS)}")
    return typed_section(POOLING_CONFIGS[name], section, subset=True)


def embedder_config(section: Any) -> EmbedderConfig:
    """The embedder's keys of the ``pooling`` section."""
    return typed_section(EmbedderConfig, section, subset=True)


def check_pooling(p: Any, key: str = "pooling") -> None:
    """The pooling section (a :class:`PoolingConfig`, its composed node or a dict): the chosen
    strategy's own keys (its config class's ``check``) and the embedder's position keys. The
    strategy name itself is a registry choice (:func:`affordvla.training.checks.check_fit_config`),
    and k against the patch grid needs the vision spec (there too). Also ``PoolingConfig.check``."""
    strategy_config(p).check(key)
    embedder_config(p).check(key)


_shared_keys_agree(tuple(POOLING_CONFIGS.values()))
# the composed node: the name first, every strategy's keys in POOLING_CONFIGS' order, the embedder's
# last (dataclass fields follow the bases' reversed MRO)
PoolingConfig = dataclass(type("PoolingConfig", (EmbedderConfig, *reversed(POOLING_CONFIGS.values()), _PoolingName), {
    "__module__": __name__, "__qualname__": "PoolingConfig",
    "__doc__": "Mask pooling: ``hard`` (region), ``soft`` (dense), ``topk_st`` (sparse top-k straight-through). "
               "Every strategy's keys (POOLING_CONFIGS) and the embedder's (EmbedderConfig), derived from their "
               "classes; :func:`strategy_config` gives the chosen strategy's own.",
    "check": check_pooling,
}))


@dataclass
class AffordanceConfig:
    """Where the affordance that conditions the action head comes from.

    ``none``: no <AFF> tokens, no head. ``implicit``: head trained by the mask loss, embedding not
    given to the action head. ``internal``: predicted logits -> pooling. ``external``: masks from an
    external segmenter (``mask_key`` in the batch) condition the action head. ``gt``: oracle masks.
    """

    #: where the affordance comes from (affordvla.models.affordance_source)
    source: str = "internal"
    #: batch key of the external masks (source=external)
    mask_key: str = "external_masks"
    #: ``external`` only: a frozen segmenter (e.g. ``color_prompt``) that produces the masks from
    #: the images and instruction whenever the batch/observation lacks ``mask_key``
    segmenter: Optional[str] = None


#: the masks a stage pools: ground truth or the head's prediction (schedule.stages[i].pool_with)
POOL_WITH = ("gt", "predicted")
#: the parts a stage can freeze (schedule.stages[i].freeze)
FREEZABLE = ("vlm", "action_head", "w_aff", "affordance_head", "aff_queries")


@dataclass
class StageConfig:
    """One training stage. Length: ``steps`` or ``fraction`` of trainer.max_steps; a last stage with
    neither runs to the end. ``pool_with``: ``gt`` or ``predicted``. ``freeze``: parts not trained."""

    #: stage name (logged)
    name: str = "main"
    #: stage length in steps
    steps: Optional[int] = None
    #: stage length as a fraction of trainer.max_steps
    fraction: Optional[float] = None
    #: masks pooled in this stage
    pool_with: str = option("predicted", choices=POOL_WITH)
    #: parts not trained in this stage
    freeze: List[str] = option(default_factory=list, choices=FREEZABLE)
    #: weight of the flow-matching loss
    act_loss_weight: float = 1.0
    #: weight of the BCE mask loss
    aff_loss_weight: float = 0.5
    #: LR warmup of this stage; null: optim.warmup_steps / optim.warmup_ratio
    warmup_steps: Optional[int] = None


@dataclass
class ScheduleConfig:
    #: schedule name (configs/schedule/<name>.yaml)
    name: str = "two_stage"
    #: the stages, in order
    stages: List[StageConfig] = field(default_factory=lambda: [StageConfig()])


#: DiT block forms action_head.block takes (affordvla.models.action_head.BLOCKS builds each)
ACTION_HEAD_BLOCKS = ("groot", "adaln_zero")


@dataclass
class ActionHeadConfig:
    """GR00T-style flow-matching DiT (paper: DiT-B, 16 layers). Chunk H and action dim D."""

    #: actions per predicted chunk (H)
    chunk_size: int = 8
    #: action dimensions (D)
    action_dim: int = 7
    #: proprioceptive state dimensions
    state_dim: int = 8
    #: DiT width
    hidden_dim: int = 768
    #: DiT blocks
    num_layers: int = 16
    #: DiT attention heads
    num_heads: int = 12
    #: width of the VLM/affordance features the DiT cross-attends to
    output_dim: int = 1024
    #: learned future tokens in the DiT input
    num_future_tokens: int = 32
    #: Euler steps of the flow at inference
    num_inference_steps: int = 4
    #: the flow's starting point at inference is ``noise_scale * eps``, eps ~ N(0, I) (1: the
    #: distribution it was trained from; < 1: a lower temperature, 0: the path from the noise's mean)
    noise_scale: float = 1.0
    #: noise draws per sample in training (GR00T)
    repeated_diffusion_steps: int = 4
    #: Beta(alpha, beta) of the flow time t
    noise_beta_alpha: float = 1.5
    #: Beta(alpha, beta) of the flow time t
    noise_beta_beta: float = 1.0
    #: t is scaled into [0, s]
    noise_s: float = 0.999
    #: discretisation of t for the timestep embedding
    num_timestep_buckets: int = 1000
    #: DiT dropout
    dropout: float = 0.0
    #: DiT block form: ``groot`` (GR00T's gate-free AdaLN on the attention norm, as the paper keeps
    #: it) or ``adaln_zero`` (the DiT paper's zero-initialised gated AdaLN on attention and MLP)
    block: str = option("groot", choices=ACTION_HEAD_BLOCKS)


#: per-key normalisations (data.normalization.action / .state; affordvla.data.normalize)
NORMALIZATION_MODES = ("min_max", "mean_std", "identity")
#: where the normalisation statistics come from (data.normalization.stats)
NORMALIZATION_STATS = ("meta", "compute")


@dataclass
class NormalizationConfig:
    """Per-key normalisation: ``min_max`` (to [-1, 1]), ``mean_std``, ``identity``.
    ``*_identity_dims``: dims kept raw (reference: the gripper, last action dim)."""

    #: action normalisation
    action: str = option("min_max", choices=NORMALIZATION_MODES)
    #: state normalisation
    state: str = option("min_max", choices=NORMALIZATION_MODES)
    #: ``meta``: read meta/stats.json where it has the key (else compute); ``compute``: from the training frames
    stats: str = option("meta", choices=NORMALIZATION_STATS)
    #: action dims kept raw (the gripper)
    action_identity_dims: List[int] = field(default_factory=lambda: [-1])
    #: state dims kept raw
    state_identity_dims: List[int] = field(default_factory=list)


@dataclass
class ModalityConfig:
    """Which dataset column is which modality (LeRobot datasets). ``cameras``: the camera feature
    key of each view in ``data.views``, in the same order. ``masks``: batch mask key -> parquet
    column prefix (``<prefix>.<view>`` holds mask PNG paths relative to the mask root)."""

    #: camera feature key of each view in data.views
    cameras: List[str] = field(default_factory=list)
    #: state column
    state: str = "observation.state"
    #: action column
    action: str = "action"
    #: batch mask key -> parquet column prefix
    masks: Dict[str, str] = field(default_factory=lambda: {"masks": "affordance_mask", "external_masks": "affordance_mask"})


@dataclass
class DatasetSourceConfig:
    """One LeRobot dataset of a mixture; ``weight`` is its share of the samples drawn."""

    #: LeRobot dataset folder
    root: str = MISSING
    #: its share of the samples drawn
    weight: float = 1.0
    mask_root: Optional[str] = None  # mask root of this dataset (null: <root>/affordance_masks)


#: data.cache: ``none`` (decode per sample) or ``memory`` (decode once at start-up; a batch is then
#: gathered whole, one index per tensor)
DATA_CACHES = ("none", "memory")


@dataclass
class DataConfig:
    #: dataset kind (affordvla.data.datamodule.DATASETS)
    name: str = "synthetic"
    #: camera views the policy sees, in order
    views: List[str] = field(default_factory=lambda: ["primary", "wrist"])
    #: synthetic: render size; lerobot: frames and masks are resized to this square size (null: native)
    image_size: Optional[int] = 128
    #: LeRobot datasets of the mixture ({root, weight, mask_root})
    sources: List[DatasetSourceConfig] = field(default_factory=list)
    modality: ModalityConfig = field(default_factory=ModalityConfig)
    #: fraction of episodes held out for validation (lerobot), seeded
    val_fraction: float = 0.1
    #: drop frames that fail validation (NaN/inf, bad mask) instead of failing, and skip frames that fail
    #: to decode at training time (the next sample is served); the counts are logged
    skip_bad_frames: bool = False
    #: with skip_bad_frames: past this many frames that failed to decode at training time, the run stops
    max_bad_frames: int = 100
    #: the start-up validation pass opens every mask PNG header and checks video frame counts
    check_files: bool = True
    #: the start-up pass also decodes every video frame and reads every mask (python -m affordvla.validate
    #: data.deep_check=true); slower, finds damaged video packets before training meets them
    deep_check: bool = False
    #: synthetic: training samples
    num_train_samples: int = 512
    #: synthetic: validation samples
    num_val_samples: int = 64
    #: synthetic: objects per scene
    num_objects: int = 3
    #: (min, max) object size as a fraction of the image side
    object_size: List[float] = field(default_factory=lambda: [0.2, 0.3])
    #: synthetic: probability a sample ends its episode
    episode_end_prob: float = 0.1
    #: mask keys the data provides (subset of what the dataset can give; [] = no masks)
    mask_keys: List[str] = field(default_factory=lambda: ["masks", "external_masks"])
    #: training batch per device
    batch_size: int = 8
    #: validation batch
    val_batch_size: int = 16
    #: DataLoader worker processes
    num_workers: int = 0
    #: lerobot: ``memory`` decodes every frame (resized) and reads every mask once at start-up,
    #: episode by episode, through the same reader and checks, and serves samples from RAM;
    #: ``none`` decodes per sample. A dataset over ``cache_max_gb`` is not cached (logged).
    cache: str = option("none", choices=DATA_CACHES)
    #: data.cache=memory only up to this size
    cache_max_gb: float = 4.0
    #: seed of the split and the sampler
    seed: int = 0
    normalization: NormalizationConfig = field(default_factory=NormalizationConfig)


@dataclass
class EmaConfig:
    """An exponential moving average of the weights (:mod:`affordvla.training.ema`): validation,
    sim evaluation, serving and export use the average instead of the last step's weights."""

    #: keep the average (checkpoints carry it under ``affordvla_ema``)
    enabled: bool = False
    #: decay per optimizer step; the average spans about 1 / (1 - decay) steps
    decay: float = 0.999
    #: decay min(decay, (1 + n) / (10 + n)) after n updates, so early averages are not stuck at the init
    warmup: bool = True
    #: global step from which the average is updated (before it, it follows the weights)
    start_step: int = 0


@dataclass
class OptimConfig:
    """AdamW with three LR groups (paper: VLM 1e-5, action head 1e-4, rest 2.5e-5), cosine to
    ``min_lr`` after a linear warmup, restarted at each stage. Warmup: ``warmup_steps`` or
    ``warmup_ratio`` of each stage."""

    #: LR of the VLM
    lr_vlm: float = 1.0e-5
    #: LR of the action head
    lr_action_head: float = 1.0e-4
    #: LR of the affordance head, <AFF> queries and W_aff
    lr_rest: float = 2.5e-5
    #: cosine floor
    min_lr: float = 1.0e-6
    #: AdamW betas
    betas: List[float] = field(default_factory=lambda: [0.9, 0.95])
    #: AdamW eps
    eps: float = 1.0e-8
    #: AdamW weight decay
    weight_decay: float = 1.0e-8
    #: linear warmup steps per stage (wins over warmup_ratio)
    warmup_steps: Optional[int] = None
    #: warmup as a fraction of each stage
    warmup_ratio: Optional[float] = 0.05
    #: AdamW's multi-tensor (foreach) update: true, false, or null (torch's default: on for CUDA
    #: tensors, a per-parameter loop on CPU)
    foreach: Optional[bool] = None
    #: AdamW's fused kernel (CPU and CUDA; excludes foreach)
    fused: bool = False
    ema: EmaConfig = field(default_factory=EmaConfig)


@dataclass
class DeepSpeedConfig:
    """ZeRO settings used when ``trainer.strategy=deepspeed`` (:mod:`affordvla.training.strategies`).
    Gradient accumulation and clipping come from the trainer keys, not from here."""

    #: ZeRO stage (2: optimizer state and gradients sharded)
    stage: int = 2
    #: optimizer state on CPU
    offload_optimizer: bool = False
    #: overlap gradient reduction with backward
    overlap_comm: bool = True
    #: copy gradients into one buffer
    contiguous_gradients: bool = True
    #: allgather bucket (elements)
    allgather_bucket_size: int = 200_000_000
    #: reduce bucket (elements)
    reduce_bucket_size: int = 200_000_000
    #: consolidate the final sharded checkpoint into one file (checkpoints/last.consolidated.ckpt) at the end
    consolidate_at_end: bool = True


#: the parts trainer.compile takes (affordvla.training.compile.PARTS builds each)
COMPILE_PARTS = ("action_head", "language_model", "vision", "affordance_head")
#: torch.compile modes trainer.compile_mode takes
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


@dataclass
class TrainerConfig:
    #: cpu, gpu, auto
    accelerator: str = "cpu"
    #: devices per node
    devices: int = 1
    #: nodes
    num_nodes: int = 1
    #: auto | ddp | ddp_spawn | deepspeed (ZeRO, see trainer.deepspeed) | any Lightning strategy name
    strategy: str = "auto"
    deepspeed: DeepSpeedConfig = field(default_factory=DeepSpeedConfig)
    #: Lightning precision (32-true, bf16-mixed, ...)
    precision: str = "32-true"
    #: optimizer steps in all
    max_steps: int = 200
    #: run N batches of train/val only (0: off)
    fast_dev_run: int = 0
    #: logging interval
    log_every_n_steps: int = 5
    #: validate every N steps (null: once per epoch)
    val_check_interval: Optional[int] = None
    #: fraction or count of validation batches
    limit_val_batches: float = 1.0
    #: validation batches before training
    num_sanity_val_steps: int = 0
    #: gradient accumulation
    accumulate_grad_batches: int = 1
    #: gradient norm clip (0: off)
    gradient_clip_val: float = 1.0
    #: deterministic kernels
    deterministic: bool = False
    #: tqdm progress bar
    enable_progress_bar: bool = True
    #: cudnn.benchmark
    benchmark: bool = False
    #: parts of the policy whose forward is torch.compile'd for training (affordvla.training.compile):
    #: any of COMPILE_PARTS, e.g. [action_head, language_model]; [] = eager
    compile: List[str] = option(default_factory=list, choices=COMPILE_PARTS)
    #: torch.compile mode (null: default)
    compile_mode: Optional[str] = option(None, choices=COMPILE_MODES)
    #: a non-finite loss or gradient norm stops the run with a named error; N > 0 skips up to N such
    #: steps over the run instead (no weight update; counted in train/nonfinite_skipped)
    skip_nonfinite_steps: int = 0


#: loggers logger.name takes
LOGGERS = ("csv", "tensorboard", "wandb", "none")


@dataclass
class LoggerConfig:
    """``csv``, ``tensorboard``, ``wandb`` (offline unless ``offline: false``) or ``none``."""

    #: logger
    name: str = option("csv", choices=LOGGERS)
    #: wandb / tensorboard project
    project: str = "affordvla"
    #: wandb: null = online when a login exists (WANDB_API_KEY or `wandb login`'s ~/.netrc), else offline;
    #: true/false force it. Offline runs sync later with `wandb sync <run_dir>/wandb/offline-run-*`
    offline: Optional[bool] = None
    #: wandb entity
    entity: Optional[str] = None
    #: wandb group
    group: Optional[str] = None
    #: wandb tags
    tags: List[str] = field(default_factory=list)
    #: log mask overlay images of the first validation batch every validation (wandb / tensorboard)
    log_images: bool = True


@dataclass
class EvalEpisodes:
    """Which episodes an evaluation runs: keys of ``python -m affordvla.evaluate``, shared with the
    training callback's section (``callbacks.sim_eval``), which passes them to it."""

    sim: str = option("pick_cube", "sim preset (configs/sim/<sim>.yaml): its task, venv, spec and protocol")
    trials: int = option(20, "episodes in all, or per task for suite sims")
    workers: int = option(2, "sim worker processes")
    seed: int = option(1_000_000, "episode i draws its scene with seed + i (disjoint from affordvla.record's seeds)")


@dataclass
class SimEvalConfig(EvalEpisodes):
    """Closed-loop sim evaluation during training (:mod:`affordvla.training.sim_eval`): every
    ``every_n_steps`` (and at the end with ``at_end``) a checkpoint file is evaluated by ``command``
    (default ``python -m affordvla.evaluate``) in a background process; results are logged as
    ``sim_eval/*`` at the checkpoint's step. ``overrides``: extra ``key=value`` evaluator arguments;
    ``env``: extra environment variables for it; ``weights_only``: eval checkpoints without optimizer state."""

    #: evaluate checkpoints in the sim during training
    enabled: bool = False
    #: evaluation interval in steps
    every_n_steps: int = 1000
    #: evaluate the final checkpoint
    at_end: bool = True
    #: an evaluation running longer is killed
    timeout_s: float = 1800.0
    #: evaluations running at once (older ones are queued)
    max_concurrent: int = 1
    #: the evaluator command (null: python -m affordvla.evaluate)
    command: Optional[List[str]] = None
    #: extra key=value arguments of the evaluator
    overrides: List[str] = field(default_factory=list)
    #: extra environment variables for it
    env: Dict[str, str] = field(default_factory=dict)
    #: evaluation checkpoints without optimizer state
    weights_only: bool = True


@dataclass
class CallbacksConfig:
    #: write a checkpoint every N steps (null: at validation)
    checkpoint_every_n_steps: Optional[int] = None
    #: keep checkpoints/last.ckpt
    save_last: bool = True
    #: checkpoints kept (-1: all)
    save_top_k: int = -1
    #: log the learning rates
    lr_monitor: bool = True
    sim_eval: SimEvalConfig = field(default_factory=SimEvalConfig)


#: video codecs of recorded / converted datasets
VIDEO_CODECS = ("av1", "h264")


@dataclass
class RecordConfig:
    """Arguments of ``python -m affordvla.record``, and (with ``enabled``) fit's ``record`` section."""

    task: str = option("pick_cube", "sim task (affordvla_sim.tasks.task_names(recordable=True))")
    suite: Optional[str] = option(None, "task=libero: the suite to record (libero_spatial, libero_object)")
    tasks: Optional[List[int]] = option(None, "task=libero: the suite's task ids (null: all 10)")
    episodes: int = option(50, "expert episodes to run (ids 0..N-1; task=libero: per task)")
    out: str = option("", "dataset folder (default <project root>/data/<task>)")
    workers: int = option(2, "simulator worker processes")
    seed: int = option(0, "episode i draws its scene with seed + i")
    expert_noise: float = option(0.0, "std of Gaussian noise on the executed translation (the clean expert action "
                                      "is recorded: DART-style recovery data)")
    steps_after_success: int = option(3, "frames recorded after the success predicate first holds")
    keep_failed: bool = option(False, "keep failed expert episodes in the dataset (they are counted either way)")
    overwrite: bool = option(False, "replace an existing dataset at out whose fingerprint differs")
    fps: Optional[int] = option(None, "dataset fps (default and only valid value: the task's control_freq, 10)")
    codec: str = option("av1", "video codec", choices=VIDEO_CODECS)
    episode_timeout_s: float = option(300.0, "a worker that finishes no episode for this long is restarted")
    progress: bool = option(True, "show a tqdm progress bar (stderr)")
    spec: Dict[str, Any] = option(help="task spec overrides (spec.KEY=VALUE)", default_factory=dict)


@dataclass
class RecordSectionConfig(RecordConfig):
    """Record (or reuse) a built-in sim task's expert dataset before training and train on it
    (``affordvla.data.record.ensure_dataset``): the dataset is reused when its fingerprint matches these
    settings, re-recorded otherwise, and ``data.sources.0.root`` is pointed at it."""

    enabled: bool = option(False, "record (or reuse) the dataset before training and train on it")


@dataclass
class ReportConfig:
    """The run report (``<run_dir>/report``): results vs targets, loss curves, held-out masks,
    a rollout, the config and wall time per phase (affordvla.reporting.report)."""

    #: write <run_dir>/report at the end of training
    enabled: bool = False
    #: targets printed beside the measured values (not asserted)
    targets: Dict[str, float] = field(default_factory=dict)


@dataclass
class Stage1Config:
    """The affordance-warmup stage of ``schedule=two_stage`` at one scale (the schedule file reads
    these through ``${scale.stage1.*}``): its length, what it freezes and its LR warmup."""

    #: stage length in steps (paper: 4000)
    steps: Optional[int] = None
    #: stage length as a fraction of trainer.max_steps (when steps is null)
    fraction: Optional[float] = 0.25
    #: parts not trained in stage 1; a pretrained VLM is frozen (paper), a random-init one is not
    freeze: List[str] = field(default_factory=lambda: ["vlm", "action_head", "w_aff"])
    #: LR warmup of stage 1; null: optim.warmup_steps / optim.warmup_ratio
    warmup_steps: Optional[int] = None


@dataclass
class ScaleConfig:
    """How big a run is (``scale=NAME``, configs/scale/): the model size, data, steps, batch and
    evaluation, orthogonal to the method's axes (affordance, pooling, schedule) that rows choose."""

    #: the scale (configs/scale/<name>.yaml): paper, cpu, tiny, smoke
    name: str = "smoke"
    #: one line: what runs at this scale and what it needs
    description: str = ""
    #: appended to an error saying this scale cannot run here (missing weights or data): the fix
    fallback: str = ""
    #: the two-stage schedule's stage 1 at this scale
    stage1: Stage1Config = field(default_factory=Stage1Config)


#: resume modes (resume.mode; the resume group's options resume=never / resume=auto)
RESUME_MODES = ("never", "auto")

#: keys a resumed run may change without naming them in resume.allow_changes (a dotted key or the
#: prefix of a section): the step limit, logging, evaluation, checkpoint cadence, the run's own
#: bookkeeping and pure speed settings; everything else must equal the checkpoint's config
RESUMABLE_KEYS = (
    "name", "run_dir", "ckpt_path", "resume", "dry_run", "hydra", "report", "logger", "record",
    "trainer.max_steps", "trainer.log_every_n_steps", "trainer.enable_progress_bar", "trainer.val_check_interval",
    "trainer.limit_val_batches", "trainer.num_sanity_val_steps", "trainer.skip_nonfinite_steps",
    "trainer.compile", "trainer.compile_mode", "trainer.benchmark",
    "callbacks.sim_eval", "callbacks.lr_monitor", "callbacks.checkpoint_every_n_steps", "callbacks.save_top_k",
    "data.num_workers", "data.sources.*.root",
)


@dataclass
class ResumeConfig:
    """Where a run continues from (``resume=auto``: its own or the newest earlier run's last.ckpt)
    and which config changes a resume accepts."""

    #: never | auto (select with resume=auto / resume=never)
    mode: str = option("never", choices=RESUME_MODES)
    #: keys (dotted, or a section's prefix such as optim) a resumed run may change besides
    #: RESUMABLE_KEYS; "data.fingerprint" accepts a different dataset
    allow_changes: List[str] = field(default_factory=list)


@dataclass
class FitConfig:
    #: experiment name (run folders, loggers)
    name: str = "affordvla"
    #: global seed (model init, data order, noise)
    seed: int = 0
    #: output folder of the run
    run_dir: str = "runs/default"
    #: resume from this checkpoint (weights, optimizer, LR schedule, RNG, data position, stage, logger run id)
    ckpt_path: Optional[str] = None
    #: resume=auto resumes from <run_dir>/checkpoints/last.ckpt, else from the newest last.ckpt
    #: of an earlier run of the same name (runs/<name>/*/), else starts fresh; a resumed run whose
    #: config differs from the checkpoint's is refused (resume.allow_changes)
    resume: ResumeConfig = field(default_factory=ResumeConfig)
    #: check everything that can be checked without training (config, data if present, the model's
    #: shapes and parameter groups on the meta device, the strategy and batch plan), write
    #: <run_dir>/dry_run.json, and exit
    dry_run: bool = False
    scale: ScaleConfig = field(default_factory=ScaleConfig)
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
