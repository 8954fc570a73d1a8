"""Lightning DataModules. ``DATASETS`` maps ``data.name`` to a DataModule class."""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import DataLoader

from affordvla.config.schema import ActionHeadConfig, DataConfig
from affordvla.data.batch import collate_batch
from affordvla.data.synthetic import SyntheticAffordanceDataset
from affordvla.registry import Registry

DATASETS: Registry[L.LightningDataModule] = Registry("dataset")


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
        gen = torch.Generator().manual_seed(self.cfg.seed)
        return DataLoader(
            dataset,
            batch_size=batch_size,
            shuffle=shuffle,
            num_workers=self.cfg.num_workers,
            collate_fn=self._collate,
            generator=gen if shuffle else None,
            drop_last=shuffle and len(dataset) >= batch_size,
            persistent_workers=self.cfg.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, self.cfg.batch_size, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, self.cfg.val_batch_size, shuffle=False)


def build_datamodule(data: DataConfig, action_head: ActionHeadConfig) -> L.LightningDataModule:
    return DATASETS.get(data.name)(data, action_head)
