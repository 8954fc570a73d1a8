"""Seeded synthetic table-top data for Afford-VLA: learning on it is measurable without a robot.

Conventions (all views, masks, state and actions):

* Scene / image coordinates are in ``[-1, 1]``: ``x`` grows to the right (image columns),
  ``y`` grows downwards (image rows), so pixel ``(row i, col j)`` of an ``S x S`` primary view
  has its centre at ``x = (j + 0.5) / S * 2 - 1``, ``y = (i + 0.5) / S * 2 - 1``. A pixel is
  covered by a shape iff its centre lies inside the shape.
* Gripper height ``z`` is in ``[0, 1]`` (0 = table).

Every item is a pure function of ``(seed, index)``: three independent numpy streams seeded by
``[seed, index, k]`` draw the scene (k=0), the episode end (k=1) and the rendering noise (k=2),
so access order, workers and ``episode_end_prob`` do not change a scene.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from affordvla.segmenters.color import PALETTE, ColorPromptSegmenter

SHAPES: tuple[str, ...] = ("square", "circle", "triangle")
TEMPLATES: tuple[str, ...] = (
    "pick up the {color} {shape}",
    "grasp the {color} {shape}",
    "move to the {color} {shape}",
)
#: Table colour before the per-sample tint (RGB).
TABLE_COLOR: tuple[int, int, int] = (150, 140, 125)
#: Flat colour of the gripper marker in the primary view (RGB).
GRIPPER_COLOR: tuple[int, int, int] = (70, 70, 70)
#: Zoom of the wrist view (view 1); view k >= 2 uses ``EXTRA_ZOOM_BASE ** (k - 1)`` (1.5x, 2.25x, ...).
WRIST_ZOOM = 2.0
EXTRA_ZOOM_BASE = 1.5
#: Scripted expert: per-step delta = clip((goal - pos) * GAIN, -MAX_STEP, MAX_STEP); action = delta / MAX_STEP.
GAIN = 0.5
MAX_STEP = 0.25
#: The expert closes the gripper (command +1, latched) once within this distance of the goal.
CLOSE_DISTANCE = 0.1
#: Object half-size range in scene units (full size 12-20 % of the image side).
HALF_SIZE_RANGE = (0.12, 0.20)
MAX_OBJECTS = 8

_TABLE_TINT = 8  # per-sample table tint, +- per channel
_OBJECT_TINT = 6  # per-object colour jitter, +- per channel
_NOISE = 6  # per-pixel texture, +- per channel


@dataclass(frozen=True)
class SceneObject:
    """One object: palette colour, shape, bounding-box centre ``(x, y)`` and half-size."""

    color: str
    shape: str
    center: tuple[float, float]
    half_size: float

    @property
    def centroid(self) -> tuple[float, float]:
        """Area centroid ``(x, y)``; for the (apex-up) triangle it lies ``half_size / 3`` below the box centre."""
        cx, cy = self.center
        return (cx, cy + self.half_size / 3.0) if self.shape == "triangle" else (cx, cy)

    def covers(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bool array (broadcast of ``x``, ``y``): which points lie inside the shape."""
        dx, dy = x - self.center[0], y - self.center[1]
        r = self.half_size
        if self.shape == "square":
            return (np.abs(dx) <= r) & (np.abs(dy) <= r)
        if self.shape == "circle":
            return dx * dx + dy * dy <= r * r
        if self.shape == "triangle":  # apex (0, -r), base y = +r from x = -r to x = +r
            return (dy <= r) & (np.abs(dx) <= (dy + r) / 2.0)
        raise ValueError(f"unknown shape {self.shape!r}")


@dataclass(frozen=True)
class Scene:
    """Privileged description of one sample (for debugging / evaluation, not model input)."""

    objects: tuple[SceneObject, ...]
    target: int
    instruction: str
    gripper: np.ndarray  # float64 [3]: x, y, z
    gripper_open: bool

    @property
    def target_object(self) -> SceneObject:
        return self.objects[self.target]


def expert_actions(start: np.ndarray, goal_xy: tuple[float, float], chunk_size: int, action_dim: int) -> np.ndarray:
    """Scripted reach towards ``(goal_x, goal_y, 0)`` from ``start`` ``[3]``.

    Returns float32 ``[chunk_size, action_dim]``: dims 0..2 the clipped xyz deltas divided by
    ``MAX_STEP`` (so in [-1, 1]), dims 3..action_dim-2 zero (rotations), last dim the gripper
    command (-1 open, +1 close once within ``CLOSE_DISTANCE`` of the goal, then kept closed).
    """
    goal = np.array([goal_xy[0], goal_xy[1], 0.0])
    pos = np.asarray(start, dtype=np.float64).copy()
    actions = np.zeros((chunk_size, action_dim), dtype=np.float32)
    closed = False
    for t in range(chunk_size):
        delta = np.clip((goal - pos) * GAIN, -MAX_STEP, MAX_STEP)
        pos = pos + delta
        closed = closed or bool(np.linalg.norm(goal - pos) < CLOSE_DISTANCE)
        actions[t, :3] = delta / MAX_STEP
        actions[t, -1] = 1.0 if closed else -1.0
    return actions


class SyntheticAffordanceDataset(Dataset):
    """Top-down table-top scenes with a named target object, a gripper and a scripted expert.

    Item (``V = num_views``, ``S = image_size``, ``H = chunk_size``)::

        images          uint8   [V, 3, S, S]  view 0 full scene (with gripper marker), view 1 a
                                              2x crop centred on the gripper, view k>=2 a
                                              1.5**(k-1)x crop centred on the gripper
                                              (outside the table: plain table colour)
        instruction     str                   e.g. "grasp the red square"
        state           float32 [state_dim]   gx, gy, gz, gripper_open (1/0), zeros
        actions         float32 [H, action_dim] see :func:`expert_actions`
        action_mask     bool    [H]           False past the episode end (actions there repeat
                                              the last valid one)
        masks           float32 [V, S, S]     target-object pixels per view, {0, 1}
        external_masks  float32 [V, S, S]     :class:`ColorPromptSegmenter` on each rendered view
        mask_valid      bool    [V]           all True
        index           int64   []

    With ``num_objects >= 3`` the scene always holds a distractor of the target's colour (other
    shape) and one of the target's shape (other colour); with 2 objects the distractor shares
    one of the two. All (colour, shape) pairs in a scene are distinct and objects do not overlap.

    ``object_size``: (min, max) size of an object as a fraction of the image side.
    """

    has_masks = True

    def __init__(
        self,
        *,
        num_samples: int,
        image_size: int = 64,
        num_views: int = 2,
        chunk_size: int = 8,
        action_dim: int = 7,
        state_dim: int = 8,
        num_objects: int = 3,
        episode_end_prob: float = 0.1,
        object_size: tuple[float, float] = HALF_SIZE_RANGE,
        seed: int = 0,
    ) -> None:
        for name, value, least, why in (
            ("num_samples", num_samples, 0, ""),
            ("image_size", image_size, 8, ""),
            ("num_views", num_views, 1, ""),
            ("chunk_size", chunk_size, 1, ""),
            ("action_dim", action_dim, 4, " (xyz deltas + gripper)"),
            ("state_dim", state_dim, 4, " (xyz + gripper_open)"),
            ("seed", seed, 0, ""),
        ):
            if value < least:
                raise ValueError(f"{name} must be >= {least}{why}, got {value}")
        if not 1 <= num_objects <= MAX_OBJECTS:
            raise ValueError(f"num_objects must be in [1, {MAX_OBJECTS}], got {num_objects}")
        if not 0.0 <= episode_end_prob <= 1.0:
            raise ValueError(f"episode_end_prob must be in [0, 1], got {episode_end_prob}")
        lo, hi = (float(v) for v in object_size)
        if not 0.02 <= lo <= hi <= 0.35:
            raise ValueError(f"object_size={list(object_size)} must satisfy 0.02 <= min <= max <= 0.35 (fraction of the image side)")
        self.object_size = (lo, hi)
        self.num_samples = int(num_samples)
        self.image_size = int(image_size)
        self.num_views = int(num_views)
        self._chunk_size = int(chunk_size)
        self._action_dim = int(action_dim)
        self._state_dim = int(state_dim)
        self.num_objects = int(num_objects)
        self.episode_end_prob = float(episode_end_prob)
        self.seed = int(seed)
        self.segmenter = ColorPromptSegmenter()
        self._zooms = tuple(
            1.0 if v == 0 else WRIST_ZOOM if v == 1 else EXTRA_ZOOM_BASE ** (v - 1) for v in range(self.num_views)
        )
        self._view_names = tuple(
            "primary" if v == 0 else "wrist" if v == 1 else f"crop_x{self._zooms[v]:g}" for v in range(self.num_views)
        )
        self._stats: dict[str, dict[str, np.ndarray]] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def view_names(self) -> tuple[str, ...]:
        """``("primary", "wrist", "crop_x1.5", "crop_x2.25", ...)``, length ``num_views``."""
        return self._view_names

    @property
    def view_zooms(self) -> tuple[float, ...]:
        return self._zooms

    @property
    def chunk_size(self) -> int:
        return self._chunk_size

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def state_dim(self) -> int:
        return self._state_dim

    def __len__(self) -> int:
        return self.num_samples

    # ------------------------------------------------------------------ generation
    def _check_index(self, index: int) -> int:
        index = operator.index(index)
        if index < 0:
            index += self.num_samples
        if not 0 <= index < self.num_samples:
            raise IndexError(f"index {index} out of range for {self.num_samples} samples")
        return index

    def scene(self, index: int) -> Scene:
        """The privileged scene description of sample ``index``."""
        index = self._check_index(index)
        rng = np.random.default_rng([self.seed, index, 0])
        colors = list(PALETTE)
        target_color = colors[rng.integers(len(colors))]
        target_shape = SHAPES[rng.integers(len(SHAPES))]
        combos = [(target_color, target_shape)]
        other_shapes = [s for s in SHAPES if s != target_shape]
        other_colors = [c for c in colors if c != target_color]
        if self.num_objects >= 2:
            same_color = (target_color, other_shapes[rng.integers(len(other_shapes))])
            same_shape = (other_colors[rng.integers(len(other_colors))], target_shape)
            if self.num_objects >= 3:
                combos += [same_color, same_shape]
            else:
                combos.append(same_color if rng.random() < 0.5 else same_shape)
        rest = [(c, s) for c in colors for s in SHAPES if (c, s) not in combos]
        for k in rng.permutation(len(rest))[: self.num_objects - len(combos)]:
            combos.append(rest[k])
        order = rng.permutation(len(combos))  # so the target is not always placed / listed first
        combos = [combos[k] for k in order]
        target = int(np.flatnonzero(order == 0)[0])

        centers, half_sizes = self._place(rng, len(combos), self.object_size)
        objects = tuple(
            SceneObject(color=c, shape=s, center=(float(centers[k, 0]), float(centers[k, 1])), half_size=float(half_sizes[k]))
            for k, (c, s) in enumerate(combos)
        )
        template = TEMPLATES[rng.integers(len(TEMPLATES))]
        gripper = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(0.0, 1.0)])
        gripper_open = bool(rng.random() < 0.8)
        return Scene(
            objects=objects,
            target=target,
            instruction=template.format(color=target_color, shape=target_shape),
            gripper=gripper,
            gripper_open=gripper_open,
        )

    @staticmethod
    def _place(rng: np.random.Generator, n: int, size_range: tuple[float, float] = HALF_SIZE_RANGE) -> tuple[np.ndarray, np.ndarray]:
        """Non-overlapping centres ``[n, 2]`` and half-sizes ``[n]`` (rejection sampling on circumcircles)."""
        margin = 0.03
        for _ in range(100):
            half = rng.uniform(*size_range, size=n)
            centers = np.zeros((n, 2))
            ok = True
            for k in range(n):
                lim = 1.0 - half[k] - margin
                cand = rng.uniform(-lim, lim, size=(64, 2))
                if k:
                    dist = np.linalg.norm(cand[:, None, :] - centers[None, :k], axis=-1)
                    free = np.all(dist > np.sqrt(2.0) * (half[k] + half[:k]) + margin, axis=1)
                else:
                    free = np.ones(len(cand), dtype=bool)
                if not free.any():
                    ok = False
                    break
                centers[k] = cand[np.argmax(free)]
            if ok:
                return centers, half
        raise RuntimeError(f"could not place {n} non-overlapping objects")

    def _episode_length(self, index: int) -> int:
        """Number of valid steps in the chunk (``chunk_size`` unless the episode ends inside it)."""
        rng = np.random.default_rng([self.seed, index, 1])
        if self._chunk_size >= 2 and rng.random() < self.episode_end_prob:
            return int(rng.integers(1, self._chunk_size))
        return self._chunk_size

    def _state_actions(self, index: int, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        state = np.zeros(self._state_dim, dtype=np.float32)
        state[:3] = scene.gripper
        state[3] = 1.0 if scene.gripper_open else 0.0
        actions = expert_actions(scene.gripper, scene.target_object.centroid, self._chunk_size, self._action_dim)
        valid = self._episode_length(index)
        action_mask = np.zeros(self._chunk_size, dtype=bool)
        action_mask[:valid] = True
        actions[valid:] = actions[valid - 1]
        return state, actions, action_mask

    def _render(self, index: int, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """Images uint8 ``[V, S, S, 3]`` and target masks float32 ``[V, S, S]``."""
        s = self.image_size
        rng = np.random.default_rng([self.seed, index, 2])
        table = np.asarray(TABLE_COLOR, dtype=np.int16) + rng.integers(-_TABLE_TINT, _TABLE_TINT + 1, size=3)
        obj_rgb = [
            np.asarray(PALETTE[o.color], dtype=np.int16) + rng.integers(-_OBJECT_TINT, _OBJECT_TINT + 1, size=3)
            for o in scene.objects
        ]
        noise = rng.integers(-_NOISE, _NOISE + 1, size=(s, s, 3)).astype(np.int16)  # texture in table pixels
        u = (np.arange(s) + 0.5) / s * 2.0 - 1.0
        gx, gy, gz = scene.gripper
        images = np.empty((self.num_views, s, s, 3), dtype=np.uint8)
        masks = np.zeros((self.num_views, s, s), dtype=np.float32)
        for v, zoom in enumerate(self._zooms):
            cx, cy = (0.0, 0.0) if v == 0 else (gx, gy)
            x = np.broadcast_to(cx + u[None, :] / zoom, (s, s))
            y = np.broadcast_to(cy + u[:, None] / zoom, (s, s))
            inside = (x >= -1.0) & (x < 1.0) & (y >= -1.0) & (y < 1.0)
            col = np.clip(((x + 1.0) * 0.5 * s).astype(np.int64), 0, s - 1)
            row = np.clip(((y + 1.0) * 0.5 * s).astype(np.int64), 0, s - 1)
            tex = noise[row, col]
            img = np.where(inside[..., None], table + tex, table)
            for k, obj in enumerate(scene.objects):
                cover = obj.covers(x, y)
                img[cover] = obj_rgb[k] + tex[cover]
                if k == scene.target:
                    masks[v] = cover
            if v == 0:  # gripper marker: a cross, arm length growing with height, 1 px thick
                arm, half_t = 0.05 + 0.06 * gz, 1.0 / s
                dx, dy = np.abs(x - gx), np.abs(y - gy)
                marker = ((dx <= half_t) & (dy <= arm)) | ((dy <= half_t) & (dx <= arm))
                img[marker] = GRIPPER_COLOR
            images[v] = np.clip(img, 0, 255)
        return images, masks

    def __getitem__(self, index: int) -> dict:
        index = self._check_index(index)
        scene = self.scene(index)
        images, masks = self._render(index, scene)
        external = np.stack([self.segmenter(img, scene.instruction) for img in images])
        state, actions, action_mask = self._state_actions(index, scene)
        return {
            "images": torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))),
            "instruction": scene.instruction,
            "state": torch.from_numpy(state),
            "actions": torch.from_numpy(actions),
            "action_mask": torch.from_numpy(action_mask),
            "masks": torch.from_numpy(masks),
            "external_masks": torch.from_numpy(external),
            "mask_valid": torch.ones(self.num_views, dtype=torch.bool),
            "index": torch.tensor(index, dtype=torch.int64),
        }

    # ------------------------------------------------------------------ statistics
    def _compute_stats(self) -> dict[str, dict[str, np.ndarray]]:
        if self._stats is None:
            n = min(self.num_samples, 512)
            if n == 0:
                raise ValueError("cannot compute statistics of an empty dataset")
            states, actions = [], []
            for i in range(n):  # no rendering needed: scene + expert only
                state, act, mask = self._state_actions(i, self.scene(i))
                states.append(state)
                actions.append(act[mask])
            self._stats = {"state": _summary(np.stack(states)), "action": _summary(np.concatenate(actions))}
        return self._stats

    def action_stats(self) -> dict[str, np.ndarray]:
        """min / max / mean / std (float32 ``[action_dim]``) over the valid steps of the first min(N, 512) samples."""
        return {k: v.copy() for k, v in self._compute_stats()["action"].items()}

    def state_stats(self) -> dict[str, np.ndarray]:
        """min / max / mean / std (float32 ``[state_dim]``) over the first min(N, 512) samples; constant dims have std 0."""
        return {k: v.copy() for k, v in self._compute_stats()["state"].items()}


def _summary(x: np.ndarray) -> dict[str, np.ndarray]:
    x = x.astype(np.float64)
    return {
        "min": x.min(0).astype(np.float32),
        "max": x.max(0).astype(np.float32),
        "mean": x.mean(0).astype(np.float32),
        "std": x.std(0).astype(np.float32),
    }
