"""affordvla.utils.proc with real subprocesses: group kills reach grandchildren that ignore SIGTERM,
time-outs come back the way the callers read them, tails are the last lines, the guard passes exit
codes through and kills its group when its parent dies."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from affordvla.utils import proc as P
from tests.conftest import process_alive, processes_gone

#: a child that ignores SIGTERM, starts a grandchild (SIG_IGN is inherited through exec), prints both pids
STUBBORN = textwrap.dedent("""
    import os, signal, subprocess, sys, time
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    print(os.getpid(), g.pid, flush=True)
    time.sleep(60)
""")


def test_the_group_kill_reaches_a_child_and_grandchild_that_ignore_sigterm(tmp_path):
    log_path = tmp_path / "logs" / "child.log"
    with P.open_log(log_path, "# header") as log:
        proc = P.spawn([sys.executable, "-c", STUBBORN], log, stdout_pipe=True, stdin=subprocess.DEVNULL)
    try:
        child, grandchild = map(int, proc.stdout.readline().split())
        assert os.getpgid(child) == os.getpgid(grandchild) == child != os.getpgid(0)  # its own group
        assert P.wait(proc, 0.2) is None  # a time-out: None, still running
        t0 = time.monotonic()
        P.kill_process_group(proc, grace_s=0.5)
        assert time.monotonic() - t0 >= 0.45  # SIGTERM was ignored: SIGKILL only after the grace period
        assert proc.returncode == -signal.SIGKILL and processes_gone(grandchild)
    finally:
        proc.stdout.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert log_path.read_text() == "# header\n"


def test_a_child_that_exits_on_sigterm_is_not_waited_for(tmp_path):
    with P.open_log(tmp_path / "c.log") as log:
        proc = P.spawn([sys.executable, "-c", "import time; print('up', flush=True); time.sleep(60)"], log,
                       stdout_pipe=True)
    assert proc.stdout.readline() == b"up\n"
    proc.stdout.close()
    t0 = time.monotonic()
    P.kill_process_group(proc, grace_s=30)
    assert time.monotonic() - t0 < 10 and proc.returncode == -signal.SIGTERM
    assert P.wait(proc, 0) == -signal.SIGTERM
    P.kill_process_group(proc, grace_s=1)  # the group is gone already: no error


def test_stderr_and_stdout_go_to_the_log_or_stdout_to_a_pipe(tmp_path):
    code = "import os, sys; print('out', flush=True); print('err', file=sys.stderr, flush=True)"
    with P.open_log(tmp_path / "both.log", "# both") as log:
        proc = P.spawn([sys.executable, "-c", code], log, env={**os.environ, "X": "1"})
    assert P.wait(proc, 30) == 0
    assert (tmp_path / "both.log").read_text().splitlines() == ["# both", "out", "err"]
    (tmp_path / "split.log").write_text("earlier\n")
    with P.open_log(tmp_path / "split.log") as log:  # appended to
        proc = P.spawn([sys.executable, "-c", code + "; print(os.getpgid(0))"], log, stdout_pipe=True, new_session=False)
    out, _ = proc.communicate(timeout=30)
    assert out.decode().split() == ["out", str(os.getpgid(0))]  # in our process group
    assert (tmp_path / "split.log").read_text() == "earlier\nerr\n"


def test_run_logged_copies_the_output_and_passes_the_environment(tmp_path, capsys):
    log_path = tmp_path / "run" / "fit.log"
    log_path.parent.mkdir()
    log_path.write_text("an older run\n")
    code = "import os, sys; print(os.environ['MARK'], os.environ['PYTHONUNBUFFERED']); sys.exit(3)"
    rc, timed_out, wall = P.run_logged([sys.executable, "-c", code], log_path, timeout_s=60, echo=True,
                                       env={**os.environ, "MARK": "kernel-path"})
    assert (rc, timed_out) == (3, False) and 0 < wall < 60
    lines = log_path.read_text().splitlines()
    assert lines[0] == "$ " + shlex.join([sys.executable, "-c", code])
    assert lines[1:] == ["kernel-path 1"]  # the file was replaced
    assert capsys.readouterr().out == "kernel-path 1\n"


def test_run_logged_times_out_killing_the_whole_group(tmp_path):
    log_path = tmp_path / "slow.log"
    t0 = time.monotonic()
    rc, timed_out, wall = P.run_logged([sys.executable, "-c", STUBBORN], log_path, timeout_s=1.0, grace_s=0.3)
    assert timed_out and rc == -signal.SIGKILL and 1.0 <= wall < 8 and time.monotonic() - t0 < 8
    child, grandchild = map(int, log_path.read_text().splitlines()[-1].split())
    assert processes_gone(child, grandchild)


def test_tail_returns_the_last_lines(tmp_path):
    log = tmp_path / "x.log"
    log.write_bytes(b"".join(b"line %d\n" % i for i in range(5000)))  # more than one block is read
    assert P.tail(log, 3) == "line 4997\nline 4998\nline 4999"
    assert P.tail(log, 1) == "line 4999"
    assert P.tail(log, 2000).splitlines() == [f"line {i}" for i in range(3000, 5000)]
    assert P.tail(log, 10, max_bytes=20) == "line 4998\nline 4999"  # only what its last 20 bytes hold
    log.write_bytes(b"a\r\nb\xff\nno newline at the end")
    assert P.tail(log, 2) == "b\ufffd\nno newline at the end"
    assert P.tail(log, 30) == "a\nb\ufffd\nno newline at the end"
    log.write_bytes(b"")
    assert P.tail(log, 5) == ""
    assert P.tail(tmp_path / "missing.log", 5) == ""
    assert P.tail(tmp_path / "missing.log", 5, unreadable="<log unreadable: {exc}>").startswith("<log unreadable: [Errno 2]")


def test_the_guard_passes_the_exit_code_through(tmp_path):
    argv = P.guarded_argv([sys.executable, "-c", "import sys; sys.exit(7)"], os.getpid(), 0.5)
    assert argv[:3] == [sys.executable, "-I", "-S"] and Path(argv[3]).resolve() == Path(P.__file__).resolve()
    assert subprocess.run(argv, timeout=30).returncode == 7
    killed = P.guarded_argv([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"],
                            os.getpid(), 0.5)
    assert subprocess.run(killed, timeout=30).returncode == 128 + signal.SIGKILL


def test_the_guard_kills_its_group_when_its_parent_dies(tmp_path):
    argv = P.guarded_argv([sys.executable, "-c", STUBBORN], -1, 0.3)
    parent_code = ("import json, os, subprocess, sys, time; argv = json.loads(sys.argv[1]); argv[4] = str(os.getpid()); "
                   "p = subprocess.Popen(argv, start_new_session=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", parent_code, json.dumps(argv)], stdout=subprocess.PIPE)
    try:
        child, grandchild = map(int, parent.stdout.readline().split())  # the guarded child prints into the pipe
        assert process_alive(child) and process_alive(grandchild)
    finally:
        parent.kill()  # SIGKILL: the parent cleans nothing up
        parent.wait()
        parent.stdout.close()
    assert processes_gone(child, grandchild)


def test_groups_registered_for_the_exit_are_killed_when_the_interpreter_exits(tmp_path):
    code = textwrap.dedent(f"""
        import subprocess, sys
        from affordvla.utils import proc as P
        with P.open_log({str(tmp_path / 'c.log')!r}) as log:
            kept = P.spawn([sys.executable, "-c", {STUBBORN!r}], log, stdout_pipe=True)
            forgotten = P.spawn([sys.executable, "-c", "import time; time.sleep(60)"], log)
        print(kept.stdout.readline().decode().strip(), forgotten.pid, flush=True)
        P.kill_at_exit(kept, 0.2)
        P.kill_at_exit(forgotten, 0.2)
        P.forget_at_exit(forgotten)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    child, grandchild, forgotten = map(int, r.stdout.split())
    try:
        assert processes_gone(child, grandchild) and process_alive(forgotten)
    finally:
        os.killpg(forgotten, signal.SIGKILL)


def test_run_parallel_keeps_order_bounds_concurrency_and_reraises():
    lock, live, peak = threading.Lock(), [0], [0]

    def work(x):
        with lock:
            live[0] += 1
            peak[0] = max(peak[0], live[0])
        time.sleep(0.05 * (5 - x))  # later items finish first
        with lock:
            live[0] -= 1
        return x * x

    assert P.run_parallel(work, list(range(5)), 2) == [0, 1, 4, 9, 16]
    assert peak[0] == 2

    def boom(x):
        if x == 1:
            raise ValueError("item 1")
        return x

    with pytest.raises(ValueError, match="item 1"):
        P.run_parallel(boom, [0, 1, 2, 3], 2)
