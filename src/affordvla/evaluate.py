"""``python -m affordvla.evaluate checkpoint=PATH sim=NAME trials=N workers=W [key=value ...]``

Evaluates a checkpoint file in sim workers (their own venv, see affordvla_sim): a policy server is
started in this process on 127.0.0.1, W worker processes run the episodes and query it. Writes to
``out`` (default ``<checkpoint's run>/eval/<sim>-step<N>``, ``<sim>-<suites>-step<N>`` for LIBERO):

LIBERO (``sim=libero``, the LIBERO venv: ``bash tools/setup_libero_venv.sh``)::

    python -m affordvla.evaluate checkpoint=PATH sim=libero suite=libero_object trials=50 workers=2
    ... suite=all | suite=[libero_goal,libero_10]  tasks=[0,3]  max_steps=40

runs ``trials`` episodes per task (init states 0..trials-1 of the suite's fixed init states) with
the protocol of configs/sim/libero.yaml, and adds per-suite results (``per_suite``: success, 95%
Wilson interval and per task) and ``suite_average`` (the mean of the suite success rates).

- ``results.json``: overall and per-task success with 95% Wilson intervals, lost episodes, worker
  failures, timing (sim steps/s, episodes/min, inference ms), the protocol and the config;
- ``results.md``: the same as a markdown table (also printed);
- ``videos/<id>.mp4``: rollouts of the first ``videos`` episodes;
- ``overlays/<id>.png``: the frames the policy saw, with the predicted affordance mask and the
  selected top-k patches drawn on them.

Episode i uses seed ``seed + i``: the seed draws the scene, so the same seed and trials give the
same initial states. Config errors exit with code 2 before any model or worker starts.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from affordvla.config.store import config_dir
from affordvla.utils.stats import wilson_interval
from affordvla.utils.io import atomic_write_text


@dataclass
class ProtocolConfig:
    max_steps: int = 60
    wait_steps: int = 0
    execute_steps: Optional[int] = 8
    rotate_180: bool = False
    views: Dict[str, str] = field(default_factory=dict)
    #: suite -> max_steps (suite sims: LIBERO), taking precedence over max_steps
    max_steps_per_suite: Dict[str, int] = field(default_factory=dict)
    #: side the sent images are resized to: null (as rendered), an int, or "model" (the
    #: checkpoint's data.image_size, the size its training images had; as rendered when that is null)
    image_size: Any = None
    #: gripper command mapping before the env: none | binarize_01 | binarize_pm1 (affordvla_sim.worker)
    gripper: str = "none"


@dataclass
class EvalConfig:
    checkpoint: str = MISSING
    sim: str = "pick_cube"
    task: str = "pick_cube"
    #: which venv's python runs the workers (affordvla.sim.workers.SIM_VENVS: sim, libero)
    venv: str = "sim"
    spec: Dict[str, Any] = field(default_factory=dict)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    #: suite sims (LIBERO): a suite, a list of suites, or all; tasks: task ids (null: every task)
    suite: Any = None
    tasks: Optional[List[int]] = None
    #: overrides protocol.max_steps and every protocol.max_steps_per_suite entry (smoke runs)
    max_steps: Optional[int] = None
    #: episodes in all, or per task for suite sims
    trials: int = 20
    workers: int = 1
    seed: int = 1_000_000  # disjoint from the seeds `affordvla.record` uses by default
    out: Optional[str] = None
    videos: int = 2
    overlay_frames: int = 6
    device: str = "cpu"
    num_steps: Optional[int] = None
    episode_timeout_s: float = 300.0
    max_restarts: int = 2
    overwrite: bool = False


class EvalConfigError(ValueError):
    pass


def sim_presets() -> dict[str, Path]:
    return {p.stem: p for p in sorted((config_dir() / "sim").glob("*.yaml"))}


def compose_eval_config(argv: list[str]):
    """Schema <- configs/sim/<sim>.yaml <- command line; unknown keys fail naming the valid ones."""
    for arg in argv:
        if "=" not in arg:
            raise EvalConfigError(f"arguments are key=value, got {arg!r}")
    cli = OmegaConf.from_dotlist(argv)
    schema = OmegaConf.structured(EvalConfig)
    sim = cli.get("sim", schema.sim)
    presets = sim_presets()
    if sim not in presets:
        raise EvalConfigError(f"unknown sim={sim!r}; configs/sim has: {', '.join(presets)}")
    try:
        cfg = OmegaConf.merge(schema, OmegaConf.load(presets[sim]), cli)
        OmegaConf.to_container(cfg, throw_on_missing=True)
    except OmegaConfBaseException as exc:
        msg = str(exc).splitlines()[0]
        keys = ", ".join(f.name for f in dataclasses.fields(EvalConfig))
        raise EvalConfigError(f"{msg} (valid keys: {keys}; protocol.* {', '.join(f.name for f in dataclasses.fields(ProtocolConfig))})") from None
    return cfg


def suite_plan(cfg) -> list[tuple[str, list[int], int]] | None:
    """For a suite sim (LIBERO): [(suite, task ids, max_steps)]; None for the others."""
    if cfg.task != "libero":
        if cfg.suite is not None or cfg.tasks is not None:
            raise EvalConfigError(f"suite= and tasks= are for suite sims (sim=libero); task {cfg.task!r} has none")
        return None
    from affordvla_sim.tasks.libero import INIT_STATES_PER_TASK, SUITES, resolve_suites

    suite = cfg.suite
    if OmegaConf.is_config(suite):
        suite = OmegaConf.to_container(suite)
    try:
        suites = resolve_suites(suite)
    except ValueError as exc:
        raise EvalConfigError(str(exc)) from None
    if cfg.trials > INIT_STATES_PER_TASK:
        raise EvalConfigError(f"trials={cfg.trials}: LIBERO has {INIT_STATES_PER_TASK} fixed init states per task")
    per_suite = dict(cfg.protocol.max_steps_per_suite)
    plan = []
    for s in suites:
        tasks = list(range(SUITES[s])) if cfg.tasks is None else [int(t) for t in cfg.tasks]
        bad = [t for t in tasks if not 0 <= t < SUITES[s]]
        if bad or not tasks:
            raise EvalConfigError(f"tasks={list(cfg.tasks or [])}: {s} has tasks 0..{SUITES[s] - 1}")
        if cfg.max_steps is None and s not in per_suite:
            raise EvalConfigError(f"protocol.max_steps_per_suite has no entry for {s} (has {sorted(per_suite)}); "
                                  f"set protocol.max_steps_per_suite.{s}=N or max_steps=N")
        plan.append((s, tasks, int(cfg.max_steps if cfg.max_steps is not None else per_suite[s])))
    return plan


def validate(cfg, policy_cfg=None) -> None:
    from affordvla.sim.workers import SIM_VENVS
    from affordvla_sim.tasks import make_spec
    from affordvla_sim.worker import GRIPPER_MAPS

    if cfg.trials < 1:
        raise EvalConfigError(f"trials={cfg.trials}: need at least 1 episode")
    if cfg.workers < 1:
        raise EvalConfigError(f"workers={cfg.workers}: need at least 1 worker")
    if cfg.venv not in SIM_VENVS:
        raise EvalConfigError(f"venv={cfg.venv!r}; known sim venvs: {', '.join(SIM_VENVS)}")
    if cfg.max_steps is not None and cfg.max_steps < 1:
        raise EvalConfigError(f"max_steps={cfg.max_steps}: need at least 1")
    p = cfg.protocol
    if p.max_steps < 1 or p.wait_steps < 0 or (p.execute_steps is not None and p.execute_steps < 1):
        raise EvalConfigError(f"protocol: max_steps>=1, wait_steps>=0, execute_steps>=1 or null; got {OmegaConf.to_container(p)}")
    if p.gripper not in GRIPPER_MAPS:
        raise EvalConfigError(f"protocol.gripper={p.gripper!r}; options: {', '.join(GRIPPER_MAPS)}")
    if not (p.image_size is None or p.image_size == "model" or (isinstance(p.image_size, int) and p.image_size >= 8)):
        raise EvalConfigError(f"protocol.image_size={p.image_size!r}: null, \"model\" or a side >= 8 pixels")
    bad = {k: v for k, v in p.max_steps_per_suite.items() if v < 1}
    if bad:
        raise EvalConfigError(f"protocol.max_steps_per_suite: values must be >= 1, got {bad}")
    suite_plan(cfg)
    try:
        spec = make_spec(cfg.task, OmegaConf.to_container(cfg.spec))
    except ValueError as exc:
        raise EvalConfigError(str(exc)) from None
    cams = set(spec.cameras)
    bad = {k: v for k, v in p.views.items() if v not in cams}
    if bad:
        raise EvalConfigError(f"protocol.views maps to cameras {bad} the task does not render; it has {sorted(cams)}")
    if policy_cfg is not None:
        views = list(policy_cfg.data.views)
        if sorted(p.views) != sorted(views):
            raise EvalConfigError(f"protocol.views has {sorted(p.views)}; the checkpoint's policy uses views {views} "
                                  "(set protocol.views.<view>=<camera> for each)")
        ah = policy_cfg.action_head
        if p.execute_steps is not None and p.execute_steps > ah.chunk_size:
            raise EvalConfigError(f"protocol.execute_steps={p.execute_steps} exceeds the policy's chunk_size={ah.chunk_size}")
        from affordvla_sim.tasks import TASKS

        task_cls = TASKS[cfg.task][1]
        if ah.action_dim != task_cls.action_dim or ah.state_dim != task_cls.state_dim:
            raise EvalConfigError(f"the policy has state_dim={ah.state_dim}, action_dim={ah.action_dim}; task "
                                  f"{cfg.task!r} has {task_cls.state_dim} and {task_cls.action_dim}")


# ---- outputs ---------------------------------------------------------------------------------
def write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    import av

    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    h, w = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2
    with av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": "20"}
        for f in frames:
            for pkt in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h, :w]), format="rgb24")):
                container.mux(pkt)
        for pkt in stream.encode():
            container.mux(pkt)
    tmp.replace(path)


def overlay(image: np.ndarray, probs: np.ndarray | None, selected: np.ndarray | None) -> np.ndarray:
    """The predicted mask as a red tint (alpha = probability) and selected patches as green boxes."""
    img = image.astype(np.float32)
    h, w = img.shape[:2]
    if probs is not None:
        gh, gw = probs.shape
        up = np.kron(probs.astype(np.float32), np.ones((math.ceil(h / gh), math.ceil(w / gw)), np.float32))[:h, :w]
        a = 0.6 * up[..., None]
        img = img * (1 - a) + np.array([255.0, 30.0, 30.0]) * a
        if selected is not None:
            ph, pw = h / gh, w / gw
            for idx in np.asarray(selected).reshape(-1):
                r, c = divmod(int(idx), gw)
                y0, y1, x0, x1 = int(r * ph), int((r + 1) * ph) - 1, int(c * pw), int((c + 1) * pw) - 1
                for y, x in ((slice(y0, y0 + 1), slice(x0, x1 + 1)), (slice(y1, y1 + 1), slice(x0, x1 + 1)),
                             (slice(y0, y1 + 1), slice(x0, x0 + 1)), (slice(y0, y1 + 1), slice(x1, x1 + 1))):
                    img[y, x] = (40.0, 255.0, 40.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def overlay_grid(arrays: dict[str, np.ndarray], views: list[str], max_frames: int) -> np.ndarray | None:
    frames = arrays.get("query_frames")
    if frames is None or frames.ndim != 5 or len(frames) == 0:
        return None
    idx = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    rows = []
    for vi, v in enumerate(views):
        probs, sel = arrays.get(f"aff_probs.{v}"), arrays.get(f"aff_selected.{v}")
        rows.append(np.concatenate([overlay(frames[i, vi], None if probs is None else probs[i],
                                            None if sel is None else np.flatnonzero(sel[i])) for i in idx], axis=1))
    return np.concatenate(rows, axis=0)


def _task_key(r: dict) -> str:
    """Per-task grouping: the instruction, or ``<suite>/<task id>`` for suite sims (LIBERO)."""
    return f"{r['suite']}/{int(r['task_id']):02d}" if r.get("suite") else r["instruction"]


def _rate(entry: dict[str, Any]) -> dict[str, Any]:
    entry["success_rate"] = entry["successes"] / entry["n"] if entry["n"] else None
    entry["ci95"] = list(wilson_interval(entry["successes"], entry["n"]))
    return entry


def summarise(results: dict[int, dict], requested: list[int]) -> dict[str, Any]:
    done = [results[i] for i in requested if i in results]
    succ = sum(bool(r["success"]) for r in done)
    per_task: dict[str, dict[str, Any]] = {}
    for r in done:
        t = per_task.setdefault(_task_key(r), {"n": 0, "successes": 0})
        if r.get("suite"):
            t.update(suite=r["suite"], task_id=int(r["task_id"]), instruction=r["instruction"],
                     task_name=r.get("task_name"))
        t["n"] += 1
        t["successes"] += int(bool(r["success"]))
    for t in per_task.values():
        _rate(t)
    per_suite: dict[str, dict[str, Any]] = {}
    for r in done:
        if not r.get("suite"):
            continue
        e = per_suite.setdefault(r["suite"], {"n": 0, "successes": 0, "steps": 0, "wall_s": 0.0, "tasks": []})
        e["n"] += 1
        e["successes"] += int(bool(r["success"]))
        e["steps"] += int(r["steps"])
        e["wall_s"] += float(r.get("wall_s") or 0.0)
        if _task_key(r) not in e["tasks"]:
            e["tasks"].append(_task_key(r))
    for e in per_suite.values():
        _rate(e)
        e["episode_wall_s_mean"] = e.pop("wall_s") / e["n"]
        e["steps_mean"] = e.pop("steps") / e["n"]
        e["tasks"] = sorted(e["tasks"])
    env_build = [r["env_build_s"] for r in done if r.get("env_build_s") is not None]
    env_reset = [r["env_reset_s"] for r in done if r.get("env_reset_s") is not None]
    steps = sum(r["steps"] for r in done)
    sim_ms = [r["sim_step_ms_mean"] for r in done if r.get("sim_step_ms_mean") is not None]
    infer = [r["infer_ms_mean"] for r in done if r.get("infer_ms_mean") is not None]
    rtt = [r["roundtrip_ms_mean"] for r in done if r.get("roundtrip_ms_mean") is not None]
    return {
        "episodes": len(done), "successes": succ,
        "success_rate": succ / len(done) if done else None,
        "success_ci95": list(wilson_interval(succ, len(done))),
        "per_task": dict(sorted(per_task.items())),
        "lost_episodes": [i for i in requested if i not in results],
        "sim_steps": steps,
        "timing": {"sim_step_ms_mean": float(np.mean(sim_ms)) if sim_ms else None,
                   "infer_ms_mean": float(np.mean(infer)) if infer else None,
                   "roundtrip_ms_mean": float(np.mean(rtt)) if rtt else None,
                   **({"env_build_s_mean": float(np.mean(env_build)), "env_builds": len(env_build)} if env_build else {}),
                   **({"env_reset_s_mean": float(np.mean(env_reset))} if env_reset else {})},
        **({"per_suite": dict(sorted(per_suite.items())),
            "suite_average": float(np.mean([e["success_rate"] for e in per_suite.values()]))} if per_suite else {}),
    }


def markdown(summary: dict[str, Any], header: str) -> str:
    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f}%"

    lines = [f"### {header}", "", "| task | successes | episodes | success | 95% CI |", "|---|---:|---:|---:|---|"]
    for name, t in summary["per_task"].items():
        label = f"{name}: {t['instruction']}" if t.get("instruction") else name
        lines.append(f"| {label} | {t['successes']} | {t['n']} | {pct(t['success_rate'])} | "
                     f"[{pct(t['ci95'][0])}, {pct(t['ci95'][1])}] |")
    for name, e in (summary.get("per_suite") or {}).items():
        lines.append(f"| *{name}* | *{e['successes']}* | *{e['n']}* | *{pct(e['success_rate'])}* | "
                     f"[{pct(e['ci95'][0])}, {pct(e['ci95'][1])}] |")
    lo, hi = summary["success_ci95"]
    lines.append(f"| **all** | **{summary['successes']}** | **{summary['episodes']}** | "
                 f"**{pct(summary['success_rate'])}** | [{pct(lo)}, {pct(hi)}] |")
    if summary.get("suite_average") is not None:
        lines += ["", f"Suite average (mean of the suite success rates): {pct(summary['suite_average'])}"]
    if summary["lost_episodes"]:
        lines += ["", f"Lost (never finished, not counted): episodes {summary['lost_episodes']}"]
    return "\n".join(lines) + "\n"


def evaluate(cfg, progress: bool = True) -> dict[str, Any]:
    from affordvla.checkpoint import checkpoint_summary, is_checkpoint
    from affordvla.serve import server_from_checkpoint
    from affordvla.sim.workers import EpisodeJob, WorkerPool, sim_python

    t_start = time.perf_counter()
    ckpt_path = Path(cfg.checkpoint)
    if not is_checkpoint(ckpt_path):  # a file, a DeepSpeed folder or an exported policy folder
        raise EvalConfigError(f"checkpoint={cfg.checkpoint!r} is not a checkpoint (a .ckpt file, a DeepSpeed checkpoint "
                              "folder or a folder from affordvla.export)" if ckpt_path.exists() else f"checkpoint={cfg.checkpoint!r} does not exist")
    python = sim_python(cfg.venv)  # a missing venv fails before the checkpoint is read
    policy_cfg, step = checkpoint_summary(ckpt_path)
    if not cfg.protocol.views:
        cfg.protocol.views = {v: v for v in policy_cfg.data.views}
    validate(cfg, policy_cfg)
    plan = suite_plan(cfg)
    name = cfg.sim if plan is None else f"{cfg.sim}-{'+'.join(s.replace('libero_', '') for s, _, _ in plan)}"
    out = Path(cfg.out) if cfg.out else ckpt_path.parent.parent / "eval" / f"{name}-step{step}"
    if (out / "results.json").exists() and not cfg.overwrite:
        raise EvalConfigError(f"{out}/results.json exists; pass overwrite=true or another out=")
    if cfg.overwrite and (out / "episodes").exists():
        import shutil

        shutil.rmtree(out / "episodes")
    out.mkdir(parents=True, exist_ok=True)
    resolved = OmegaConf.to_container(cfg, resolve=True)

    from affordvla_sim.tasks import TASKS, make_spec, spec_to_dict

    spec = spec_to_dict(make_spec(cfg.task, OmegaConf.to_container(cfg.spec)))
    # a task that lists its own episodes (simpler_bridge: per env, scene configuration, horizon)
    planner = getattr(TASKS[cfg.task][1], "plan_episodes", None)
    if plan is None and planner is not None:
        episodes = planner(spec, cfg.trials, int(cfg.seed), max_steps=cfg.max_steps)
    elif plan is None:
        episodes = [{"id": i, "seed": int(cfg.seed) + i} for i in range(cfg.trials)]
    else:  # suite, task, init state i (the suite's fixed init states; the seed is its index)
        episodes = [{"suite": s, "task_id": t, "init_state": i, "seed": i, "max_steps": ms}
                    for s, tasks, ms in plan for t in tasks for i in range(cfg.trials)]
        for n, e in enumerate(episodes):
            e["id"] = n
    protocol = OmegaConf.to_container(cfg.protocol, resolve=True)
    if protocol["image_size"] == "model":
        protocol["image_size"] = policy_cfg.data.get("image_size")
        protocol["image_size_from"] = "checkpoint data.image_size"
    if cfg.max_steps is not None:
        protocol["max_steps"] = int(cfg.max_steps)
        protocol["max_steps_override"] = int(cfg.max_steps)
    if plan is not None:
        protocol["max_steps_used"] = {s: ms for s, _, ms in plan}
    elif planner is not None:
        protocol["max_steps_used"] = {str(ep.get("env_id", cfg.task)): int(ep["max_steps"]) for ep in episodes}
    server = server_from_checkpoint(ckpt_path, device=cfg.device, num_steps=cfg.num_steps, seed=int(cfg.seed))
    t_policy = time.perf_counter()
    server.start()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(episodes), desc=f"eval {name} step {step}", unit="ep", dynamic_ncols=True)
    succ = [0]

    def on_episode(r: dict) -> None:
        succ[0] += int(bool(r["success"]))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{succ[0]}/{bar.n}")

    pool = WorkerPool(out, workers=cfg.workers, episode_timeout_s=cfg.episode_timeout_s,
                      max_restarts=cfg.max_restarts, python=python)
    job = EpisodeJob(mode="eval", task=cfg.task, spec=spec, episodes=episodes,
                     extra={"server": server.url, "protocol": protocol,
                            "rollouts": list(range(min(cfg.videos, len(episodes))))})
    t_run = time.perf_counter()
    try:
        results = pool.run(job, on_episode=on_episode)
    finally:
        server.stop()
        if bar is not None:
            bar.close()
    run_s = time.perf_counter() - t_run
    summary = summarise(results, [e["id"] for e in episodes])
    views = list(protocol["views"])
    fps = int(spec.get("control_freq", 10))
    media = {"videos": [], "overlays": []}
    for ep_id in sorted(results):
        npz = out / "episodes" / f"{ep_id:06d}.npz"
        if not npz.exists():
            continue
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files}
        if arrays["video"].shape[0]:
            (out / "videos").mkdir(exist_ok=True)
            vp = out / "videos" / f"{ep_id:06d}.mp4"
            write_video(vp, arrays["video"], fps)
            media["videos"].append(str(vp.relative_to(out)))
        grid = overlay_grid(arrays, views, cfg.overlay_frames)
        if grid is not None:
            from PIL import Image

            (out / "overlays").mkdir(exist_ok=True)
            op = out / "overlays" / f"{ep_id:06d}.png"
            tmp = op.with_name(f".{op.name}.tmp.png")
            Image.fromarray(grid).save(tmp)
            tmp.replace(op)
            media["overlays"].append(str(op.relative_to(out)))
    total_s = time.perf_counter() - t_start
    report = {
        "checkpoint": str(ckpt_path.resolve()), "global_step": step, "sim": cfg.sim, "task": cfg.task,
        **summary,
        "worker_failures": [f.to_dict() for f in pool.failures],
        "protocol": protocol, "spec": spec, "seeds": [e["seed"] for e in episodes],
        "workers": cfg.workers, "venv": cfg.venv, "python": str(python),
        "wall_s": total_s, "policy_load_s": t_policy - t_start, "episodes_wall_s": run_s,
        "episodes_per_min": 60.0 * summary["episodes"] / run_s if run_s > 0 else None,
        "sim_steps_per_s": summary["sim_steps"] / run_s if run_s > 0 else None,
        "media": media, "config": resolved,
        "policy": {"experiment": policy_cfg.name, "affordance": policy_cfg.affordance.source,
                   "pooling": policy_cfg.pooling.name},
    }
    atomic_write_text(out / "results.json", json.dumps(report, indent=1))
    md = markdown(summary, f"{name}: {ckpt_path.name} (step {step}), {summary['episodes']} episodes")
    md += (f"\n{cfg.workers} worker(s): {report['episodes_per_min']:.1f} episodes/min, "
           f"{report['sim_steps_per_s']:.1f} sim steps/s overall; policy "
           f"{summary['timing']['infer_ms_mean'] or 0:.1f} ms per chunk. Protocol: {json.dumps(protocol)}\n")
    if pool.failures:
        md += "\nWorker failures:\n" + "".join(f"- {f.worker}: {f.reason} (log {f.log})\n" for f in pool.failures)
    atomic_write_text(out / "results.md", md)
    report["out"] = str(out)
    return report


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg = compose_eval_config(argv)
        validate(cfg)
        report = evaluate(cfg)
    except (EvalConfigError, FileNotFoundError) as exc:
        print(f"affordvla.evaluate: {exc}", file=sys.stderr)
        return 2
    print((Path(report["out"]) / "results.md").read_text())
    print(f"[affordvla] evaluation written to {report['out']}/results.json")
    return 0 if report["episodes"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
