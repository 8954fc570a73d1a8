"""Layout constants of the LeRobot dataset format and small file helpers shared by reader and writer.

Facts (checked against lerobot 0.4.4, codebase v3.0):
- ``meta/info.json`` holds ``codebase_version``, ``robot_type``, ``total_episodes``, ``total_frames``,
  ``total_tasks``, ``chunks_size`` (1000), ``data_files_size_in_mb`` (100),
  ``video_files_size_in_mb`` (200), ``fps``, ``splits`` ({"train": "0:N"}), ``data_path``,
  ``video_path`` (None without videos) and ``features``.
- Data: ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``; videos:
  ``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`` holding consecutive
  episodes; ``meta/episodes/chunk-XXX/file-XXX.parquet`` says per episode where its rows and video
  spans are; ``meta/tasks.parquet`` is a pandas frame indexed by the task text with a
  ``task_index`` column.
- Every dataset carries the default per-frame columns below, after the user features.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from affordvla.utils.io import atomic_write_bytes, atomic_write_text, commit_temp
from affordvla.utils.io import temp_beside as temp_path_beside  # noqa: F401  (video.py and writer.py stream into one)

V30 = "v3.0"
V21 = "v2.1"
SUPPORTED_VERSIONS = (V30, V21)

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
VIDEO_DIR = "videos"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = DATA_DIR + "/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = VIDEO_DIR + "/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"

# v2.1 (legacy) layout
V21_EPISODES_PATH = "meta/episodes.jsonl"
V21_TASKS_PATH = "meta/tasks.jsonl"
V21_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"

DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

CAMERA_DTYPES = ("video", "image")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's stats keys q01 q10 q50 q90 q99


def quantile_key(q: float) -> str:
    return f"q{int(round(q * 100)):02d}"


def next_chunk_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """The file after (chunk, file): a chunk folder holds at most ``chunks_size`` files."""
    if file_index >= chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def read_json(path: Path) -> Any:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=4, ensure_ascii=False) + "\n")


def table_to_parquet_bytes(table: pa.Table) -> bytes:
    sink = io.BytesIO()
    pq.write_table(table, sink, compression="snappy")
    return sink.getvalue()


def write_parquet(path: Path, table: pa.Table) -> None:
    atomic_write_bytes(path, table_to_parquet_bytes(table))


def commit(tmp: Path, final: Path) -> None:
    """fsync ``tmp`` (from ``temp_path_beside``) and rename it over ``final``, then fsync the folder
    (the streaming counterpart of atomic_write_bytes)."""
    commit_temp(tmp, final, fsync=True, fsync_dir=True)
