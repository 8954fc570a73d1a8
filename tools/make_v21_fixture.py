#!/usr/bin/env python
"""Build the LeRobot codebase-v2.1 test fixture by laying out the documented v2.1 format by hand.

lerobot 0.4.4 cannot write v2.1 (it only converts v2.1 -> v3.0), so this script writes it:

    data/chunk-000/episode_000000.parquet          one parquet per episode (global `index` column)
    videos/chunk-000/<video_key>/episode_000000.mp4 one video per episode and camera, starting at t=0
    meta/info.json        codebase_version "v2.1", total_episodes/frames/tasks/videos/chunks,
                          chunks_size, fps, splits, data_path/video_path templates with
                          {episode_chunk} / {episode_index} / {video_key}, features (+ video info)
    meta/episodes.jsonl   {"episode_index", "tasks", "length"} per line
    meta/tasks.jsonl      {"task_index", "task"} per line
    meta/episodes_stats.jsonl  {"episode_index", "stats": {feature: {min, max, mean, std, count}}}

The fixture has one H.264 video camera and one "image" camera (PNG bytes in the parquet, as v2.x
datasets stored them), an 8-dim state and a 7-dim action: 3 episodes of 5, 7 and 8 frames.

The expected frames (`v21_frames.npz`) come from the REAL LeRobot: the folder is converted to v3.0
with lerobot's own `convert_dataset_v21_to_v30` and loaded with `LeRobotDataset` (via
tools/lerobot_interop.py in the side venv), which also checks that the hand-laid layout is what
LeRobot understands as v2.1.

    .venv/bin/python tools/make_v21_fixture.py [OUT_DIR]   # default tests/fixtures/lerobot
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot_interop import synthetic_frame, synthetic_vectors  # noqa: E402

from affordvla.data.lerobot.stats import to_json, vector_stats  # noqa: E402
from affordvla.data.lerobot.video import encode_video  # noqa: E402
from affordvla.utils.io import atomic_write_bytes, atomic_write_text  # noqa: E402

FPS = 10
H, W = 48, 64
LENGTHS = (5, 7, 8)
TASKS = ("stack the blue cup on the plate", "wipe the table", "stack the blue cup on the plate")
VIDEO_KEY = "observation.images.front"
IMAGE_KEY = "observation.images.wrist"
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def features() -> dict:
    cam = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
           "info": {"video.fps": float(FPS), "video.height": H, "video.width": W, "video.channels": 3,
                    "video.codec": "h264", "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                    "has_audio": False}}
    return {
        VIDEO_KEY: cam,
        IMAGE_KEY: {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [8], "names": [f"joint_{i}" for i in range(8)]},
        "action": {"dtype": "float32", "shape": [7], "names": [f"motor_{i}" for i in range(7)]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def hf_metadata() -> bytes:
    """The `huggingface` schema metadata that `datasets` 2.x/3.x put in v2.1 parquet files."""
    def seq(n: int) -> dict:
        return {"feature": {"dtype": "float32", "_type": "Value"}, "length": n, "_type": "Sequence"}

    feats = {
        IMAGE_KEY: {"_type": "Image"},
        "observation.state": seq(8),
        "action": seq(7),
        "timestamp": {"dtype": "float32", "_type": "Value"},
        **{k: {"dtype": "int64", "_type": "Value"} for k in ("frame_index", "episode_index", "index", "task_index")},
    }
    return json.dumps({"info": {"features": feats}}).encode()


def build(root: Path) -> None:
    if root.exists():
        shutil.rmtree(root)
    tasks: list[str] = []
    for t in TASKS:
        if t not in tasks:
            tasks.append(t)
    task_index = {t: i for i, t in enumerate(tasks)}
    image_struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    schema = pa.schema([
        (IMAGE_KEY, image_struct),
        ("observation.state", pa.list_(pa.float32(), 8)),
        ("action", pa.list_(pa.float32(), 7)),
        ("timestamp", pa.float32()),
        ("frame_index", pa.int64()),
        ("episode_index", pa.int64()),
        ("index", pa.int64()),
        ("task_index", pa.int64()),
    ], metadata={b"huggingface": hf_metadata()})
    episodes, ep_stats = [], []
    start = 0
    for ep, n in enumerate(LENGTHS):
        chunk = ep // 1000
        video = np.stack([synthetic_frame(0, ep + 3, f) for f in range(n)])
        encode_video(video, root / VIDEO_PATH.format(episode_chunk=chunk, video_key=VIDEO_KEY, episode_index=ep),
                     FPS, "h264")
        stills = np.stack([synthetic_frame(1, ep + 3, f) for f in range(n)])
        pngs = []
        for f, img in enumerate(stills):
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            pngs.append({"bytes": buf.getvalue(), "path": f"frame_{f:06d}.png"})
        vecs = [synthetic_vectors(ep + 3, f) for f in range(n)]
        state = np.stack([v[0] for v in vecs])
        action = np.stack([v[1] for v in vecs])
        cols = {
            IMAGE_KEY: pa.array(pngs, image_struct),
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 8),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), 7),
            "timestamp": pa.array((np.arange(n) / FPS).astype(np.float32)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, ep, dtype=np.int64)),
            "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
            "task_index": pa.array(np.full(n, task_index[TASKS[ep]], dtype=np.int64)),
        }
        table = pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)
        sink = io.BytesIO()
        pq.write_table(table, sink)
        atomic_write_bytes(root / DATA_PATH.format(episode_chunk=chunk, episode_index=ep), sink.getvalue())
        episodes.append({"episode_index": ep, "tasks": [TASKS[ep]], "length": n})
        stats = {
            "observation.state": vector_stats(state, [8]),
            "action": vector_stats(action, [7]),
            "timestamp": vector_stats(np.asarray(cols["timestamp"]), [1]),
            "frame_index": vector_stats(np.arange(n), [1]),
            "episode_index": vector_stats(np.full(n, ep), [1]),
            "index": vector_stats(np.arange(start, start + n), [1]),
            "task_index": vector_stats(np.full(n, task_index[TASKS[ep]]), [1]),
        }
        stats = {k: {s: v for s, v in d.items() if s in ("min", "max", "mean", "std", "count")}
                 for k, d in stats.items()}
        for key, imgs in ((VIDEO_KEY, video), (IMAGE_KEY, stills)):
            x = imgs.astype(np.float64) / 255.0
            stats[key] = {
                "min": x.min(axis=(0, 1, 2)).reshape(3, 1, 1), "max": x.max(axis=(0, 1, 2)).reshape(3, 1, 1),
                "mean": x.mean(axis=(0, 1, 2)).reshape(3, 1, 1), "std": x.std(axis=(0, 1, 2)).reshape(3, 1, 1),
                "count": np.array([n]),
            }
        ep_stats.append({"episode_index": ep, "stats": to_json(stats)})
        start += n

    info = {
        "codebase_version": "v2.1",
        "robot_type": "synthetic_arm",
        "total_episodes": len(LENGTHS),
        "total_frames": start,
        "total_tasks": len(tasks),
        "total_videos": len(LENGTHS),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features(),
    }
    atomic_write_text(root / "meta/info.json", json.dumps(info, indent=4) + "\n")

    def jsonl(rows: list[dict]) -> str:
        return "".join(json.dumps(r) + "\n" for r in rows)

    atomic_write_text(root / "meta/episodes.jsonl", jsonl(episodes))
    atomic_write_text(root / "meta/tasks.jsonl", jsonl([{"task_index": i, "task": t} for i, t in enumerate(tasks)]))
    atomic_write_text(root / "meta/episodes_stats.jsonl", jsonl(ep_stats))


def expected_from_lerobot(root: Path, out_npz: Path, side_python: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(side_python), str(REPO / "tools/lerobot_interop.py"), "convert21", str(root), tmp, str(out_npz)]
        subprocess.run(cmd, check=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", nargs="?", default=str(REPO / "tests/fixtures/lerobot"))
    p.add_argument("--side-python", default=str(REPO / ".venv-lerobot/bin/python"),
                   help="python of the side venv with lerobot (tools/setup_lerobot_venv.sh)")
    args = p.parse_args(argv)
    out = Path(args.out_dir)
    build(out / "v21")
    side = Path(args.side_python)
    if not side.exists():
        print(f"built {out / 'v21'}; no side venv at {side}: expected frames not generated "
              "(run tools/setup_lerobot_venv.sh first)", file=sys.stderr)
        return 1
    expected_from_lerobot(out / "v21", out / "v21_frames.npz", side)
    print(f"built {out / 'v21'} and {out / 'v21_frames.npz'} (frames decoded by LeRobot)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
