"""A colour-prompted segmenter: the stand-in "external segmenter" for synthetic scenes.

It reads the first palette colour word in the instruction and marks every pixel whose RGB
value lies within ``threshold`` (Euclidean, 0-255 scale) of that palette colour. It knows
nothing about shapes, so all objects of the named colour are segmented, including
same-colour distractors, and pixels hidden under another object (e.g. the gripper marker) are
missed: the imperfections expected of a real open-vocabulary segmenter.
"""

from __future__ import annotations

import re
from typing import Mapping

import numpy as np
import torch

#: Object colours (name -> RGB uint8 triple) shared with ``affordvla.data.synthetic``.
#: Pairwise distances are >= 99 and every entry is >= 100 away from the synthetic table
#: and gripper colours, so a threshold of 40 separates them despite the rendering noise.
PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (205, 35, 40),
    "green": (40, 165, 60),
    "blue": (40, 80, 215),
    "yellow": (235, 225, 60),
    "purple": (145, 60, 185),
    "orange": (240, 125, 20),
    "cyan": (40, 200, 210),
    "pink": (240, 130, 190),
}

_WORD = re.compile(r"[a-z]+")


class ColorPromptSegmenter:
    """Thresholds pixel distance to the palette colour named in the instruction.

    Args:
        threshold: maximum Euclidean RGB distance (0-255 scale) of a foreground pixel.
        palette: colour name -> RGB; defaults to :data:`PALETTE`.
    """

    def __init__(self, threshold: float = 40.0, palette: Mapping[str, tuple[int, int, int]] | None = None) -> None:
        if threshold <= 0:
            raise ValueError(f"threshold must be positive, got {threshold}")
        self.threshold = float(threshold)
        self.palette = dict(PALETTE if palette is None else palette)

    def color_from_instruction(self, instruction: str) -> str:
        """The first palette colour word in ``instruction`` (case-insensitive, whole words)."""
        for word in _WORD.findall(instruction.lower()):
            if word in self.palette:
                return word
        raise ValueError(
            f"instruction {instruction!r} names no known colour; known: {', '.join(sorted(self.palette))}"
        )

    def __call__(self, image: np.ndarray | torch.Tensor, instruction: str) -> np.ndarray | torch.Tensor:
        """Segment ``image`` for the colour named in ``instruction``.

        Args:
            image: uint8 RGB, numpy ``[H, W, 3]`` or torch ``[3, H, W]`` (other numeric dtypes
                are read on the 0-255 scale).
            instruction: text naming a palette colour.

        Returns:
            float32 mask ``[H, W]`` in {0, 1}; a numpy array for numpy input, a torch tensor
            (on the input's device) for torch input.
        """
        color = np.asarray(self.palette[self.color_from_instruction(instruction)], dtype=np.float32)
        if isinstance(image, torch.Tensor):
            if image.ndim != 3 or image.shape[0] != 3:
                raise ValueError(f"torch image must be [3, H, W], got {tuple(image.shape)}")
            device = image.device
            hwc = image.detach().to("cpu").permute(1, 2, 0).numpy()
            return torch.from_numpy(self._segment(hwc, color)).to(device)
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"numpy image must be [H, W, 3], got {image.shape}")
        return self._segment(image, color)

    def _segment(self, hwc: np.ndarray, color: np.ndarray) -> np.ndarray:
        diff = hwc.astype(np.float32) - color
        dist_sq = np.einsum("hwc,hwc->hw", diff, diff)
        return (dist_sq <= self.threshold**2).astype(np.float32)
