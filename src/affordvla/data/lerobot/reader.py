"""Reading LeRobot datasets (codebase v3.0 and v2.1) from a local folder, without lerobot itself.

The frame table (every parquet column but image bytes) is held in memory as numpy arrays; camera
frames are decoded on demand. Video decoders are opened lazily per (camera key, file), cached per
process (a forked DataLoader worker opens its own), and keep their position between requests so that
sequential reads decode forward without seeking.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ._common import (
    CAMERA_DTYPES,
    DATA_DIR,
    EPISODES_DIR,
    INFO_PATH,
    STATS_PATH,
    SUPPORTED_VERSIONS,
    TASKS_PATH,
    V21_EPISODES_PATH,
    V21_TASKS_PATH,
    V30,
    read_json,
)
from .errors import DatasetFormatError
from .video import _INHERITED, VideoDecoder

MAX_OPEN_DECODERS = 64


@dataclass(frozen=True)
class Episode:
    index: int  # episode_index
    length: int  # frames
    start: int  # global index (row in the concatenated frame table) of its first frame
    tasks: tuple[str, ...]


@dataclass(frozen=True)
class _VideoSpan:
    path: Path
    from_timestamp: float


def _pandas_index_column(schema: pa.Schema) -> str | None:
    meta = schema.metadata or {}
    raw = meta.get(b"pandas")
    if not raw:
        return None
    try:
        cols = json.loads(raw).get("index_columns") or []
    except (ValueError, AttributeError):
        return None
    for col in cols:
        if isinstance(col, str) and col in schema.names:
            return col
    return None


def _is_string(t: pa.DataType) -> bool:
    return pa.types.is_string(t) or pa.types.is_large_string(t)


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


def _column_to_numpy(col: pa.ChunkedArray | pa.Array, feature: dict | None) -> np.ndarray:
    """A parquet column as numpy: floats -> float32, ints -> int64, lists -> [N, ...], strings -> object."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(arr)
    t = arr.type
    if _is_string(t):
        return np.array(arr.to_pylist(), dtype=object)
    if _is_list(t):
        shape: list[int] = []
        values = arr
        while _is_list(values.type):
            if values.null_count:
                return np.array(arr.to_pylist(), dtype=object)
            if pa.types.is_fixed_size_list(values.type):
                size = values.type.list_size
            else:
                lengths = np.unique(values.value_lengths().to_numpy(zero_copy_only=False))
                if len(lengths) > 1:
                    return np.array(arr.to_pylist(), dtype=object)
                size = int(lengths[0]) if len(lengths) else 0
            shape.append(size)
            values = values.flatten()
        out = _scalar_to_numpy(values).reshape((n, *shape))
    else:
        out = _scalar_to_numpy(arr)
    if feature is not None and list(feature.get("shape") or []) == [1] and out.ndim == 2 and out.shape[1] == 1:
        out = out[:, 0]
    return out


def _scalar_to_numpy(arr: pa.Array) -> np.ndarray:
    t = arr.type
    if _is_string(t):
        return np.array(arr.to_pylist(), dtype=object)
    out = arr.to_numpy(zero_copy_only=False)
    if pa.types.is_floating(t):
        return out.astype(np.float32, copy=False)
    if pa.types.is_integer(t):
        return out.astype(np.int64, copy=False) if arr.null_count == 0 else out.astype(np.float32)
    return out


def _read_parquet(path: Path, what: str, columns: list[str] | None = None, schema_only: bool = False):
    """A parquet table (or schema) whose read failure names the file and what it holds."""
    try:
        return pq.read_schema(path) if schema_only else pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowException, ValueError) as exc:
        raise DatasetFormatError(f"cannot read {what} {path} ({type(exc).__name__}: {exc})", path=path,
                                 fix=f"restore {path.name} from the dataset's source (it is truncated or damaged)") from None


def _check_widths(table: pa.Table, path: Path, features: dict[str, dict]) -> None:
    """Every row of a numeric feature has the width meta/info.json declares (a ragged or narrower
    row would fail the first training step, after the model is built)."""
    import pyarrow.compute as pc

    for name in table.column_names:
        ft = features.get(name) or {}
        shape = list(ft.get("shape") or [])
        if ft.get("dtype") in ("video", "image", "string") or len(shape) != 1:
            continue
        col = table.column(name)
        if not _is_list(col.type):
            if shape[0] != 1:
                raise DatasetFormatError(
                    f"{path}: column {name!r} holds scalars but meta/info.json declares shape {shape}", path=path,
                    fix=f"write {name} as a list of {shape[0]} values per row, or correct its shape in meta/info.json")
            continue
        lengths = pc.list_value_length(col.combine_chunks()).to_numpy(zero_copy_only=False)
        bad = np.flatnonzero(lengths != shape[0])
        if bad.size:
            r = int(bad[0])
            where = ", ".join(f"{k} {table.column(k)[r].as_py()}" for k in ("episode_index", "frame_index")
                              if k in table.column_names)
            widths = sorted({int(x) for x in np.unique(lengths[bad]) if x == x})
            raise DatasetFormatError(
                f"{path}: column {name!r} has {bad.size} row(s) of width {widths} but meta/info.json declares shape "
                f"{shape} (first: row {r}{', ' + where if where else ''})", path=path,
                fix=f"rewrite {name} with {shape[0]} values in every row, or correct its shape in meta/info.json")


class LeRobotReader:
    """A LeRobot dataset folder (codebase v3.0 or v2.1) read with pyarrow + PyAV."""

    def __init__(self, root: str | Path, *, tolerance_s: float = 1e-4) -> None:
        self.root = Path(root)
        self.tolerance_s = float(tolerance_s)
        self._decoders: OrderedDict[tuple[str, Path], VideoDecoder] = OrderedDict()
        self._pid = os.getpid()

        if not self.root.is_dir():
            raise DatasetFormatError(
                f"dataset root {self.root} is not a folder", path=self.root,
                fix="pass the folder that holds meta/, data/ (and videos/)",
            )
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            raise DatasetFormatError(
                f"missing {info_path}", path=info_path,
                fix="point root at a LeRobot dataset folder (the one holding meta/info.json), "
                "or write the dataset with LeRobotWriter",
            )
        try:
            info = read_json(info_path)
        except (OSError, ValueError) as exc:
            raise DatasetFormatError(f"cannot parse {info_path}: {exc}", path=info_path,
                                     fix="restore meta/info.json (valid JSON)") from exc
        if not isinstance(info, dict):
            raise DatasetFormatError(f"{info_path} is not a JSON object", path=info_path, fix="restore meta/info.json")
        self.info: dict[str, Any] = info
        version = info.get("codebase_version")
        if version not in SUPPORTED_VERSIONS:
            raise DatasetFormatError(
                f"unknown codebase_version {version!r} in {info_path}", path=info_path,
                fix=f"this reader supports {', '.join(SUPPORTED_VERSIONS)}; convert the dataset with "
                "LeRobot's converters (lerobot.datasets.v30.convert_dataset_v21_to_v30 for v2.1 -> v3.0)",
            )
        self.version: str = version
        for key in ("fps", "features"):
            if key not in info:
                raise DatasetFormatError(f"{info_path} has no {key!r}", path=info_path,
                                         fix=f"add {key!r} to meta/info.json")
        if not isinstance(info["features"], dict):
            raise DatasetFormatError(f"'features' in {info_path} is not an object", path=info_path,
                                     fix="restore the features mapping in meta/info.json")
        self.fps = float(info["fps"])
        self.robot_type: str | None = info.get("robot_type")
        self.features: dict[str, dict] = info["features"]
        self.camera_keys = [k for k, ft in self.features.items() if ft.get("dtype") in CAMERA_DTYPES]
        self.video_keys = [k for k, ft in self.features.items() if ft.get("dtype") == "video"]
        self.image_keys = [k for k, ft in self.features.items() if ft.get("dtype") == "image"]

        self._cols: dict[str, np.ndarray] = {}
        self._image_cols: dict[str, pa.Array] = {}
        self._column_names: list[str] = []
        self.tasks: dict[int, str] = {}
        self.episodes: list[Episode] = []
        self._video_spans: dict[str, list[_VideoSpan]] = {}  # per video key, per episode position

        if self.version == V30:
            self._load_v30()
        else:
            self._load_v21()
        self._check_timestamps()

        stats_path = self.root / STATS_PATH
        if stats_path.is_file():
            try:
                self.stats: dict[str, dict[str, list]] | None = read_json(stats_path)
            except (OSError, ValueError) as exc:
                raise DatasetFormatError(f"cannot parse {stats_path}: {exc}", path=stats_path,
                                         fix="rewrite meta/stats.json or delete it") from exc
        else:
            self.stats = None

    # ------------------------------------------------------------------ loading
    def _read_data_files(self, files: list[Path]) -> None:
        needed = [k for k, ft in self.features.items() if ft.get("dtype") != "video"]
        tables = []
        for path in files:
            schema = _read_parquet(path, "data parquet", schema_only=True)
            missing = [k for k in needed if k not in schema.names]
            if missing:
                raise DatasetFormatError(
                    f"parquet file {path} lacks the column(s) {missing} declared in meta/info.json features",
                    path=path,
                    fix="write those columns to every data file (add_string_columns for strings) "
                    "or remove the features from meta/info.json",
                )
            table = _read_parquet(path, "data parquet")
            _check_widths(table, path, self.features)
            tables.append(table)
        if not tables:
            raise DatasetFormatError(f"no data parquet files under {self.root / DATA_DIR}",
                                     path=self.root / DATA_DIR, fix="restore the data/ folder")
        common = [n for n in tables[0].column_names if all(n in t.column_names for t in tables)]
        try:
            table = pa.concat_tables([t.select(common) for t in tables], promote_options="permissive")
        except pa.ArrowException as exc:
            raise DatasetFormatError(f"data files under {self.root / DATA_DIR} disagree on column types: {exc}",
                                     path=self.root / DATA_DIR, fix="rewrite the data files with one schema") from exc
        self._column_names = list(table.column_names)
        for name in table.column_names:
            ft = self.features.get(name)
            col = table.column(name)
            is_image = ft is not None and ft.get("dtype") == "image"
            if is_image or pa.types.is_struct(col.type) or pa.types.is_binary(col.type):
                self._image_cols[name] = col.combine_chunks()
                continue
            arr = _column_to_numpy(col, ft)
            arr.flags.writeable = False
            self._cols[name] = arr
        for key in ("episode_index", "timestamp", "frame_index", "task_index"):
            if key not in self._cols:
                raise DatasetFormatError(f"data files under {self.root / DATA_DIR} have no {key!r} column",
                                         path=self.root / DATA_DIR,
                                         fix="every LeRobot dataset has timestamp, frame_index, "
                                         "episode_index, index and task_index")

    def _assign_episodes(self, meta: list[dict], meta_path: Path) -> None:
        """Build self.episodes from metadata rows (episode_index, length, tasks) and the frame table."""
        ep_col = self._cols["episode_index"]
        n = len(ep_col)
        if n:
            change = np.flatnonzero(np.diff(ep_col)) + 1
            starts = np.concatenate([[0], change])
            ends = np.concatenate([change, [n]])
            run_eps = ep_col[starts]
        else:
            starts = ends = run_eps = np.zeros(0, dtype=np.int64)
        uniq, counts = np.unique(run_eps, return_counts=True)
        if np.any(counts > 1):
            bad = int(uniq[counts > 1][0])
            raise DatasetFormatError(
                f"the rows of episode {bad} are not contiguous in the data files under {self.root / DATA_DIR}",
                path=self.root / DATA_DIR, fix="rewrite the data files with each episode's frames in one block",
            )
        run = {int(e): (int(s), int(t - s)) for e, s, t in zip(run_eps, starts, ends, strict=True)}
        episodes = []
        for row in sorted(meta, key=lambda r: int(r["episode_index"])):
            idx = int(row["episode_index"])
            if idx not in run:
                raise DatasetFormatError(
                    f"episode {idx} is listed in {meta_path} but has no rows in the data files",
                    path=meta_path, fix="restore the episode's data file or drop it from the episode metadata",
                )
            start, length = run.pop(idx)
            if row.get("length") is not None and int(row["length"]) != length:
                raise DatasetFormatError(
                    f"episode {idx}: {meta_path} says length {int(row['length'])} but the data files hold "
                    f"{length} rows", path=meta_path, fix="make the episode metadata agree with the data",
                )
            tasks = row.get("tasks") or []
            if isinstance(tasks, str):
                tasks = [tasks]
            episodes.append(Episode(index=idx, length=length, start=start, tasks=tuple(str(t) for t in tasks)))
        if run:
            extra = sorted(run)[:5]
            raise DatasetFormatError(
                f"episodes {extra} have rows in the data files but are missing from {meta_path}",
                path=meta_path, fix="restore the episode metadata",
            )
        self.episodes = episodes
        self._ep_pos = {ep.index: i for i, ep in enumerate(episodes)}
        self._row_ep_pos = np.empty(n, dtype=np.int64)
        for i, ep in enumerate(episodes):
            self._row_ep_pos[ep.start : ep.start + ep.length] = i
        total = self.info.get("total_frames")
        if total is not None and int(total) != n:
            raise DatasetFormatError(
                f"{self.root / INFO_PATH} says total_frames={total} but the data files hold {n} rows",
                path=self.root / INFO_PATH, fix="restore the missing data files or correct total_frames",
            )

    def _load_v30(self) -> None:
        root = self.root
        tasks_path = root / TASKS_PATH
        if not tasks_path.is_file():
            raise DatasetFormatError(f"missing {tasks_path}", path=tasks_path,
                                     fix="restore meta/tasks.parquet (task text -> task_index)")
        tasks_table = _read_parquet(tasks_path, "the task table")
        if "task_index" not in tasks_table.column_names:
            raise DatasetFormatError(f"{tasks_path} has no task_index column", path=tasks_path,
                                     fix="restore meta/tasks.parquet")
        text_col = _pandas_index_column(tasks_table.schema)
        if text_col is None and "task" in tasks_table.column_names:
            text_col = "task"
        if text_col is None:
            text_col = next((f.name for f in tasks_table.schema if _is_string(f.type)), None)
        if text_col is None:
            raise DatasetFormatError(f"{tasks_path} has no task text column", path=tasks_path,
                                     fix="restore meta/tasks.parquet (a pandas frame indexed by task text)")
        indices = tasks_table.column("task_index").to_pylist()
        texts = tasks_table.column(text_col).to_pylist()
        self.tasks = {int(i): str(t) for i, t in zip(indices, texts, strict=True)}

        ep_dir = root / EPISODES_DIR
        ep_files = sorted(ep_dir.glob("*/*.parquet")) if ep_dir.is_dir() else []
        if not ep_files:
            raise DatasetFormatError(f"missing episode metadata {ep_dir}/chunk-*/file-*.parquet", path=ep_dir,
                                     fix="restore meta/episodes/ (written by LeRobot's finalize())")
        rows: list[dict] = []
        for path in ep_files:
            names = _read_parquet(path, "episode metadata", schema_only=True).names
            keep = [n for n in names if not n.startswith("stats/")]
            for col in ("episode_index", "length", "data/chunk_index", "data/file_index"):
                if col not in keep:
                    raise DatasetFormatError(f"episode metadata {path} has no {col!r} column", path=path,
                                             fix="restore meta/episodes/ as LeRobot writes it")
            rows.extend(_read_parquet(path, "episode metadata", columns=keep).to_pylist())
        data_tpl = self.info.get("data_path") or "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        referenced = []
        for r in rows:
            p = root / data_tpl.format(chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"]))
            if not p.is_file():
                raise DatasetFormatError(
                    f"data file {p} of episode {r['episode_index']} is missing", path=p,
                    fix="restore the data/ folder of the dataset",
                )
            referenced.append(p)
        data_files = sorted(set(referenced) | set((root / DATA_DIR).glob("*/*.parquet")))
        self._read_data_files(data_files)
        self._assign_episodes(rows, ep_files[0].parent.parent)

        video_tpl = self.info.get("video_path")
        if self.video_keys and not video_tpl:
            raise DatasetFormatError(f"{root / INFO_PATH} declares video features but no video_path",
                                     path=root / INFO_PATH, fix="set video_path in meta/info.json")
        by_index = {int(r["episode_index"]): r for r in rows}
        for key in self.video_keys:
            spans = []
            for ep in self.episodes:
                r = by_index[ep.index]
                cols = [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
                if any(c not in r or r[c] is None for c in cols):
                    raise DatasetFormatError(
                        f"episode {ep.index} has no {cols} in meta/episodes", path=root / EPISODES_DIR,
                        fix=f"restore the video metadata of {key!r} (LeRobot writes it in save_episode)",
                    )
                p = root / video_tpl.format(video_key=key, chunk_index=int(r[cols[0]]), file_index=int(r[cols[1]]))
                spans.append(_VideoSpan(p, float(r[cols[2]])))
            self._video_spans[key] = spans
        self._check_videos()

    def _load_v21(self) -> None:
        root = self.root
        for rel in (V21_EPISODES_PATH, V21_TASKS_PATH):
            if not (root / rel).is_file():
                raise DatasetFormatError(f"missing {root / rel}", path=root / rel,
                                         fix=f"restore {rel} (v2.1 metadata, one JSON object per line)")

        def jsonl(rel: str) -> list[dict]:
            out = []
            with open(root / rel, encoding="utf-8") as fh:
                for n, line in enumerate(fh, 1):
                    if line.strip():
                        try:
                            out.append(json.loads(line))
                        except ValueError as exc:
                            raise DatasetFormatError(f"{root / rel} line {n} is not JSON: {exc}",
                                                     path=root / rel, fix=f"repair {rel}") from exc
            return out

        self.tasks = {int(r["task_index"]): str(r["task"]) for r in jsonl(V21_TASKS_PATH)}
        rows = sorted(jsonl(V21_EPISODES_PATH), key=lambda r: int(r["episode_index"]))
        chunks_size = int(self.info.get("chunks_size") or 1000)
        data_tpl = self.info.get("data_path") or "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        files = []
        for r in rows:
            ep = int(r["episode_index"])
            p = root / data_tpl.format(episode_chunk=ep // chunks_size, episode_index=ep)
            if not p.is_file():
                raise DatasetFormatError(f"data file {p} of episode {ep} is missing", path=p,
                                         fix="restore the data/ folder of the dataset")
            files.append(p)
        self._read_data_files(files)
        self._assign_episodes(rows, root / V21_EPISODES_PATH)
        video_tpl = self.info.get("video_path")
        if self.video_keys and not video_tpl:
            raise DatasetFormatError(f"{root / INFO_PATH} declares video features but no video_path",
                                     path=root / INFO_PATH, fix="set video_path in meta/info.json")
        for key in self.video_keys:
            self._video_spans[key] = [
                _VideoSpan(root / video_tpl.format(episode_chunk=ep.index // chunks_size, video_key=key,
                                                   episode_index=ep.index), 0.0)
                for ep in self.episodes
            ]
        self._check_videos()

    def _check_timestamps(self) -> None:
        """Within each episode consecutive timestamps step by 1/fps (``tolerance_s``), as LeRobot's
        loader requires: data recorded at another rate than meta/info.json's fps would be trained
        with the wrong action horizon and played back at the wrong speed."""
        if not self.fps > 0:
            raise DatasetFormatError(f"{self.root / INFO_PATH} says fps={self.info['fps']!r}", path=self.root / INFO_PATH,
                                     fix="set fps in meta/info.json to the rate the data was recorded at")
        ts = self._cols["timestamp"].astype(np.float64)
        period = 1.0 / self.fps
        for ep in self.episodes:
            if ep.length < 2:
                continue
            steps = np.diff(ts[ep.start : ep.start + ep.length])
            bad = np.flatnonzero(np.abs(steps - period) > self.tolerance_s)
            if not len(bad):
                continue
            first = int(bad[0])
            median = float(np.median(steps))
            rate = f"{1.0 / median:.4g} Hz" if median > 0 else "not increasing"
            frame = int(self._cols["frame_index"][ep.start + first + 1])
            raise DatasetFormatError(
                f"episode {ep.index}: its timestamps step by {steps[first]:.6f} s at frame_index {frame} "
                f"({len(bad)} of {len(steps)} steps off; median step {median:.6f} s = {rate}), but "
                f"{self.root / INFO_PATH} says fps={self.info['fps']} (a step of {period:.6f} s, tolerance "
                f"{self.tolerance_s:g} s)", path=self.root / INFO_PATH,
                fix="set fps in meta/info.json to the rate the data was recorded at, or rewrite the timestamps "
                "as frame_index / fps (LeRobot's loader refuses this dataset too)",
            )

    def _check_videos(self) -> None:
        for key, spans in self._video_spans.items():
            for ep, span in zip(self.episodes, spans, strict=True):
                if not span.path.is_file():
                    raise DatasetFormatError(
                        f"video file {span.path} ({key}, episode {ep.index}) is missing", path=span.path,
                        fix="restore the videos/ folder (or re-download / re-encode the dataset's videos)",
                    )

    # ------------------------------------------------------------------ public API
    def fingerprint(self) -> str:
        """A cheap identity of the dataset on disk: SHA-256 over its metadata files' bytes and every
        data/video file's path and size (not their bytes: a 100 GB dataset is fingerprinted in
        milliseconds). A re-recorded, converted, trimmed or extended dataset gets another one."""
        h = hashlib.sha256()
        meta = self.root / "meta"
        for path in sorted(p for p in meta.rglob("*") if p.is_file()):
            h.update(str(path.relative_to(self.root)).encode() + b"\0" + path.read_bytes() + b"\0")
        for folder in ("data", "videos"):
            for path in sorted(p for p in (self.root / folder).rglob("*") if p.is_file()):
                h.update(f"{path.relative_to(self.root)}:{path.stat().st_size}\0".encode())
        return h.hexdigest()[:16]

    @property
    def num_frames(self) -> int:
        return len(self._cols["episode_index"])

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def __len__(self) -> int:
        return self.num_frames

    def columns(self) -> list[str]:
        """The parquet columns (present in every data file), in file order."""
        return list(self._column_names)

    def column(self, key: str) -> np.ndarray:
        """A whole column in row order: numeric -> float32/int64 [N] or [N, ...]; strings -> object [N]."""
        if key in self._cols:
            return self._cols[key]
        if key in self._image_cols:
            return np.array(self._image_cols[key].to_pylist(), dtype=object)
        if key in self.video_keys:
            raise KeyError(f"{key!r} is a video feature (no parquet column): use frames({key!r}, rows)")
        raise KeyError(f"no column {key!r} in {self.root}; columns: {self._column_names}")

    def task_index_column(self) -> np.ndarray:
        return self._cols["task_index"]

    def task_of(self, row: int) -> str:
        ti = int(self._cols["task_index"][row])
        try:
            return self.tasks[ti]
        except KeyError:
            raise DatasetFormatError(
                f"row {row} has task_index {ti}, which is not in the task table", path=self.root / "meta",
                fix="restore the task metadata (meta/tasks.parquet or meta/tasks.jsonl)",
            ) from None

    def episode_positions(self, rows) -> np.ndarray:
        """Position in :attr:`episodes` of the episode holding each global row."""
        return self._row_ep_pos[np.asarray(rows, dtype=np.int64)]

    def episode_of(self, row: int) -> Episode:
        return self.episodes[int(self._row_ep_pos[row])]

    def episode(self, index: int) -> Episode:
        """The episode with this episode_index."""
        return self.episodes[self._ep_pos[int(index)]]

    def video_path(self, key: str, row: int) -> Path:
        return self._video_spans[key][int(self._row_ep_pos[row])].path

    def frame_time(self, key: str, row: int) -> float:
        """The time (s) in its video file at which the frame of ``row`` is decoded."""
        span = self._video_spans[key][int(self._row_ep_pos[row])]
        return span.from_timestamp + float(self._cols["timestamp"][row])

    def _decoder(self, key: str, path: Path) -> VideoDecoder:
        pid = os.getpid()
        if pid != self._pid:  # forked: never use (or free) the parent's containers
            _INHERITED.extend(self._decoders.values())
            self._decoders = OrderedDict()
            self._pid = pid
        dec = self._decoders.get((key, path))
        if dec is None:
            dec = VideoDecoder(path, tolerance_s=self.tolerance_s)
            self._decoders[(key, path)] = dec
            while len(self._decoders) > MAX_OPEN_DECODERS:
                _, old = self._decoders.popitem(last=False)
                old.close()
        else:
            self._decoders.move_to_end((key, path))
        return dec

    def frames(self, key: str, rows: Sequence[int]) -> np.ndarray:
        """uint8 [n, H, W, 3] frames of camera ``key`` at global ``rows``."""
        if key not in self.camera_keys:
            raise KeyError(f"{key!r} is not a camera feature of {self.root}; cameras: {self.camera_keys}")
        rows_arr = np.asarray(rows, dtype=np.int64).reshape(-1)
        n = self.num_frames
        if rows_arr.size and (rows_arr.min() < -n or rows_arr.max() >= n):
            raise IndexError(f"rows out of range for {n} frames: {rows_arr[(rows_arr < -n) | (rows_arr >= n)][:5]}")
        rows_arr = np.where(rows_arr < 0, rows_arr + n, rows_arr)
        if key in self.video_keys:
            return self._video_frames(key, rows_arr)
        return self._image_frames(key, rows_arr)

    def _video_frames(self, key: str, rows: np.ndarray) -> np.ndarray:
        spans = self._video_spans[key]
        ts = self._cols["timestamp"]
        fi = self._cols["frame_index"]
        groups: dict[Path, list[int]] = {}
        for pos, row in enumerate(rows.tolist()):
            groups.setdefault(spans[int(self._row_ep_pos[row])].path, []).append(pos)
        out: np.ndarray | None = None
        for path, positions in groups.items():
            dec = self._decoder(key, path)
            prow = [int(rows[p]) for p in positions]
            times = [spans[int(self._row_ep_pos[r])].from_timestamp + float(ts[r]) for r in prow]
            labels = [
                f"{key}, episode {self.episodes[int(self._row_ep_pos[r])].index}, frame_index {int(fi[r])} "
                f"(row {r}, parquet timestamp {float(ts[r]):.6f} s)"
                for r in prow
            ]
            imgs = dec.get_many(times, labels=labels)
            if out is None:
                out = np.empty((len(rows), *imgs.shape[1:]), dtype=np.uint8)
            out[positions] = imgs
        if out is None:
            shape = self.features[key].get("shape") or [0, 0, 3]
            h, w = self._hw(key, shape)
            out = np.empty((0, h, w, 3), dtype=np.uint8)
        return out

    def frame_hw(self, key: str) -> tuple[int, int]:
        """(height, width) of camera ``key``'s frames, from its feature shape (HWC or CHW)."""
        return self._hw(key, list(self.features[key].get("shape", [0, 0, 3])))

    def _hw(self, key: str, shape: list[int]) -> tuple[int, int]:
        names = self.features[key].get("names") or []
        if list(names)[:1] == ["channels"] or (len(shape) == 3 and shape[0] == 3 and shape[2] != 3):
            return int(shape[1]), int(shape[2])
        return int(shape[0]), int(shape[1])

    def _image_frames(self, key: str, rows: np.ndarray) -> np.ndarray:
        from PIL import Image

        col = self._image_cols.get(key)
        if col is None:
            raise DatasetFormatError(f"image feature {key!r} has no parquet column under {self.root / DATA_DIR}",
                                     path=self.root / DATA_DIR, fix="restore the image column")
        imgs = []
        for row in rows.tolist():
            value = col[row].as_py()
            data = None
            ref = None
            if isinstance(value, dict):
                data, ref = value.get("bytes"), value.get("path")
            elif isinstance(value, bytes | bytearray):
                data = value
            elif isinstance(value, str):
                ref = value
            try:
                if data is not None:
                    img = Image.open(io.BytesIO(data))
                elif ref:
                    p = Path(ref)
                    img = Image.open(p if p.is_absolute() else self.root / p)
                else:
                    raise OSError("empty image value")
                imgs.append(np.asarray(img.convert("RGB"), dtype=np.uint8))
            except OSError as exc:
                ep = self.episodes[int(self._row_ep_pos[row])]
                raise DatasetFormatError(
                    f"cannot decode image {key!r} at row {row} (episode {ep.index}, frame_index "
                    f"{int(self._cols['frame_index'][row])}): {exc}", path=self.root / DATA_DIR,
                    fix="store PNG/JPEG bytes (or a valid image path) in the column",
                ) from exc
        if not imgs:
            h, w = self._hw(key, self.features[key].get("shape") or [0, 0, 3])
            return np.empty((0, h, w, 3), dtype=np.uint8)
        return np.stack(imgs)

    def close(self) -> None:
        if self._pid == os.getpid():
            for dec in self._decoders.values():
                dec.close()
        else:
            _INHERITED.extend(self._decoders.values())
        self._decoders = OrderedDict()

    def __enter__(self) -> LeRobotReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_decoders"] = OrderedDict()
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._pid = os.getpid()
        for arr in self._cols.values():
            arr.flags.writeable = False

    def __repr__(self) -> str:
        return (f"LeRobotReader({str(self.root)!r}, version={self.version}, episodes={self.num_episodes}, "
                f"frames={self.num_frames}, cameras={self.camera_keys})")
