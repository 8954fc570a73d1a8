"""``sim_gt``: ground-truth target masks recorded with the episodes by the simulator.

Recording convention: the recorder writes the instance segmentation of the target object of
every frame as a PNG (> 127 = target, e.g. 0/255) at::

    <dataset root>/sim_masks/<view or camera_key>/episode_{e:06d}/frame_{f:06d}.png

(:func:`sim_mask_path`, :func:`write_sim_mask`). The folder under ``sim_masks`` is the view name
(``primary``) or, failing that, the camera key (``observation.images.image``). The segmenter
ignores the image content and the instruction and reads that file for the frame's
:class:`~affordvla.segmenters.base.FrameContext`; a missing file is an error naming the expected
path, never a silent empty mask.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from affordvla.segmenters.base import FrameContext, Segmenter, mask_relpath, read_mask_png, write_mask_png

SIM_MASK_DIR = "sim_masks"
_MAX_LISTED = 5


def sim_mask_path(root: str | Path, view_or_key: str, episode: int, frame_index: int, mask_dir: str | Path = SIM_MASK_DIR) -> Path:
    """Where a recorder puts the target mask of ``(episode, frame_index)`` for a view / camera key."""
    base = Path(mask_dir) if Path(mask_dir).is_absolute() else Path(root) / mask_dir
    return base / mask_relpath(view_or_key, episode, frame_index)


def write_sim_mask(root: str | Path, view_or_key: str, episode: int, frame_index: int, mask: np.ndarray,
                   mask_dir: str | Path = SIM_MASK_DIR) -> Path:
    """Record one frame's target mask (atomic write); returns its path."""
    path = sim_mask_path(root, view_or_key, episode, frame_index, mask_dir)
    write_mask_png(path, mask)
    return path


class SimGTSegmenter(Segmenter):
    """Reads the simulator's recorded target mask of the frame named by the context.

    Args:
        mask_dir: folder of the recordings, relative to the dataset root (default ``sim_masks``)
            or absolute.
    """

    name = "sim_gt"
    prompted = False
    options = ()

    def __init__(self, mask_dir: str | Path = SIM_MASK_DIR) -> None:
        self.mask_dir = str(mask_dir)

    def candidate_paths(self, context: FrameContext) -> list[Path]:
        """The recorded-mask paths tried for ``context``: by view name first, then by camera key."""
        if context.root is None:
            raise ValueError("sim_gt needs FrameContext.root (the dataset root) to find the recorded masks")
        names = [context.view] if context.view == context.camera_key else [context.view, context.camera_key]
        return [sim_mask_path(context.root, n, context.episode, context.frame_index, self.mask_dir) for n in names]

    def _find(self, context: FrameContext) -> Path | None:
        for path in self.candidate_paths(context):
            if path.is_file():
                return path
        return None

    def __call__(self, image: np.ndarray, instruction: str, *, context: FrameContext | None = None) -> np.ndarray:
        if context is None:
            raise ValueError("sim_gt reads the mask recorded for a frame and needs its FrameContext (context=...)")
        path = self._find(context)
        if path is None:
            expected = " or ".join(str(p) for p in self.candidate_paths(context))
            raise FileNotFoundError(
                f"sim_gt: no recorded mask for episode {context.episode} frame {context.frame_index} "
                f"({context.view}); expected {expected}"
            )
        hw = tuple(np.shape(image)[:2]) if image is not None else None
        return read_mask_png(path, hw)

    def preflight(self, contexts: Sequence[FrameContext], instructions: Sequence[str]) -> None:
        """Every frame to segment must have its recorded mask; lists the first missing ones."""
        missing = [ctx for ctx in contexts if self._find(ctx) is None]
        if missing:
            listed = "\n  ".join(str(self.candidate_paths(ctx)[0]) for ctx in missing[:_MAX_LISTED])
            more = f"\n  ... and {len(missing) - _MAX_LISTED} more" if len(missing) > _MAX_LISTED else ""
            raise FileNotFoundError(
                f"sim_gt: {len(missing)} of {len(contexts)} frames have no recorded mask "
                f"(expected under <dataset>/{self.mask_dir}/<view or camera_key>/episode_XXXXXX/frame_XXXXXX.png):\n  {listed}{more}"
            )

    def config(self) -> dict[str, Any]:
        return {"mask_dir": self.mask_dir}
