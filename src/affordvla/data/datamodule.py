"""Lightning DataModules. ``DATASETS`` maps ``data.name`` to a DataModule class."""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import ConcatDataset, DataLoader

from affordvla.config.schema import ActionHeadConfig, DataConfig
import logging

from affordvla.data.batch import collate_batch
from affordvla.data.lerobot import DatasetFormatError, LeRobotReader
from affordvla.data.lerobot.samples import (
    LeRobotChunkDataset,
    check_source,
    combine_stats,
    source_stats,
    split_episodes,
)
from affordvla.data.sampler import ResumableDataLoader, ResumableSampler
from affordvla.data.synthetic import SyntheticAffordanceDataset
from affordvla.registry import Registry

DATASETS: Registry[L.LightningDataModule] = Registry("dataset")
log = logging.getLogger("affordvla.data")


@DATASETS.register("synthetic")
class SyntheticDataModule(L.LightningDataModule):
    """Generated table-top scenes (see :class:`SyntheticAffordanceDataset`); validation scenes use
    a different seed, so they never repeat training scenes."""

    #: batch keys holding masks this data provides
    mask_keys = ("masks", "external_masks")

    def __init__(self, data: DataConfig, action_head: ActionHeadConfig) -> None:
        super().__init__()
        self.cfg = data
        common = dict(
            image_size=data.image_size,
            num_views=len(data.views),
            chunk_size=action_head.chunk_size,
            action_dim=action_head.action_dim,
            state_dim=action_head.state_dim,
            num_objects=data.num_objects,
            episode_end_prob=data.episode_end_prob,
            object_size=tuple(data.object_size),
        )
        self.train_set = SyntheticAffordanceDataset(num_samples=data.num_train_samples, seed=data.seed, **common)
        self.val_set = SyntheticAffordanceDataset(num_samples=data.num_val_samples, seed=data.seed + 1_000_003, **common)
        unknown = [k for k in data.mask_keys if k not in self.mask_keys]
        if unknown:
            raise ValueError(f"data.mask_keys has {unknown}; the synthetic dataset provides {list(self.mask_keys)}")
        self._drop = [k for k in self.mask_keys if k not in data.mask_keys]
        names = list(self.train_set.view_names)
        if names != list(data.views):
            raise ValueError(f"data.views={list(data.views)} but the synthetic dataset renders views {names}")

    def check_data(self) -> None:
        """Generated data is valid by construction."""

    def fingerprint(self) -> str:
        """Generated data is a function of the data config (compared on resume on its own)."""
        return "synthetic"

    def stats(self) -> dict[str, dict[str, list[float]]]:
        """Normalisation stats from the training split: {"state": {...}, "action": {...}}."""
        return {
            "state": {k: v.tolist() for k, v in self.train_set.state_stats().items()},
            "action": {k: v.tolist() for k, v in self.train_set.action_stats().items()},
        }

    def _collate(self, samples: list[dict]) -> dict:
        batch = collate_batch(samples)
        for key in self._drop:
            batch.pop(key, None)
        if not self.cfg.mask_keys:
            batch.pop("mask_valid", None)
        return batch

    def _loader(self, dataset, batch_size: int, shuffle: bool) -> DataLoader:
        return resumable_loader(dataset, batch_size, self.cfg, self._collate, shuffle=shuffle, train=shuffle)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, self.cfg.batch_size, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, self.cfg.val_batch_size, shuffle=False)


@DATASETS.register("lerobot")
class LeRobotDataModule(L.LightningDataModule):
    """One or more LeRobot datasets (``data.sources``), split by episode, mixed by weight.

    :meth:`check_data` is the start-up pass (``fit`` runs it before building the model): schema,
    dims, NaN/inf, empty episodes, mask columns and files, video frame counts. Frame-level
    problems fail the run unless ``data.skip_bad_frames``; then the skipped count is logged.
    """

    mask_keys = ("masks", "external_masks")

    def __init__(self, data: DataConfig, action_head: ActionHeadConfig) -> None:
        super().__init__()
        if not data.sources:
            raise DatasetFormatError("data.sources is empty; add data.sources=[{root: /path/to/lerobot/dataset}]")
        self.cfg, self.action_cfg = data, action_head
        self.readers = []
        for i, src in enumerate(data.sources):
            if src.weight <= 0:
                raise DatasetFormatError(f"data.sources[{i}].weight={src.weight} must be > 0")
            self.readers.append(LeRobotReader(src.root))
        self.reports = None
        self.splits = [split_episodes([e.index for e in r.episodes], data.val_fraction, data.seed + i) for i, r in enumerate(self.readers)]
        self._built: tuple | None = None

    def check_data(self) -> None:
        if self.reports is not None:
            return
        reports = []
        for reader, src in zip(self.readers, self.cfg.sources):
            rep = check_source(reader, src, self.cfg.modality, self.cfg.views, self.cfg.mask_keys,
                               action_dim=self.action_cfg.action_dim, state_dim=self.action_cfg.state_dim,
                               check_files=self.cfg.check_files, image_size=self.cfg.image_size,
                               deep=self.cfg.deep_check)
            rep.raise_if_failed(self.cfg.skip_bad_frames)
            if rep.bad_rows:
                log.warning("%s: skipping %d bad frames (data.skip_bad_frames=true): %s", reader.root, len(rep.bad_rows),
                            "; ".join(str(p) for p in rep.problems[:3]))
            reports.append(rep)
        self.reports = reports

    def fingerprint(self) -> str:
        """The sources' fingerprints (:meth:`LeRobotReader.fingerprint`) and weights, in order."""
        return ";".join(f"{r.fingerprint()}*{src.weight:g}" for r, src in zip(self.readers, self.cfg.sources))

    def bad_frames_skipped(self) -> int:
        """Frames that failed to decode during training and were skipped (data.skip_bad_frames)."""
        if self._built is None:
            return 0
        return sum(ds.bad_frames_skipped for split in self._built for ds in split)

    def _datasets(self):
        self.check_data()
        if self._built is None:
            train, val = [], []
            for reader, src, (tr, va), rep in zip(self.readers, self.cfg.sources, self.splits, self.reports):
                kw = dict(chunk_size=self.action_cfg.chunk_size, mask_keys=self.cfg.mask_keys, image_size=self.cfg.image_size,
                          exclude_rows=rep.bad_rows, skip_bad_frames=self.cfg.skip_bad_frames,
                          max_bad_frames=self.cfg.max_bad_frames)
                train.append(LeRobotChunkDataset(reader, src, self.cfg.modality, self.cfg.views, tr, **kw))
                val.append(LeRobotChunkDataset(reader, src, self.cfg.modality, self.cfg.views, va, **kw))
            if self.cfg.cache == "memory":
                self._fill_cache(train + val)
            self._built = (train, val)
        return self._built

    def _fill_cache(self, datasets) -> None:
        import time

        budget = int(self.cfg.cache_max_gb * 1e9)
        need = sum(ds.cache_bytes() for ds in datasets)
        if need > budget:
            log.warning("data.cache=memory: the frames need %.2f GB > data.cache_max_gb=%.2f GB; decoding per sample "
                        "instead (raise data.cache_max_gb to cache)", need / 1e9, self.cfg.cache_max_gb)
            return
        t0, frames = time.perf_counter(), sum(len(ds) for ds in datasets)
        for ds in datasets:
            ds.build_cache(budget)
        log.info("data.cache=memory: %d frames x %d views decoded into %.0f MB in %.1f s", frames, len(self.cfg.views),
                 need / 1e6, time.perf_counter() - t0)
        self.cache_info = {"frames": frames, "bytes": need, "seconds": round(time.perf_counter() - t0, 2)}

    def stats(self) -> dict[str, dict[str, list[float]]]:
        train, _ = self._datasets()
        out = {}
        for name, key in (("state", self.cfg.modality.state), ("action", self.cfg.modality.action)):
            parts = []
            for reader, ds in zip(self.readers, train):
                st, where = source_stats(reader, key, ds.rows, self.cfg.normalization.stats)
                log.info("%s: %s stats %s", reader.root, key, where)
                parts.append((st, len(ds)))
            out[name] = combine_stats(parts)
        return out

    def _collate(self, samples: list[dict]) -> dict:
        return collate_batch(samples)

    def train_dataloader(self) -> DataLoader:
        train, _ = self._datasets()
        if len(train) == 1:
            dataset, weights = train[0], None
        else:
            empty = [str(src.root) for ds, src in zip(train, self.cfg.sources) if len(ds) == 0]
            if empty:
                raise DatasetFormatError(f"mixture sources {empty} have no training frames (episode split / skipping); "
                                         "lower data.val_fraction or drop them from data.sources")
            dataset = ConcatDataset(train)
            total = sum(s.weight for s in self.cfg.sources)
            weights = torch.cat([torch.full((len(ds),), src.weight / total / max(len(ds), 1)) for ds, src in zip(train, self.cfg.sources)])
        if len(dataset) == 0:
            raise DatasetFormatError("no training frames left after the episode split / skipping")
        return resumable_loader(dataset, self.cfg.batch_size, self.cfg, self._collate, shuffle=True, train=True, weights=weights)

    def val_dataloader(self) -> DataLoader:
        _, val = self._datasets()
        dataset = ConcatDataset(val)
        return resumable_loader(dataset, self.cfg.val_batch_size, self.cfg, self._collate, shuffle=False, train=False)


def resumable_loader(dataset, batch_size: int, data: DataConfig, collate, *, shuffle: bool, train: bool,
                     weights: torch.Tensor | None = None) -> ResumableDataLoader:
    """A loader whose order depends only on ``data.seed`` and the epoch, split across ranks by the
    sampler (the Trainer's ``use_distributed_sampler`` is off), and resumable mid-epoch."""
    sampler = ResumableSampler(len(dataset), seed=data.seed, shuffle=shuffle, weights=weights)
    return ResumableDataLoader(
        dataset,
        sampler=sampler,
        batch_size=batch_size,
        drop_last=train and len(sampler) >= batch_size,
        num_workers=data.num_workers,
        collate_fn=collate,
        persistent_workers=data.num_workers > 0,
        # worker base seeds come from this generator, never from the global RNG the model draws from
        generator=torch.Generator().manual_seed(data.seed),
    )


def build_datamodule(data: DataConfig, action_head: ActionHeadConfig) -> L.LightningDataModule:
    return DATASETS.get(data.name)(data, action_head)
