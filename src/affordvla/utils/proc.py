"""Supervising child processes: the one place the sim-eval callback, the sim worker pool and the
ablation drivers start, wait for, kill and read the logs of their subprocesses.

- :func:`open_log` / :func:`spawn`: a child with its output in a log file (a header line first),
  by default in its own session and so its own process group;
- :func:`wait`: its exit code, or ``None`` when it still runs after a time-out;
- :func:`kill_process_group`: SIGTERM the whole group, SIGKILL what is left after a grace period;
- :func:`kill_at_exit` / :func:`forget_at_exit`: groups killed when this interpreter exits;
- :func:`run_logged`: run one command to its end (output copied to a log, optionally echoed),
  with a time-out;
- :func:`tail`: the last lines of a log;
- :func:`guarded_argv` / :func:`guard`: run a command under a guard process that kills its group
  when the parent process disappears, even by SIGKILL.

Standard library only and no affordvla import: :func:`guarded_argv` runs this very file as a script
(``python -I -S .../proc.py PARENT_PID GRACE_S CMD...``), which starts in milliseconds.
"""

from __future__ import annotations

import atexit
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, Callable, Mapping, Sequence


# ============================================================================ start
def open_log(path: str | Path, header: str | None = None, append: bool = True) -> IO[bytes]:
    """``path`` opened for binary writing (appended to, or truncated with ``append=False``; its
    folder made), with ``header`` and a newline written and flushed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    log = open(path, "ab" if append else "wb")
    try:
        if header is not None:
            log.write((header + "\n").encode())
            log.flush()
    except BaseException:
        log.close()
        raise
    return log


def spawn(cmd: Sequence[str], log: IO[bytes], *, stdout_pipe: bool = False, env: Mapping[str, str] | None = None,
          cwd: str | Path | None = None, stdin: int | IO | None = None, new_session: bool = True) -> subprocess.Popen:
    """Start ``cmd`` with its stderr, and its stdout unless ``stdout_pipe`` (then ``proc.stdout`` is
    a pipe for the caller to read), going to the open file ``log``; the caller may close ``log``
    once this returns. ``new_session``: the child leads its own session and process group, so
    :func:`kill_process_group` reaches whatever it starts; ``False`` keeps it in our group, so that a
    kill of our group reaches it. ``OSError`` when ``cmd`` cannot be started."""
    return subprocess.Popen(
        list(cmd), stdin=stdin, stdout=subprocess.PIPE if stdout_pipe else log, stderr=log,
        env=None if env is None else dict(env), cwd=cwd, start_new_session=new_session, close_fds=True,
    )


# ============================================================================ wait, kill
def wait(proc: subprocess.Popen, timeout_s: float | None) -> int | None:
    """``proc``'s exit code (reaped), or ``None`` if it still runs after ``timeout_s`` (``None``: no limit)."""
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def kill_process_group(proc: subprocess.Popen, grace_s: float, pgid: int | None = None) -> None:
    """SIGTERM the process group ``pgid`` (default: the one ``proc`` leads, see :func:`spawn`), give
    ``proc`` ``grace_s`` seconds to exit, SIGKILL what is left of the group (members that ignored
    SIGTERM, or outlived ``proc``), reap ``proc``. ``pgid=0``: the caller's own group (the caller
    dies with it)."""
    group = proc.pid if pgid is None else pgid
    _signal_group(group, signal.SIGTERM)
    wait(proc, grace_s)
    _signal_group(group, signal.SIGKILL)
    proc.wait()


# Groups killed when the interpreter exits, however it exits (see kill_at_exit).
_AT_EXIT: dict[int, tuple[subprocess.Popen, float]] = {}
_AT_EXIT_LOCK = threading.Lock()


@atexit.register
def _kill_at_exit() -> None:
    with _AT_EXIT_LOCK:
        entries = list(_AT_EXIT.values())
        _AT_EXIT.clear()
    for proc, grace_s in entries:
        kill_process_group(proc, grace_s)


def kill_at_exit(proc: subprocess.Popen, grace_s: float = 1.0) -> None:
    """Kill ``proc``'s process group (:func:`kill_process_group`) when this interpreter exits,
    unless :func:`forget_at_exit` is called first."""
    with _AT_EXIT_LOCK:
        _AT_EXIT[proc.pid] = (proc, grace_s)


def forget_at_exit(proc: subprocess.Popen) -> None:
    with _AT_EXIT_LOCK:
        _AT_EXIT.pop(proc.pid, None)


# ============================================================================ run to the end
def run_logged(cmd: Sequence[str], log_path: Path, timeout_s: float | None, echo: bool = False,
               env: Mapping[str, str] | None = None, grace_s: float = 5.0) -> tuple[int, bool, float]:
    """Run ``cmd`` in its own process group (in ``env``, default this process's environment, with
    ``PYTHONUNBUFFERED=1`` unless set), its output (stdout and stderr) copied to ``log_path`` (a
    ``$ <command>`` line first; the file is replaced) and, with ``echo``, to the console. Returns
    (returncode, timed_out, wall seconds); after ``timeout_s``, and on any exception (Ctrl-C), the
    whole group is killed (SIGTERM, SIGKILL after ``grace_s``), and at interpreter exit while it runs
    (:func:`kill_at_exit`: a call in a daemon thread is not unwound when the interpreter exits)."""
    env = dict(os.environ if env is None else env)
    env.setdefault("PYTHONUNBUFFERED", "1")
    t0 = time.perf_counter()
    timed_out = threading.Event()
    with open_log(log_path, "$ " + shlex.join(cmd), append=False) as log:
        proc = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                                env=env)
        kill_at_exit(proc, grace_s)  # also when this process ends without unwinding (a daemon thread's run)

        def on_timeout() -> None:
            timed_out.set()
            kill_process_group(proc, grace_s)

        timer = threading.Timer(timeout_s, on_timeout) if timeout_s else None
        if timer:
            timer.daemon = True
            timer.start()
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                log.write(line)
                log.flush()
                if echo:
                    sys.stdout.write(line.decode("utf-8", errors="replace"))
                    sys.stdout.flush()
            rc = proc.wait()
        except BaseException:
            kill_process_group(proc, grace_s)
            raise
        finally:
            forget_at_exit(proc)
            if timer:
                timer.cancel()
    return rc, timed_out.is_set(), time.perf_counter() - t0


def run_parallel(fn: Callable[[Any], Any], items: Sequence[Any], n: int) -> list[Any]:
    """``[fn(x) for x in items]`` with ``n`` daemon threads, in the items' order. Daemon threads, so
    that Ctrl-C ends the process at once (its subprocesses' groups are killed at exit by
    :func:`run_logged`); the first exception a call raises is raised here."""
    out: list[Any] = [None] * len(items)
    errors: list[BaseException] = []
    lock = threading.Lock()
    todo = list(enumerate(items))

    def worker() -> None:
        while True:
            with lock:
                if not todo or errors:
                    return
                i, item = todo.pop(0)
            try:
                out[i] = fn(item)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                with lock:
                    errors.append(exc)
                return

    threads = [threading.Thread(target=worker, daemon=True, name=f"ablate-{k}") for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(0.5)  # a timed join, so that KeyboardInterrupt reaches this thread
    if errors:
        raise errors[0]
    return out


# ============================================================================ logs
def tail(path: str | Path, lines: int = 20, *, max_bytes: int | None = None, unreadable: str = "") -> str:
    """The last ``lines`` lines of the log ``path`` (read from its end, UTF-8 with replacement
    characters), looked for in at most its last ``max_bytes`` bytes (``None``: the whole file);
    ``unreadable`` (``{exc}``: the error) if it cannot be read."""
    if lines < 1:
        return ""
    try:
        with open(path, "rb") as fh:
            end = fh.seek(0, os.SEEK_END)
            floor = 0 if max_bytes is None else max(0, end - max_bytes)
            start, data, block = end, b"", 8192
            # more newlines than lines: the lines wanted lie after the first one, whole
            while start > floor and data.count(b"\n") <= lines:
                start, block = max(floor, start - block), 2 * block
                fh.seek(start)
                data = fh.read(end - start)
    except OSError as exc:
        return unreadable.format(exc=exc)
    return "\n".join(data.decode("utf-8", errors="replace").splitlines()[-lines:])


# ============================================================================ the guard
def guarded_argv(command: Sequence[str], parent_pid: int, grace_s: float) -> list[str]:
    """argv that runs ``command`` under :func:`guard` (this file, ``python -I -S``: no site, no
    environment variables, milliseconds to start), watching ``parent_pid``. Start it with
    ``new_session=True``: the guard leads the group it kills."""
    return [sys.executable, "-I", "-S", os.path.abspath(__file__), str(parent_pid), str(grace_s), *command]


def guard(argv: Sequence[str]) -> int:
    """``PARENT_PID GRACE_S CMD...``: run CMD as a child (same process group) and return its exit code
    (``128 + N`` when killed by signal N); if PARENT_PID stops being our parent, kill the whole group
    (SIGTERM, SIGKILL after GRACE_S; the guard dies with it). A Python-level SIGTERM handler (not
    SIG_IGN, which exec would pass on to CMD) lets the guard outlive a group-wide SIGTERM until CMD
    has exited, so its exit code is CMD's."""
    parent, grace_s = int(argv[0]), float(argv[1])
    signal.signal(signal.SIGTERM, lambda *_: None)
    child = subprocess.Popen(list(argv[2:]))
    while True:
        rc = wait(child, 0.5)
        if rc is not None:
            return rc if rc >= 0 else 128 - rc
        if os.getppid() != parent:
            kill_process_group(child, grace_s, pgid=0)


__all__ = ["open_log", "spawn", "wait", "kill_process_group", "kill_at_exit", "forget_at_exit", "run_logged", "tail",
           "guarded_argv", "guard"]


if __name__ == "__main__":
    sys.exit(guard(sys.argv[1:]))
