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

LIBERO-Plus (``sim=libero_plus``, the same venv; configs/sim/libero_plus.yaml)::

    python -m affordvla.evaluate checkpoint=PATH sim=libero_plus categories=[camera,robot,language,noise] tasks_per_category=N

runs each selected task once with LIBERO's protocol of its suite and adds ``per_category`` and
``libero_plus`` (per category: counts, or ``{"status": "assets missing", "fix": CMD}``), the
shape :func:`affordvla.reporting.tables.libero_plus_table` takes; ``table.md`` is that table (LIBERO:
:func:`affordvla.reporting.tables.libero_table`), and ``plan.classification`` says where the categories came
from (a task_classification.json, or the built-in rules).

Throughput, for every sim: ``shard=i/n`` runs episodes i, i+n, ... of the plan (n machines or a
job array cover it exactly once; each shard's results.json records the shard, its episodes and
their results); ``python -m affordvla.evaluate merge=[DIR,...] out=DIR`` (or ``merge='eval/x-shard*'``)
combines them into what one run gives, and exits 2 when the shards disagree on the checkpoint,
sim, protocol, spec or plan, or an episode is missing or duplicated. Each policy query is seeded
from (seed, episode id, query index), so an episode's actions do not depend on the shard or
worker that ran it.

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

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
from omegaconf import OmegaConf

from affordvla import cli
from affordvla.config.checks import check_noise_scale
from affordvla.config.schema import EvalEpisodes
from affordvla.config.store import config_dir
from affordvla.errors import ConfigError
from affordvla.evaluation.shards import MergeConfig, _merge, parse_shard, plan_digest
from affordvla.evaluation.benchmarks import benchmark_for, write_tables
from affordvla.evaluation.summary import markdown, summarise
from affordvla.reporting.figures import overlay_grid, write_video
from affordvla.simulation.workers import SIM_VENVS, EpisodeJob, WorkerPool, sim_python
from affordvla.utils.io import atomic_path, atomic_write_text


@dataclass
class ProtocolConfig:
    max_steps: int = cli.option(60, "control steps per episode before it counts as failed")
    wait_steps: int = cli.option(0, "no-op steps at the start of an episode (objects settle; LIBERO: 10)")
    execute_steps: Optional[int] = cli.option(8, "actions of each predicted chunk executed before the next query (null: the whole chunk)")
    rotate_180: bool = cli.option(False, "rotate rendered images by 180 degrees before sending them (LIBERO's cameras)")
    views: Dict[str, str] = cli.option(help="policy view name -> sim camera name (empty: the task's defaults)", default_factory=dict)
    max_steps_per_suite: Dict[str, int] = cli.option(
        help="suite -> max_steps (suite sims: LIBERO), taking precedence over max_steps", default_factory=dict)
    image_size: Any = cli.option(None, "side the sent images are resized to: null (as rendered), an int, or model "
                                       "(the checkpoint's data.image_size)")
    gripper: str = cli.option("none", "gripper command mapping before the env (affordvla_sim.worker)",
                              choices=("none", "binarize_01", "binarize_pm1"))


@dataclass
class EvalConfig(EvalEpisodes):
    checkpoint: str = cli.option(help="a .ckpt written by affordvla.fit, an exported policy folder or a DeepSpeed folder")
    task: str = cli.option("pick_cube", "sim task the workers run (set by the sim preset)")
    venv: str = cli.option("sim", "which venv's python runs the workers (affordvla.simulation.workers.SIM_VENVS: sim, libero, maniskill)")
    spec: Dict[str, Any] = cli.option(help="task spec overrides (spec.KEY=VALUE)", default_factory=dict)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    suite: Any = cli.option(None, "suite sims (LIBERO): a suite, a list of suites, or all")
    tasks: Optional[List[int]] = cli.option(None, "suite sims: task ids (null: every task)")
    categories: Any = cli.option(None, "LIBERO-Plus: categories (a list, a name, or all = the seven)")
    tasks_per_category: Optional[int] = cli.option(None, "LIBERO-Plus: tasks of each category (null: all)")
    classification: Optional[str] = cli.option(
        None, "LIBERO-Plus: upstream's task_classification.json (null: .cache/liberoplus/task_classification.json "
              "when it exists, else the built-in name rules)")
    max_steps: Optional[int] = cli.option(None, "overrides protocol.max_steps and every protocol.max_steps_per_suite entry (smoke runs)")
    shard: Optional[str] = cli.option(None, "i/n (0 <= i < n): run only episodes i, i+n, i+2n, ... of the plan (merge with merge=[DIR,...])")
    out: Optional[str] = cli.option(None, "output folder (null: <checkpoint's run>/eval/<sim>-step<N>)")
    videos: int = cli.option(2, "rollout videos of the first N episodes")
    overlay_frames: int = cli.option(6, "frames per overlay image (what the policy saw, with its predicted mask)")
    device: str = cli.option("cpu", "torch device of the policy server")
    dtype: str = cli.option("auto", "the policy server's parameter dtype: auto (bfloat16 on CUDA, float32 on CPU), "
                                    "float32, bfloat16", choices=("auto", "float32", "bfloat16"))
    max_batch: Optional[int] = cli.option(None, "the server batches the workers' queries up to this many per forward "
                                                "pass (null: workers; 1: serialised)")
    batch_window_ms: float = cli.option(2.0, "how long the server waits for more queries to batch with the first")
    num_steps: Optional[int] = cli.option(None, "flow-matching integration steps (null: the checkpoint's)")
    noise_scale: Optional[float] = cli.option(None, "scale of the flow's starting noise, in [0, 1] (null: the checkpoint's action_head.noise_scale)")
    episode_timeout_s: float = cli.option(300.0, "a worker that finishes no episode for this long is restarted")
    max_restarts: int = cli.option(2, "restarts per worker before its episodes count as lost")
    overwrite: bool = cli.option(False, "replace an existing out folder's results")


def sim_presets() -> dict[str, Path]:
    return {p.stem: p for p in sorted((config_dir() / "sim").glob("*.yaml"))}


def compose_eval_config(argv: list[str]):
    """Schema <- configs/sim/<sim>.yaml <- command line (a typed DictConfig); raises ConfigError."""
    sim = next((a.split("=", 1)[1] for a in argv if a.startswith("sim=")), EvalConfig.sim)
    presets = sim_presets()
    if sim not in presets:
        raise ConfigError(f"sim={sim!r} is not a valid choice; valid choices: {', '.join(presets)} (configs/sim/)")
    return cli.parse_config(EvalConfig, argv, bases=[OmegaConf.load(presets[sim])], as_object=False)


def check_eval_config(cfg, policy_cfg=None) -> None:
    """An evaluate config's checks that need no simulator: counts, the protocol, the benchmark's keys,
    the shard and the task spec; with the checkpoint's ``policy_cfg``, that its views, chunk and
    state/action dims fit the task. Raises ConfigError."""
    # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
    from affordvla_sim.tasks import make_spec
    from affordvla_sim.worker import GRIPPER_MAPS

    if cfg.trials < 1:
        raise ConfigError(f"trials={cfg.trials}: need at least 1 episode")
    if cfg.workers < 1:
        raise ConfigError(f"workers={cfg.workers}: need at least 1 worker")
    if cfg.max_batch is not None and cfg.max_batch < 1:
        raise ConfigError(f"max_batch={cfg.max_batch}: need at least 1 (1: serialised inference)")
    if not 0 <= cfg.batch_window_ms <= 1000:
        raise ConfigError(f"batch_window_ms={cfg.batch_window_ms}: must be in [0, 1000]")
    if cfg.venv not in SIM_VENVS:
        raise ConfigError(f"venv={cfg.venv!r}; known sim venvs: {', '.join(SIM_VENVS)}")
    if cfg.max_steps is not None and cfg.max_steps < 1:
        raise ConfigError(f"max_steps={cfg.max_steps}: need at least 1")
    if cfg.num_steps is not None and cfg.num_steps < 1:
        raise ConfigError(f"num_steps={cfg.num_steps}: need at least 1 flow-matching step (null: the checkpoint's)")
    check_noise_scale(cfg.noise_scale)
    p = cfg.protocol
    if p.max_steps < 1 or p.wait_steps < 0 or (p.execute_steps is not None and p.execute_steps < 1):
        raise ConfigError(f"protocol: max_steps>=1, wait_steps>=0, execute_steps>=1 or null; got {OmegaConf.to_container(p)}")
    if p.gripper not in GRIPPER_MAPS:
        raise ConfigError(f"protocol.gripper={p.gripper!r}; options: {', '.join(GRIPPER_MAPS)}")
    if not (p.image_size is None or p.image_size == "model" or (isinstance(p.image_size, int) and p.image_size >= 8)):
        raise ConfigError(f"protocol.image_size={p.image_size!r}: null, \"model\" or a side >= 8 pixels")
    bad = {k: v for k, v in p.max_steps_per_suite.items() if v < 1}
    if bad:
        raise ConfigError(f"protocol.max_steps_per_suite: values must be >= 1, got {bad}")
    benchmark_for(cfg.task).plan(cfg)
    parse_shard(cfg.shard)
    try:
        spec = make_spec(cfg.task, OmegaConf.to_container(cfg.spec))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    cams = set(spec.cameras)
    bad = {k: v for k, v in p.views.items() if v not in cams}
    if bad:
        raise ConfigError(f"protocol.views maps to cameras {bad} the task does not render; it has {sorted(cams)}")
    if policy_cfg is not None:
        views = list(policy_cfg.data.views)
        if sorted(p.views) != sorted(views):
            raise ConfigError(f"protocol.views has {sorted(p.views)}; the checkpoint's policy uses views {views} "
                                  "(set protocol.views.<view>=<camera> for each)")
        ah = policy_cfg.action_head
        if p.execute_steps is not None and p.execute_steps > ah.chunk_size:
            raise ConfigError(f"protocol.execute_steps={p.execute_steps} exceeds the policy's chunk_size={ah.chunk_size}")
        # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
        from affordvla_sim.tasks import TASKS

        task_cls = TASKS[cfg.task][1]
        if ah.action_dim != task_cls.action_dim or ah.state_dim != task_cls.state_dim:
            raise ConfigError(f"the policy has state_dim={ah.state_dim}, action_dim={ah.action_dim}; task "
                                  f"{cfg.task!r} has {task_cls.state_dim} and {task_cls.action_dim}")
        check_render_matches_recording(cfg, spec, policy_cfg)


#: spec keys that change what the frames look like: an evaluation must render as the training data was recorded
RENDER_KEYS = ("renderer", "camera_size")


def check_render_matches_recording(cfg, spec, policy_cfg) -> None:
    """A policy trained on frames this project recorded (the checkpoint's ``record`` section, same sim
    task) is evaluated on frames rendered the same way: ``spec.renderer`` / ``spec.camera_size`` that
    differ from the recording's fail naming the values to pass. Raises ConfigError."""
    rec = policy_cfg.get("record")
    if not rec or not rec.get("enabled") or rec.get("task") != cfg.task:
        return
    recorded = rec.get("spec") or {}
    recorded = OmegaConf.to_container(recorded) if OmegaConf.is_config(recorded) else dict(recorded)
    # lazy: affordvla_sim's task registry (+20 ms), see check_eval_config
    from affordvla_sim.tasks import make_spec

    want = make_spec(cfg.task, dict(recorded))
    diff = {k: (getattr(want, k), getattr(spec, k)) for k in RENDER_KEYS
            if hasattr(want, k) and getattr(want, k) != getattr(spec, k)}
    if diff:
        fix = " ".join(f"spec.{k}={a}" for k, (a, _) in diff.items())
        got = ", ".join(f"spec.{k}={b}" for k, (_, b) in diff.items())
        raise ConfigError(f"the checkpoint's policy was trained on {cfg.task} frames recorded with {fix}; this "
                          f"evaluation renders {got}: pass {fix}")


def evaluate(cfg, progress: bool = True) -> dict[str, Any]:
    # lazy: inference.checkpoint/server import torch and transformers (+4.6 s); `evaluate --help` takes ~0.3 s
    from affordvla.inference.checkpoint import checkpoint_summary, is_checkpoint
    from affordvla.inference.server import server_from_checkpoint

    t_start = time.perf_counter()
    ckpt_path = Path(cfg.checkpoint)
    if not is_checkpoint(ckpt_path):  # a file, a DeepSpeed folder or an exported policy folder
        raise ConfigError(f"checkpoint={cfg.checkpoint!r} is not a checkpoint (a .ckpt file, a DeepSpeed checkpoint "
                              "folder or a folder from affordvla.export)" if ckpt_path.exists() else f"checkpoint={cfg.checkpoint!r} does not exist")
    python = sim_python(cfg.venv)  # a missing venv fails before the checkpoint is read
    policy_cfg, step = checkpoint_summary(ckpt_path)
    if not cfg.protocol.views:
        cfg.protocol.views = {v: v for v in policy_cfg.data.views}
    check_eval_config(cfg, policy_cfg)
    bench = benchmark_for(cfg.task)
    plan = bench.plan(cfg)
    shard = parse_shard(cfg.shard)
    name = bench.run_name(cfg, plan)
    if shard is not None:
        name = f"{name}-shard{shard[0]}of{shard[1]}"
    out = Path(cfg.out) if cfg.out else ckpt_path.parent.parent / "eval" / f"{name}-step{step}"
    if (out / "results.json").exists() and not cfg.overwrite:
        raise ConfigError(f"{out}/results.json exists; pass overwrite=true or another out=")
    if cfg.overwrite and (out / "episodes").exists():
        import shutil

        shutil.rmtree(out / "episodes")
    out.mkdir(parents=True, exist_ok=True)
    resolved = OmegaConf.to_container(cfg, resolve=True)

    # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
    from affordvla_sim.tasks import make_spec, spec_to_dict

    spec = spec_to_dict(make_spec(cfg.task, OmegaConf.to_container(cfg.spec)))
    episodes = bench.episodes(cfg, plan, spec, python)
    protocol = OmegaConf.to_container(cfg.protocol, resolve=True)
    if protocol["image_size"] == "model":
        protocol["image_size"] = policy_cfg.data.get("image_size")
        protocol["image_size_from"] = "checkpoint data.image_size"
    if cfg.max_steps is not None:
        protocol["max_steps"] = int(cfg.max_steps)
        protocol["max_steps_override"] = int(cfg.max_steps)
    protocol.update(bench.protocol_info(cfg, plan, episodes))
    protocol["policy_noise"] = "seeded per request from (seed, episode id, query index)"
    ah = policy_cfg.action_head
    protocol["flow_steps"] = int(ah.num_inference_steps if cfg.num_steps is None else cfg.num_steps)
    protocol["noise_scale"] = float(ah.noise_scale if cfg.noise_scale is None else cfg.noise_scale)
    plan_info = {"episodes_total": len(episodes), "sha256": plan_digest(episodes), **bench.plan_info(cfg, plan)}
    all_episodes = episodes
    if shard is not None:
        episodes = episodes[shard[0]::shard[1]]
        if not episodes:
            raise ConfigError(f"shard={cfg.shard}: the plan has {len(all_episodes)} episodes, none for this shard")
    server = server_from_checkpoint(ckpt_path, device=cfg.device, num_steps=cfg.num_steps, seed=int(cfg.seed),
                                    dtype=cfg.dtype, max_batch=cfg.max_batch or cfg.workers,
                                    batch_window_ms=cfg.batch_window_ms, noise_scale=cfg.noise_scale)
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
                     extra={"server": server.url, "protocol": protocol, "noise_seed": int(cfg.seed),
                            "rollouts": [e["id"] for e in episodes[: max(cfg.videos, 0)]]})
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
            with atomic_path(op, fsync=False, suffix=".png") as tmp:  # PIL picks the format from the extension
                Image.fromarray(grid).save(tmp)
            media["overlays"].append(str(op.relative_to(out)))
    total_s = time.perf_counter() - t_start
    report = {
        "checkpoint": str(ckpt_path.resolve()), "global_step": step, "sim": cfg.sim, "task": cfg.task,
        "trials": int(cfg.trials),  # as asked: episodes in all, or per task for suite sims
        **summary,
        "worker_failures": [f.to_dict() for f in pool.failures],
        **bench.entries(summary, episodes, results),
        "plan": plan_info,
        **({"shard": {"index": shard[0], "count": shard[1], "spec": cfg.shard, "episode_ids": [e["id"] for e in episodes],
                      "episodes": episodes, "episode_results": {str(i): results[i] for i in sorted(results)}}}
           if shard is not None else {}),
        "protocol": protocol, "spec": spec, "seeds": [e["seed"] for e in episodes],
        "workers": cfg.workers, "venv": cfg.venv, "python": str(python),
        "wall_s": total_s, "policy_load_s": t_policy - t_start, "episodes_wall_s": run_s,
        "episodes_per_min": 60.0 * summary["episodes"] / run_s if run_s > 0 else None,
        # the policy server's share of the episodes' wall time: near 1, the policy is the limit; low,
        # the simulators are
        "server": {"max_batch": server.max_batch, "batch_invariant": server.batch_invariant,
                   "dtype": str(server.dtype).replace("torch.", ""), "requests": server.stats["requests"],
                   "batches": server.stats["batches"], "busy_fraction":
                   server.stats["infer_ms_total"] / 1e3 / run_s if run_s > 0 else None},
        "sim_steps_per_s": summary["sim_steps"] / run_s if run_s > 0 else None,
        "media": media, "config": resolved,
        "policy": {"experiment": policy_cfg.name, "affordance": policy_cfg.affordance.source,
                   "pooling": policy_cfg.pooling.name},
    }
    atomic_write_text(out / "results.json", json.dumps(report, indent=1))
    write_tables(out, report)
    md = markdown(summary, f"{name}: {ckpt_path.name} (step {step}), {summary['episodes']} episodes")
    md += (f"\n{cfg.workers} worker(s): {report['episodes_per_min']:.1f} episodes/min, "
           f"{report['sim_steps_per_s']:.1f} sim steps/s overall; policy "
           f"{summary['timing']['infer_ms_mean'] or 0:.1f} ms per chunk. Protocol: {json.dumps(protocol)}\n")
    if pool.failures:
        md += "\nWorker failures:\n" + "".join(f"- {f.worker}: {f.reason} (log {f.log})\n" for f in pool.failures)
    atomic_write_text(out / "results.md", md)
    report["out"] = str(out)
    return report


def _evaluate(cfg) -> int:
    try:
        check_eval_config(cfg)
        report = evaluate(cfg)
    except FileNotFoundError as exc:
        raise ConfigError(str(exc)) from None
    print((Path(report["out"]) / "results.md").read_text())
    print(f"[affordvla] evaluation written to {report['out']}/results.json")
    return 0 if report["episodes"] > 0 else 1


def _epilog() -> str:
    lines = ["merging shards: python -m affordvla.evaluate merge=[DIR,...] out=DIR [overwrite=false]",
             *(f"  {k.key:<10} {k.type:<6} = {k.default}  {k.help}" for k in cli.keys(MergeConfig)),
             "", "sim presets (configs/sim/): " + ", ".join(sim_presets())]
    return "\n".join(lines)


COMMAND = cli.Command("evaluate", EvalConfig, __doc__, parser=compose_eval_config, epilog=_epilog)
MERGE_COMMAND = cli.Command("evaluate", MergeConfig, __doc__)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a.startswith("merge=") for a in argv):
        return cli.run(MERGE_COMMAND, _merge, argv)
    return cli.run(COMMAND, _evaluate, argv)


if __name__ == "__main__":
    sys.exit(main())
