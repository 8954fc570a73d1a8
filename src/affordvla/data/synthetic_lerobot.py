"""Write generated table-top scenes as a LeRobot v3.0 dataset (with mask PNGs and mask columns).

One scene per episode; within an episode the gripper state follows the scripted expert's actions,
frames repeat the scene's rendering. Used by tests and the loader benchmark to get LeRobot data
of any size without a simulator.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from affordvla.data.lerobot import LeRobotWriter, add_string_columns
from affordvla.data.synthetic import SyntheticAffordanceDataset

LIBERO_CAMERAS = {"primary": "observation.images.image", "wrist": "observation.images.wrist_image"}


def write_synthetic_lerobot(
    root: str | Path,
    *,
    episode_lengths: tuple[int, ...] = (5, 7, 4),
    image_size: int = 32,
    cameras: dict[str, str] = LIBERO_CAMERAS,
    codec: str = "h264",
    fps: int = 10,
    masks: bool = True,
    seed: int = 0,
    task_prefix: str = "",
) -> Path:
    """Write the dataset to ``root``; mask PNGs under ``root/affordance_masks/<view>/...`` and the
    columns ``affordance_mask.<view>`` when ``masks``. Returns ``root``."""
    root = Path(root)
    views = list(cameras)
    ds = SyntheticAffordanceDataset(num_samples=len(episode_lengths), image_size=image_size, num_views=len(views), seed=seed)
    features = {
        "observation.state": {"dtype": "float32", "shape": [ds.state_dim], "names": None},
        "action": {"dtype": "float32", "shape": [ds.action_dim], "names": None},
        **{cameras[v]: {"dtype": "video", "shape": [image_size, image_size, 3], "names": ["height", "width", "channels"]} for v in views},
    }
    rng = np.random.default_rng(seed)
    writer = LeRobotWriter(root, fps=fps, features=features, video_codec=codec)
    columns: dict[str, list[str]] = {f"affordance_mask.{v}": [] for v in views}
    for e, n in enumerate(episode_lengths):
        item = ds[e]
        state = item["state"].numpy().copy()
        for f in range(n):
            action = item["actions"][min(f, ds.chunk_size - 1)].numpy().copy()
            action[:3] += rng.normal(0, 0.01, 3).astype(np.float32)
            frame = {"observation.state": state.copy(), "action": action, "task": task_prefix + item["instruction"]}
            for v, view in enumerate(views):
                frame[cameras[view]] = item["images"][v].permute(1, 2, 0).numpy()
                if masks:
                    rel = f"{view}/episode_{e:06d}/frame_{f:06d}.png"
                    path = root / "affordance_masks" / rel
                    path.parent.mkdir(parents=True, exist_ok=True)
                    Image.fromarray((item["masks"][v].numpy() * 255).astype(np.uint8)).save(path)
                    columns[f"affordance_mask.{view}"].append(rel)
            writer.add_frame(frame)
            state[:3] = np.clip(state[:3] + 0.25 * action[:3], -1.0, 1.0)
        writer.save_episode()
    writer.finalize()
    if masks:
        add_string_columns(root, columns)
    return root
