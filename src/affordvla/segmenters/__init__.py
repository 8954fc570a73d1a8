"""External affordance segmenters: (image, instruction) -> binary mask, frozen, outside the VLA.

``SEGMENTERS`` maps a config name to a class. The ``external`` affordance source uses one to
produce masks at inference (and in training when the data carries none).
"""

from affordvla.registry import Registry

SEGMENTERS: Registry = Registry("segmenter")

from affordvla.segmenters.color import ColorPromptSegmenter  # noqa: E402

SEGMENTERS.register("color_prompt")(ColorPromptSegmenter)

__all__ = ["SEGMENTERS", "ColorPromptSegmenter"]
