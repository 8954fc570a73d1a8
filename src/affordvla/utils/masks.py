"""Binary masks read as people write them: one rule for every reader (the training loader, the
segmenters' files, annotate's skip check, validate).

A pixel is foreground when

- mode ``1`` (bool PNG): it is set;
- mode ``P`` (palette, e.g. VOC-style class maps): its palette index is not 0;
- otherwise (``L``, ``LA``, ``I;16``, ``RGB``, ``RGBA``; colour: the brightest channel, alpha ignored):
  its value is > 0 when the whole mask lies in {0, 1} (masks saved as 0/1), else > 127 (SPEC's
  rule for 0/255 and 8-bit soft masks).

So 0/255, 0/1, bool and palette PNGs of the same mask give the same mask.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image


def _values(img: Image.Image) -> np.ndarray:
    """``[H, W]`` values of a non-palette, non-bool mask: colour -> its brightest channel, alpha ignored."""
    arr = np.asarray(img)
    if arr.ndim == 3:
        arr = arr[..., : min(arr.shape[-1], 3) if img.mode not in ("LA", "La") else 1].max(axis=-1)
    return arr


def mask_from_image(img: Image.Image) -> np.ndarray:
    """Bool ``[H, W]`` foreground of an opened mask image (the module's rule)."""
    if img.mode == "1":
        return np.asarray(img, dtype=bool)
    if img.mode == "P":
        return np.asarray(img) != 0
    arr = _values(img)
    if arr.dtype.kind == "f":
        return arr >= 0.5 if float(np.nanmax(arr, initial=0.0)) <= 1.0 else arr > 127
    return arr > 0 if int(arr.max(initial=0)) <= 1 else arr > 127


def faint_pixels(img: Image.Image) -> int:
    """Pixels that are non-zero but not foreground under the rule (e.g. a mask saved with values
    0/100): a mask that reads empty while its file holds marks is worth a warning."""
    if img.mode in ("1", "P"):
        return 0
    return int(np.count_nonzero(_values(img))) - int(np.count_nonzero(mask_from_image(img)))


def read_mask(path: str | Path, hw: tuple[int, int] | None = None) -> np.ndarray:
    """Bool ``[H, W]`` of the mask file at ``path``. Raises ``FileNotFoundError`` when missing and
    ``ValueError`` naming the file when unreadable or (with ``hw``) of another size."""
    path = Path(path)
    try:
        with Image.open(path) as img:
            img.load()
            mask = mask_from_image(img)
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 - PIL raises several types for corrupt files
        raise ValueError(f"mask file {path} is unreadable ({type(exc).__name__}: {exc})") from exc
    if hw is not None and tuple(mask.shape[:2]) != tuple(hw):
        raise ValueError(f"mask file {path} is {mask.shape[0]}x{mask.shape[1]} but the frame is {hw[0]}x{hw[1]}")
    return mask
