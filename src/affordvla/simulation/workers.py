"""Running episodes in sim worker processes (the sim venv's python) and surviving their failures:
what evaluation (:mod:`affordvla.evaluation.runner`) and recording (:mod:`affordvla.data.record`) share.

The pool splits episodes over W workers, each a ``python -m affordvla_sim.worker JOB.json``
subprocess with its stderr in ``<out>/logs/worker-N.log``. A worker that exits non-zero, or
finishes no episode within ``episode_timeout_s``, is killed and reported (with the tail of its
log); its unfinished episodes go to a fresh worker, up to ``max_restarts`` times. Episodes whose
result file exists are done: nothing is counted twice, and nothing is invented for an episode
that never finished (it is reported as lost).
"""
from __future__ import annotations

import dataclasses
import json
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from affordvla.config.store import project_root
from affordvla.utils.io import atomic_write_text
from affordvla.utils.proc import open_log, spawn, tail

SIM_VENV_ENV = "AFFORDVLA_SIM_PYTHON"


@dataclasses.dataclass(frozen=True)
class SimVenv:
    """A venv that sim workers run in: its folder under the project root, the variable that
    overrides its interpreter, the command that creates it and what it holds."""

    folder: str
    env_var: str
    setup: str
    holds: str


#: venv name (a sim config's ``venv``) -> where its interpreter is
SIM_VENVS: dict[str, SimVenv] = {
    "sim": SimVenv(".venv-sim", SIM_VENV_ENV, "make sim-venv", "robosuite and mujoco"),
    "libero": SimVenv(".venv-libero", "AFFORDVLA_LIBERO_PYTHON", "bash tools/setup_libero_venv.sh",
                      "LIBERO, robosuite 1.4 and its assets"),
    "maniskill": SimVenv(".venv-maniskill", "AFFORDVLA_MANISKILL_PYTHON", "bash tools/setup_maniskill_venv.sh",
                         "ManiSkill3, SAPIEN and the CPU torch"),
}


def sim_python(venv: str = "sim") -> Path:
    """A sim venv's interpreter: ``$<env_var>``, else <project root>/<folder>/bin/python
    (``sim``: $AFFORDVLA_SIM_PYTHON or .venv-sim; ``libero``: $AFFORDVLA_LIBERO_PYTHON or .venv-libero)."""
    if venv not in SIM_VENVS:
        raise ValueError(f"unknown sim venv {venv!r}; known: {', '.join(SIM_VENVS)}")
    v = SIM_VENVS[venv]
    env = os.environ.get(v.env_var)
    path = Path(env) if env else project_root() / v.folder / "bin" / "python"
    if not path.exists():
        raise FileNotFoundError(
            f"no interpreter for the {venv!r} sim venv at {path}: run `{v.setup}` (creates {v.folder} with {v.holds}), "
            f"or set {v.env_var} to a python that has them"
        )
    return path


def sim_env() -> dict[str, str]:
    """Environment for a worker: headless rendering, the checkout's src on the path, one thread."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    src = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env.setdefault(var, "1")
    env.setdefault("LP_NUM_THREADS", "1")  # Mesa llvmpipe: one raster thread per worker
    env.pop("VIRTUAL_ENV", None)
    return env


@dataclasses.dataclass
class EpisodeJob:
    """What every worker of one run shares; `episodes` is split between them."""

    mode: str
    task: str
    spec: dict[str, Any]
    episodes: list[dict[str, int]]
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class WorkerFailure:
    worker: str
    reason: str
    returncode: int | None
    log: str
    log_tail: str
    requeued: list[int]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class _Worker:
    def __init__(self, name: str, episodes: list[dict[str, int]], job: EpisodeJob, out_dir: Path, python: Path):
        self.name = name
        self.episodes = episodes
        self.job_path = out_dir / "jobs" / f"{name}.json"
        self.log_path = out_dir / "logs" / f"{name}.log"
        payload = {"mode": job.mode, "task": job.task, "spec": job.spec, "episodes": episodes,
                   "out_dir": str(out_dir), **job.extra}
        atomic_write_text(self.job_path, json.dumps(payload, indent=1))
        with open_log(self.log_path) as log:  # in our process group: killing ours (sim_eval's guard) kills it
            self.proc = spawn([str(python), "-m", "affordvla_sim.worker", str(self.job_path)], log, stdout_pipe=True,
                              env=sim_env(), cwd=str(out_dir), new_session=False)
        self.last_progress = time.monotonic()
        self.lines: queue.Queue[str] = queue.Queue()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self.lines.put(raw.decode(errors="replace").strip())

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


class WorkerPool:
    def __init__(self, out_dir: str | Path, workers: int = 1, episode_timeout_s: float = 300.0,
                 startup_timeout_s: float = 180.0, max_restarts: int = 2, python: Path | None = None):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.out_dir = Path(out_dir).absolute()  # workers run with cwd=out_dir
        self.workers = workers
        self.episode_timeout_s = episode_timeout_s
        self.startup_timeout_s = startup_timeout_s
        self.max_restarts = max_restarts
        self.python = python or sim_python()
        self.failures: list[WorkerFailure] = []

    def result_path(self, ep_id: int) -> Path:
        return self.out_dir / "episodes" / f"{ep_id:06d}.json"

    def _done(self, ep_id: int) -> bool:
        return self.result_path(ep_id).exists()

    def run(self, job: EpisodeJob, on_episode: Callable[[dict], None] | None = None,
            should_stop: Callable[[], bool] | None = None) -> dict[int, dict]:
        """Run every episode of ``job``; returns id -> result for the episodes that finished."""
        for sub in ("episodes", "jobs", "logs"):
            (self.out_dir / sub).mkdir(parents=True, exist_ok=True)
        pending = [e for e in job.episodes if not self._done(int(e["id"]))]
        shards = [pending[i :: self.workers] for i in range(self.workers)]
        active: list[_Worker] = []
        counter = 0
        restarts = 0

        def start(episodes: list[dict[str, int]]) -> None:
            nonlocal counter
            active.append(_Worker(f"worker-{counter}", episodes, job, self.out_dir, self.python))
            counter += 1

        for shard in shards:
            if shard:
                start(shard)
        seen: set[int] = set()
        try:
            while active:
                if should_stop is not None and should_stop():
                    raise KeyboardInterrupt
                time.sleep(0.05)
                for w in list(active):
                    while True:
                        try:
                            line = w.lines.get_nowait()
                        except queue.Empty:
                            break
                        try:
                            msg = json.loads(line)
                        except json.JSONDecodeError:
                            continue
                        w.last_progress = time.monotonic()
                        ep = int(msg.get("episode", -1))
                        if ep >= 0 and ep not in seen and self._done(ep):
                            seen.add(ep)
                            if on_episode is not None:
                                on_episode(json.loads(self.result_path(ep).read_text()))
                    rc = w.proc.poll()
                    first = not any(self._done(int(e["id"])) for e in w.episodes)
                    limit = self.startup_timeout_s + self.episode_timeout_s if first else self.episode_timeout_s
                    hung = rc is None and time.monotonic() - w.last_progress > limit
                    if rc is None and not hung:
                        continue
                    if rc is not None:
                        w.reader.join(timeout=5)
                        while not w.lines.empty():  # results printed just before exiting
                            try:
                                msg = json.loads(w.lines.get_nowait())
                            except (json.JSONDecodeError, queue.Empty):
                                continue
                            ep = int(msg.get("episode", -1))
                            if ep >= 0 and ep not in seen and self._done(ep):
                                seen.add(ep)
                                if on_episode is not None:
                                    on_episode(json.loads(self.result_path(ep).read_text()))
                    w.kill()
                    active.remove(w)
                    left = [e for e in w.episodes if not self._done(int(e["id"]))]
                    if rc == 0 and not left:
                        continue
                    reason = (f"no episode finished within {limit:.0f}s; killed" if hung
                              else f"exited with code {rc}" if rc != 0 else "exited before finishing its episodes")
                    requeue = restarts < self.max_restarts and bool(left)
                    self.failures.append(WorkerFailure(
                        worker=w.name, reason=reason, returncode=None if hung else rc, log=str(w.log_path),
                        log_tail=tail(w.log_path, 30), requeued=[int(e["id"]) for e in left] if requeue else []))
                    print(f"[affordvla] sim {w.name} {reason}; log: {w.log_path}\n{tail(w.log_path, 10)}",
                          file=sys.stderr, flush=True)
                    if requeue:
                        restarts += 1
                        start(left)
        finally:
            for w in active:
                w.kill()
        results = {}
        for e in job.episodes:
            p = self.result_path(int(e["id"]))
            if p.exists():
                results[int(e["id"])] = json.loads(p.read_text())
        for ep_id, res in results.items():
            if ep_id not in seen and on_episode is not None:
                seen.add(ep_id)
                on_episode(res)  # finished in an earlier (resumed) run
        return results
