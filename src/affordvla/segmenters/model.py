"""``model``: a segmentation network loaded from a local folder (``local_files_only``, no hub).

Two families, detected from the folder's ``config.json`` (or forced with ``family=``):

* ``clipseg`` (prompted): ``CLIPSegForImageSegmentation`` with a tokenizer and an image
  processor saved in the same folder; the instruction is the text prompt and the mask is
  ``sigmoid(logits) > threshold``.
* ``semantic`` (unprompted): any ``AutoModelForSemanticSegmentation`` with its image processor;
  the mask is ``softmax(logits)[label_id] > threshold`` (``sigmoid`` for a one-label model).
  ``label_id`` is an int (or a label name from ``config.id2label``); it defaults to the only /
  second label of a one- / two-label model and is required otherwise.

Probabilities are resized to the frame size (bilinear) before thresholding, so masks are always
``[H, W]`` of the input frame. :func:`build_tiny_clipseg` makes a tiny random-init CLIPSeg with
the project's offline tokenizer (the test and demo model); :func:`train_tiny_clipseg` fine-tunes
it on (image, instruction, mask) triples, e.g. from ``SyntheticAffordanceDataset``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from affordvla.segmenters.base import FrameContext, Segmenter
from affordvla.utils.io import atomic_merge

FAMILIES = ("auto", "clipseg", "semantic")
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]


class ModelSegmenter(Segmenter):
    """A local CLIPSeg or semantic-segmentation model as a :class:`Segmenter`.

    Args:
        model_path: local folder written by ``save_pretrained`` (model + processor / tokenizer).
        threshold: probability threshold in (0, 1).
        device: torch device string (``"cpu"`` by default).
        label_id: semantic family only: the class whose probability is thresholded.
        family: ``"auto"`` (from ``config.json``), ``"clipseg"`` or ``"semantic"``.
    """

    name = "model"
    options = ("model_path", "threshold", "device", "label_id", "family")

    def __init__(self, model_path: str | Path, threshold: float = 0.5, device: str = "cpu",
                 label_id: int | str | None = None, family: str = "auto") -> None:
        path = Path(model_path).expanduser()
        if not path.is_dir():
            raise FileNotFoundError(f"model_path {str(path)!r} is not a directory; pass a local folder saved with save_pretrained")
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"model_path {str(path)!r} has no config.json; is it a saved transformers model?")
        threshold = float(threshold)
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1) for the model segmenter, got {threshold}")
        if family not in FAMILIES:
            raise ValueError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
        try:
            self.device = torch.device(device)
        except RuntimeError as exc:
            raise ValueError(f"bad device {device!r}: {exc}") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available; use device=cpu")
        self.model_path = path.resolve()
        self.threshold = threshold

        # lazy: `annotate --help` (2.1 s) imports this module (segmenters registers it) and answers without transformers (+0.5 s)
        from transformers import AutoConfig, AutoImageProcessor

        config = AutoConfig.from_pretrained(str(path), local_files_only=True)
        self.model_type = config.model_type
        if family == "auto":
            family = "clipseg" if config.model_type == "clipseg" else "semantic"
        if family == "clipseg" and label_id is not None:
            raise ValueError("label_id applies to semantic-segmentation models, not CLIPSeg (which is prompted by the instruction)")
        self.family = family
        self.image_processor = AutoImageProcessor.from_pretrained(str(path), local_files_only=True)
        if family == "clipseg":
            # lazy: `annotate --help` (2.1 s) imports this module (segmenters registers it) and answers without transformers (+0.5 s)
            from transformers import AutoTokenizer, CLIPSegForImageSegmentation

            self.model = CLIPSegForImageSegmentation.from_pretrained(str(path), local_files_only=True)
            self.tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
            self.max_text_len = int(self.model.config.text_config.max_position_embeddings)
            self.prompted = True
            self.label_id = None
        else:
            # lazy: `annotate --help` (2.1 s) imports this module (segmenters registers it) and answers without transformers (+0.5 s)
            from transformers import AutoModelForSemanticSegmentation

            try:
                self.model = AutoModelForSemanticSegmentation.from_pretrained(str(path), local_files_only=True)
            except ValueError as exc:
                raise ValueError(
                    f"model at {str(path)!r} (model_type {config.model_type!r}) is neither CLIPSeg nor an "
                    f"AutoModelForSemanticSegmentation model: {exc}"
                ) from exc
            self.tokenizer = None
            self.prompted = False
            self.label_id = self._resolve_label(label_id, self.model.config)
        self.model.to(self.device).eval()

    @classmethod
    def from_options(cls, **options: Any) -> "ModelSegmenter":
        options = cls._check_options(options)
        if "model_path" not in options:
            raise ValueError("segmenter 'model' needs model_path=DIR (a local folder saved with save_pretrained)")
        return cls(**options)

    @staticmethod
    def _resolve_label(label_id: int | str | None, config: Any) -> int:
        num = int(config.num_labels)
        id2label = {int(k): str(v) for k, v in (getattr(config, "id2label", None) or {}).items()}
        labels = ", ".join(f"{k}={v}" for k, v in sorted(id2label.items()))
        if label_id is None:
            if num <= 2:
                return num - 1
            raise ValueError(f"the model has {num} labels; pass label_id (one of: {labels})")
        if isinstance(label_id, str) and not label_id.lstrip("-").isdigit():
            by_name = {v: k for k, v in id2label.items()}
            if label_id not in by_name:
                raise ValueError(f"label_id {label_id!r} is not a label of the model; labels: {labels}")
            return by_name[label_id]
        idx = int(label_id)
        if not 0 <= idx < num:
            raise ValueError(f"label_id {idx} out of range for a model with {num} labels ({labels})")
        return idx

    # ---------------------------------------------------------------------------- inference
    def _pixel_values(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        out = self.image_processor(images=[np.asarray(img) for img in images], return_tensors="pt")
        return out["pixel_values"].to(self.device)

    def _text_inputs(self, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        enc = self.tokenizer(list(instructions), padding=True, truncation=True, max_length=self.max_text_len,
                             return_tensors="pt")
        return {k: v.to(self.device) for k, v in enc.items() if k in ("input_ids", "attention_mask")}

    @torch.inference_mode()
    def probabilities(self, images: Sequence[np.ndarray], instructions: Sequence[str]) -> torch.Tensor:
        """Foreground probability at the model's output resolution, float32 ``[n, h, w]``."""
        pixel_values = self._pixel_values(images)
        if self.family == "clipseg":
            logits = self.model(pixel_values=pixel_values, **self._text_inputs(instructions)).logits
            logits = logits.reshape(len(images), *logits.shape[-2:])
            return torch.sigmoid(logits.float())
        logits = self.model(pixel_values=pixel_values).logits.float()  # [n, C, h, w]
        probs = torch.sigmoid(logits) if logits.shape[1] == 1 else torch.softmax(logits, dim=1)
        return probs[:, self.label_id]

    def segment_batch(self, images, instructions, contexts=None) -> list[np.ndarray]:
        """One forward pass over all ``images`` (uint8 ``[H, W, 3]``, any mix of sizes)."""
        images = [np.asarray(img) for img in images]
        if len(images) != len(instructions):
            raise ValueError(f"got {len(images)} images but {len(instructions)} instructions")
        for img in images:
            if img.ndim != 3 or img.shape[-1] != 3:
                raise ValueError(f"images must be [H, W, 3], got {img.shape}")
        if not images:
            return []
        probs = self.probabilities(images, instructions)
        out: list[np.ndarray] = [None] * len(images)  # type: ignore[list-item]
        for hw in dict.fromkeys(img.shape[:2] for img in images):
            idx = [i for i, img in enumerate(images) if img.shape[:2] == hw]
            p = probs[idx]
            if tuple(p.shape[-2:]) != tuple(hw):
                p = F.interpolate(p[:, None], size=hw, mode="bilinear", align_corners=False)[:, 0]
            masks = (p > self.threshold).cpu().numpy()
            for k, i in enumerate(idx):
                out[i] = masks[k]
        return out

    def __call__(self, image: np.ndarray, instruction: str, *, context: FrameContext | None = None) -> np.ndarray:
        return self.segment_batch([image], [instruction])[0]

    def config(self) -> dict[str, Any]:
        cfg: dict[str, Any] = {"model_path": str(self.model_path), "family": self.family,
                               "model_type": self.model_type, "threshold": self.threshold}
        if self.family == "semantic":
            cfg["label_id"] = self.label_id
        return cfg


# ------------------------------------------------------------------------------- tiny CLIPSeg
def _tiny_clipseg_tokenizer(max_length: int):
    from tokenizers import processors

    # lazy: models.tokenizer imports transformers (+0.8 s), which `annotate --help` (2.1 s) never imports
    from affordvla.models.tokenizer import IM_START, PAD_TOKEN, build_offline_tokenizer

    tok = build_offline_tokenizer()
    bos, eos = tok.convert_tokens_to_ids(IM_START), tok.convert_tokens_to_ids(PAD_TOKEN)
    # CLIP convention: <bos> text <eos>, pad = eos; the text model pools at the first eos.
    tok.backend_tokenizer.post_processor = processors.TemplateProcessing(
        single=f"{IM_START} $A {PAD_TOKEN}",
        pair=f"{IM_START} $A {PAD_TOKEN} $B {PAD_TOKEN}",
        special_tokens=[(IM_START, bos), (PAD_TOKEN, eos)],
    )
    tok.bos_token = IM_START
    tok.eos_token = PAD_TOKEN
    tok.model_max_length = max_length
    return tok, bos, eos


def build_tiny_clipseg(path: str | Path, seed: int = 0, *, image_size: int = 64, patch_size: int = 8,
                       hidden_size: int = 32, num_layers: int = 2, max_text_len: int = 32,
                       reduce_dim: int | None = None) -> Path:
    """Create and save a tiny random-init CLIPSeg (model + tokenizer + image processor) at ``path``.

    Offline and deterministic in ``seed``; the tokenizer is the project's offline BPE with
    ``<|im_start|>`` as bos and ``<|endoftext|>`` as eos / pad (ids set in the text config).
    Returns ``path``.
    """
    # lazy: `annotate --help` (2.1 s) imports this module (segmenters registers it) and answers without transformers (+0.5 s)
    from transformers import CLIPSegConfig, CLIPSegForImageSegmentation, ViTImageProcessor

    if image_size % patch_size:
        raise ValueError(f"image_size {image_size} must be a multiple of patch_size {patch_size}")
    path = Path(path)
    tok, bos, eos = _tiny_clipseg_tokenizer(max_text_len)
    heads = max(1, hidden_size // 16)
    config = CLIPSegConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=hidden_size, intermediate_size=2 * hidden_size,
                         num_hidden_layers=num_layers, num_attention_heads=heads, max_position_embeddings=max_text_len,
                         pad_token_id=eos, bos_token_id=bos, eos_token_id=eos),
        vision_config=dict(hidden_size=hidden_size, intermediate_size=2 * hidden_size, num_hidden_layers=num_layers,
                           num_attention_heads=heads, image_size=image_size, patch_size=patch_size),
        projection_dim=hidden_size,
        extract_layers=list(range(num_layers)),
        reduce_dim=reduce_dim or hidden_size // 2,
        decoder_num_attention_heads=max(1, (reduce_dim or hidden_size // 2) // 16),
        decoder_intermediate_size=2 * (reduce_dim or hidden_size // 2),
        conditional_layer=0,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = CLIPSegForImageSegmentation(config)
    processor = ViTImageProcessor(do_resize=True, size={"height": image_size, "width": image_size},
                                  do_rescale=True, do_normalize=True, image_mean=CLIP_MEAN, image_std=CLIP_STD)

    with atomic_merge(path) as tmp:  # each file is renamed into ``path`` once all are written
        model.save_pretrained(tmp)
        tok.save_pretrained(tmp)
        processor.save_pretrained(tmp)
    return path


def _training_triples(dataset: Any, num_items: int) -> tuple[list[np.ndarray], list[str], torch.Tensor]:
    images, texts, masks = [], [], []
    for i in range(num_items):
        item = dataset[i]
        views = item["images"].numpy()  # [V, 3, S, S]
        for v in range(views.shape[0]):
            images.append(views[v].transpose(1, 2, 0))
            texts.append(item["instruction"])
            masks.append(item["masks"][v].float())
    return images, texts, torch.stack(masks)


def _clipseg_logits(model: Any, pixel_values: torch.Tensor, text: dict[str, torch.Tensor], full: bool) -> torch.Tensor:
    """CLIPSeg logits ``[n, h, w]``; with ``full`` the CLIP encoders get gradients too.

    ``CLIPSegForImageSegmentation.forward`` runs the encoders under ``no_grad``; the full path
    composes the same public pieces (image features with hidden states, text features, decoder).
    """
    if not full:
        logits = model(pixel_values=pixel_values, **text).logits
    else:
        vision = model.clip.get_image_features(pixel_values=pixel_values, output_hidden_states=True)
        activations = [vision.hidden_states[i + 1] for i in model.extract_layers]
        cond = model.clip.get_text_features(**text).pooler_output
        logits = model.decoder(activations, cond).logits
    return logits.reshape(len(pixel_values), *logits.shape[-2:])


def train_tiny_clipseg(path: str | Path, dataset: Any, steps: int = 300, *, batch_size: int = 16, lr: float = 1e-2,
                       num_items: int | None = None, seed: int = 0, full: bool = True) -> dict[str, float]:
    """Fine-tune the CLIPSeg saved at ``path`` on ``dataset`` triples and save it back in place.

    ``dataset[i]`` gives ``images`` uint8 ``[V, 3, S, S]``, ``instruction`` and ``masks``
    ``[V, S, S]`` (e.g. ``SyntheticAffordanceDataset``); every view is one (image, instruction,
    mask) triple; the loss is BCE + soft Dice on the target mask at the logits' resolution.
    ``full=True`` trains the whole (random-init) model; ``full=False`` only the decoder (FiLM,
    reduce layers, decoder transformer, transposed convolution), the CLIPSeg recipe for a
    pretrained CLIP. Returns ``{"loss_first", "loss_last"}`` (means over the first / last 10 %
    of the steps).
    """
    seg = ModelSegmenter(path)
    if seg.family != "clipseg":
        raise ValueError(f"train_tiny_clipseg trains a CLIPSeg model, found model_type {seg.model_type!r}")
    model = seg.model.train()
    n = len(dataset) if num_items is None else min(int(num_items), len(dataset))
    images, texts, masks = _training_triples(dataset, n)
    pixel_values = seg._pixel_values(images)
    text = seg._text_inputs(texts)
    with torch.no_grad():
        out_hw = model(pixel_values=pixel_values[:1], **{k: v[:1] for k, v in text.items()}).logits.shape[-2:]
    if tuple(masks.shape[-2:]) != tuple(out_hw):
        masks = F.interpolate(masks[:, None], size=tuple(out_hw), mode="bilinear", align_corners=False)[:, 0]
    masks = masks.to(seg.device)
    params = [p for p in (model.parameters() if full else model.decoder.parameters()) if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(1, steps), pct_start=0.1)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    for _ in range(steps):
        idx = torch.randint(len(images), (min(batch_size, len(images)),), generator=gen)
        logits = _clipseg_logits(model, pixel_values[idx], {k: v[idx] for k, v in text.items()}, full)
        logits = logits.reshape(len(idx), *logits.shape[-2:])
        target = masks[idx]
        bce = F.binary_cross_entropy_with_logits(logits, target)
        prob = torch.sigmoid(logits)
        dice = 1 - (2 * (prob * target).sum((1, 2)) + 1) / (prob.sum((1, 2)) + target.sum((1, 2)) + 1)
        loss = bce + dice.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    model.eval()
    tenth = max(1, len(losses) // 10)
    with atomic_merge(path) as tmp:  # the tokenizer and image processor files in ``path`` are kept
        model.save_pretrained(tmp)
    return {"loss_first": float(np.mean(losses[:tenth])) if losses else float("nan"),
            "loss_last": float(np.mean(losses[-tenth:])) if losses else float("nan")}


def mean_iou(segmenter: Segmenter, dataset: Any, indices: Sequence[int], view: int = 0) -> float:
    """Mean IoU of ``segmenter`` against ``dataset[i]["masks"][view]`` over ``indices`` (empty union = 1)."""
    ious = []
    for i in indices:
        item = dataset[i]
        image = item["images"][view].permute(1, 2, 0).numpy()
        pred = np.asarray(segmenter(image, item["instruction"]), dtype=bool)
        gt = item["masks"][view].numpy() > 0.5
        union = np.logical_or(pred, gt).sum()
        ious.append(1.0 if union == 0 else np.logical_and(pred, gt).sum() / union)
    return float(np.mean(ious))
