"""The segmenter interface: ``(image, instruction, context) -> binary mask``, plus mask-file helpers.

Every segmenter in :data:`affordvla.segmenters.SEGMENTERS` is a :class:`Segmenter`:

* ``name`` (the registry name) and ``prompted`` (whether the instruction changes the mask);
* ``__call__(image, instruction, *, context=None)``: ``image`` uint8 ``[H, W, 3]``; returns a
  bool or float ``{0, 1}`` mask ``[H, W]`` at the frame's resolution;
* ``segment_batch(images, instructions, contexts)``: a list of masks (the default loops; a model
  segmenter overrides it to run one forward pass);
* ``config()``: a JSON-able dict of everything that determines the masks (recorded in
  ``meta/affordance.json``; a re-run whose config differs needs ``overwrite=true``);
* ``preflight(contexts, instructions)``: cheap checks run before any segmentation work (e.g. the
  recorded masks exist, every instruction is understood); raises with a clear message.

:func:`Segmenter.from_options` builds one from CLI-style keyword options and rejects options the
segmenter does not take, listing those it does.

Mask files (the layout shared by the annotator, ``sim_gt`` recordings and the LeRobot loader):
``<root>/<view>/episode_{episode:06d}/frame_{frame_index:06d}.png``, mode ``"L"``, 0 or 255.
"""

from __future__ import annotations

import io
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np
from PIL import Image

from affordvla.utils.io import atomic_write_bytes
from affordvla.utils.masks import mask_from_image, read_mask


@dataclass(frozen=True)
class FrameContext:
    """Where a frame comes from: lets a segmenter use per-frame side data (e.g. recorded masks).

    Attributes:
        root: the dataset root folder (``None`` for an image outside any dataset).
        camera_key: the dataset feature of the frame, e.g. ``"observation.images.image"``.
        view: the view name the annotator uses for it, e.g. ``"primary"``.
        episode: episode index.
        frame_index: index of the frame inside its episode.
        row: global row of the frame in the dataset.
    """

    root: Path | None
    camera_key: str
    view: str
    episode: int
    frame_index: int
    row: int


class Segmenter(ABC):
    """Base class of all segmenters (see the module docstring for the contract)."""

    #: Registry name, e.g. ``"color_prompt"``.
    name: ClassVar[str] = ""
    #: True when the instruction selects what is segmented (an instance may override it).
    prompted: bool = True
    #: Keyword options :meth:`from_options` accepts (CLI keys such as ``threshold``).
    options: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def __call__(self, image: np.ndarray, instruction: str, *, context: FrameContext | None = None) -> np.ndarray:
        """Mask ``[H, W]`` (bool, or float in {0, 1}) of ``image`` (uint8 ``[H, W, 3]``)."""

    def segment_batch(
        self,
        images: Sequence[np.ndarray] | np.ndarray,
        instructions: Sequence[str],
        contexts: Sequence[FrameContext | None] | None = None,
    ) -> list[np.ndarray]:
        """Masks of several frames; the default calls :meth:`__call__` on each."""
        if len(images) != len(instructions):
            raise ValueError(f"got {len(images)} images but {len(instructions)} instructions")
        if contexts is None:
            contexts = [None] * len(images)
        elif len(contexts) != len(images):
            raise ValueError(f"got {len(images)} images but {len(contexts)} contexts")
        return [self(img, text, context=ctx) for img, text, ctx in zip(images, instructions, contexts)]

    def config(self) -> dict[str, Any]:
        """JSON-able settings that determine the masks (recorded in ``meta/affordance.json``)."""
        return {}

    def preflight(self, contexts: Sequence[FrameContext], instructions: Sequence[str]) -> None:
        """Checks before any segmentation work; raises ``ValueError``/``FileNotFoundError``. No-op by default."""

    @classmethod
    def from_options(cls, **options: Any) -> "Segmenter":
        """Build from keyword options (``None`` values mean "use the default")."""
        return cls(**cls._check_options(options))

    @classmethod
    def _check_options(cls, options: dict[str, Any]) -> dict[str, Any]:
        """``options`` without ``None`` values; raises ``ValueError`` naming any the class does not take."""
        options = {k: v for k, v in options.items() if v is not None}
        unknown = sorted(set(options) - set(cls.options))
        if unknown:
            takes = ", ".join(cls.options) if cls.options else "no options"
            raise ValueError(f"segmenter {cls.name!r} does not take {', '.join(unknown)}; it takes: {takes}")
        return options


# ---------------------------------------------------------------------------------- mask files
def mask_relpath(view: str, episode: int, frame_index: int) -> str:
    """``<view>/episode_{episode:06d}/frame_{frame_index:06d}.png`` (POSIX separators)."""
    return f"{view}/episode_{int(episode):06d}/frame_{int(frame_index):06d}.png"


def as_binary_mask(mask: Any, hw: tuple[int, int] | None = None) -> np.ndarray:
    """A segmenter output (bool / float / int, numpy or torch, ``[H, W]``) as bool ``[H, W]``.

    Float masks are foreground where ``> 0.5``; integer masks where nonzero. With ``hw``, the
    shape must equal it.
    """
    if hasattr(mask, "detach"):  # torch tensor
        mask = mask.detach().to("cpu").numpy()
    arr = np.asarray(mask)
    if arr.ndim != 2:
        raise ValueError(f"a mask must be [H, W], got shape {arr.shape}")
    if hw is not None and tuple(arr.shape) != tuple(hw):
        raise ValueError(f"mask is {arr.shape[0]}x{arr.shape[1]} but the frame is {hw[0]}x{hw[1]}")
    if arr.dtype == bool:
        return arr
    if np.issubdtype(arr.dtype, np.floating):
        return arr > 0.5
    return arr != 0


def encode_mask_png(mask: np.ndarray) -> bytes:
    """PNG bytes of a binary mask: mode ``"L"``, 0 = background, 255 = foreground."""
    arr = as_binary_mask(mask).astype(np.uint8) * 255
    buf = io.BytesIO()
    Image.fromarray(arr, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def write_mask_png(path: str | Path, mask: np.ndarray) -> None:
    """Write a binary mask PNG atomically (temporary file + rename); creates parent folders."""
    atomic_write_bytes(path, encode_mask_png(mask))


def read_mask_png(path: str | Path, hw: tuple[int, int] | None = None) -> np.ndarray:
    """Bool ``[H, W]``: the foreground of the mask file at ``path``, by the rule every reader shares
    (:mod:`affordvla.utils.masks`: 0/255, 0/1, bool and palette PNGs give the same mask).

    Raises ``FileNotFoundError`` when missing, ``ValueError`` when unreadable or (with ``hw``)
    of another size.
    """
    return read_mask(path, hw)


def probe_mask_png(path: str | Path, hw: tuple[int, int]) -> bool | None:
    """``None`` unless ``path`` is a readable single-channel PNG of size ``hw`` (``(H, W)``);
    otherwise whether the mask is empty (the loaders' rule, :mod:`affordvla.utils.masks`)."""
    try:
        with Image.open(path) as img:
            if img.format != "PNG" or img.mode not in ("L", "1") or img.size != (hw[1], hw[0]):
                return None
            img.load()  # decodes the whole file: a truncated one fails here
            return not bool(mask_from_image(img).any())
    except Exception:
        return None
