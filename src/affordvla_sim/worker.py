"""A sim worker: runs a list of episodes in one simulator process, in the sim venv.

    python -m affordvla_sim.worker JOB.json

The job file (written by ``affordvla.record`` / ``affordvla.evaluate``) is a JSON map:
    mode          "record" (scripted expert, frames + masks saved) or "eval" (policy server drives)
    task, spec    task name and spec fields (see affordvla_sim.tasks)
    episodes      [{"id": int, "seed": int, ...}, ...]; the seed draws the scene (the init-state id);
                  other keys go to ``task.reset(seed, **keys)`` (LIBERO: suite, task_id, init_state),
                  except ``max_steps``, which overrides the protocol's for that episode
    out_dir       where episodes/<id>.json (+ .npz) go; an episode whose .json exists is skipped,
                  so a restarted worker resumes where a crashed one stopped
    record:       expert_noise (float: std of the noise added to the executed translation; the
                  clean expert action is what is recorded), steps_after_success (int)
    eval:         server (ws URL), protocol {max_steps, wait_steps, execute_steps, views: {policy
                  view: sim camera}, rotate_180, image_size (resize the sent images to it; null: as
                  rendered), gripper (none | binarize_01 | binarize_pm1, see map_gripper)}, rollouts
                  [ids whose frames and affordance are saved], noise_seed (int: each policy query
                  carries a seed from it, the episode id and the query index; null: none)

An episode the task cannot run raises an exception with an ``episode_status`` (LIBERO-Plus:
``"assets missing"``): its result is written with that ``status``, ``success: null`` and the
exception's ``episode_info()``, and the worker goes on with the next episode.

A task may define ``observe_next_step()``: the worker calls it before each step whose observation
the policy will be sent (LIBERO renders its cameras only then), and ``episode_info()``: a map added
to each episode's result. In eval mode, ``affordvla_sim.outcomes`` adds the episode's failure
class where the task has one (LIBERO's pick-and-place goals).

One JSON line per finished episode goes to stdout (the parent's progress bar); logs go to stderr.
Every file is written to a temporary name and renamed, so a killed worker leaves no partial file.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from affordvla_sim.outcomes import outcome_tracker
from affordvla_sim.tasks import make_expert, make_spec, make_task


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    _atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=1).encode()))


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    _atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def _episode_paths(out_dir: Path, ep_id: int) -> tuple[Path, Path]:
    d = out_dir / "episodes"
    return d / f"{ep_id:06d}.json", d / f"{ep_id:06d}.npz"


def record_episode(task, name: str, seed: int, noise: float, steps_after_success: int,
                   scene: dict | None = None) -> tuple[dict, dict]:
    task.reset(seed, **(scene or {}))
    spec = task.spec
    # the state the episode starts from (LIBERO: the layout of its fixed init states), before settling
    init_state = task.sim_state() if hasattr(task, "sim_state") else None
    noop = np.zeros(task.action_dim)
    noop[-1] = -1.0
    for _ in range(int(getattr(spec, "wait_steps", 0))):  # no-op steps while the objects settle (LIBERO)
        task.step(noop)
    # DART-style noise: the executed translation is perturbed, the recorded label is the clean
    # expert action at the state reached, so the data shows how to recover from off-nominal states
    expert = make_expert(name, task)
    rng = np.random.default_rng(seed + 1_000_003)
    views = tuple(spec.cameras)
    turn = bool(getattr(task, "record_rotate_180", False))  # LIBERO: the datasets' frames are turned 180 degrees
    frames: dict[str, list] = {v: [] for v in views}
    masks: dict[str, list] = {v: [] for v in views}
    states, actions = [], []
    t0 = time.perf_counter()
    after = -1
    for _ in range(int(getattr(spec, "record_horizon", 0) or spec.horizon)):
        imgs, msk = task.render(views), task.target_masks(views)
        action = expert.act()
        executed = action.copy()
        if noise > 0:
            executed[:3] = np.clip(executed[:3] + rng.normal(0.0, noise, 3), -1.0, 1.0)
        for v in views:
            frames[v].append(np.ascontiguousarray(imgs[v][::-1, ::-1]) if turn else imgs[v])
            masks[v].append(np.ascontiguousarray(msk[v][::-1, ::-1]) if turn else msk[v])
        states.append(task.state())
        actions.append(action.astype(np.float32))
        task.step(executed)
        # done once the predicate has held for steps_after_success more steps (LIBERO's can hold for a
        # step while a released object still moves: such a flicker does not end the episode)
        after = after + 1 if task.success() else -1
        if after >= steps_after_success:
            break
    arrays = {f"image.{v}": np.stack(frames[v]) for v in views}
    arrays.update({f"mask.{v}": np.stack(masks[v]) for v in views})
    arrays["state"] = np.stack(states)
    arrays["action"] = np.stack(actions)
    if init_state is not None:
        arrays["init_state"] = np.asarray(init_state, dtype=np.float64)
    info = {"seed": seed, "instruction": task.instruction, "success": task.success(),
            "steps": len(actions), "wall_s": time.perf_counter() - t0}
    if getattr(expert, "phase", None) is not None:
        info["expert_phase"] = str(expert.phase)  # where a failed expert stopped
    if getattr(expert, "reasons", None):
        info["expert_notes"] = list(expert.reasons)
    return info, arrays


GRIPPER_MAPS = ("none", "binarize_01", "binarize_pm1")


def map_gripper(action: np.ndarray, mode: str | None) -> np.ndarray:
    """The last action dimension (gripper) as the env wants it.

    ``none``: unchanged; ``binarize_01``: a [0, 1] command -> {-1, +1} (2x - 1, then its sign: -1
    open, +1 closed; exactly 0.5 closes); ``binarize_pm1``: a [-1, 1] command -> its sign (0 closes)."""
    if mode in (None, "none"):
        return action
    a = np.array(action, dtype=np.float64)
    if mode == "binarize_01":
        a[-1] = 1.0 if 2.0 * a[-1] - 1.0 >= 0.0 else -1.0
    elif mode == "binarize_pm1":
        a[-1] = 1.0 if a[-1] >= 0.0 else -1.0
    else:
        raise ValueError(f"protocol.gripper={mode!r}; options: {', '.join(GRIPPER_MAPS)}")
    return a


def _resize(img: np.ndarray, size: int | None) -> np.ndarray:
    """Square ``size`` with PIL's antialiased bilinear filter (the training loader's resize:
    bilinear, antialias, align_corners=False); unchanged when it already has that size."""
    if not size or img.shape[0] == img.shape[1] == size:
        return img
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((int(size), int(size)), Image.BILINEAR))


def _observe(task) -> None:
    hook = getattr(task, "observe_next_step", None)
    if hook is not None:
        hook()


def _noise_seed(job: dict, ep_id: int) -> int | None:
    """The policy-noise seed of an episode: from the job's ``noise_seed`` and the episode id, so an
    episode's actions do not depend on which worker, shard or order ran it (None: the server's own
    generator, shared by every request)."""
    base = job.get("noise_seed")
    if base is None:
        return None
    return (int(base) * 1_000_003 + int(ep_id) * 7_919) % (2**62)


def eval_episode(task, client, seed: int, protocol: dict, save: bool,
                 scene: dict | None = None, noise_seed: int | None = None) -> tuple[dict, dict | None]:
    views: dict[str, str] = protocol["views"]
    max_steps, wait = int(protocol["max_steps"]), int(protocol.get("wait_steps", 0))
    execute = protocol.get("execute_steps")
    rotate, size, gripper = bool(protocol.get("rotate_180")), protocol.get("image_size"), protocol.get("gripper")
    map_gripper(np.zeros(task.action_dim), gripper)  # an unknown mode fails before the episode
    t0 = time.perf_counter()
    task.reset(seed, **(scene or {}))
    reset_s = time.perf_counter() - t0
    noop = np.zeros(task.action_dim)
    noop[-1] = -1.0
    for i in range(wait):
        if i == wait - 1:
            _observe(task)
        task.step(noop)
    tracker, tracker_error = None, None
    try:  # failure analysis (privileged state); it never stops an episode
        tracker = outcome_tracker(task)
    except Exception as exc:
        tracker_error = f"{type(exc).__name__}: {exc}"
    steps, calls = 0, 0
    infer_ms, server_ms, roundtrip_ms, sim_ms = [], [], [], []
    video, query_frames, aff_probs, aff_sel, query_steps = [], [], {v: [] for v in views}, {v: [] for v in views}, []
    success = task.success()
    while steps < max_steps and not success:
        sim_imgs = task.render(tuple(views.values()))
        if rotate:
            sim_imgs = {k: np.ascontiguousarray(v[::-1, ::-1]) for k, v in sim_imgs.items()}
        sim_imgs = {k: _resize(v, size) for k, v in sim_imgs.items()}
        obs = {"images": {pv: sim_imgs[sv] for pv, sv in views.items()}, "state": task.state(),
               "instruction": task.instruction}
        t1 = time.perf_counter()
        kw = {} if noise_seed is None else {"noise_seed": (noise_seed + calls) % (2**62)}
        reply = client.infer(obs, return_affordance=save, **kw)
        roundtrip_ms.append((time.perf_counter() - t1) * 1e3)
        infer_ms.append(float(reply["timing"]["infer_ms"]))
        server_ms.append(float(reply["timing"]["server_ms"]))
        calls += 1
        chunk = np.asarray(reply["actions"], dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != task.action_dim:
            raise RuntimeError(f"policy returned actions of shape {chunk.shape}; the task needs [T, {task.action_dim}]")
        if save:
            query_steps.append(steps)
            query_frames.append(np.stack([obs["images"][pv] for pv in views]))
            for pv in views:
                a = (reply.get("affordance") or {}).get(pv)
                if a is not None:
                    probs = np.asarray(a["probs"], dtype=np.float32)
                    chosen = np.zeros(probs.size, dtype=bool)  # a mask: hard pooling selects a varying count
                    chosen[np.asarray(a["selected"], dtype=np.int64)] = True
                    aff_probs[pv].append(probs)
                    aff_sel[pv].append(chosen)
        todo = chunk[: execute or len(chunk)]
        for j, action in enumerate(todo):
            if j == len(todo) - 1:
                _observe(task)  # the policy is queried on the state after this step
            t2 = time.perf_counter()
            executed = map_gripper(action, gripper)
            task.step(executed)
            sim_ms.append((time.perf_counter() - t2) * 1e3)
            steps += 1
            if tracker is not None:
                try:
                    tracker.step(executed)
                except Exception as exc:
                    tracker, tracker_error = None, f"{type(exc).__name__}: {exc}"
            if save:
                cam = next(iter(views.values()))
                frame = task.render((cam,))[cam]
                video.append(np.ascontiguousarray(frame[::-1, ::-1]) if rotate else frame)
            success = task.success()
            if success or steps >= max_steps:
                break
    info = {"seed": seed, "instruction": task.instruction, "success": bool(success), "steps": steps,
            "policy_calls": calls, "wall_s": time.perf_counter() - t0, "reset_s": reset_s,
            "infer_ms_mean": float(np.mean(infer_ms)) if infer_ms else None,
            "server_ms_mean": float(np.mean(server_ms)) if server_ms else None,
            "roundtrip_ms_mean": float(np.mean(roundtrip_ms)) if roundtrip_ms else None,
            "sim_step_ms_mean": float(np.mean(sim_ms)) if sim_ms else None}
    if tracker is not None:
        info.update(tracker.info(bool(success)))
    elif tracker_error:
        info["outcome_error"] = tracker_error
    arrays = None
    if save:
        arrays = {"video": np.stack(video) if video else np.zeros((0, task.size, task.size, 3), np.uint8),
                  "query_frames": np.stack(query_frames) if query_frames else np.zeros((0,), np.uint8),
                  "query_steps": np.asarray(query_steps, dtype=np.int32)}
        for pv in views:
            if aff_probs[pv] and len(aff_probs[pv]) == calls:
                arrays[f"aff_probs.{pv}"] = np.stack(aff_probs[pv])
                arrays[f"aff_selected.{pv}"] = np.stack(aff_sel[pv])
    return info, arrays


def run_job(job: dict) -> int:
    mode = job["mode"]
    if mode not in ("record", "eval"):
        raise ValueError(f"job mode must be 'record' or 'eval', got {mode!r}")
    name = job["task"]
    spec = make_spec(name, job.get("spec") or {})
    out_dir = Path(job["out_dir"])
    (out_dir / "episodes").mkdir(parents=True, exist_ok=True)
    todo = [e for e in job["episodes"] if not _episode_paths(out_dir, int(e["id"]))[0].exists()]
    if not todo:
        return 0
    t_build = time.perf_counter()
    task = make_task(name, spec)
    print(f"worker {os.getpid()}: built {name} in {time.perf_counter() - t_build:.1f}s; "
          f"{len(todo)} episodes", file=sys.stderr, flush=True)
    client = None
    if mode == "eval":
        from affordvla_client import PolicyClient

        client = PolicyClient(job["server"], timeout=float(job.get("request_timeout_s", 300)))
    rollouts = set(int(i) for i in job.get("rollouts", []))
    try:
        for e in todo:
            ep_id, seed = int(e["id"]), int(e["seed"])
            scene = {k: v for k, v in e.items() if k not in ("id", "seed", "max_steps")}
            js, npz = _episode_paths(out_dir, ep_id)
            if mode == "record":
                info, arrays = record_episode(task, name, seed, float(job.get("expert_noise", 0.0)),
                                              int(job.get("steps_after_success", 3)), scene)
            else:
                protocol = dict(job["protocol"])
                if e.get("max_steps") is not None:
                    protocol["max_steps"] = int(e["max_steps"])
                try:
                    info, arrays = eval_episode(task, client, seed, protocol, ep_id in rollouts, scene,
                                                noise_seed=_noise_seed(job, ep_id))
                except Exception as exc:  # an episode the task cannot run (LIBERO-Plus: assets missing)
                    if not getattr(exc, "episode_status", None):
                        raise
                    print(f"worker {os.getpid()}: episode {ep_id}: {exc}", file=sys.stderr, flush=True)
                    info, arrays = {"seed": seed, "success": None, "steps": 0, "status": exc.episode_status,
                                    "error": str(exc), **scene, **exc.episode_info()}, None
                info["max_steps"] = int(protocol["max_steps"])
            if hasattr(task, "episode_info") and not info.get("status"):
                info.update(task.episode_info())
            info.update({"id": ep_id, "task": name, "worker_pid": os.getpid()})
            if arrays is not None:
                write_npz(npz, arrays)
                info["arrays"] = npz.name
            write_json(js, info)
            print(json.dumps({"episode": ep_id, "success": info["success"], "steps": info["steps"]}), flush=True)
    finally:
        if client is not None:
            client.close()
        task.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m affordvla_sim.worker JOB.json", file=sys.stderr)
        return 2
    job = json.loads(Path(argv[0]).read_text())
    return run_job(job)


if __name__ == "__main__":
    sys.exit(main())
