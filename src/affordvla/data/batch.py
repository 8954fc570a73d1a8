"""Collation of per-sample dicts into a batch dict."""

from __future__ import annotations

from typing import Any

import torch


class Collated(dict):
    """A batch a dataset gathered whole (its ``__getitems__``); :func:`collate_batch` passes it
    through unchanged."""


def collate_batch(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of sample dicts into one batch dict.

    Tensors ``[...]`` become ``[B, ...]`` (all samples must agree in shape and dtype); strings
    (e.g. ``"instruction"``) and other values become lists of length ``B``. Optional keys (e.g.
    ``"masks"``) may be absent from every sample, but a key present in some samples and not
    in others is an error.

    Raises:
        ValueError: empty input, inconsistent keys, or a shape / dtype / type mismatch (the
            message names the key and the two differing values).
    """
    if not samples:
        raise ValueError("collate_batch needs at least one sample")
    if isinstance(samples[0], Collated):
        if len(samples) != 1:
            raise ValueError(f"collate_batch got {len(samples)} items, the first an already collated batch: "
                             "a dataset's __getitems__ returns one Collated batch or the samples one by one")
        return dict(samples[0])
    keys = list(samples[0])
    key_set = set(keys)
    for i, sample in enumerate(samples[1:], start=1):
        if set(sample) != key_set:
            missing = sorted(key_set - set(sample))
            extra = sorted(set(sample) - key_set)
            raise ValueError(
                f"sample {i} keys differ from sample 0: missing {missing}, extra {extra} "
                "(optional keys must be absent from all samples or present in all)"
            )
    batch: dict[str, Any] = {}
    for key in keys:
        first = samples[0][key]
        values = [sample[key] for sample in samples]
        if isinstance(first, torch.Tensor):
            for i, value in enumerate(values[1:], start=1):
                if not isinstance(value, torch.Tensor):
                    raise ValueError(f"key {key!r}: sample 0 holds a tensor, sample {i} a {type(value).__name__}")
                if value.shape != first.shape:
                    raise ValueError(
                        f"key {key!r}: shape {tuple(value.shape)} in sample {i} differs from "
                        f"shape {tuple(first.shape)} in sample 0"
                    )
                if value.dtype != first.dtype:
                    raise ValueError(f"key {key!r}: dtype {value.dtype} in sample {i} differs from {first.dtype} in sample 0")
            batch[key] = torch.stack(values)
        else:
            for i, value in enumerate(values[1:], start=1):
                if isinstance(value, torch.Tensor):
                    raise ValueError(f"key {key!r}: sample {i} holds a tensor, sample 0 a {type(first).__name__}")
            batch[key] = values
    return batch
