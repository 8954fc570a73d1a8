"""Qwen-VL image input: resize, normalise and patchify images in torch, and patch-order conversion.

Qwen's vision encoder takes ``pixel_values`` rows in *merge-window* order: for a grid of
``gh x gw`` patches and merge size ``m``, rows run over ``(gh/m, gw/m, m, m)``. The encoder's
per-patch outputs (before the merger) keep that order. Spatial code (masks, position
embeddings, pooling) needs raster order, so :func:`merge_window_to_raster` converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


def merge_window_to_raster(x: torch.Tensor, grid: tuple[int, int], merge: int) -> torch.Tensor:
    """Reorder ``[..., gh*gw, C]`` from Qwen's merge-window order to raster (row-major) order."""
    gh, gw = grid
    if gh % merge or gw % merge:
        raise ValueError(f"grid {grid} is not divisible by the merge size {merge}")
    lead, n, c = x.shape[:-2], x.shape[-2], x.shape[-1]
    if n != gh * gw:
        raise ValueError(f"expected {gh * gw} patches for grid {grid}, got {n}")
    x = x.reshape(*lead, gh // merge, gw // merge, merge, merge, c)
    nd = len(lead)
    # (..., bh, bw, mh, mw, C) -> (..., bh, mh, bw, mw, C)
    x = x.permute(*range(nd), nd, nd + 2, nd + 1, nd + 3, nd + 4)
    return x.reshape(*lead, gh * gw, c)


def raster_to_merge_window(x: torch.Tensor, grid: tuple[int, int], merge: int) -> torch.Tensor:
    """Inverse of :func:`merge_window_to_raster`."""
    gh, gw = grid
    if gh % merge or gw % merge:
        raise ValueError(f"grid {grid} is not divisible by the merge size {merge}")
    if x.shape[-2] != gh * gw:
        raise ValueError(f"expected {gh * gw} patches for grid {grid}, got {x.shape[-2]}")
    lead, c = x.shape[:-2], x.shape[-1]
    x = x.reshape(*lead, gh // merge, merge, gw // merge, merge, c)
    nd = len(lead)
    x = x.permute(*range(nd), nd, nd + 2, nd + 1, nd + 3, nd + 4)
    return x.reshape(*lead, gh * gw, c)


@dataclass(frozen=True)
class VisionInputSpec:
    """How images become Qwen-VL ``pixel_values`` (paper: 224 -> 256 px, patch 16, merge 2 -> 16x16)."""

    resize_to: tuple[int, int] = (256, 256)
    patch_size: int = 16
    merge_size: int = 2
    temporal_patch_size: int = 2
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def __post_init__(self) -> None:
        factor = self.patch_size * self.merge_size
        h, w = self.resize_to
        if h % factor or w % factor:
            raise ValueError(
                f"backbone.image.resize_to={list(self.resize_to)} must be multiples of patch_size*merge_size={factor}"
            )

    @property
    def grid(self) -> tuple[int, int]:
        return self.resize_to[0] // self.patch_size, self.resize_to[1] // self.patch_size

    @property
    def num_patches(self) -> int:
        gh, gw = self.grid
        return gh * gw

    @property
    def num_llm_tokens(self) -> int:
        return self.num_patches // self.merge_size**2


def preprocess_images(images: torch.Tensor, spec: VisionInputSpec) -> torch.Tensor:
    """``[M, 3, H, W]`` uint8 (or float in [0, 1]) -> resized, normalised float ``[M, 3, h, w]``."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be [M, 3, H, W], got {tuple(images.shape)}")
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    if tuple(x.shape[-2:]) != tuple(spec.resize_to):
        x = F.interpolate(x, size=spec.resize_to, mode="bicubic", align_corners=False, antialias=True)
        x = x.clamp(0.0, 1.0)
    mean = torch.tensor(spec.image_mean, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(spec.image_std, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def patchify(pixels: torch.Tensor, spec: VisionInputSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised ``[M, 3, h, w]`` -> (``pixel_values`` [M*gh*gw, 3*T*p*p] in merge-window order, ``grid_thw`` [M, 3]).

    Each still image is repeated ``temporal_patch_size`` times, as Qwen's image processor does.
    """
    m_imgs, c, h, w = pixels.shape
    p, m, t = spec.patch_size, spec.merge_size, spec.temporal_patch_size
    gh, gw = h // p, w // p
    x = pixels.unsqueeze(1).expand(m_imgs, t, c, h, w)
    x = x.reshape(m_imgs, t, c, gh // m, m, p, gw // m, m, p)
    # -> (M, gh/m, gw/m, m, m, C, T, p, p)
    x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)
    pixel_values = x.reshape(m_imgs * gh * gw, c * t * p * p)
    grid_thw = torch.tensor([[1, gh, gw]] * m_imgs, dtype=torch.long, device=pixels.device)
    return pixel_values, grid_thw


def unpatchify_raster(rows: torch.Tensor, spec: VisionInputSpec) -> torch.Tensor:
    """Raster-ordered patch rows ``[gh*gw, 3*T*p*p]`` of one image -> image ``[3, h, w]`` (first frame)."""
    gh, gw = spec.grid
    p, t = spec.patch_size, spec.temporal_patch_size
    x = rows.reshape(gh, gw, 3, t, p, p)[:, :, :, 0]  # (gh, gw, C, p, p)
    return x.permute(2, 0, 3, 1, 4).reshape(3, gh * p, gw * p)


def qwen_image_processor_class():
    """transformers' Qwen2-VL image processor: its PIL backend where the release has one (it needs no
    torchvision, which the training stack does not install), else the torchvision one."""
    try:
        # lazy: only save_pretrained builds a processor, and on older releases the fallback below imports torchvision
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        return Qwen2VLImageProcessorPil
    except ImportError:  # older releases (the GPU machines' 5.17) ship torchvision beside it
        # lazy: optional dependency: this backend imports torchvision, which the training stack does not install
        from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor

        return Qwen2VLImageProcessor


def build_image_processor(spec: VisionInputSpec):
    """transformers' Qwen-VL image processor configured like ``spec`` (built offline).

    Saved next to a model by :meth:`~affordvla.models.backbone.Qwen3VLBackbone.save_pretrained`,
    so a saved folder is a complete local Qwen3-VL snapshot; training itself uses the batched torch
    path above.
    """
    pixels = spec.resize_to[0] * spec.resize_to[1]
    return qwen_image_processor_class()(
        patch_size=spec.patch_size,
        merge_size=spec.merge_size,
        temporal_patch_size=spec.temporal_patch_size,
        image_mean=list(spec.image_mean),
        image_std=list(spec.image_std),
        size={"shortest_edge": pixels, "longest_edge": pixels},
    )


def check_processor_config(path, spec: VisionInputSpec) -> None:
    """Fail if a local model folder's ``preprocessor_config.json`` disagrees with ``spec``."""
    import json
    from pathlib import Path

    file = Path(path) / "preprocessor_config.json"
    if not file.is_file():
        return
    saved = json.loads(file.read_text())
    expect = {
        "patch_size": spec.patch_size,
        "merge_size": spec.merge_size,
        "temporal_patch_size": spec.temporal_patch_size,
        "image_mean": list(spec.image_mean),
        "image_std": list(spec.image_std),
    }
    for key, want in expect.items():
        have = saved.get(key, want)
        if (list(have) if isinstance(have, (list, tuple)) else have) != want:
            raise ValueError(
                f"{file}: {key}={have!r} but the backbone config expects {want!r}; align backbone.patch_size / "
                "spatial_merge_size / temporal_patch_size / image.mean / image.std with the model folder"
            )
