#!/usr/bin/env python
"""Interoperability helper around the REAL LeRobot (run it with the side venv's python).

    .venv-lerobot/bin/python tools/lerobot_interop.py write ROOT        # LeRobot's own writer
    .venv-lerobot/bin/python tools/lerobot_interop.py dump ROOT OUT.npz  # LeRobot's own loader
    .venv-lerobot/bin/python tools/lerobot_interop.py convert21 SRC WORK OUT.npz  # v2.1 -> v3.0 (LeRobot's
                                                              # converter, on a copy) + dump
    .venv-lerobot/bin/python tools/lerobot_interop.py info ROOT          # metadata summary (JSON)

`write` builds a small deterministic dataset (3 episodes of 6/9/12 frames, two 48x64 camera views
stored as video, an 8-dim float32 state, a 7-dim action, one task string per episode) with
`LeRobotDataset.create(..., use_videos=True)` + `add_frame` + `save_episode` + `finalize`.
`write --layout libero` writes the same frames in the hub's LeRobot LIBERO layout (cameras
`observation.images.image` / `observation.images.wrist_image`, 64x64, a Panda, 20 fps, LIBERO
instructions), the layout `experiment=libero_spatial_cpu` trains from.

`dump` loads ROOT with `LeRobotDataset` and saves, for every frame in global row order, the decoded
camera images as uint8 HWC (`<key>` -> [N, H, W, 3]), every numeric feature, `episode_index`,
`frame_index`, `timestamp`, `task` (strings) and every string feature declared in info.json.
The frames LeRobot returns are float32 CHW in [0, 1] computed as uint8 / 255, so rounding
`x * 255` recovers the decoder's uint8 output exactly.

This file is never imported by affordvla (the training venv cannot hold lerobot); the tests run it
as a subprocess with the side venv's interpreter. Everything runs offline (HF_HUB_OFFLINE=1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np

FPS = 10
H, W = 48, 64
EPISODE_LENGTHS = (6, 9, 12)
TASKS = ("pick up the red block", "push the green cube to the left", "open the top drawer")
CAMERAS = ("observation.images.front", "observation.images.wrist")
#: ``write --layout``: repo id, cameras, frame size, fps, robot and task texts
LAYOUTS = {
    "generic": dict(repo_id="affordvla/interop_fixture", cameras=CAMERAS, size=(H, W), fps=FPS,
                    robot_type="synthetic_arm", tasks=TASKS),
    "libero": dict(repo_id="affordvla/libero_layout_fixture",
                   cameras=("observation.images.image", "observation.images.wrist_image"), size=(64, 64), fps=20,
                   robot_type="panda",
                   tasks=("pick up the red bowl and place it on the plate",
                          "pick up the green box and place it in the basket",
                          "pick up the red bowl next to the plate and place it on the plate")),
}


def synthetic_frame(camera: int, episode: int, frame: int, h: int = H, w: int = W) -> np.ndarray:
    """A deterministic uint8 HWC frame: a smooth background and two coloured squares that move."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[..., 0] = (40 + 60 * xx / max(w - 1, 1) + 20 * camera).astype(np.uint8)
    img[..., 1] = ((30 + 50 * yy / max(h - 1, 1) + 15 * episode) % 256).astype(np.uint8)
    img[..., 2] = (90 + 30 * camera) % 256
    side = 12
    x0 = (4 + 3 * frame + 7 * episode + 11 * camera) % (w - side)
    y0 = (6 + 2 * frame + 5 * camera) % (h - side)
    img[y0 : y0 + side, x0 : x0 + side] = (230, (40 + 60 * episode) % 256, (30 + 80 * camera) % 256)
    x1 = (w - side - 2 * frame - 5 * episode) % (w - side)
    y1 = (h - side - 1 - frame) % (h - side)
    img[y1 : y1 + side // 2, x1 : x1 + side // 2] = (20, 200, (240 - 50 * camera) % 256)
    return img


def synthetic_vectors(episode: int, frame: int) -> tuple[np.ndarray, np.ndarray]:
    t = frame / FPS
    state = np.array([np.sin(t + k + episode) for k in range(8)], dtype=np.float32)
    action = np.array([np.cos(0.5 * t + k - episode) for k in range(7)], dtype=np.float32)
    return state, action


def cmd_write(args: argparse.Namespace) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    layout = LAYOUTS[args.layout]
    h, w = layout["size"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [f"q{i}" for i in range(8)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    for cam in layout["cameras"]:
        features[cam] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(
        repo_id=layout["repo_id"],
        fps=layout["fps"],
        features=features,
        root=args.root,
        robot_type=layout["robot_type"],
        use_videos=True,
        vcodec=args.vcodec,
    )
    for ep, length in enumerate(EPISODE_LENGTHS):
        for f in range(length):
            state, action = synthetic_vectors(ep, f)
            frame = {"observation.state": state, "action": action, "task": layout["tasks"][ep]}
            for c, cam in enumerate(layout["cameras"]):
                frame[cam] = synthetic_frame(c, ep, f, h, w)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    print(f"wrote {args.root}: {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames")


def cmd_dump(args: argparse.Namespace) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="local/dataset", root=args.root, video_backend=args.backend)
    feats = ds.meta.features
    out: dict[str, list] = {}
    for i in range(len(ds)):
        item = ds[i]
        for key, value in item.items():
            ft = feats.get(key)
            if key == "task" or (ft is not None and ft["dtype"] == "string"):
                out.setdefault(key, []).append(str(value))
            elif ft is not None and ft["dtype"] in ("video", "image"):
                arr = value.detach().cpu().numpy()  # float32 CHW in [0, 1]
                img = np.clip(np.rint(arr * 255.0), 0, 255).astype(np.uint8).transpose(1, 2, 0)
                out.setdefault(key, []).append(img)
            elif ft is not None:
                out.setdefault(key, []).append(np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value))
    arrays = {}
    for key, values in out.items():
        if isinstance(values[0], str):
            arrays[key] = np.array(values, dtype=np.str_)
        else:
            arrays[key] = np.stack(values)
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.{os.getpid()}.tmp")  # atomic: write aside, then rename
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, out_path)
    summary = {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()}
    print(json.dumps({"frames": len(ds), "episodes": ds.meta.total_episodes, "backend": ds.video_backend,
                      "arrays": summary}))


def cmd_convert21(args: argparse.Namespace) -> None:
    """Convert a v2.1 dataset with LeRobot's own converter (in a scratch copy) and dump the result."""
    import shutil

    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset

    work = Path(args.workdir)
    repo_id = "local/v21"
    dst = work / repo_id
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(args.src, dst)
    convert_dataset(repo_id=repo_id, root=str(work), push_to_hub=False)
    cmd_dump(argparse.Namespace(root=str(dst), out=args.out, backend=args.backend))


def cmd_info(args: argparse.Namespace) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id="local/dataset", root=args.root)
    eps = meta.episodes.to_pandas()
    print(json.dumps({
        "info": meta.info,
        "tasks": {str(k): int(v) for k, v in meta.tasks["task_index"].items()},
        "episode_columns": list(eps.columns),
        "episodes": json.loads(eps.to_json(orient="records")),
    }, indent=1, default=str))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write", help="write a small dataset with LeRobot's own writer")
    w.add_argument("root")
    w.add_argument("--vcodec", default="libsvtav1")
    w.add_argument("--layout", choices=sorted(LAYOUTS), default="generic",
                   help="generic (front / wrist cameras) or libero (the hub's LeRobot LIBERO keys)")
    d = sub.add_parser("dump", help="load ROOT with LeRobotDataset and save every frame to OUT.npz")
    d.add_argument("root")
    d.add_argument("out")
    d.add_argument("--backend", default=None, help="torchcodec (LeRobot's default here) or pyav")
    c = sub.add_parser("convert21", help="convert a v2.1 dataset to v3.0 with LeRobot's converter, then dump it")
    c.add_argument("src")
    c.add_argument("workdir", help="scratch folder (the converted copy lands in WORKDIR/local/v21)")
    c.add_argument("out")
    c.add_argument("--backend", default=None)
    i = sub.add_parser("info", help="print LeRobot's view of the metadata as JSON")
    i.add_argument("root")
    args = p.parse_args(argv)
    {"write": cmd_write, "dump": cmd_dump, "convert21": cmd_convert21, "info": cmd_info}[args.cmd](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
