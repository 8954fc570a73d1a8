"""Writing LeRobot codebase-v3.0 datasets that LeRobot's own ``LeRobotDataset`` loads.

Layout written (facts from lerobot 0.4.4's writer):
- ``data/chunk-000/file-000.parquet``: one row per frame, the user features then the default columns
  ``timestamp`` (float32, frame_index / fps), ``frame_index``, ``episode_index``, ``index`` (global),
  ``task_index`` (int64); vectors as fixed-size lists, strings as strings, images as
  ``struct<bytes: binary, path: string>`` holding PNG bytes. A new file starts once a file reaches
  ``data_files_size_in_mb``; a chunk folder holds ``chunks_size`` files.
- ``videos/<key>/chunk-000/file-000.mp4``: every episode of a camera, one after the other (frame k of
  the file at k / fps s). Episode ``e`` spans ``[from_timestamp, to_timestamp)`` of its file; a new
  file starts once one reaches ``video_files_size_in_mb``.
- ``meta/episodes/chunk-000/file-000.parquet``: per episode ``episode_index, tasks, length,
  data/chunk_index, data/file_index, dataset_from_index, dataset_to_index``, per video key
  ``videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp}``, ``stats/<key>/<stat>``, and
  ``meta/episodes/chunk_index``, ``meta/episodes/file_index``.
- ``meta/tasks.parquet`` (pandas frame: index = task text, column task_index), ``meta/stats.json``,
  ``meta/info.json`` (written last).

Every file goes through a temporary name and os.replace (affordvla.utils.io for whole files).
"""

from __future__ import annotations

import io
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from affordvla.utils.io import atomic_write_text

from ._common import (
    CAMERA_DTYPES,
    DATA_PATH,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_FEATURES,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    EPISODES_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    V30,
    VIDEO_PATH,
    commit,
    next_chunk_file,
    temp_path_beside,
    write_json,
    write_parquet,
)
from .errors import DatasetFormatError
from .stats import ImageStats, to_json, vector_stats
from .video import DEFAULT_CRF, DEFAULT_GOP, VideoEncoder, require_av, resolve_codec

log = logging.getLogger(__name__)

_INCOMPLETE_MARKER = ".affordvla-writing"
_MB = 1024 * 1024


def _numpy_dtype(dtype: str) -> np.dtype | None:
    try:
        dt = np.dtype(dtype)
    except TypeError:
        return None
    return dt if dt.kind in "biuf" else None


def _arrow_type(dt: np.dtype) -> pa.DataType:
    return pa.from_numpy_dtype(dt)


def tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                     "__index_level_0__": pa.array(tasks, pa.string())}, schema=schema)


def _stat_array(values: np.ndarray, is_count: bool) -> Any:
    return np.asarray(values).astype(np.int64 if is_count else np.float64).tolist()


class LeRobotWriter:
    """Writes a LeRobot v3.0 dataset: ``add_frame`` per frame, ``save_episode`` per episode, ``finalize``."""

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        features: dict[str, dict],
        robot_type: str | None = None,
        video_codec: str = "av1",
        overwrite: bool = False,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        crf: int | None = DEFAULT_CRF,
        gop: int | None = DEFAULT_GOP,
    ) -> None:
        self.root = Path(root)
        if int(fps) != fps or fps <= 0:
            raise DatasetFormatError(f"fps must be a positive integer, got {fps!r}",
                                     fix="LeRobot stores fps as an int in meta/info.json")
        self.fps = int(fps)
        self.robot_type = robot_type
        self.video_codec = video_codec
        self._ffmpeg_codec = resolve_codec(video_codec)
        self.chunks_size = int(chunks_size)
        self.data_files_size_in_mb = data_files_size_in_mb
        self.video_files_size_in_mb = video_files_size_in_mb
        self._crf, self._gop = crf, gop
        self.features = self._check_features(features)
        self.camera_keys = [k for k, ft in self.features.items() if ft["dtype"] in CAMERA_DTYPES]
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self.image_keys = [k for k, ft in self.features.items() if ft["dtype"] == "image"]
        self.string_keys = [k for k, ft in self.features.items() if ft["dtype"] == "string"]
        self.numeric_keys = [k for k, ft in self.features.items() if _numpy_dtype(ft["dtype"]) is not None]
        self._all_features = {**self.features, **{k: dict(v) for k, v in DEFAULT_FEATURES.items()}}
        self._schema = self._build_schema()
        self._prepare_root(overwrite)

        self._buffer: list[dict] = []
        self._tasks: list[str] = []
        self._task_index: dict[str, int] = {}
        self._episodes: list[dict] = []
        self._num_frames = 0
        self._numeric_store: dict[str, list[np.ndarray]] = {k: [] for k in self._all_features
                                                             if k in self.numeric_keys or k in DEFAULT_FEATURES}
        self._image_stats = {k: ImageStats() for k in self.camera_keys}
        # current data file
        self._data_chunk, self._data_file = 0, 0
        self._data_tmp: Path | None = None
        self._data_writer: pq.ParquetWriter | None = None
        self._data_frames_in_file = 0
        # current video file per camera
        self._video_pos = {k: (0, 0) for k in self.video_keys}
        self._encoders: dict[str, VideoEncoder] = {}
        self._video_info: dict[str, dict] = {}
        self.finalized = False

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _check_features(features: dict[str, dict]) -> dict[str, dict]:
        if not isinstance(features, dict) or not features:
            raise DatasetFormatError("features must be a non-empty dict of name -> {dtype, shape, names}",
                                     fix="follow LeRobot's convention, e.g. {'action': {'dtype': 'float32', "
                                     "'shape': [7], 'names': None}}")
        out: dict[str, dict] = {}
        for name, ft in features.items():
            if name in DEFAULT_FEATURES:
                continue  # the writer adds (and fills) these itself
            if "/" in name:
                raise DatasetFormatError(f"feature name {name!r} contains '/'", fix="LeRobot forbids '/' in names")
            if name == "task":
                raise DatasetFormatError("'task' is not a feature (it is given per frame and stored as task_index)",
                                         fix="remove 'task' from features")
            if not isinstance(ft, dict) or "dtype" not in ft:
                raise DatasetFormatError(f"feature {name!r} must be a dict with a 'dtype'", fix="add dtype/shape")
            dtype = ft["dtype"]
            shape = [int(s) for s in (ft.get("shape") or ([1] if dtype == "string" else []))]
            if dtype in CAMERA_DTYPES:
                if len(shape) != 3 or 3 not in (shape[0], shape[2]):
                    raise DatasetFormatError(f"camera feature {name!r} needs shape [H, W, 3], got {shape}",
                                             fix="declare shape [height, width, 3]")
            elif dtype == "string":
                shape = [1]
            elif _numpy_dtype(dtype) is None:
                raise DatasetFormatError(f"feature {name!r} has unsupported dtype {dtype!r}",
                                         fix="use video, image, string or a numeric numpy dtype (float32, int64, bool)")
            elif not shape:
                raise DatasetFormatError(f"feature {name!r} has no shape", fix="declare e.g. 'shape': [7]")
            entry = {"dtype": dtype, "shape": shape, "names": ft.get("names")}
            for k, v in ft.items():
                if k not in entry and k != "info":
                    entry[k] = v
            out[name] = entry
        return out

    def _hw(self, key: str) -> tuple[int, int]:
        ft = self.features[key]
        shape = ft["shape"]
        names = list(ft.get("names") or [])
        if names[:1] == ["channels"] or (shape[0] == 3 and shape[2] != 3):
            return shape[1], shape[2]
        return shape[0], shape[1]

    def _build_schema(self) -> pa.Schema:
        fields = []
        for key, ft in self._all_features.items():
            dtype = ft["dtype"]
            if dtype == "video":
                continue
            if dtype == "image":
                fields.append(pa.field(key, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
            elif dtype == "string":
                fields.append(pa.field(key, pa.string()))
            else:
                t = _arrow_type(_numpy_dtype(dtype))
                shape = ft["shape"]
                if shape != [1]:
                    for size in reversed(shape):
                        t = pa.list_(t, int(size))
                fields.append(pa.field(key, t))
        return pa.schema(fields)

    def _prepare_root(self, overwrite: bool) -> None:
        root = self.root
        if root.exists() and not root.is_dir():
            raise DatasetFormatError(f"{root} exists and is not a folder", path=root, fix="choose another root")
        if root.is_dir() and any(root.iterdir()):
            ours = (root / INFO_PATH).is_file() or (root / _INCOMPLETE_MARKER).exists()
            if not overwrite:
                raise DatasetFormatError(f"{root} already exists and is not empty", path=root,
                                         fix="pass overwrite=True to replace it, or choose a new root")
            if not ours:
                raise DatasetFormatError(
                    f"{root} is not empty and does not look like a LeRobot dataset; refusing to delete it",
                    path=root, fix="choose an empty or new root folder",
                )
            shutil.rmtree(root)
        root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(root / _INCOMPLETE_MARKER, "LeRobotWriter: dataset being written; finalize() removes this\n")

    # ------------------------------------------------------------------ frames
    def add_frame(self, frame: dict) -> None:
        """Buffer one frame: every declared feature plus ``"task"`` (str)."""
        if self.finalized:
            raise DatasetFormatError(f"writer for {self.root} is finalized", path=self.root,
                                     fix="open a new LeRobotWriter to write more")
        if not isinstance(frame, dict):
            raise DatasetFormatError("a frame must be a dict of feature -> value", fix="pass a dict")
        frame_no = len(self._buffer)
        where = f"episode {len(self._episodes)}, frame {frame_no}"
        extra = set(frame) - set(self.features) - {"task"}
        if extra:
            hint = ("timestamps are written as frame_index / fps; drop them" if extra & set(DEFAULT_FEATURES)
                    else "declare them in features or drop them")
            raise DatasetFormatError(f"{where}: unknown keys {sorted(extra)}", fix=hint)
        missing = [k for k in self.features if k not in frame]
        if "task" not in frame:
            missing.append("task")
        if missing:
            raise DatasetFormatError(f"{where}: missing {missing}", fix="give every feature and 'task' in each frame")
        task = frame["task"]
        if not isinstance(task, str) or not task:
            raise DatasetFormatError(f"{where}: 'task' must be a non-empty str, got {task!r}",
                                     fix="pass the task's text")
        out: dict[str, Any] = {"task": task}
        for key, ft in self.features.items():
            value = frame[key]
            if hasattr(value, "detach"):
                value = value.detach().cpu().numpy()
            dtype = ft["dtype"]
            if dtype in CAMERA_DTYPES:
                img = np.asarray(value)
                h, w = self._hw(key)
                if img.shape == (3, h, w) and img.shape != (h, w, 3):
                    img = img.transpose(1, 2, 0)
                if img.shape != (h, w, 3) or img.dtype != np.uint8:
                    raise DatasetFormatError(
                        f"{where}: camera {key!r} must be uint8 [{h}, {w}, 3], got {img.dtype} {img.shape}",
                        fix="pass HWC uint8 RGB frames of the declared shape",
                    )
                out[key] = np.ascontiguousarray(img)
            elif dtype == "string":
                if not isinstance(value, str):
                    raise DatasetFormatError(f"{where}: string feature {key!r} got {type(value).__name__}",
                                             fix="pass a str")
                out[key] = value
            else:
                arr = np.asarray(value)
                shape = tuple(ft["shape"])
                if arr.shape != shape and not (shape == (1,) and arr.shape == ()):
                    raise DatasetFormatError(f"{where}: {key!r} has shape {arr.shape}, declared {list(shape)}",
                                             fix="match features[key]['shape']")
                try:
                    out[key] = arr.astype(_numpy_dtype(dtype), casting="same_kind").reshape(shape)
                except TypeError as exc:
                    raise DatasetFormatError(f"{where}: {key!r} of dtype {arr.dtype} cannot be stored as {dtype}",
                                             fix=f"pass {dtype} values") from exc
        self._buffer.append(out)

    # ------------------------------------------------------------------ episodes
    def _register_task(self, task: str) -> int:
        if task not in self._task_index:
            self._task_index[task] = len(self._tasks)
            self._tasks.append(task)
        return self._task_index[task]

    def _episode_table(self, cols: dict[str, Any]) -> pa.Table:
        arrays = []
        for field in self._schema:
            value = cols[field.name]
            ft = self._all_features[field.name]
            if ft["dtype"] == "image":
                arrays.append(pa.array(value, type=field.type))
            elif ft["dtype"] == "string":
                arrays.append(pa.array(value, type=pa.string()))
            else:
                arr = np.ascontiguousarray(value)
                flat = pa.array(arr.reshape(-1))
                out: pa.Array = flat
                for size in reversed(ft["shape"] if ft["shape"] != [1] else []):
                    out = pa.FixedSizeListArray.from_arrays(out, int(size))
                arrays.append(out.cast(field.type) if out.type != field.type else out)
        return pa.Table.from_arrays(arrays, schema=self._schema)

    def _open_data_file(self) -> None:
        path = self.root / DATA_PATH.format(chunk_index=self._data_chunk, file_index=self._data_file)
        self._data_tmp = temp_path_beside(path)
        self._data_writer = pq.ParquetWriter(self._data_tmp, self._schema, compression="snappy")
        self._data_frames_in_file = 0

    def _close_data_file(self) -> None:
        if self._data_writer is None:
            return
        self._data_writer.close()
        path = self.root / DATA_PATH.format(chunk_index=self._data_chunk, file_index=self._data_file)
        commit(self._data_tmp, path)
        self._data_writer = None
        self._data_tmp = None

    def _write_data(self, table: pa.Table) -> tuple[int, int]:
        if self._data_writer is not None and self._data_frames_in_file:
            size = self._data_tmp.stat().st_size
            per_frame = size / self._data_frames_in_file
            if size + per_frame * table.num_rows >= self.data_files_size_in_mb * _MB:
                self._close_data_file()
                self._data_chunk, self._data_file = next_chunk_file(self._data_chunk, self._data_file,
                                                                    self.chunks_size)
        if self._data_writer is None:
            self._open_data_file()
        self._data_writer.write_table(table)
        self._data_frames_in_file += table.num_rows
        return self._data_chunk, self._data_file

    def _write_video(self, key: str, frames: np.ndarray) -> dict[str, Any]:
        enc = self._encoders.get(key)
        chunk, file = self._video_pos[key]
        # Like LeRobot: start a new file when this one plus the new episode (estimated from the
        # file's bytes per frame so far) would reach video_files_size_in_mb.
        if enc is not None and enc.frames_written and (
            enc.size_bytes() * (1 + len(frames) / enc.frames_written) >= self.video_files_size_in_mb * _MB
        ):
            enc.close()
            self._probe_video(key, enc.path)
            chunk, file = next_chunk_file(chunk, file, self.chunks_size)
            self._video_pos[key] = (chunk, file)
            enc = None
        if enc is None:
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            enc = VideoEncoder(path, self.fps, self._ffmpeg_codec, crf=self._crf, gop=self._gop)
            self._encoders[key] = enc
        start = enc.frames_written
        enc.add(frames)
        enc.end_segment()
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": start / self.fps,
            f"videos/{key}/to_timestamp": enc.frames_written / self.fps,
        }

    def save_episode(self) -> int:
        """Write the buffered frames as the next episode; returns its episode_index."""
        if self.finalized:
            raise DatasetFormatError(f"writer for {self.root} is finalized", path=self.root,
                                     fix="open a new LeRobotWriter to write more")
        if not self._buffer:
            raise DatasetFormatError("save_episode() without frames", fix="call add_frame() first")
        frames, n = self._buffer, len(self._buffer)
        ep_index = len(self._episodes)
        start = self._num_frames
        task_idx = np.array([self._register_task(f["task"]) for f in frames], dtype=np.int64)
        ep_tasks = list(dict.fromkeys(f["task"] for f in frames))
        cols: dict[str, Any] = {}
        for key in self.numeric_keys:
            cols[key] = np.stack([f[key] for f in frames])
        for key in self.string_keys:
            cols[key] = [f[key] for f in frames]
        cols["timestamp"] = (np.arange(n, dtype=np.float64) / self.fps).astype(np.float32)
        cols["frame_index"] = np.arange(n, dtype=np.int64)
        cols["episode_index"] = np.full(n, ep_index, dtype=np.int64)
        cols["index"] = np.arange(start, start + n, dtype=np.int64)
        cols["task_index"] = task_idx
        ep_stats: dict[str, dict[str, np.ndarray]] = {}
        for key in self.image_keys:
            imgs = []
            for i, f in enumerate(frames):
                buf = io.BytesIO()
                from PIL import Image

                Image.fromarray(f[key]).save(buf, format="PNG", compress_level=1)
                imgs.append({"bytes": buf.getvalue(), "path": f"frame-{i:06d}.png"})
            cols[key] = imgs
        meta: dict[str, Any] = {"episode_index": ep_index, "tasks": ep_tasks, "length": n}
        chunk, file = self._write_data(self._episode_table(cols))
        meta.update({"data/chunk_index": chunk, "data/file_index": file,
                     "dataset_from_index": start, "dataset_to_index": start + n})
        for key in self.video_keys:
            meta.update(self._write_video(key, np.stack([f[key] for f in frames])))
        for key, ft in self._all_features.items():
            if ft["dtype"] in CAMERA_DTYPES:
                st = ImageStats()
                st.update(np.stack([f[key] for f in frames]))
                self._image_stats[key].merge(st)
                ep_stats[key] = st.get()
            elif key in self._numeric_store:
                self._numeric_store[key].append(np.asarray(cols[key]))
                ep_stats[key] = vector_stats(cols[key], ft["shape"])
        for key, st in ep_stats.items():
            for name, value in st.items():
                meta[f"stats/{key}/{name}"] = _stat_array(value, name == "count")
        meta["meta/episodes/chunk_index"] = 0
        meta["meta/episodes/file_index"] = 0
        self._episodes.append(meta)
        self._num_frames += n
        self._buffer = []
        return ep_index

    def discard_episode(self) -> None:
        """Drop the frames buffered since the last save_episode()."""
        self._buffer = []

    # ------------------------------------------------------------------ finalize
    def _probe_video(self, key: str, path: Path) -> None:
        if key in self._video_info:
            return
        with require_av(f"checking the video {path}").open(str(path)) as c:
            s = c.streams.video[0]
            self._video_info[key] = {
                "video.height": s.codec_context.height,
                "video.width": s.codec_context.width,
                "video.codec": s.codec_context.codec.canonical_name,
                "video.pix_fmt": s.codec_context.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": self.fps,
                "video.channels": 3,
                "has_audio": False,
            }

    def _stats(self) -> dict[str, dict[str, np.ndarray]]:
        out: dict[str, dict[str, np.ndarray]] = {}
        for key, ft in self._all_features.items():
            if key in self._numeric_store and self._numeric_store[key]:
                out[key] = vector_stats(np.concatenate(self._numeric_store[key]), ft["shape"])
            elif key in self._image_stats and self._image_stats[key].frames:
                out[key] = self._image_stats[key].get()
        return out

    def _episodes_table(self) -> pa.Table:
        names: list[str] = []
        for ep in self._episodes:
            for k in ep:
                if k not in names:
                    names.append(k)
        # LeRobot's column order: the meta/episodes location columns come last.
        tail = ["meta/episodes/chunk_index", "meta/episodes/file_index"]
        names = [n for n in names if n not in tail] + tail
        columns = {}
        for name in names:
            values = [ep.get(name) for ep in self._episodes]
            if name == "tasks":
                columns[name] = pa.array(values, pa.list_(pa.string()))
            elif name.endswith("_timestamp"):
                columns[name] = pa.array(values, pa.float64())
            elif name.startswith("stats/"):
                columns[name] = pa.array(values)
            else:
                columns[name] = pa.array(values, pa.int64())
        return pa.table(columns)

    def _info(self) -> dict[str, Any]:
        features = json.loads(json.dumps(self._all_features))
        for key in self.video_keys:
            features[key]["info"] = self._video_info[key]
        return {
            "codebase_version": V30,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._num_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_files_size_in_mb,
            "video_files_size_in_mb": self.video_files_size_in_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": features,
        }

    def finalize(self) -> None:
        """Close the data/video files and write meta/ (info.json last). Idempotent."""
        if self.finalized:
            return
        if self._buffer:
            raise DatasetFormatError(
                f"{len(self._buffer)} frames were added after the last save_episode()", path=self.root,
                fix="call save_episode() (or discard_episode()) before finalize()",
            )
        if not self._episodes:
            raise DatasetFormatError(f"no episode was saved to {self.root}", path=self.root,
                                     fix="add frames and call save_episode() before finalize()")
        self._close_data_file()
        for key, enc in self._encoders.items():
            enc.close()
            self._probe_video(key, enc.path)
        root = self.root
        write_parquet(root / TASKS_PATH, tasks_table(self._tasks))
        write_parquet(root / EPISODES_PATH.format(chunk_index=0, file_index=0), self._episodes_table())
        write_json(root / STATS_PATH, to_json(self._stats()))
        write_json(root / INFO_PATH, self._info())
        (root / _INCOMPLETE_MARKER).unlink(missing_ok=True)
        self.finalized = True

    def abort(self) -> None:
        """Stop without finalizing: close and drop the partial files (the folder stays incomplete)."""
        if self.finalized:
            return
        for enc in self._encoders.values():
            enc.abort()
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_tmp.unlink(missing_ok=True)
            self._data_writer = None
        self.finalized = True

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()
            return
        # An exception inside the block: keep what was saved, drop the unsaved episode.
        self._buffer = []
        if self._episodes:
            try:
                self.finalize()
            except Exception:  # noqa: BLE001 - the original exception matters more
                log.exception("finalize() after an exception failed for %s", self.root)
                self.abort()
        else:
            self.abort()

    def __del__(self) -> None:  # close open files if the writer is dropped unfinalized
        try:
            if not getattr(self, "finalized", True):
                self.abort()
        except Exception:  # noqa: BLE001
            pass


__all__ = ["LeRobotWriter", "tasks_table"]
