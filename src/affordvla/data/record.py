"""``python -m affordvla.record task=pick_cube episodes=N [key=value ...]``: expert demos -> LeRobot v3.0.

The task's scripted expert runs in ``workers`` simulator processes (the sim venv, ``make sim-venv``;
:class:`affordvla.simulation.workers.WorkerPool`), episode ``i`` on scene seed ``seed + i``. Finished episodes are
converted in episode-id order into a LeRobot codebase-v3.0 dataset:

- video features ``observation.images.<view>`` (one per task camera: ``primary``, ``wrist``),
  ``observation.state`` (8), ``action`` (7), the instruction as the frame's task;
- ground-truth target masks (the simulator's segmentation render) as PNGs under
  ``<out>/sim_masks/<view>/episode_XXXXXX/frame_XXXXXX.png`` (the ``sim_gt`` recording layout) and
  the string columns ``affordance_mask.<view>`` (paths relative to ``sim_masks``), declared in
  ``meta/info.json``; ``meta/affordance.json`` names ``sim_masks`` as the mask root, so the loader's
  ``masks`` and ``external_masks`` batch keys both read them (``data=pick_cube``);
- ``meta/affordvla_record.json``: the task, resolved spec, seeds (per kept episode: its sim id and
  seed), episodes requested / finished / kept / failed / lost, the expert's success rate with its 95%
  Wilson interval, wall time, steps/s, worker failures and the ``fingerprint``.

Failed expert episodes are dropped unless ``keep_failed=true``; they are always counted and printed.
The dataset is built in a temporary folder beside ``out`` and renamed into place; the workers' npz
files go to a staging folder beside it (named by the fingerprint, so a killed run resumes where it
stopped) which is removed at the end. :func:`ensure_dataset` reuses a dataset whose fingerprint
matches and regenerates one that does not. Config errors (unknown keys, a bad spec key or value)
exit with code 2 before any worker starts.

Keys (``key=value``): see :class:`RecordConfig`; ``spec.KEY=VALUE`` sets a field of the task's spec
(YAML values: ``spec.colours=[red,green,blue,yellow] spec.num_objects=4``).
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from omegaconf import OmegaConf

from affordvla import cli
from affordvla.config.schema import RecordConfig
from affordvla.errors import ConfigError
from affordvla.utils.stats import wilson_interval
from affordvla.utils.io import atomic_folder, atomic_write_text
import affordvla_sim
from affordvla_sim import __version__ as sim_version
from affordvla_sim import worker
from affordvla_sim.tasks import TASKS, make_spec, spec_to_dict, task_names
from affordvla_sim.tasks.libero import RECORDABLE_SUITES, SUITES

#: Bump when the conversion (layout, columns, metadata) changes: datasets with another version regenerate.
FORMAT_VERSION = 1
RECORD_META = "meta/affordvla_record.json"
MASK_DIR = "sim_masks"
MASK_COLUMN = "affordance_mask"
#: tasks whose workers run in another sim venv than .venv-sim (affordvla.simulation.workers.SIM_VENVS)
TASK_VENVS = {"libero": "libero"}

STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_left", "gripper_qpos_right"]
ACTION_NAMES = ["d_x", "d_y", "d_z", "d_roll", "d_pitch", "d_yaw", "gripper"]


class RecordFailure(RuntimeError):
    """The recording ran but produced no usable dataset (exit code 1)."""


def config_from(values: Mapping[str, Any]) -> RecordConfig:
    """A typed :class:`RecordConfig` from a mapping (``spec`` a mapping, or ``spec.KEY`` entries)."""
    nested: dict[str, Any] = {}
    for key, value in values.items():
        head, dot, rest = str(key).partition(".")
        if dot:
            if not rest:
                raise ConfigError(f"{key}= needs a key after the dot ({head}.KEY=VALUE)")
            nested.setdefault(head, {})[rest] = value
        else:
            nested[head] = value
    try:
        return cli.parse_config(RecordConfig, [], bases=[OmegaConf.create(nested)])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


# ----------------------------------------------------------------------------------- resolving
@dataclass
class ResolvedRecord:
    cfg: RecordConfig
    out: Path
    spec: dict[str, Any]  # the task's full spec, JSON-safe
    fps: int
    views: list[str]  # the task's cameras (arrays ``image.<camera>`` in the workers' files)
    fingerprint: str
    identity: dict[str, Any]  # what the fingerprint hashes
    episodes: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # the workers' episode list
    #: camera -> (policy view of its mask column ``affordance_mask.<view>``, dataset key ``observation.images.<key>``)
    layout: dict[str, tuple[str, str]] = dataclasses.field(default_factory=dict)


def _sim_code_digest() -> str:
    """sha256 over the code that produces the recorded data: the task modules (scenes, rendering,
    masks, success, expert) and the worker's ``record_episode`` (not its eval code)."""
    import inspect

    base = Path(affordvla_sim.__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted((base / "tasks").glob("*.py")):
        h.update(path.relative_to(base).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(inspect.getsource(worker.record_episode).encode())
    return h.hexdigest()


def resolve(cfg: RecordConfig) -> ResolvedRecord:
    """Check every argument (no simulator, no worker) and compute the dataset's fingerprint."""
    # lazy: config.store imports Hydra (+80 ms), over 25% of `record --help` (0.28 s)
    from affordvla.config.store import project_root

    # lazy: data.lerobot imports av and pyarrow (+0.1 s), over 35% of `record --help` (0.28 s)
    from affordvla.data.lerobot import DatasetFormatError
    from affordvla.data.lerobot.video import resolve_codec

    if cfg.task not in task_names(recordable=True):
        raise ConfigError(f"unknown task {cfg.task!r}; valid tasks: {', '.join(task_names(recordable=True))}")
    try:
        spec_obj = make_spec(cfg.task, _typed_spec(cfg.task, cfg.spec))
    except (ValueError, TypeError) as exc:
        raise ConfigError(str(exc)) from None
    spec = spec_to_dict(spec_obj)
    if cfg.episodes < 1:
        raise ConfigError(f"episodes={cfg.episodes}: must be >= 1")
    if cfg.workers < 1:
        raise ConfigError(f"workers={cfg.workers}: must be >= 1")
    if cfg.seed < 0:
        raise ConfigError(f"seed={cfg.seed}: must be >= 0")
    if not (cfg.expert_noise >= 0.0 and math.isfinite(cfg.expert_noise)):
        raise ConfigError(f"expert_noise={cfg.expert_noise}: must be a finite number >= 0")
    if cfg.steps_after_success < 0:
        raise ConfigError(f"steps_after_success={cfg.steps_after_success}: must be >= 0")
    if cfg.episode_timeout_s <= 0:
        raise ConfigError(f"episode_timeout_s={cfg.episode_timeout_s}: must be > 0")
    control = int(spec.get("control_freq", 10))
    fps = control if cfg.fps is None else int(cfg.fps)
    if fps != control:
        raise ConfigError(f"fps={fps} but the task steps at spec.control_freq={control} Hz: one frame per step, "
                          f"so fps must equal it (set spec.control_freq={fps} to record at {fps} Hz)")
    try:
        resolve_codec(cfg.codec)
    except DatasetFormatError as exc:
        raise ConfigError(f"codec={cfg.codec!r}: {exc}") from None
    if cfg.codec not in ("av1", "h264"):
        raise ConfigError(f"codec={cfg.codec!r}; valid: av1, h264")
    views = list(spec.get("cameras", []))
    if not views:
        raise ConfigError("the spec has no cameras; set spec.cameras=[primary,wrist]")
    task_cls = TASKS[cfg.task][1]
    layout = {v: tuple(getattr(task_cls, "record_views", {}).get(v, (v, v))) for v in views}
    episodes, suite_part = _episode_plan(cfg)
    out = Path(cfg.out).expanduser() if cfg.out else project_root() / "data" / (suite_part or cfg.task)
    out = out.absolute()
    identity = {
        "format_version": FORMAT_VERSION,
        "sim_package": sim_version,
        "sim_code": _sim_code_digest(),
        "task": cfg.task,
        "spec": spec,
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "expert_noise": cfg.expert_noise,
        "steps_after_success": cfg.steps_after_success,
        "keep_failed": cfg.keep_failed,
        "fps": fps,
        "codec": cfg.codec,
    }
    if suite_part:  # keys that only LIBERO recordings have (pick_cube's fingerprint is unchanged)
        identity["suite"], identity["tasks"] = cfg.suite, sorted({int(e["task_id"]) for e in episodes})
    digest = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()
    return ResolvedRecord(cfg=cfg, out=out, spec=spec, fps=fps, views=views, fingerprint=digest, identity=identity,
                          episodes=episodes, layout=layout)


def _episode_plan(cfg: RecordConfig) -> tuple[list[dict[str, Any]], str | None]:
    """The workers' episodes, and the suite for LIBERO (whose default ``out`` is data/<suite>).

    pick_cube: episode i on scene seed ``seed + i``. LIBERO: ``episodes`` per task of ``suite``;
    episode ``i`` of task ``t`` has id ``t * episodes + i`` and starts from the scene LIBERO's
    placement samplers draw with ``placement_seed = seed + id`` (the official init states are
    never used: they stay for evaluation)."""
    if cfg.task != "libero":
        for key in ("suite", "tasks"):
            if getattr(cfg, key) is not None:
                raise ConfigError(f"{key}= is for task=libero only (task={cfg.task})")
        return [{"id": i, "seed": cfg.seed + i} for i in range(cfg.episodes)], None
    if cfg.suite not in RECORDABLE_SUITES:
        raise ConfigError(f"task=libero needs suite=NAME; the scripted expert records {', '.join(RECORDABLE_SUITES)}"
                          + (f" (got suite={cfg.suite!r})" if cfg.suite else ""))
    n = SUITES[cfg.suite]
    tasks = list(range(n)) if cfg.tasks is None else [int(t) for t in cfg.tasks]
    bad = [t for t in tasks if not 0 <= t < n]
    if bad or not tasks or len(set(tasks)) != len(tasks):
        raise ConfigError(f"tasks={cfg.tasks}: {cfg.suite} has task ids 0..{n - 1}, each at most once")
    episodes = []
    for t in tasks:
        for i in range(cfg.episodes):
            ep = t * cfg.episodes + i
            episodes.append({"id": ep, "seed": cfg.seed + ep, "suite": cfg.suite, "task_id": t,
                             "placement_seed": cfg.seed + ep})
    return episodes, cfg.suite


def _typed_spec(task: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Spec overrides checked against the spec field's default type (YAML gives ints, lists, ...)."""
    if task not in TASKS:
        return dict(overrides)
    spec_cls = TASKS[task][0]
    defaults = {f.name: f.default for f in dataclasses.fields(spec_cls)}
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in defaults:
            out[key] = value  # make_spec names the unknown key and the valid ones
            continue
        default = defaults[key]
        where = f"spec.{key}={value!r}"
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}: expected true or false")
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where}: expected an integer")
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}: expected a number")
            value = float(value)
        elif isinstance(default, str):
            value = str(value)
        elif isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where}: expected a list like {list(default)}")
            if default and all(isinstance(d, (int, float)) and not isinstance(d, bool) for d in default):
                if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) or len(value) != len(default):
                    raise ConfigError(f"{where}: expected {len(default)} numbers like {list(default)}")
                value = [float(v) for v in value]
            elif default and all(isinstance(d, str) for d in default):
                value = [str(v) for v in value]
        out[key] = value
    return out


# ----------------------------------------------------------------------------------- statistics
def _fmt_rate(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} = {100.0 * k / max(n, 1):.1f}% (95% Wilson CI {100 * lo:.1f}-{100 * hi:.1f}%)"


# ----------------------------------------------------------------------------------- recording
def read_record_meta(out: str | Path) -> dict | None:
    """``meta/affordvla_record.json`` of a recorded dataset, or None."""
    path = Path(out) / RECORD_META
    if not (Path(out) / "meta" / "info.json").is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _staging_dir(r: ResolvedRecord) -> Path:
    return r.out.parent / f".{r.out.name}.staging-{r.fingerprint[:12]}"


def _run_workers(r: ResolvedRecord, staging: Path, log: Callable[[str], None]) -> tuple[dict[int, dict], list[dict], float]:
    # lazy: simulation.workers imports config.store (Hydra, +0.1 s), over 30% of `record --help` (0.28 s)
    from affordvla.simulation.workers import EpisodeJob, WorkerPool, sim_python

    cfg = r.cfg
    try:
        pool = WorkerPool(staging, workers=min(cfg.workers, len(r.episodes)), episode_timeout_s=cfg.episode_timeout_s,
                          python=sim_python(TASK_VENVS.get(cfg.task, "sim")))
    except FileNotFoundError as exc:  # no sim venv
        raise ConfigError(str(exc)) from None
    episodes = r.episodes
    job = EpisodeJob(mode="record", task=cfg.task, spec=r.spec, episodes=episodes,
                     extra={"expert_noise": cfg.expert_noise, "steps_after_success": cfg.steps_after_success})
    from tqdm.auto import tqdm

    done = {"n": 0, "ok": 0}
    t0 = time.perf_counter()
    with tqdm(total=len(r.episodes), desc=f"record {cfg.suite or cfg.task}", unit="ep", disable=not cfg.progress,
              file=sys.stderr, dynamic_ncols=True) as bar:
        def on_episode(res: dict) -> None:
            done["n"] += 1
            done["ok"] += int(bool(res.get("success")))
            bar.set_postfix_str(f"expert success {done['ok']}/{done['n']} ({100.0 * done['ok'] / done['n']:.0f}%)")
            bar.update(1)

        results = pool.run(job, on_episode=on_episode)
    wall = time.perf_counter() - t0
    return results, [f.to_dict() for f in pool.failures], wall


def _features(r: ResolvedRecord, first: dict[str, np.ndarray]) -> dict[str, dict]:
    feats: dict[str, dict] = {}
    for v in r.views:
        h, w = first[f"image.{v}"].shape[1:3]
        feats[f"observation.images.{r.layout[v][1]}"] = {"dtype": "video", "shape": [int(h), int(w), 3],
                                                         "names": ["height", "width", "channels"]}
    s, a = first["state"].shape[1], first["action"].shape[1]
    feats["observation.state"] = {"dtype": "float32", "shape": [int(s)],
                                  "names": STATE_NAMES if s == len(STATE_NAMES) else None}
    feats["action"] = {"dtype": "float32", "shape": [int(a)], "names": ACTION_NAMES if a == len(ACTION_NAMES) else None}
    for v in r.views:
        feats[f"{MASK_COLUMN}.{r.layout[v][0]}"] = {"dtype": "string", "shape": [1], "names": None}
    return feats


def _npz_path(staging: Path, res: dict) -> Path:
    """The worker's arrays file of one finished episode."""
    return staging / "episodes" / res.get("arrays", f"{int(res['id']):06d}.npz")


def _load_npz(staging: Path, res: dict, views: list[str]) -> dict[str, np.ndarray]:
    path = _npz_path(staging, res)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    need = [f"image.{v}" for v in views] + [f"mask.{v}" for v in views] + ["state", "action"]
    missing = [k for k in need if k not in arrays]
    if missing:
        raise RecordFailure(f"{path}: the worker wrote no arrays {missing} (has {sorted(arrays)})")
    n = len(arrays["action"])
    bad = [k for k in need if len(arrays[k]) != n]
    if bad or n == 0:
        raise RecordFailure(f"{path}: arrays {bad or need} disagree on the step count / are empty")
    return arrays


def _write_dataset(r: ResolvedRecord, staging: Path, kept: list[dict], dest: Path,
                   log: Callable[[str], None]) -> dict[str, int]:
    """Convert the kept episodes (in id order) into a LeRobot v3.0 dataset at ``dest``; returns empty-mask counts."""
    # lazy: data.lerobot imports av and pyarrow (+0.1 s), over 35% of `record --help` (0.28 s)
    from affordvla.data.lerobot import LeRobotWriter

    # lazy: the segmenters package imports torch (+1.3 s); `record --help` takes 0.28 s
    from affordvla.segmenters.base import encode_mask_png, mask_relpath

    first = _load_npz(staging, kept[0], r.views)
    writer = LeRobotWriter(dest, fps=r.fps, features=_features(r, first), robot_type="panda",
                           video_codec=r.cfg.codec)
    empty = {r.layout[v][0]: 0 for v in r.views}
    frames = 0
    from tqdm.auto import tqdm

    try:
        for ep_index, res in enumerate(tqdm(kept, desc="convert", unit="ep", disable=not r.cfg.progress,
                                            file=sys.stderr, dynamic_ncols=True)):
            arrays = first if ep_index == 0 else _load_npz(staging, res, r.views)
            task = str(res["instruction"])
            for t in range(len(arrays["action"])):
                frame: dict[str, Any] = {"observation.state": arrays["state"][t].astype(np.float32),
                                         "action": arrays["action"][t].astype(np.float32), "task": task}
                for v in r.views:
                    view, key = r.layout[v]
                    rel = mask_relpath(view, ep_index, t)
                    mask = arrays[f"mask.{v}"][t]
                    path = dest / MASK_DIR / rel
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_bytes(encode_mask_png(mask))  # the whole folder is renamed into place at the end
                    empty[view] += int(not mask.any())
                    frame[f"observation.images.{key}"] = arrays[f"image.{v}"][t]
                    frame[f"{MASK_COLUMN}.{view}"] = rel
                writer.add_frame(frame)
                frames += 1
            writer.save_episode()
            if ep_index == 0:
                first = {}
        writer.finalize()
    except BaseException:
        writer.abort()
        raise
    marker = json.dumps({"segmenter": "sim_gt", "segmenter_config": {"mask_dir": MASK_DIR}}, indent=2, sort_keys=True) + "\n"
    for v in r.views:
        atomic_write_text(dest / MASK_DIR / r.layout[v][0] / ".segmenter.json", marker)
    affordance = {
        "mask_root": MASK_DIR,
        "segmenter": "sim_gt",
        "segmenter_config": {"mask_dir": MASK_DIR},
        "views": {r.layout[v][0]: f"observation.images.{r.layout[v][1]}" for v in r.views},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "frames": frames,
        "empty_masks": empty,
    }
    atomic_write_text(dest / "meta" / "affordance.json", json.dumps(affordance, indent=2) + "\n")
    return empty


def record(cfg: RecordConfig | ResolvedRecord, *, log: Callable[[str], None] | None = None) -> Path:
    """Record the dataset ``cfg`` describes (replacing ``out`` only with ``overwrite`` or when the
    old one is a recording of ours being regenerated by :func:`ensure_dataset`); returns ``out``."""
    log = log or (lambda msg: print(msg, flush=True))
    r = cfg if isinstance(cfg, ResolvedRecord) else resolve(cfg)
    cfg = r.cfg
    out = r.out
    if out.exists():
        if not out.is_dir():
            raise ConfigError(f"out={str(out)!r} exists and is not a folder")
        old = read_record_meta(out)
        if any(out.iterdir()) and old is None:
            raise ConfigError(f"out={str(out)!r} exists and is not a dataset recorded by affordvla.record; "
                              f"refusing to replace it: choose another out=")
        if old is not None and not cfg.overwrite:
            same = old.get("fingerprint") == r.fingerprint
            raise ConfigError(f"out={str(out)!r} already holds a recording "
                              f"({'with the same fingerprint: nothing to do' if same else 'of other settings: ' + describe_mismatch(old, r)}); "
                              f"pass overwrite=true to record it again")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = _staging_dir(r)
    resumed = len(list((staging / "episodes").glob("*.json"))) if staging.is_dir() else 0
    n_req = len(r.episodes)
    log(f"[affordvla] recording {n_req} {cfg.task}{' ' + cfg.suite if cfg.suite else ''} expert episodes "
        f"(seeds {cfg.seed}..{cfg.seed + max(int(e['id']) for e in r.episodes)}, "
        f"{cfg.workers} worker{'s' * (cfg.workers > 1)}) -> {out}"
        + (f"; resuming: {resumed} episodes already in {staging}" if resumed else ""))
    t_start = time.perf_counter()
    results, failures, worker_wall = _run_workers(r, staging, log)
    finished = [results[i] for i in sorted(results)]
    lost = sorted({int(e["id"]) for e in r.episodes} - set(results))
    ok = [res for res in finished if res.get("success")]
    failed = [res for res in finished if not res.get("success")]
    kept = finished if cfg.keep_failed else ok
    steps = sum(int(res.get("steps", 0)) for res in finished)
    rate_line = _fmt_rate(len(ok), len(finished))
    log(f"[affordvla] expert success {rate_line}; "
        + (f"{len(failed)} failed episode{'s' * (len(failed) != 1)} "
           + ("kept (keep_failed=true)" if cfg.keep_failed else "dropped") + f" (ids {[int(f['id']) for f in failed][:20]})"
           if failed else "no failed episodes")
        + (f"; {len(lost)} episodes LOST to worker crashes (ids {lost[:20]})" if lost else ""))
    per_task = _per_task(finished)
    for line in _per_task_lines(per_task):
        log(line)
    if finished and len(ok) / len(finished) < 0.9:
        log(f"[affordvla] WARNING: the expert succeeded in under 90% of the episodes (expert_noise={cfg.expert_noise})")
    if not kept:
        raise RecordFailure(f"no episode to write: {len(finished)} finished, {len(ok)} succeeded, {len(lost)} lost"
                            + (f"; worker failures: {[f['reason'] for f in failures]}; see {staging / 'logs'}" if failures else ""))

    # written in a fresh scratch folder beside ``out``; the old dataset is kept aside until the new one is in place
    with atomic_folder(out, unique=True) as dest:
        t_conv = time.perf_counter()
        empty = _write_dataset(r, staging, kept, dest, log)
        # lazy: data.lerobot imports av and pyarrow (+0.1 s), over 35% of `record --help` (0.28 s)
        from affordvla.data.lerobot import LeRobotReader

        with LeRobotReader(dest) as reader:  # our reader must accept what we wrote
            frames = int(reader.num_frames)
            if reader.num_episodes != len(kept):
                raise RecordFailure(f"wrote {len(kept)} episodes but the reader sees {reader.num_episodes}")
        convert_s = time.perf_counter() - t_conv
        k, n = len(ok), len(finished)
        lo, hi = wilson_interval(k, n)
        meta = {
            "fingerprint": r.fingerprint,
            "identity": r.identity,
            "task": cfg.task,
            "spec": r.spec,
            "instruction_examples": sorted({str(x["instruction"]) for x in kept})[:10],
            "seed": cfg.seed,
            "seeds": [int(e["seed"]) for e in r.episodes],
            "expert_noise": cfg.expert_noise,
            "steps_after_success": cfg.steps_after_success,
            "keep_failed": cfg.keep_failed,
            "fps": r.fps,
            "codec": cfg.codec,
            "episodes_requested": n_req,
            "episodes_finished": n,
            "episodes_kept": len(kept),
            "episodes_failed": len(failed),
            "episodes_dropped": 0 if cfg.keep_failed else len(failed),
            "episodes_lost": lost,
            "failed_ids": [int(x["id"]) for x in failed],
            "expert_success": {"successes": k, "episodes": n, "rate": k / n if n else None,
                               "wilson95": [lo, hi]},
            "frames": frames,
            "empty_masks": empty,
            "steps": steps,
            "workers": cfg.workers,
            "wall_s": {"workers": round(worker_wall, 3), "convert": round(convert_s, 3),
                       "total": round(time.perf_counter() - t_start, 3)},
            "steps_per_s": steps / worker_wall if worker_wall > 0 else None,
            "episodes_per_min": 60.0 * n / worker_wall if worker_wall > 0 else None,
            "resumed_episodes": resumed,
            "worker_failures": failures,
            "per_task": per_task,
            "episodes": [{"episode_index": i, "sim_id": int(x["id"]), "seed": int(x["seed"]),
                          "success": bool(x.get("success")), "steps": int(x["steps"]),
                          "instruction": str(x["instruction"]),
                          **{k: x[k] for k in ("suite", "task_id", "placement_seed") if k in x}}
                         for i, x in enumerate(kept)],
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_text(dest / RECORD_META, json.dumps(meta, indent=1) + "\n")
        _write_init_states(staging, kept, dest)
        os.sync()  # the mask PNGs were written without per-file fsync: flush them before the rename
    shutil.rmtree(staging, ignore_errors=True)
    log(f"[affordvla] wrote LeRobot v3.0 dataset {out}: {len(kept)} episodes, {frames} frames; "
        f"{steps} sim steps in {worker_wall:.1f} s ({steps / max(worker_wall, 1e-9):.1f} steps/s, "
        f"{60.0 * n / max(worker_wall, 1e-9):.1f} episodes/min), conversion {convert_s:.1f} s")
    return out


def _per_task(finished: list[dict]) -> dict[str, dict]:
    """Per task (LIBERO: ``<suite>/<task_id>``; others: the task), the expert's success and why it failed."""
    out: dict[str, dict] = {}
    for res in finished:
        key = f"{res['suite']}/{res['task_id']}" if "task_id" in res else str(res.get("task", "task"))
        row = out.setdefault(key, {"instruction": str(res.get("instruction", "")), "episodes": 0, "successes": 0,
                                   "failures": {}})
        row["episodes"] += 1
        if res.get("success"):
            row["successes"] += 1
        else:
            why = f"stopped in phase {res['expert_phase']}" if res.get("expert_phase") else "failed"
            if res.get("expert_notes"):
                why += " (" + "; ".join(res["expert_notes"]) + ")"
            row["failures"][why] = row["failures"].get(why, 0) + 1
    for row in out.values():
        row["rate"] = row["successes"] / row["episodes"]
        row["wilson95"] = list(wilson_interval(row["successes"], row["episodes"]))
    return out


def _per_task_lines(per_task: dict[str, dict]) -> list[str]:
    if len(per_task) < 2:
        return []
    lines = []
    for key, row in per_task.items():
        why = "; ".join(f"{n}x {w}" for w, n in row["failures"].items())
        lines.append(f"[affordvla]   {key}: {_fmt_rate(row['successes'], row['episodes'])}  {row['instruction']}"
                     + (f"  failures: {why}" if why else ""))
    return lines


def _write_init_states(staging: Path, kept: list[dict], dest: Path) -> None:
    """``meta/init_states.npz``: per kept episode, the MuJoCo state it started from (LIBERO's init-state layout)."""
    states, ids = [], []
    for i, res in enumerate(kept):
        with np.load(_npz_path(staging, res), allow_pickle=False) as z:
            if "init_state" not in z.files:
                return
            states.append(z["init_state"])
            ids.append(i)
    path = dest / "meta" / "init_states.npz"
    with open(path, "wb") as fh:  # inside the dataset's scratch folder, renamed into place with it
        np.savez_compressed(fh, episode_index=np.asarray(ids), init_state=np.stack(states))


def describe_mismatch(old: Mapping[str, Any], r: ResolvedRecord) -> str:
    """Which fingerprinted settings differ between a recorded dataset and ``r``."""
    before = old.get("identity") or {}
    diffs = []
    for key in sorted(set(before) | set(r.identity)):
        a, b = before.get(key), r.identity.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            sub = [f"spec.{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
            diffs.extend(sub)
        elif key == "sim_code":
            diffs.append("sim code (affordvla_sim tasks/worker) changed")
        else:
            diffs.append(f"{key}: {a!r} -> {b!r}")
    return ", ".join(diffs) or "fingerprint differs"


def ensure_dataset(cfg: RecordConfig | Mapping[str, Any] | Sequence[str] | None = None, *,
                   log: Callable[[str], None] | None = None) -> Path:
    """The dataset ``cfg`` describes: reused when ``out`` holds one with the same fingerprint,
    (re)recorded otherwise (a recording of other settings is replaced). Prints one line saying which."""
    log = log or (lambda msg: print(msg, flush=True))
    if cfg is None:
        cfg = RecordConfig()
    elif isinstance(cfg, Mapping):
        cfg = config_from(cfg)
    elif not isinstance(cfg, RecordConfig):
        cfg = cli.parse_config(RecordConfig, list(cfg))
    r = resolve(cfg)
    with recording_lock(r.out, log):
        old = read_record_meta(r.out)
        if old is not None and old.get("fingerprint") == r.fingerprint:
            log(f"[affordvla] {cfg.task} dataset: reusing {r.out} (fingerprint {r.fingerprint[:12]} matches; "
                f"{old.get('episodes_kept')} episodes, expert success {100 * (old.get('expert_success', {}).get('rate') or 0):.1f}%)")
            return r.out
        if old is not None:
            log(f"[affordvla] {cfg.task} dataset: regenerating {r.out} (fingerprint {str(old.get('fingerprint'))[:12]} -> "
                f"{r.fingerprint[:12]}: {describe_mismatch(old, r)})")
        else:
            log(f"[affordvla] {cfg.task} dataset: recording {r.out} (none there yet)")
        r.cfg = dataclasses.replace(cfg, overwrite=True)
        return record(r, log=log)


def lock_path(out: Path) -> Path:
    """The lock file of dataset folder ``out``: in the temp folder, named by a hash of its absolute
    path (nothing is left beside the dataset; the empty file stays after use)."""
    digest = hashlib.sha1(str(Path(out).absolute()).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"affordvla-record-{digest}.lock"


@contextmanager
def recording_lock(out: Path, log: Callable[[str], None]):
    """Hold the exclusive lock on dataset folder ``out`` (``flock`` on :func:`lock_path`, released when
    its holder exits, however it exits). Runs started together (``ablate parallel=2``, two sweep agents
    on one machine) that need the same recording take turns: the first records it, the others wait and
    then find it recorded with their fingerprint and reuse it, instead of recording it twice into one folder."""
    path = lock_path(Path(out))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"[affordvla] {out}: another process holds {path} (recording it); waiting for it")
            t0 = time.perf_counter()
            fcntl.flock(fh, fcntl.LOCK_EX)
            log(f"[affordvla] {out}: lock free after {time.perf_counter() - t0:.0f}s")
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _record(cfg: RecordConfig) -> int:
    r = resolve(cfg)
    old = read_record_meta(r.out)
    if old is not None and old.get("fingerprint") == r.fingerprint and not cfg.overwrite:
        print(f"[affordvla] {r.out} is up to date (fingerprint {r.fingerprint[:12]}); nothing to do "
              f"(overwrite=true records it again)")
        return 0
    try:
        record(r)
    except RecordFailure as exc:
        print(f"affordvla.record: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: the finished episodes stay in the staging folder; re-run the same command to resume",
              file=sys.stderr)
        return 130
    return 0


def _tasks() -> str:
    return "recordable tasks: " + ", ".join(task_names(recordable=True))


COMMAND = cli.Command("record", RecordConfig, __doc__, epilog=_tasks, body=_record)
main = COMMAND.main


if __name__ == "__main__":
    sys.exit(main())
