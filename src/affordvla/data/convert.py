"""``python -m affordvla.convert src=DIR out=DIR [key=value ...]``: folders of episodes -> LeRobot v3.0.

Input layout (one folder per episode, sorted by name; e.g. the per-step image + HDF5 layout)::

    SRC/<episode>/
        data.hdf5 | data.npz     arrays  state [T, S], action [T, D]   (names: state_key / action_key)
                                 optional string  task / language_instruction (dataset or attribute)
        images/<camera>/*.png    one image per step, sorted by name (or .jpg)
        task.txt                 optional: the instruction (wins over the data file)

Every camera folder becomes a video feature ``observation.images.<camera>``; ``state_key`` and
``action_key`` become ``observation.state`` and ``action``. Every episode is checked before anything
is written (step counts agree across arrays and cameras, no NaN/inf, images of one camera share a
size), and the output is written to a temporary folder that replaces ``out`` only when complete.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from affordvla import cli
from affordvla.errors import InputError
from affordvla.utils.io import atomic_folder

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class ConvertConfig:
    src: str = cli.option(help="folder of episode folders (layout above)")
    out: str = cli.option(help="the LeRobot v3.0 dataset folder to write")
    fps: int = cli.option(10, "frames per second of the episodes")
    codec: str = cli.option("av1", "video codec", choices=("av1", "h264"))
    state_key: str = cli.option("state", "name of the state array in data.hdf5 / data.npz")
    action_key: str = cli.option("action", "name of the action array in data.hdf5 / data.npz")
    robot_type: str = cli.option("unknown", "meta/info.json robot_type")
    task: str = cli.option("", "instruction for episodes that carry none")
    overwrite: bool = cli.option(False, "replace an existing out folder")


@dataclass
class EpisodeFolder:
    path: Path
    state: np.ndarray
    action: np.ndarray
    task: str
    images: dict[str, list[Path]]


def _as_str(raw) -> str:
    """A string stored as str, bytes, or a (0-d or 1-element) array of either."""
    if isinstance(raw, np.ndarray):
        raw = raw.reshape(-1)[0]
    return raw.decode() if isinstance(raw, bytes) else str(raw)


def _read_arrays(folder: Path, cfg: ConvertConfig) -> tuple[np.ndarray, np.ndarray, str]:
    h5, npz = folder / "data.hdf5", folder / "data.npz"
    task = ""
    if h5.is_file():
        import h5py

        with h5py.File(h5, "r") as f:
            missing = [k for k in (cfg.state_key, cfg.action_key) if k not in f]
            if missing:
                raise InputError(f"{h5}: no datasets {missing} (has {sorted(f.keys())}); set state_key=/action_key=")
            state, action = np.asarray(f[cfg.state_key]), np.asarray(f[cfg.action_key])
            for k in ("task", "language_instruction"):
                raw = f[k][()] if k in f else f.attrs.get(k)
                if raw is not None:
                    task = _as_str(raw)
                    break
        source = h5
    elif npz.is_file():
        with np.load(npz, allow_pickle=False) as f:
            missing = [k for k in (cfg.state_key, cfg.action_key) if k not in f]
            if missing:
                raise InputError(f"{npz}: no arrays {missing} (has {sorted(f.files)}); set state_key=/action_key=")
            state, action = f[cfg.state_key], f[cfg.action_key]
            for k in ("task", "language_instruction"):
                if k in f:
                    task = _as_str(f[k])
                    break
        source = npz
    else:
        raise InputError(f"{folder}: no data.hdf5 or data.npz")
    for name, arr in (("state", state), ("action", action)):
        if arr.ndim != 2:
            raise InputError(f"{source}: {name} must be [T, D], got shape {arr.shape}")
        bad = np.flatnonzero(~np.isfinite(arr.astype(np.float64)).all(axis=1))
        if len(bad):
            raise InputError(f"{source}: {name} has NaN/inf at steps {bad[:10].tolist()}")
    if len(state) != len(action):
        raise InputError(f"{source}: {len(state)} states but {len(action)} actions")
    if len(state) == 0:
        raise InputError(f"{source}: the episode is empty")
    if (folder / "task.txt").is_file():
        task = (folder / "task.txt").read_text().strip()
    return state.astype(np.float32), action.astype(np.float32), task


def scan(cfg: ConvertConfig) -> list[EpisodeFolder]:
    """Read and check every episode folder; nothing is written."""
    src = Path(cfg.src)
    if not src.is_dir():
        raise InputError(f"src={cfg.src!r} is not a directory")
    folders = sorted(p for p in src.iterdir() if p.is_dir())
    if not folders:
        raise InputError(f"{src}: no episode folders")
    episodes: list[EpisodeFolder] = []
    cameras: list[str] | None = None
    dims: tuple[int, int] | None = None
    for folder in folders:
        state, action, task = _read_arrays(folder, cfg)
        task = task or cfg.task
        if not task:
            raise InputError(f"{folder}: no instruction (task.txt, a task dataset, or task=... on the command line)")
        img_root = folder / "images"
        cams = sorted(p.name for p in img_root.iterdir() if p.is_dir()) if img_root.is_dir() else []
        if not cams:
            raise InputError(f"{folder}: no images/<camera>/ folders")
        if cameras is None:
            cameras = cams
        elif cams != cameras:
            raise InputError(f"{folder}: cameras {cams} differ from the first episode's {cameras}")
        if dims is None:
            dims = (state.shape[1], action.shape[1])
        elif (state.shape[1], action.shape[1]) != dims:
            raise InputError(f"{folder}: state/action dims {(state.shape[1], action.shape[1])} differ from the first episode's {dims}")
        images = {}
        for cam in cams:
            files = sorted(p for p in (img_root / cam).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if len(files) != len(state):
                raise InputError(f"{img_root / cam}: {len(files)} images but {len(state)} steps")
            images[cam] = files
        episodes.append(EpisodeFolder(folder, state, action, task, images))
    return episodes


def convert(cfg: ConvertConfig) -> Path:
    # lazy: data.lerobot imports av and pyarrow (+0.1 s), over 40% of `convert --help` (0.24 s)
    from affordvla.data.lerobot import LeRobotWriter

    episodes = scan(cfg)
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise InputError(f"out={cfg.out!r} exists; pass overwrite=true to replace it")
    first = episodes[0]
    sizes = {}
    for cam, files in first.images.items():
        with Image.open(files[0]) as im:
            sizes[cam] = (im.height, im.width)
    features = {
        "observation.state": {"dtype": "float32", "shape": [first.state.shape[1]], "names": None},
        "action": {"dtype": "float32", "shape": [first.action.shape[1]], "names": None},
        **{f"observation.images.{cam}": {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
           for cam, (h, w) in sizes.items()},
    }
    # written in a fresh scratch folder beside ``out``; the old dataset is kept aside until the new one is in place
    with atomic_folder(out, unique=True) as dest:
        from tqdm import tqdm

        writer = LeRobotWriter(dest, fps=cfg.fps, features=features, robot_type=cfg.robot_type, video_codec=cfg.codec)
        for ep in tqdm(episodes, desc="convert", unit="episode"):
            for t in range(len(ep.state)):
                frame = {"observation.state": ep.state[t], "action": ep.action[t], "task": ep.task}
                for cam, files in ep.images.items():
                    with Image.open(files[t]) as im:
                        arr = np.asarray(im.convert("RGB"))
                    if arr.shape[:2] != sizes[cam]:
                        raise InputError(f"{files[t]}: {arr.shape[0]}x{arr.shape[1]} but camera {cam!r} is {sizes[cam][0]}x{sizes[cam][1]}")
                    frame[f"observation.images.{cam}"] = arr
                writer.add_frame(frame)
            writer.save_episode()
        writer.finalize()
    return out


def _convert(cfg: ConvertConfig) -> int:
    if cfg.fps < 1:
        raise InputError(f"fps={cfg.fps}: must be >= 1")
    out = convert(cfg)
    print(f"[affordvla] wrote LeRobot v3.0 dataset {out}")
    return 0


COMMAND = cli.Command("convert", ConvertConfig, __doc__, body=_convert)
main = COMMAND.main


if __name__ == "__main__":
    sys.exit(main())
