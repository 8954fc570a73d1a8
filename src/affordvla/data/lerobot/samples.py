"""A LeRobot dataset as model samples: views, state, an H-step action chunk, task text, masks.

:class:`LeRobotChunkDataset` maps one LeRobot dataset (any codebase the reader supports) and a
:class:`~affordvla.config.schema.ModalityConfig` to the plain batch dicts the policy consumes
(see :mod:`affordvla.data.batch`). Action chunks never cross an episode end: steps past it repeat
the last valid action and are False in ``action_mask``. :func:`check_source` is the start-up
pass: every problem is reported with its file, episode and frame, before any training.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch.utils.data import Dataset

from affordvla.config.schema import DatasetSourceConfig, ModalityConfig
from affordvla.data.lerobot import DatasetFormatError, DatasetFrameError, LeRobotReader, VideoDecoder
from affordvla.data.batch import Collated
from affordvla.data.normalize import stats_from_arrays
from affordvla.utils.masks import faint_pixels, mask_from_image, read_mask

log = logging.getLogger("affordvla.data")
_FAINT_WARNED: set[Path] = set()  # one warning per mask file and process

DEFAULT_MASK_ROOT = "affordance_masks"
MAX_REPORTED = 20


def camera_map(modality: ModalityConfig, views: Sequence[str]) -> dict[str, str]:
    """View name -> camera feature key (``data.modality.cameras`` is in ``data.views`` order)."""
    if len(modality.cameras) != len(views):
        raise DatasetFormatError(f"data.modality.cameras={list(modality.cameras)} must have one key per view in {list(views)}")
    return dict(zip(views, modality.cameras))


def mask_root_of(source: DatasetSourceConfig) -> Path:
    """``data.sources[i].mask_root``; else the one ``affordvla.annotate`` recorded in
    meta/affordance.json; else ``<root>/affordance_masks``. Relative paths are under the root."""
    import json

    root = Path(source.root)
    m = source.mask_root
    if m is None:
        meta = root / "meta" / "affordance.json"
        if meta.is_file():
            try:
                m = json.loads(meta.read_text()).get("mask_root")
            except (json.JSONDecodeError, AttributeError) as exc:
                raise DatasetFormatError(f"{meta} is not valid JSON ({exc}); re-run python -m affordvla.annotate") from None
    m = Path(m or DEFAULT_MASK_ROOT).expanduser()
    return m if m.is_absolute() else root / m


@dataclass
class Problem:
    """One defect found in a dataset; ``str()`` says where and how to fix it."""

    what: str
    file: str | None = None
    episode: int | None = None
    frame: int | None = None
    fix: str = ""

    def __str__(self) -> str:
        where = ", ".join(
            x for x in (self.file and f"file {self.file}", self.episode is not None and f"episode {self.episode}",
                        self.frame is not None and f"frame {self.frame}") if x
        )
        return f"{self.what}" + (f" ({where})" if where else "") + (f"; {self.fix}" if self.fix else "")


@dataclass
class ValidationReport:
    root: str
    problems: list[Problem] = field(default_factory=list)
    bad_rows: set[int] = field(default_factory=set)  # rows a frame-level problem makes unusable
    fatal: bool = False  # a dataset-level problem no skipping can fix

    def raise_if_failed(self, skip_bad_frames: bool) -> None:
        if not self.problems or (skip_bad_frames and not self.fatal):
            return
        shown = "\n  - ".join(str(p) for p in self.problems[:MAX_REPORTED])
        more = f"\n  ... and {len(self.problems) - MAX_REPORTED} more" if len(self.problems) > MAX_REPORTED else ""
        hint = "" if self.fatal else "\n(set data.skip_bad_frames=true to drop the bad frames instead; the count is logged)"
        raise DatasetFormatError(f"dataset {self.root} failed validation:\n  - {shown}{more}{hint}")


def _mask_columns(reader: LeRobotReader, modality: ModalityConfig, views: Sequence[str], mask_keys: Sequence[str]) -> dict[str, list[str]]:
    return {key: [f"{modality.masks[key]}.{v}" for v in views] for key in mask_keys}


def check_source(
    reader: LeRobotReader,
    source: DatasetSourceConfig,
    modality: ModalityConfig,
    views: Sequence[str],
    mask_keys: Sequence[str],
    *,
    action_dim: int,
    state_dim: int,
    check_files: bool = True,
    image_size: int | None = 0,
    deep: bool = False,
) -> ValidationReport:
    """Check one dataset against the config; frame-level problems mark rows in ``bad_rows``.
    ``deep``: also decode every video frame and read every mask (what training will read)."""
    rep = ValidationReport(str(reader.root))
    info = str(reader.root / "meta" / "info.json")

    def fatal(what: str, fix: str, file: str | None = info) -> None:
        rep.problems.append(Problem(what, file=file, fix=fix))
        rep.fatal = True

    columns = set(reader.columns())
    cameras = camera_map(modality, views)
    for view, cam in cameras.items():
        if cam not in reader.camera_keys:
            fatal(f"camera {cam!r} (view {view!r}) is not in the dataset; it has {reader.camera_keys}",
                  "set data.modality.cameras to the dataset's camera keys, one per view")
    if image_size is None and not rep.fatal:
        sizes = {v: reader.frame_hw(c) for v, c in cameras.items()}
        if len(set(sizes.values())) > 1:
            fatal(f"views have different frame sizes {sizes} and data.image_size is null", "set data.image_size=<pixels>")
    for key, want, cfg_key in ((modality.state, state_dim, "action_head.state_dim"), (modality.action, action_dim, "action_head.action_dim")):
        if key not in reader.features or key not in columns:
            fatal(f"column {key!r} is missing (columns: {sorted(columns)})", "set data.modality.state / data.modality.action")
            continue
        shape = list(reader.features[key].get("shape", []))
        dim = int(shape[0]) if shape else 1
        if dim != want:
            fatal(f"{key!r} has {dim} dims but {cfg_key}={want}", f"set {cfg_key}={dim}")
    if reader.num_episodes == 0:
        fatal("the dataset has no episodes", "record or convert episodes first")
    for ep in reader.episodes:
        if ep.length <= 0:
            fatal(f"episode {ep.index} is empty", "delete it or re-record it", None)
    for key, cols in _mask_columns(reader, modality, views, mask_keys).items():
        for col in cols:
            if col not in columns:
                fatal(f"mask column {col!r} (batch key {key!r}) is missing",
                      f"run: python -m affordvla.annotate dataset={reader.root} segmenter=<name>, or remove {key!r} from data.mask_keys")
    if rep.fatal:
        return rep

    ep_of_row = np.array([reader.episode_of(r).index for r in range(reader.num_frames)], dtype=np.int64)
    unknown_tasks = sorted(set(np.unique(reader.task_index_column()).tolist()) - set(reader.tasks))
    if unknown_tasks:
        fatal(f"task_index values {unknown_tasks[:10]} are not in the task table", "restore meta/tasks.parquet (or tasks.jsonl)",
              str(reader.root / "meta"))
        return rep
    frame_of_row = reader.column("frame_index") if "frame_index" in columns else np.concatenate([np.arange(e.length) for e in reader.episodes])
    for key in (modality.state, modality.action):
        values = np.asarray(reader.column(key), dtype=np.float64).reshape(reader.num_frames, -1)
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        for row in bad:
            rep.problems.append(Problem(f"{key} has NaN/inf", episode=int(ep_of_row[row]), frame=int(frame_of_row[row]),
                                        fix="clean or drop the frame"))
        rep.bad_rows.update(int(r) for r in bad)
    if not check_files:
        return rep
    mroot = mask_root_of(source)
    sizes = {v: reader.frame_hw(cam) for v, cam in cameras.items()}
    seen: set[str] = set()
    annotated = _annotation_meta(reader.root)
    for key, cols in _mask_columns(reader, modality, views, mask_keys).items():
        for view, col in zip(views, cols):
            if col in seen:
                continue
            seen.add(col)
            paths = reader.column(col)
            empty = 0
            for row, rel in enumerate(paths):
                if not rel:
                    continue
                path = mroot / str(rel)
                problem = _check_mask_file(path, sizes[view])
                if problem is None and deep:
                    try:
                        empty += int(not read_mask(path, sizes[view]).any())
                    except (OSError, ValueError) as exc:
                        problem = str(exc)
                if problem:
                    rep.problems.append(Problem(problem, file=str(path), episode=int(ep_of_row[row]), frame=int(frame_of_row[row]),
                                                fix="re-run python -m affordvla.annotate (it redoes missing or bad masks)"))
                    rep.bad_rows.add(row)
            said = (annotated.get("empty_masks") or {}).get(view)
            if deep and said is not None and empty > int(said):
                rep.problems.append(Problem(
                    f"{col}: {empty} masks read as empty, but the annotation (meta/affordance.json) recorded {said}; "
                    "the mask files were rewritten in an encoding the loader reads as empty", file=str(mroot),
                    fix="write masks as 0/255, 0/1, bool or palette PNGs, or re-run python -m affordvla.annotate"))
    for cam in cameras.values():
        if cam in reader.video_keys:
            check_video_frames(reader, cam, rep)
            if deep:
                decode_every_frame(reader, cam, rep)
    return rep


def _annotation_meta(root: Path) -> dict:
    """``meta/affordance.json`` (written by annotate and record beside the dataset's own meta), or {}."""
    import json

    try:
        return json.loads((root / "meta" / "affordance.json").read_text())
    except (OSError, ValueError):
        return {}


def decode_every_frame(reader: LeRobotReader, key: str, rep: ValidationReport) -> None:
    """Decode every frame of camera ``key``, episode by episode in time order (the deep check);
    a frame that fails is a problem naming file, episode and frame, and its row goes to ``bad_rows``."""
    for ep in reader.episodes:
        rows = np.arange(ep.start, ep.start + ep.length)
        try:
            reader.frames(key, rows)
            continue
        except DatasetFormatError:
            pass
        for row in rows.tolist():  # find exactly which frames fail
            try:
                reader.frames(key, [row])
            except DatasetFormatError as exc:
                rep.problems.append(Problem(f"{key}: {exc}", file=str(reader.video_path(key, row)), episode=ep.index,
                                            frame=row - ep.start, fix="re-encode the episode's video from its source frames"))
                rep.bad_rows.add(int(row))


def check_video_frames(reader: LeRobotReader, key: str, rep: ValidationReport) -> None:
    """Every frame of every episode must have a video frame at its timestamp (packets are indexed,
    not decoded). An episode whose frame count disagrees with its video is one problem; its
    unmatched rows go to ``bad_rows``."""
    decoders: dict[Path, VideoDecoder] = {}
    unreadable: dict[Path, str] = {}
    for ep in reader.episodes:
        rows = range(ep.start, ep.start + ep.length)
        path = reader.video_path(key, ep.start)
        if path not in decoders and path not in unreadable:
            try:
                dec = VideoDecoder(path, tolerance_s=reader.tolerance_s)
                dec.num_frames  # opens and indexes the file
                decoders[path] = dec
            except DatasetFormatError as exc:
                unreadable[path] = str(exc)
        if path in unreadable:
            rep.problems.append(Problem(f"{key}: {unreadable[path]}", file=str(path), episode=ep.index,
                                        fix="restore or re-encode the video"))
            rep.bad_rows.update(rows)
            continue
        dec = decoders[path]
        missing = []
        for row in rows:
            try:
                dec.frame_index(reader.frame_time(key, row))
            except DatasetFormatError:
                missing.append(row)
        if missing:
            rep.problems.append(Problem(
                f"{key}: {len(missing)} of {ep.length} frames have no video frame at their timestamp "
                f"(first: frame {missing[0] - ep.start}); the video and the frame table disagree",
                file=str(path), episode=ep.index, fix="re-encode the episode's video or re-record the episode"))
            rep.bad_rows.update(missing)
    for dec in decoders.values():
        dec.close()


def _check_mask_file(path: Path, frame_hw: tuple[int, int]) -> str | None:
    if not path.is_file():
        return "mask file is missing"
    try:
        with Image.open(path) as im:
            w, h = im.size
    except Exception as exc:  # noqa: BLE001 - any decoder failure is a bad file
        return f"mask file is unreadable ({type(exc).__name__}: {exc})"
    if frame_hw and all(frame_hw) and (h, w) != tuple(frame_hw):
        return f"mask is {h}x{w} but the frame is {frame_hw[0]}x{frame_hw[1]}"
    return None


def _resize(x: torch.Tensor, size: int | None, mode: str) -> torch.Tensor:
    """``x`` [C, H, W] -> [C, size, size] (``None``: unchanged)."""
    if size is None or tuple(x.shape[-2:]) == (size, size):
        return x
    if mode == "nearest":
        # pixel-centre sampling, the same geometry as the bilinear image resize (align_corners=False)
        return F.interpolate(x[None].float(), size=(size, size), mode="nearest-exact")[0].to(x.dtype)
    y = F.interpolate(x[None].float(), size=(size, size), mode="bilinear", align_corners=False, antialias=True)[0]
    return y.round().clamp(0, 255).to(torch.uint8)


class LeRobotChunkDataset(Dataset):
    """Samples of one LeRobot dataset over a subset of its episodes.

    Item: ``images`` uint8 [V, 3, S, S], ``instruction`` str, ``state`` float32 [S_dim],
    ``actions`` float32 [H, D], ``action_mask`` bool [H], per mask key float32 [V, S, S] in {0, 1},
    ``mask_valid`` bool [V] (a frame whose mask path is empty has no mask), ``index`` (global row).
    """

    def __init__(
        self,
        reader: LeRobotReader,
        source: DatasetSourceConfig,
        modality: ModalityConfig,
        views: Sequence[str],
        episodes: Sequence[int],
        *,
        chunk_size: int,
        mask_keys: Sequence[str] = (),
        image_size: int | None = None,
        exclude_rows: set[int] | frozenset[int] = frozenset(),
        skip_bad_frames: bool = False,
        max_bad_frames: int = 100,
    ) -> None:
        self.reader = reader
        self.skip_bad_frames, self.max_bad_frames = bool(skip_bad_frames), int(max_bad_frames)
        # frames that failed to decode while training, shared with forked DataLoader workers
        self._bad_frames = mp.get_context("fork").Value("i", 0)
        self.root = Path(source.root)
        self.mask_root = mask_root_of(source)
        self.modality = modality
        self.views = list(views)
        self.cameras = list(camera_map(modality, self.views).values())
        self.chunk_size = int(chunk_size)
        self.mask_keys = list(mask_keys)
        self.image_size = image_size
        by_index = {e.index: e for e in reader.episodes}
        missing = [e for e in episodes if e not in by_index]
        if missing:
            raise DatasetFormatError(f"{reader.root}: no episodes {missing}")
        rows, ends = [], []
        for e in sorted(episodes):
            ep = by_index[e]
            r = np.arange(ep.start, ep.start + ep.length)
            rows.append(r)
            ends.append(np.full(ep.length, ep.start + ep.length))
        rows_arr = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        ends_arr = np.concatenate(ends) if ends else np.zeros(0, dtype=np.int64)
        if exclude_rows:
            # a chunk also ends before the next bad frame, so no chunk reaches a NaN action
            bad = np.array(sorted(exclude_rows), dtype=np.int64)
            nxt = np.searchsorted(bad, rows_arr, side="right")
            has_next = nxt < len(bad)
            ends_arr = np.where(has_next, np.minimum(ends_arr, bad[np.minimum(nxt, len(bad) - 1)]), ends_arr)
        keep = np.array([r not in exclude_rows for r in rows_arr], dtype=bool) if exclude_rows else np.ones(len(rows_arr), bool)
        self.skipped = int((~keep).sum())
        self.rows, self.episode_end = rows_arr[keep], ends_arr[keep]
        self.state = np.asarray(reader.column(modality.state), dtype=np.float32).reshape(reader.num_frames, -1)
        self.action = np.asarray(reader.column(modality.action), dtype=np.float32).reshape(reader.num_frames, -1)
        self.mask_paths = {
            key: [reader.column(f"{modality.masks[key]}.{v}") for v in self.views] for key in self.mask_keys
        }

    def __len__(self) -> int:
        return len(self.rows)

    def _mask(self, key: str, v: int, row: int, hw: tuple[int, int]) -> tuple[np.ndarray, bool]:
        rel = self.mask_paths[key][v][row]
        if not rel:
            return np.zeros(hw, dtype=np.float32), False
        path = self.mask_root / str(rel)
        try:
            with Image.open(path) as im:
                im.load()
                mask = mask_from_image(im)  # 0/255, 0/1, bool and palette PNGs alike
                faint = faint_pixels(im) if not mask.any() else 0
        except FileNotFoundError:
            raise DatasetFormatError(f"mask file {path} is missing (row {row}); re-run python -m affordvla.annotate") from None
        except Exception as exc:  # noqa: BLE001
            raise DatasetFormatError(f"mask file {path} is unreadable ({exc}); re-run python -m affordvla.annotate") from None
        if mask.shape != hw:
            raise DatasetFormatError(f"mask {path} is {mask.shape[0]}x{mask.shape[1]} but its frame is {hw[0]}x{hw[1]}")
        if faint and path not in _FAINT_WARNED:
            _FAINT_WARNED.add(path)
            log.warning("mask %s reads as empty but has %d non-zero pixels, none above 127 (and not a 0/1 mask): "
                        "write masks as 0/255, 0/1, bool or palette PNGs", path, faint)
        return mask.astype(np.float32), True

    # ----------------------------------------------------------------- in-memory cache
    def cache_bytes(self) -> int:
        """RAM the in-memory cache of this split would take (resized frames + one mask per column)."""
        n, v = len(self.rows), len(self.cameras)
        hws = [self._out_hw(cam) for cam in self.cameras]
        img = sum(3 * h * w for h, w in hws) * n
        columns = {self.modality.masks[k] for k in self.mask_keys}
        return img + len(columns) * sum(h * w for h, w in hws) * n + n * v * len(columns)

    def _out_hw(self, cam: str) -> tuple[int, int]:
        return (self.image_size, self.image_size) if self.image_size else self.reader.frame_hw(cam)

    def build_cache(self, max_bytes: int, progress=None) -> bool:
        """Decode every frame of this split (episode by episode, in time order, through the reader's
        checked decoding path) and read every mask once, keeping the resized uint8 results in RAM;
        :meth:`__getitem__` then serves them with the same values as the uncached path (a test
        compares every item). Returns False (nothing cached) when it would exceed ``max_bytes``."""
        need = self.cache_bytes()
        if need > max_bytes:
            log.warning("%s: not caching %d frames in memory: %.2f GB > data.cache_max_gb=%.2f GB", self.reader.root,
                        len(self.rows), need / 1e9, max_bytes / 1e9)
            return False
        n = len(self.rows)
        images = [torch.empty((n, 3, *self._out_hw(cam)), dtype=torch.uint8) for cam in self.cameras]
        columns = sorted({self.modality.masks[k] for k in self.mask_keys})
        masks = {c: [torch.empty((n, *self._out_hw(cam)), dtype=torch.uint8) for cam in self.cameras] for c in columns}
        valid = {c: torch.ones((n, len(self.cameras)), dtype=torch.bool) for c in columns}
        key_of_column = {self.modality.masks[k]: k for k in self.mask_keys}
        # contiguous runs of one episode: decoded together, in time order
        ep_pos = self.reader.episode_positions(self.rows) if n else np.zeros(0, dtype=np.int64)
        bounds = np.flatnonzero(np.diff(ep_pos)) + 1 if n else np.zeros(0, dtype=np.int64)
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, n]):
            lo, hi = int(lo), int(hi)
            rows = self.rows[lo:hi]
            for v, cam in enumerate(self.cameras):
                frames = self.reader.frames(cam, rows)
                for j, frame in enumerate(frames):
                    images[v][lo + j] = _resize(torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1),
                                                self.image_size, "bilinear")
                for c in columns:
                    key = key_of_column[c]
                    for j, row in enumerate(rows.tolist()):
                        m, ok = self._mask(key, v, row, self.reader.frame_hw(cam))
                        masks[c][v][lo + j] = _resize(torch.from_numpy(m)[None], self.image_size, "nearest")[0].to(torch.uint8)
                        valid[c][lo + j, v] = ok
            if progress is not None:
                progress(hi - lo)
        self._cache = {
            "images": torch.stack(images, dim=1),  # [N, V, 3, S, S]
            "masks": {c: torch.stack(ms, dim=1) for c, ms in masks.items()},  # [N, V, S, S] in {0, 1}
            "valid": valid,
        }
        return True

    @property
    def cached(self) -> bool:
        return getattr(self, "_cache", None) is not None

    @property
    def bad_frames_skipped(self) -> int:
        """Frames that failed to decode at training time and were skipped (every worker's)."""
        return int(self._bad_frames.value)

    def __getstate__(self) -> dict:  # spawned workers: a local count (forked ones share the parent's)
        state = dict(self.__dict__)
        state["_bad_frames"] = int(self._bad_frames.value)
        return state

    def __setstate__(self, state: dict) -> None:
        count = state.pop("_bad_frames")
        self.__dict__.update(state)
        self._bad_frames = mp.get_context("fork").Value("i", count)

    def __getitem__(self, i: int) -> dict:
        """The sample at ``i``; a frame that fails to decode raises an error naming the file, camera,
        episode and frame, or (``skip_bad_frames``) is counted and the next sample is served."""
        for attempt in range(len(self)):
            try:
                return self._item((i + attempt) % len(self))
            except DatasetFrameError as exc:
                if not self.skip_bad_frames:
                    raise
                with self._bad_frames.get_lock():
                    self._bad_frames.value += 1
                    n = self._bad_frames.value
                if n > self.max_bad_frames:
                    raise DatasetFormatError(
                        f"{n} frames of {self.reader.root} failed to decode during training, more than "
                        f"data.max_bad_frames={self.max_bad_frames}; the last: {exc}",
                        fix="re-encode the damaged videos (python -m affordvla.validate data.deep_check=true lists every "
                            "bad frame) or raise data.max_bad_frames") from None
                log.warning("skipped a frame that failed to decode (%d so far; data.max_bad_frames=%d): %s",
                            n, self.max_bad_frames, exc)
        raise DatasetFormatError(f"{self.reader.root}: no sample of this split could be read")

    def __getitems__(self, indices: Sequence[int]) -> list:
        """A whole batch at once (torch's DataLoader calls this instead of one ``__getitem__`` per
        sample). From the in-memory cache it is gathered with one index per tensor, already
        collated (:class:`~affordvla.data.batch.Collated`), with exactly the values that collating
        the samples one by one gives (a test compares them); uncached, the samples one by one."""
        cache = getattr(self, "_cache", None)
        if cache is None or not len(indices):
            return [self[i] for i in indices]
        idx = np.asarray(indices, dtype=np.int64)
        if idx.min() < 0 or idx.max() >= len(self):
            raise IndexError(f"sample indices {idx.min()}..{idx.max()} out of range for {len(self)} samples")
        t_idx = torch.from_numpy(idx)
        rows, ends = self.rows[idx], self.episode_end[idx]
        # each chunk's rows, the last real row repeated past the episode's end (as _item pads)
        steps = np.arange(self.chunk_size)
        last = np.minimum(rows + self.chunk_size, ends)
        chunk_rows = np.minimum(rows[:, None] + steps[None], (last - 1)[:, None])
        batch = {
            "images": cache["images"].index_select(0, t_idx),
            "instruction": [self.reader.task_of(int(r)) for r in rows],
            # torch.tensor copies into torch's own (64-byte aligned) memory, as collating does: a
            # GEMM may round differently on a differently aligned input, and the batch must be the same
            "state": torch.tensor(self.state[rows]),
            "actions": torch.tensor(self.action[chunk_rows]),
            "action_mask": torch.tensor(steps[None] < (last - rows)[:, None]),
            "index": torch.tensor(rows, dtype=torch.int64),
        }
        if self.mask_keys:
            valid = torch.ones((len(idx), len(self.views)), dtype=torch.bool)
            for key in self.mask_keys:
                column = self.modality.masks[key]
                batch[key] = cache["masks"][column].index_select(0, t_idx).float()
                valid &= cache["valid"][column].index_select(0, t_idx)
            batch["mask_valid"] = valid
        return [Collated(batch)]

    def _item(self, i: int) -> dict:
        row = int(self.rows[i])
        end = int(self.episode_end[i])
        cache = getattr(self, "_cache", None)
        if cache is not None:
            images = cache["images"][i]
        else:
            frames = []
            for cam in self.cameras:
                frame = self.reader.frames(cam, [row])[0]  # [H, W, 3]
                frames.append(_resize(torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1), self.image_size, "bilinear"))
            images = torch.stack(frames)
        last = min(row + self.chunk_size, end)
        chunk = self.action[row:last]
        pad = self.chunk_size - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
        item = {
            "images": images,
            "instruction": self.reader.task_of(row),
            "state": torch.from_numpy(self.state[row].copy()),
            "actions": torch.tensor(chunk),  # a copy: reader columns are read-only views
            "action_mask": torch.arange(self.chunk_size) < (last - row),
            "index": torch.tensor(row, dtype=torch.int64),
        }
        if self.mask_keys:
            valid = np.ones(len(self.views), dtype=bool)
            for key in self.mask_keys:
                if cache is not None:
                    column = self.modality.masks[key]
                    item[key] = cache["masks"][column][i].float()
                    valid &= cache["valid"][column][i].numpy()
                    continue
                masks = []
                for v, cam in enumerate(self.cameras):
                    m, ok = self._mask(key, v, row, self.reader.frame_hw(cam))
                    valid[v] &= ok
                    masks.append(_resize(torch.from_numpy(m)[None], self.image_size, "nearest")[0])
                item[key] = torch.stack(masks)
            item["mask_valid"] = torch.from_numpy(valid)
        return item


def split_episodes(episodes: Sequence[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Seeded split by episode: (train, val); val gets round(fraction * n) episodes, at least one
    when the fraction is positive and there are two or more episodes."""
    eps = sorted(episodes)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"data.val_fraction={val_fraction} must lie in [0, 1)")
    n_val = 0 if val_fraction == 0 or len(eps) < 2 else min(len(eps) - 1, max(1, round(val_fraction * len(eps))))
    order = np.random.default_rng(seed).permutation(len(eps))
    val = sorted(eps[i] for i in order[:n_val])
    train = [e for e in eps if e not in set(val)]
    return train, val


def combine_stats(parts: list[tuple[dict[str, list[float]], int]]) -> dict[str, list[float]]:
    """Pool per-source stats (min of mins, max of maxes, count-weighted mean and variance)."""
    if len(parts) == 1:
        return parts[0][0]
    n = np.array([c for _, c in parts], dtype=np.float64)
    mins = np.array([p["min"] for p, _ in parts])
    maxs = np.array([p["max"] for p, _ in parts])
    means = np.array([p["mean"] for p, _ in parts])
    stds = np.array([p["std"] for p, _ in parts])
    w = (n / n.sum())[:, None]
    mean = (w * means).sum(0)
    var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
    return {"min": mins.min(0).tolist(), "max": maxs.max(0).tolist(), "mean": mean.tolist(), "std": np.sqrt(var).tolist()}


def source_stats(reader: LeRobotReader, key: str, rows: np.ndarray, mode: str) -> tuple[dict[str, list[float]], str]:
    """Stats of ``key`` for normalisation: from meta/stats.json (``mode="meta"``, when it has the
    key with min/max/mean/std) or computed over ``rows``. Returns (stats, where they came from)."""
    if mode not in ("meta", "compute"):
        raise ValueError(f"data.normalization.stats={mode!r}; valid: meta, compute")
    meta = (reader.stats or {}).get(key) if mode == "meta" else None
    if meta and all(s in meta for s in ("min", "max", "mean", "std")):
        picked = {s: [float(x) for x in np.ravel(meta[s])] for s in ("min", "max", "mean", "std")}
        if all(np.isfinite(v).all() for v in picked.values()):
            return picked, "meta/stats.json"
        log.warning("%s: meta/stats.json has non-finite stats for %r; computing them from the frames", reader.root, key)
    values = np.asarray(reader.column(key), dtype=np.float64).reshape(reader.num_frames, -1)[rows]
    if not len(values) or not math.isfinite(float(values.sum())):
        raise DatasetFormatError(f"{reader.root}: cannot compute stats of {key!r} over {len(values)} frames (empty or non-finite)")
    return stats_from_arrays(values), "computed"
