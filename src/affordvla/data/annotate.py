"""Offline affordance-mask annotation of a LeRobot dataset.

    python -m affordvla.annotate dataset=PATH segmenter=NAME [views=primary,wrist | preset=libero]
        [mask_root=DIR] [model_path=DIR] [threshold=X] [label_id=ID] [device=cpu]
        [overwrite=false] [batch_size=16] [progress=true]

For every frame and view the segmenter's binary mask is written as a PNG (mode ``"L"``, 0/255, at
the frame's resolution) under the mask root (default ``<dataset>/affordance_masks``; a relative
``mask_root`` is relative to the dataset root) at
``<view>/episode_{episode:06d}/frame_{frame_index:06d}.png``. The parquet string column
``affordance_mask.<view>`` then holds each frame's path relative to the mask root, and
``meta/affordance.json`` records the mask root, the segmenter and its config, the views, the
time, the frame count and the empty masks per view.

Views: ``preset=libero`` maps ``primary`` / ``wrist`` to LIBERO's camera keys; without a preset
each camera key is a view named by its last dotted component (``observation.images.front`` ->
``front``). ``views=`` picks some of them, or names camera keys, or gives explicit
``view:camera_key`` pairs.

The run is resumable and idempotent: a mask PNG that exists and is valid (readable, single
channel, frame size) is skipped, every file is written atomically, and columns / metadata are
only rewritten when they change, so a re-run with the same segmenter changes nothing (it prints
the summary). ``overwrite=true`` redoes every mask. A different segmenter (or config) than the
one that made the masks already under the mask root is refused unless ``overwrite=true``.

Bad arguments (unknown key, unknown segmenter, missing dataset or camera key, a segmenter
requirement such as a missing ``model_path``) exit with code 2 before any segmentation work.
"""

from __future__ import annotations

import json
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Optional, Sequence, TextIO

import numpy as np

from affordvla import cli
from affordvla.data.lerobot import DatasetFormatError, LeRobotReader, add_string_columns
from affordvla.errors import ConfigError
from affordvla.segmenters import SEGMENTERS, build_segmenter
from affordvla.segmenters.base import (
    FrameContext,
    Segmenter,
    as_binary_mask,
    mask_relpath,
    probe_mask_png,
    write_mask_png,
)
from affordvla.utils.io import atomic_write_text

DEFAULT_MASK_ROOT = "affordance_masks"
COLUMN_PREFIX = "affordance_mask"
METADATA_PATH = "meta/affordance.json"
MARKER_NAME = ".segmenter.json"
#: Camera-view presets: view name -> camera feature key.
PRESETS: dict[str, dict[str, str]] = {
    "libero": {"primary": "observation.images.image", "wrist": "observation.images.wrist_image"},
}
#: CLI keys forwarded to the segmenter (when set).
SEGMENTER_OPTION_KEYS = ("model_path", "threshold", "label_id", "device")
#: Frames decoded at once (within one episode); segmenter batches are cut from these.
DECODE_CHUNK = 256
_VIEW_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


@dataclass
class AnnotateConfig:
    """Arguments of ``python -m affordvla.annotate`` (``key=value`` each; ``null`` = unset)."""

    dataset: str = cli.option(help="dataset root (LeRobot codebase v3.0; v2.1 datasets must be converted first)")
    segmenter: str = cli.option(help="segmenter name", choices=SEGMENTERS.names)
    views: Optional[str] = cli.option(None, "comma-separated view names, camera keys or view:camera_key pairs "
                                            "(default: every view of the preset / generic map)")
    preset: Optional[str] = cli.option(None, "camera-view preset (default: camera key -> its last dotted component)",
                                       choices=tuple(sorted(PRESETS)))
    mask_root: Optional[str] = cli.option(None, "mask root; relative = relative to the dataset root (default affordance_masks)")
    model_path: Optional[str] = cli.option(None, "segmenter=model: local model folder")
    threshold: Optional[float] = cli.option(None, "segmenter threshold (model: probability, default 0.5; "
                                                  "color_prompt: RGB distance, default 40)")
    label_id: Optional[str] = cli.option(None, "segmenter=model, semantic family: class id or label name")
    device: Optional[str] = cli.option(None, "segmenter=model: torch device (default cpu)")
    overwrite: bool = cli.option(False, "redo every mask, even valid existing ones")
    batch_size: int = cli.option(16, "frames per segmenter call")
    progress: bool = cli.option(True, "show a tqdm progress bar (stderr)")


def parse_args(argv: Sequence[str]) -> AnnotateConfig:
    """``key=value`` arguments -> :class:`AnnotateConfig`; raises :class:`ConfigError`."""
    cfg = cli.parse_config(AnnotateConfig, argv)
    if cfg.batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {cfg.batch_size}")
    return cfg


# ------------------------------------------------------------------------------------ views
def generic_views(camera_keys: Sequence[str]) -> dict[str, str]:
    """Each camera key named by its last dotted component (``observation.images.front`` -> ``front``)."""
    out: dict[str, str] = {}
    for key in camera_keys:
        name = key.rsplit(".", 1)[-1]
        if name in out:
            raise ConfigError(f"camera keys {out[name]!r} and {key!r} both end in {name!r}; "
                                f"name the views explicitly: views={name}:{out[name]},other:{key}")
        out[name] = key
    return out


def resolve_views(views: str | None, preset: str | None, camera_keys: Sequence[str]) -> dict[str, str]:
    """View name -> camera key for this run; every camera key must exist in the dataset."""
    camera_keys = list(camera_keys)
    mapping = dict(PRESETS[preset]) if preset else generic_views(camera_keys)
    if views is None or not views.strip():
        selected = mapping
    else:
        selected = {}
        for entry in (e.strip() for e in views.split(",")):
            if not entry:
                continue
            if ":" in entry:
                name, key = (s.strip() for s in entry.split(":", 1))
            elif entry in mapping:
                name, key = entry, mapping[entry]
            elif entry in camera_keys:
                name, key = entry.rsplit(".", 1)[-1], entry
            else:
                hint = ""
                if not preset and all(k in camera_keys for k in PRESETS["libero"].values()):
                    hint = "; this looks like a LIBERO dataset: add preset=libero"
                raise ConfigError(
                    f"unknown view {entry!r}; views of {'preset ' + preset if preset else 'this dataset'}: "
                    f"{', '.join(mapping) or 'none'} (or a camera key: {', '.join(camera_keys) or 'none'}, "
                    f"or view:camera_key){hint}"
                )
            if name in selected:
                raise ConfigError(f"view {name!r} given twice")
            selected[name] = key
    if not selected:
        raise ConfigError(f"no views to annotate; the dataset's camera keys: {', '.join(camera_keys) or 'none'}")
    for name, key in selected.items():
        if not _VIEW_NAME.match(name):
            raise ConfigError(f"view name {name!r} is not a plain folder name (letters, digits, _ . -)")
        if key not in camera_keys:
            raise ConfigError(f"view {name!r} maps to camera key {key!r}, which the dataset does not have; "
                                f"its camera keys: {', '.join(camera_keys) or 'none'}")
    return selected


def frame_hw(feature: dict) -> tuple[int, int]:
    """``(H, W)`` of a camera feature from its ``shape`` / ``names`` in ``meta/info.json``."""
    shape = [int(s) for s in feature["shape"]]
    names = list(feature.get("names") or [])
    if "height" in names and "width" in names and len(names) == len(shape):
        return shape[names.index("height")], shape[names.index("width")]
    if len(shape) == 3 and shape[0] in (1, 3) and shape[-1] not in (1, 3):
        return shape[1], shape[2]
    return shape[0], shape[1]


# ---------------------------------------------------------------------------------- running
@dataclass
class ViewStats:
    camera_key: str
    frames: int = 0
    written: int = 0
    skipped: int = 0
    empty: int = 0


@dataclass
class AnnotateSummary:
    """What a run did, per view; ``columns_updated`` / ``metadata_updated``: files rewritten."""

    dataset: Path
    mask_root: Path
    segmenter: str
    views: dict[str, ViewStats] = field(default_factory=dict)
    seconds: float = 0.0
    columns_updated: bool = False
    metadata_updated: bool = False

    @property
    def written(self) -> int:
        return sum(v.written for v in self.views.values())

    @property
    def skipped(self) -> int:
        return sum(v.skipped for v in self.views.values())

    def table(self) -> str:
        rows = [("view", "frames", "written", "skipped", "empty masks")]
        total = ViewStats("")
        for name, s in self.views.items():
            rows.append((name, str(s.frames), str(s.written), str(s.skipped), _pct(s.empty, s.frames)))
            total.frames += s.frames
            total.written += s.written
            total.skipped += s.skipped
            total.empty += s.empty
        rows.append(("total", str(total.frames), str(total.written), str(total.skipped), _pct(total.empty, total.frames)))
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = [f"affordance masks of {self.dataset} -> {self.mask_root} (segmenter {self.segmenter})"]
        for k, r in enumerate(rows):
            lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
            if k == 0 or k == len(rows) - 2:
                lines.append("  ".join("-" * w for w in widths))
        lines.append(f"masks written: {total.written}, skipped (already done): {total.skipped}, time: {self.seconds:.1f} s")
        return "\n".join(lines)


def _pct(n: int, d: int) -> str:
    return f"{n} ({100.0 * n / d:.1f}%)" if d else f"{n} (-)"


def _resolve_mask_root(root: Path, mask_root: str | None) -> tuple[Path, str]:
    """Absolute mask root and its record for ``affordance.json`` (relative to ``root`` when inside it)."""
    path = Path(mask_root) if mask_root else Path(DEFAULT_MASK_ROOT)
    path = path.expanduser()
    absolute = (path if path.is_absolute() else root / path).resolve()
    try:
        record = absolute.relative_to(root.resolve()).as_posix()
    except ValueError:
        record = str(absolute)
    return absolute, record


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _open_reader(root: Path):
    if not root.exists():
        raise ConfigError(f"dataset {str(root)!r} does not exist")
    try:
        return LeRobotReader(root)
    except (DatasetFormatError, OSError, ValueError) as exc:
        raise ConfigError(f"dataset {str(root)!r} is not a readable LeRobot dataset: {exc}") from exc


def _has_column(reader: Any, name: str) -> bool:
    try:
        return name in set(reader.columns())
    except Exception:
        return False


def annotate(cfg: AnnotateConfig, *, out: TextIO | None = None) -> AnnotateSummary:
    """Run the annotation described by ``cfg``; prints the summary table to ``out`` (stdout).

    Raises :class:`ConfigError` for bad arguments / unmet requirements before any work.
    """
    out = sys.stdout if out is None else out
    start = time.perf_counter()
    if cfg.segmenter not in SEGMENTERS:
        raise ConfigError(f"unknown segmenter {cfg.segmenter!r}; valid choices: {', '.join(SEGMENTERS.names())}")
    root = Path(cfg.dataset).expanduser()
    reader = _open_reader(root)
    if reader.version != "v3.0":
        raise ConfigError(f"dataset {str(root)!r} is codebase {reader.version}; mask columns can only be added to "
                            f"v3.0 datasets: convert it first (lerobot.datasets.v30.convert_dataset_v21_to_v30)")
    views = resolve_views(cfg.views, cfg.preset, reader.camera_keys)
    sizes = {}
    for view, key in views.items():
        try:
            sizes[view] = frame_hw(reader.features[key])
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise ConfigError(f"camera feature {key!r} has no usable shape in meta/info.json: {exc}") from exc
    options = {k: getattr(cfg, k) for k in SEGMENTER_OPTION_KEYS if getattr(cfg, k) is not None}
    try:
        segmenter: Segmenter = build_segmenter(cfg.segmenter, **options)
    except (ValueError, FileNotFoundError, OSError, TypeError) as exc:
        raise ConfigError(f"segmenter {cfg.segmenter!r}: {exc}") from exc
    seg_config = segmenter.config()
    identity = {"segmenter": cfg.segmenter, "segmenter_config": seg_config}
    mask_root, mask_root_record = _resolve_mask_root(root, cfg.mask_root)

    # The frames: (row, episode, frame_index) in row order.
    n = int(reader.num_frames)
    frame_col = reader.column("frame_index") if _has_column(reader, "frame_index") else None
    plan: list[tuple[int, int, list[int], list[int]]] = []  # (episode, start, rows, frame indices)
    for ep in sorted(reader.episodes, key=lambda e: e.start):
        rows = list(range(int(ep.start), int(ep.start) + int(ep.length)))
        fidx = [int(frame_col[r]) for r in rows] if frame_col is not None else [r - int(ep.start) for r in rows]
        plan.append((int(ep.index), int(ep.start), rows, fidx))

    # Masks made by another segmenter are not silently mixed with this one's.
    for view in views:
        marker = _read_json(mask_root / view / MARKER_NAME)
        if marker is not None and marker != identity and not cfg.overwrite:
            raise ConfigError(
                f"the masks under {mask_root / view} were made by segmenter {marker.get('segmenter')!r} "
                f"({marker.get('segmenter_config')}); this run uses {cfg.segmenter!r} ({seg_config}). "
                f"Pass overwrite=true to redo them, or mask_root=... to keep both"
            )

    summary = AnnotateSummary(dataset=root, mask_root=mask_root, segmenter=cfg.segmenter,
                              views={v: ViewStats(k, frames=n) for v, k in views.items()})
    columns = {view: [""] * n for view in views}
    todo: dict[str, dict[int, list[int]]] = {view: {} for view in views}  # view -> episode -> rows
    where: dict[int, tuple[int, int]] = {}
    for view in views:
        for episode, _, rows, fidx in plan:
            for row, f in zip(rows, fidx):
                rel = mask_relpath(view, episode, f)
                columns[view][row] = rel
                where[row] = (episode, f)
                state = None if cfg.overwrite else probe_mask_png(mask_root / rel, sizes[view])
                if state is None:
                    todo[view].setdefault(episode, []).append(row)
                else:
                    summary.views[view].skipped += 1
                    summary.views[view].empty += int(state)
    missing_rows = [r for r in range(n) if r not in where]
    if missing_rows:
        raise ConfigError(f"{len(missing_rows)} rows belong to no episode (first: {missing_rows[:5]}); the episode metadata is inconsistent")

    def context(view: str, row: int) -> FrameContext:
        episode, f = where[row]
        return FrameContext(root=root, camera_key=views[view], view=view, episode=episode, frame_index=f, row=row)

    todo_rows = sorted({r for per_view in todo.values() for rows in per_view.values() for r in rows})
    tasks = {r: str(reader.task_of(r)) for r in todo_rows}
    try:
        segmenter.preflight([context(v, r) for v, per in todo.items() for rows in per.values() for r in rows],
                            [tasks[r] for per in todo.values() for rows in per.values() for r in rows])
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigError(f"segmenter {cfg.segmenter!r} cannot annotate this dataset: {exc}") from exc

    # Segment and write the masks, episode by episode, in row order.
    marker_text = json.dumps(identity, indent=2, sort_keys=True) + "\n"
    for view in views:
        vdir = mask_root / view
        for stale in vdir.glob("episode_*/.*.tmp"):  # left by a killed run
            stale.unlink(missing_ok=True)
        if todo[view] and _read_json(vdir / MARKER_NAME) != identity:
            atomic_write_text(vdir / MARKER_NAME, marker_text)

    from tqdm.auto import tqdm

    with tqdm(total=n * len(views), disable=not cfg.progress, unit="frame", desc="annotate", file=sys.stderr) as bar:
        bar.update(summary.skipped)
        for episode, _, _, _ in plan:
            for view, key in views.items():
                rows = todo[view].get(episode, [])
                stats, hw = summary.views[view], sizes[view]
                for c in range(0, len(rows), DECODE_CHUNK):
                    chunk = rows[c:c + DECODE_CHUNK]
                    frames = np.asarray(reader.frames(key, chunk))
                    if frames.ndim != 4 or tuple(frames.shape[1:3]) != tuple(hw):
                        raise RuntimeError(f"decoded frames of {key!r} are {frames.shape}, expected [n, {hw[0]}, {hw[1]}, 3] "
                                           f"(meta/info.json shape)")
                    for b in range(0, len(chunk), cfg.batch_size):
                        batch = chunk[b:b + cfg.batch_size]
                        masks = segmenter.segment_batch(frames[b:b + len(batch)], [tasks[r] for r in batch], [context(view, r) for r in batch])
                        for row, mask in zip(batch, masks):
                            binary = as_binary_mask(mask, hw)
                            write_mask_png(mask_root / columns[view][row], binary)
                            stats.written += 1
                            stats.empty += int(not binary.any())
                            bar.update(1)

    # Columns and metadata: rewritten only when they change.
    new_columns = {}
    for view in views:
        name = f"{COLUMN_PREFIX}.{view}"
        if not _has_column(reader, name) or [str(v) for v in reader.column(name)] != columns[view]:
            new_columns[name] = columns[view]
    if new_columns:
        add_string_columns(root, new_columns)
        summary.columns_updated = True

    meta_path = root / METADATA_PATH
    old = _read_json(meta_path) or {}
    record_views = {v: k for v, k in views.items()}
    empty = {v: summary.views[v].empty for v in views}
    if (old.get("mask_root") == mask_root_record and old.get("segmenter") == cfg.segmenter
            and old.get("segmenter_config") == seg_config and old.get("frames") == n):
        # same masks: keep the other views annotated earlier
        record_views = {**{v: k for v, k in (old.get("views") or {}).items() if v not in views}, **record_views}
        empty = {**{v: c for v, c in (old.get("empty_masks") or {}).items() if v in record_views and v not in views}, **empty}
    unchanged = old and not summary.written and not new_columns
    created = old.get("created") if unchanged else datetime.now(timezone.utc).isoformat(timespec="seconds")
    meta = {
        "mask_root": mask_root_record,
        "segmenter": cfg.segmenter,
        "segmenter_config": seg_config,
        "views": record_views,
        "created": created,
        "frames": n,
        "empty_masks": empty,
    }
    if meta != old:
        atomic_write_text(meta_path, json.dumps(meta, indent=2) + "\n")
        summary.metadata_updated = True

    summary.seconds = time.perf_counter() - start
    print(summary.table(), file=out)
    return summary


def _annotate(cfg: AnnotateConfig) -> int:
    try:
        annotate(cfg)
    except KeyboardInterrupt:
        print("interrupted: the masks written so far are complete files; re-run the same command to resume",
              file=sys.stderr)
        return 130
    return 0


COMMAND = cli.Command("annotate", AnnotateConfig, __doc__, parser=parse_args,
                      epilog=lambda: f"segmenters: {', '.join(SEGMENTERS.names())}; presets: {', '.join(sorted(PRESETS))}", body=_annotate)
main = COMMAND.main


if __name__ == "__main__":
    sys.exit(main())
