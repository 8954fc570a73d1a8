"""The one error type of the LeRobot format layer."""

from __future__ import annotations

from pathlib import Path

from affordvla.errors import InputError


class DatasetFormatError(InputError):
    """A dataset on disk (or a value handed to the writer) does not follow the LeRobot format.

    Messages name the file, the episode/frame where relevant, and what would fix it.
    """

    def __init__(self, message: str, *, path: str | Path | None = None, fix: str | None = None) -> None:
        parts = [message]
        if path is not None and str(path) not in message:
            parts.append(f"(file: {path})")
        if fix:
            parts.append(f"Fix: {fix}")
        super().__init__(" ".join(parts))
        self.path = Path(path) if path is not None else None
        self.fix = fix


class DatasetFrameError(DatasetFormatError):
    """One frame could not be read (a damaged video packet, a missing frame): ``label`` names the
    camera, episode and frame. ``data.skip_bad_frames=true`` turns it into a counted skip."""

    def __init__(self, message: str, *, path: str | Path | None = None, fix: str | None = None, label: str = "") -> None:
        super().__init__(message, path=path, fix=fix)
        self.label = label
