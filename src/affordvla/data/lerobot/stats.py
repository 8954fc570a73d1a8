"""Feature statistics in LeRobot's stats.json layout.

Per feature: ``min``, ``max``, ``mean``, ``std`` (population), ``count`` ([number of frames]) and the
quantiles ``q01 q10 q50 q90 q99``. Vector features get per-dimension lists (a shape-[1] feature a
one-element list); camera features get per-channel values scaled to [0, 1] with shape (3, 1, 1).
LeRobot estimates quantiles from histograms over sampled frames; here they are exact (numpy's
linear interpolation over all values; for images over all pixels, via 256-bin histograms).
"""

from __future__ import annotations

import numpy as np

from ._common import QUANTILES, quantile_key


def vector_stats(values: np.ndarray, shape: list[int] | tuple[int, ...]) -> dict[str, np.ndarray]:
    """Stats over axis 0 of ``values`` ([n] or [n, *shape]); result arrays have ``shape``."""
    arr = np.asarray(values, dtype=np.float64).reshape((len(values), *[int(s) for s in shape]))
    out = {
        "min": arr.min(axis=0),
        "max": arr.max(axis=0),
        "mean": arr.mean(axis=0),
        "std": arr.std(axis=0),
        "count": np.array([len(arr)], dtype=np.int64),
    }
    qs = np.quantile(arr, QUANTILES, axis=0)
    for q, v in zip(QUANTILES, qs, strict=True):
        out[quantile_key(q)] = v
    return out


class ImageStats:
    """Exact per-channel pixel statistics of uint8 RGB frames, accumulated as histograms."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def update(self, frames: np.ndarray) -> None:
        frames = np.asarray(frames, dtype=np.uint8).reshape(-1, *np.shape(frames)[-3:])
        for c in range(3):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)
        self.frames += len(frames)

    def merge(self, other: ImageStats) -> None:
        self.hist += other.hist
        self.frames += other.frames

    def get(self) -> dict[str, np.ndarray]:
        levels = np.arange(256, dtype=np.float64)
        total = self.hist.sum(axis=1).astype(np.float64)
        mean = (self.hist * levels).sum(axis=1) / total
        var = (self.hist * levels**2).sum(axis=1) / total - mean**2
        nz = [np.flatnonzero(h) for h in self.hist]
        out = {
            "min": np.array([n[0] for n in nz], dtype=np.float64),
            "max": np.array([n[-1] for n in nz], dtype=np.float64),
            "mean": mean,
            "std": np.sqrt(np.maximum(var, 0.0)),
        }
        cum = np.cumsum(self.hist, axis=1)
        for q in QUANTILES:
            vals = []
            for c in range(3):
                pos = q * (total[c] - 1)
                lo, hi = int(np.floor(pos)), int(np.ceil(pos))
                v_lo = int(np.searchsorted(cum[c], lo, side="right"))
                v_hi = int(np.searchsorted(cum[c], hi, side="right"))
                vals.append(v_lo + (v_hi - v_lo) * (pos - lo))
            out[quantile_key(q)] = np.array(vals, dtype=np.float64)
        scaled = {k: (v / 255.0).reshape(3, 1, 1) for k, v in out.items()}
        scaled["count"] = np.array([self.frames], dtype=np.int64)
        return scaled


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}
