"""The project's error classes for bad input (no imports: every layer may raise them).

Every command exits with code 2 on an :class:`InputError`, before any expensive work, printing the
message, which names the file, key or value and what would fix it (:mod:`affordvla.cli`).
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input to a command: a config key or value, an argument, or a data file."""


class ConfigError(InputError):
    """An unknown key, a value of the wrong type or outside its choices, a missing required key,
    or an inconsistent combination of keys, in any command's config or command line."""


class CheckpointError(InputError):
    """A checkpoint that cannot be used: unreadable (truncated, not a checkpoint), without the
    metadata affordvla stores, with weights that do not fit the model its config builds, or with
    non-finite weights. The message names the file."""


class TrainingDiverged(RuntimeError):
    """A training step produced a non-finite loss, gradient norm or weight: the message names the
    step, the loss or parameter group, and the last good checkpoint (the run stops before any
    non-finite value reaches the weights or a checkpoint)."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (no space left, a quota, a file-size limit): the message
    names the path, the bytes the checkpoint needed and the space that was free; the previous
    checkpoint at that path is left as it was."""
