"""External affordance segmenters: (image, instruction) -> binary mask, frozen, outside the VLA.

``SEGMENTERS`` maps a config name to a :class:`~affordvla.segmenters.base.Segmenter` class. The
``external`` affordance source uses one to produce masks at inference (and in training when the
data carries none); ``python -m affordvla.annotate`` uses one to write mask files offline.

* ``color_prompt``: thresholds the palette colour named in the instruction (synthetic scenes);
* ``sim_gt``: reads the target masks the simulator recorded with the episodes;
* ``model``: a local segmentation model (CLIPSeg, prompted; or any semantic-segmentation model).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from affordvla.registry import Registry
from affordvla.segmenters.base import FrameContext, Segmenter
from affordvla.segmenters.color import PALETTE, ColorPromptSegmenter

SEGMENTERS: Registry = Registry("segmenter")


@SEGMENTERS.register("color_prompt")
class ColorPrompt(Segmenter, ColorPromptSegmenter):
    """:class:`ColorPromptSegmenter` behind the :class:`Segmenter` interface (same masks).

    Still accepts torch ``[3, H, W]`` images (returning a tensor), as the ``external``
    affordance source passes them.
    """

    name = "color_prompt"
    prompted = True
    options = ("threshold",)

    def __init__(self, threshold: float = 40.0, palette: Mapping[str, tuple[int, int, int]] | None = None) -> None:
        ColorPromptSegmenter.__init__(self, threshold=threshold, palette=palette)

    def __call__(self, image, instruction: str, *, context: FrameContext | None = None):
        return ColorPromptSegmenter.__call__(self, image, instruction)

    def preflight(self, contexts: Sequence[FrameContext], instructions: Sequence[str]) -> None:
        """Every instruction must name a palette colour."""
        for text in dict.fromkeys(instructions):
            self.color_from_instruction(text)

    def config(self) -> dict[str, Any]:
        palette = None if self.palette == PALETTE else {k: list(v) for k, v in sorted(self.palette.items())}
        return {"threshold": self.threshold, "palette": palette}


from affordvla.segmenters.model import ModelSegmenter  # noqa: E402
from affordvla.segmenters.sim_gt import SimGTSegmenter  # noqa: E402

SEGMENTERS.register("sim_gt")(SimGTSegmenter)
SEGMENTERS.register("model")(ModelSegmenter)


def build_segmenter(name: str, **options: Any) -> Segmenter:
    """``SEGMENTERS.get(name).from_options(**options)``; ``None`` options mean the defaults.

    Raises ``KeyError`` (unknown name, listing the valid ones) or ``ValueError`` /
    ``FileNotFoundError`` (bad options, e.g. a missing ``model_path``).
    """
    return SEGMENTERS.get(name).from_options(**options)


__all__ = [
    "SEGMENTERS",
    "ColorPrompt",
    "ColorPromptSegmenter",
    "FrameContext",
    "ModelSegmenter",
    "Segmenter",
    "SimGTSegmenter",
    "build_segmenter",
]
