"""Resumable, rank-aware sampling: the data-loader position is part of every checkpoint.

:class:`ResumableSampler` draws each epoch's order from ``(seed, epoch)`` alone (its own
generator, never the global RNG), splits it across data-parallel ranks itself, and can start an
epoch part-way through. :class:`ResumableDataLoader` counts the batches it has handed out and
implements Lightning's ``state_dict`` / ``load_state_dict`` loader interface, so a run resumed
from a mid-epoch checkpoint sees exactly the batches the uninterrupted run would have seen next.
The count is of batches *handed out*, not of indices prefetched by workers, so it is exact with
``num_workers > 0`` too. (Lightning does not prefetch from a loader with a length.)
"""

from __future__ import annotations

from typing import Any, Iterator, Sequence

import torch
from torch.utils.data import DataLoader, Sampler


def _dist_rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ResumableSampler(Sampler[int]):
    """Indices for one rank: a seeded permutation (``shuffle``), sequential order, or a weighted
    draw with replacement (``weights``, for mixtures), per epoch.

    Across ``world`` ranks each epoch's order is padded by wrapping to a multiple of ``world`` and
    rank ``r`` takes every ``world``-th index from ``r`` (the same split as torch's
    ``DistributedSampler``). Rank and world size are read from ``torch.distributed`` when the
    sampler is iterated unless given.
    """

    def __init__(self, num_samples: int, seed: int = 0, shuffle: bool = True, weights: Sequence[float] | torch.Tensor | None = None,
                 rank: int | None = None, world_size: int | None = None) -> None:
        if num_samples < 0:
            raise ValueError(f"ResumableSampler needs num_samples >= 0, got {num_samples}")
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.weights = None if weights is None else torch.as_tensor(weights, dtype=torch.double)
        if self.weights is not None and (self.weights.numel() == 0 or bool((self.weights < 0).any()) or float(self.weights.sum()) <= 0):
            raise ValueError("ResumableSampler weights must be non-negative with a positive sum")
        self._rank, self._world = rank, world_size
        self.epoch = 0
        self._resume: tuple[int, int] | None = None  # (epoch, indices of this rank already consumed)

    # --------------------------------------------------------------- distribution
    def _rw(self) -> tuple[int, int]:
        r, w = _dist_rank_world()
        return (self._rank if self._rank is not None else r), (self._world if self._world is not None else w)

    def __len__(self) -> int:
        _, world = self._rw()
        return -(-self.num_samples // world)

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning at the start of every epoch (also when resuming, with the restored epoch)."""
        self.epoch = int(epoch)

    def resume_at(self, epoch: int, consumed: int) -> None:
        """The next iteration of ``epoch`` starts after this rank's first ``consumed`` indices."""
        self._resume = (int(epoch), int(consumed))

    def epoch_order(self, epoch: int) -> torch.Tensor:
        """Every rank's indices for ``epoch``, before the rank split (deterministic in seed and epoch)."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        if self.weights is not None:
            if self.weights.numel() != self.num_samples:
                raise ValueError(f"ResumableSampler has {self.weights.numel()} weights for {self.num_samples} samples")
            return torch.multinomial(self.weights, self.num_samples, replacement=True, generator=g)
        if self.shuffle:
            return torch.randperm(self.num_samples, generator=g)
        return torch.arange(self.num_samples)

    def __iter__(self) -> Iterator[int]:
        rank, world = self._rw()
        if self.num_samples == 0:
            return iter(())
        order = self.epoch_order(self.epoch)
        per_rank = -(-self.num_samples // world)
        if per_rank * world > order.numel():  # pad by wrapping so every rank has the same count
            order = torch.cat([order, order[: per_rank * world - order.numel()]])
        mine = order[rank::world].tolist()
        start = 0
        if self._resume is not None:
            epoch, consumed = self._resume
            self._resume = None
            if epoch == self.epoch:
                start = min(consumed, len(mine))
        return iter(mine[start:])


class ResumableDataLoader(DataLoader):
    """A :class:`DataLoader` over a :class:`ResumableSampler` whose position is checkpointed."""

    def __init__(self, dataset, *, sampler: ResumableSampler, batch_size: int, drop_last: bool, **kwargs: Any) -> None:
        if not isinstance(sampler, ResumableSampler):
            raise TypeError("ResumableDataLoader needs a ResumableSampler")
        super().__init__(dataset, sampler=sampler, batch_size=batch_size, drop_last=drop_last, **kwargs)
        self._batches = 0  # handed out in the current epoch, counting the batches skipped on resume
        self._skipped = 0

    def __iter__(self):
        sampler: ResumableSampler = self.sampler  # type: ignore[assignment]
        pending = sampler._resume
        self._batches = 0
        if pending is not None and pending[0] == sampler.epoch:
            self._batches = pending[1] // self.batch_size
        for batch in super().__iter__():
            self._batches += 1
            yield batch

    def __len__(self) -> int:  # a resumed epoch is shorter, but Lightning sizes the epoch from the full length
        return super().__len__()

    def state_dict(self) -> dict[str, Any]:
        sampler: ResumableSampler = self.sampler  # type: ignore[assignment]
        return {"epoch": sampler.epoch, "batches": self._batches, "batch_size": self.batch_size, "seed": sampler.seed,
                "num_samples": sampler.num_samples, "world_size": sampler._rw()[1]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sampler: ResumableSampler = self.sampler  # type: ignore[assignment]
        mine = {"batch_size": self.batch_size, "seed": sampler.seed, "num_samples": sampler.num_samples, "world_size": sampler._rw()[1]}
        changed = {k: (state.get(k), v) for k, v in mine.items() if k in state and state[k] != v}
        if changed:
            import warnings

            warnings.warn("resuming with a different data setup (" + ", ".join(f"{k}: {a} -> {b}" for k, (a, b) in changed.items())
                          + "); the data order cannot continue exactly, so the resumed epoch starts from its beginning",
                          stacklevel=2)
            return
        sampler.resume_at(int(state["epoch"]), int(state["batches"]) * self.batch_size)


__all__ = ["ResumableSampler", "ResumableDataLoader"]
