"""One training job per run folder: ``<run_dir>/.affordvla.lock`` names its holder.

Two jobs writing one folder would interleave their checkpoints and logs, and the second one's
start-up cleanup would delete the first one's half-written checkpoint. :func:`run_lock` creates the
lock file exclusively (``O_CREAT | O_EXCL``) with the holder's pid, host, command, start time and
SLURM job id, and a daemon thread touches it every :data:`HEARTBEAT_S` seconds while it is held.
A second fit on the folder refuses with :class:`RunLockedError` naming the holder, unless the lock
is stale, in which case it is taken over with a warning:

- the holder ran on this host and its pid is gone;
- the holder is this SLURM job (a requeued job runs again under the same job id, often on another node);
- the holder ran on another host and its heartbeat is older than :data:`STALE_AFTER_S`.

Only the job's global rank 0 takes the lock (the other ranks of the same job share its folder).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from affordvla.errors import InputError
from affordvla.utils.io import atomic_write_text

log = logging.getLogger("affordvla")

LOCK_NAME = ".affordvla.lock"
#: the holder touches its lock this often
HEARTBEAT_S = 30.0
#: a lock from another host whose heartbeat is older than this is stale
STALE_AFTER_S = 600.0

#: environment variables that give a process's rank in a launched job (any non-zero: not rank 0)
_RANK_VARS = ("RANK", "SLURM_PROCID", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK")


class RunLockedError(InputError):
    """The run folder is held by another live job."""


def is_global_rank_zero() -> bool:
    """This process is rank 0 of its job (or not part of a launched job at all)."""
    return all(os.environ.get(v, "0") in ("", "0") for v in _RANK_VARS)


def _holder_text(h: dict[str, Any]) -> str:
    started = h.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    job = f", SLURM job {h['slurm_job_id']}" if h.get("slurm_job_id") else ""
    return f"pid {h.get('pid')} on host {h.get('host')}{job}, started {when}, command: {h.get('command', '?')}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def _read(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def stale_reason(holder: dict[str, Any] | None, age_s: float, me: dict[str, Any]) -> str | None:
    """Why a lock held by ``holder`` (heartbeat ``age_s`` seconds ago) may be taken over by ``me``,
    or None when its holder may still be running."""
    if holder is None:
        return "the lock file is unreadable (a holder killed while writing it)"
    if holder.get("slurm_job_id") and holder.get("slurm_job_id") == me.get("slurm_job_id"):
        return f"it was taken by an earlier run of this SLURM job ({holder['slurm_job_id']}, requeued)"
    if holder.get("host") == me["host"]:
        pid = holder.get("pid")
        if not isinstance(pid, int) or not _pid_alive(pid):
            return f"its holder (pid {pid} on this host) is gone"
        return None
    if age_s > STALE_AFTER_S:
        return f"its holder on host {holder.get('host')} has not touched it for {age_s / 60:.0f} min"
    return None


class _Heartbeat(threading.Thread):
    def __init__(self, path: Path, token: str) -> None:
        super().__init__(name="affordvla-run-lock", daemon=True)
        self.path, self.token = path, token
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(HEARTBEAT_S):
            held = _read(self.path)
            if held is None or held.get("token") != self.token:
                log.warning("run lock %s was removed or taken by another job while this one runs", self.path)
                return
            try:
                os.utime(self.path)
            except OSError:
                pass


@contextmanager
def run_lock(run_dir: str | Path) -> Iterator[Path | None]:
    """Hold ``<run_dir>/.affordvla.lock`` for the block (rank 0 only; other ranks yield None)."""
    if not is_global_rank_zero():
        yield None
        return
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_NAME
    token = uuid.uuid4().hex
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "token": token,
          "slurm_job_id": os.environ.get("SLURM_JOB_ID") or None, "command": " ".join(sys.argv)[:500]}
    text = json.dumps(me, indent=1)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        holder = _read(path)
        try:
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:  # released between the two calls
            age = float("inf")
        reason = stale_reason(holder, age, me)
        if reason is None:
            raise RunLockedError(
                f"run folder {run_dir} is in use by another training job: {_holder_text(holder or {})} (lock file "
                f"{path}). Wait for it to finish, pass another run_dir=..., or, if that job is gone (a crashed "
                f"node), delete {path}") from None
        log.warning("taking over the stale run lock %s: %s (was: %s)", path, reason, _holder_text(holder or {}))
        print(f"[affordvla] taking over the stale run lock {path}: {reason}", file=sys.stderr, flush=True)
        atomic_write_text(path, text)
        if (_read(path) or {}).get("token") != token:  # another job took it over at the same moment
            raise RunLockedError(f"run folder {run_dir} was taken over by another job at the same moment: "
                                 f"{_holder_text(_read(path) or {})}") from None
    else:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    beat = _Heartbeat(path, token)
    beat.start()
    try:
        yield path
    finally:
        beat.stop.set()
        if (_read(path) or {}).get("token") == token:
            path.unlink(missing_ok=True)


__all__ = ["run_lock", "RunLockedError", "LOCK_NAME", "is_global_rank_zero", "stale_reason"]
