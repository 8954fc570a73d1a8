#!/usr/bin/env python
"""Server soak: one policy server under 8 stand-in clients for a bounded time (issue 24, item 7).

One ``python -m affordvla.serve`` process (its default settings: batching on, ``max_batch=8``, the
CPU default ``batch_invariant``) on a checkpoint, and ``--clients`` client processes that loop
recorded observations (frames of the checkpoint's training dataset, as ``bench_serving.py`` part 1
sends them) at it for ``--minutes``, one request in flight per client. The server's resident memory
(RSS, plus its thread and file-descriptor counts) is sampled every ``--sample-seconds``; every
request's completion time, round-trip latency and outcome is recorded.

Reported per minute: requests/s, p50 / p99 latency of the ok replies, error / non-ok replies, the
mean batch size the server reported and the server's RSS at the end of the minute. Then the memory
growth ``(RSS at the end - RSS at minute 2) / RSS at minute 2`` against the target (issue 24:
under 5%), as a verdict in the report (a missed target does not change the exit status).

Usage (repository root)::

    .venv/bin/python benchmarks/bench_server_soak.py [--checkpoint PATH] [--clients 8] [--minutes 10]
        [--sample-seconds 5] [--out benchmarks/results/server_soak] [--serve-arg KEY=VALUE ...]

``--checkpoint`` defaults to bench_serving.py's defaults, then the demo's config trained by
``make demo-spread`` (seed 0); where none exists a tiny checkpoint is trained first
(``affordvla.fit`` at ``scale=smoke``, 2 steps, into runs/server_soak_smoke). Writes
``soak.json`` (every sample and request) and ``soak.md`` (the table) under ``--out``, atomically,
and the server's log as ``server.log``. Exit status: 0 after a complete soak (whatever the
verdict), 1 when the server or a client died or no request succeeded, 2 for bad arguments,
130 on Ctrl-C / SIGTERM; the server and the clients are stopped on every path.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import multiprocessing as mp
import os
import platform
import queue as _queue
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

# torch stays out of the module top: the client processes (spawned) import this file and must start fast.
DEMO_CHECKPOINT = "runs/spread/quickstart_ema/threads1/seed0/checkpoints/last.ckpt"
SMOKE_RUN_DIR = "runs/server_soak_smoke"
SMOKE_FIT = ["experiment=synthetic_afford_vla", "scale=smoke", "trainer.max_steps=2", "trainer.val_check_interval=2",
             "trainer.limit_val_batches=1", "data.num_train_samples=16", "data.num_val_samples=4",
             "data.batch_size=2", "data.val_batch_size=2", "trainer.compile=[]", "logger=csv",
             "trainer.enable_progress_bar=false"]
MIB = float(1 << 20)


# ---- the client processes -----------------------------------------------------------------------
def soak_client(cid: int, url: str, observations: list, barrier, stop, results, flush_s: float) -> None:
    """Loop ``observations`` at the server until ``stop`` is set (or the parent is gone); send
    ``(t_done, latency_ms, code, batch_size)`` per request back in chunks (code "" = ok)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us through `stop`, after Ctrl-C too
    import numpy as np
    from affordvla_client import PolicyClient, PolicyError

    parent = os.getppid()
    try:
        client = PolicyClient(url, timeout=120)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which fails the run
        results.put(("failed", cid, f"connect: {type(exc).__name__}: {exc}"))
        barrier.abort()
        return
    try:
        barrier.wait(timeout=600)
    except Exception:  # noqa: BLE001 - another client failed: the parent reports it
        client.close()
        return
    recs: list[tuple] = []
    last_flush = time.monotonic()
    i = 0
    while not stop.is_set() and os.getppid() == parent:
        t0 = time.monotonic()
        batch = 0
        try:
            reply = client.infer(observations[i % len(observations)], noise_seed=cid * 1_000_000 + i)
            actions = reply.get("actions")
            code = "" if actions is not None and np.isfinite(np.asarray(actions, dtype=np.float32)).all() else "bad_reply"
            batch = int((reply.get("timing") or {}).get("batch_size", 0))
        except PolicyError as exc:  # an error reply: the connection stays open
            code = exc.code
        except Exception as exc:  # noqa: BLE001 - the connection broke: count it, reconnect
            code = type(exc).__name__
            try:
                client.close()
            except Exception:  # noqa: BLE001
                pass
            time.sleep(1.0)
            try:
                client = PolicyClient(url, timeout=120)
            except Exception:  # noqa: BLE001 - the next request counts the next failure
                pass
        t1 = time.monotonic()
        recs.append((t1, (t1 - t0) * 1e3, code, batch))
        i += 1
        if t1 - last_flush >= flush_s:
            results.put(("records", cid, recs))
            recs, last_flush = [], t1
    results.put(("records", cid, recs))
    results.put(("done", cid, i))
    try:
        client.close()
    except Exception:  # noqa: BLE001
        pass


# ---- helpers of the parent ----------------------------------------------------------------------
def machine() -> str:
    model, hyper = platform.processor() or "?", False
    try:
        text = Path("/proc/cpuinfo").read_text()
        m = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
        model = m.group(1).strip() if m else model
        hyper = bool(re.search(r"^flags\s*:.*\bhypervisor\b", text, re.M))
    except OSError:
        pass
    vendor = ""
    if hyper:
        try:
            out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
            m = re.search(r"Hypervisor vendor:\s*(\S+)", out)
            vendor = m.group(1) if m else "a hypervisor"
        except (OSError, subprocess.SubprocessError):
            vendor = "a hypervisor"
    return f"{model}, {os.cpu_count()} cores" + (f", {vendor}" if vendor else "")


def _die_with_parent() -> None:  # preexec_fn of the server: SIGTERM when this process dies, however
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the finally blocks still stop it
        pass


def rel(p: Path) -> str:
    p = Path(p).absolute()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def find_checkpoint(arg: Path | None) -> tuple[Path, str]:
    """The checkpoint to serve and where it came from; trains the tiny one where none exists."""
    if arg is not None:
        return arg, "--checkpoint"
    from bench_serving import DEFAULT_CHECKPOINTS

    for c in (*DEFAULT_CHECKPOINTS, DEMO_CHECKPOINT):
        if (ROOT / c).is_file():
            return ROOT / c, "default"
    smoke = ROOT / SMOKE_RUN_DIR / "checkpoints" / "last.ckpt"
    if not smoke.is_file():
        print(f"[soak] no checkpoint found ({', '.join((*DEFAULT_CHECKPOINTS, DEMO_CHECKPOINT))}): training a tiny one "
              f"(scale=smoke, 2 steps) into {SMOKE_RUN_DIR}", flush=True)
        cmd = [sys.executable, "-m", "affordvla.fit", *SMOKE_FIT, f"run_dir={SMOKE_RUN_DIR}", "name=server_soak_smoke"]
        rc = subprocess.run(cmd, cwd=ROOT).returncode
        if rc != 0 or not smoke.is_file():
            raise RuntimeError(f"training the tiny checkpoint failed (exit {rc}): {' '.join(cmd)}")
    return smoke, "tiny smoke checkpoint trained by this benchmark (scale=smoke, 2 steps)"


def observations_for(ckpt: Path, n: int) -> tuple[list[dict], str, int | None]:
    """bench_serving's recorded frames of the checkpoint's training data; a dataset root recorded on
    another machine is looked for under this repository's data/ by its folder name."""
    from affordvla.inference.checkpoint import load_policy_and_step
    from bench_serving import recorded_observations

    policy, cfg, step = load_policy_and_step(ckpt, device="cpu")
    for src in (cfg.data.get("sources") or []):
        root = src.get("root")
        if root and not Path(root).exists() and (ROOT / "data" / Path(root).name).is_dir():
            print(f"[soak] dataset root {root} is not here: using {rel(ROOT / 'data' / Path(root).name)}", flush=True)
            src.root = str(ROOT / "data" / Path(root).name)
    obs, source = recorded_observations(policy, cfg, n=n)
    return obs, f"{source} ({len(obs)} observations)", step


def start_server(ckpt: Path, device: str, extra: list[str], log_path: Path, timeout_s: float):
    cmd = [sys.executable, "-m", "affordvla.serve", f"checkpoint={ckpt}", "host=127.0.0.1", "port=0",
           f"device={device}", *extra]
    log = open(log_path, "wb")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                            preexec_fn=_die_with_parent)
    log.close()
    return proc, cmd


def wait_for_url(proc, log_path: Path, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = re.search(r"affordvla\.serve: .* on (ws://[\w.\-]+:\d+)", log_path.read_text(errors="replace"))
        if m:
            return m.group(1)
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with code {proc.returncode} before listening:\n{tail(log_path)}")
        time.sleep(0.5)
    raise RuntimeError(f"the server did not print its URL within {timeout_s:.0f} s:\n{tail(log_path)}")


def tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def stop_process(proc, grace_s: float = 15.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            proc.send_signal(sig)
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue
        except ProcessLookupError:
            return


def sample_memory(ps_proc, t: float) -> dict:
    with ps_proc.oneshot():
        mem = ps_proc.memory_info()
        cpu = ps_proc.cpu_times()
        row = {"t_s": round(t, 3), "rss_mib": round(mem.rss / MIB, 3), "vms_mib": round(mem.vms / MIB, 1),
               "threads": ps_proc.num_threads(), "fds": ps_proc.num_fds(),
               "cpu_s": round(cpu.user + cpu.system, 2)}
    row["loadavg_1m"] = round(os.getloadavg()[0], 2)
    return row


def percentile(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    import numpy as np

    return float(np.percentile(np.asarray(xs), q))


def rss_near(samples: list[dict], t: float) -> dict | None:
    return min(samples, key=lambda s: abs(s["t_s"] - t)) if samples else None


def summarise(records: list[tuple], samples: list[dict], duration_s: float, baseline_min: float, target_pct: float) -> dict:
    """Per-minute rows and the memory verdict from the requests and the RSS samples."""
    import numpy as np

    rows = []
    n_min = int(np.ceil(duration_s / 60 - 1e-9))
    for m in range(n_min):
        lo, hi = 60.0 * m, min(60.0 * (m + 1), duration_s)
        sel = [r for r in records if lo <= r[0] < hi or (hi == duration_s and r[0] == hi)]
        ok = [r[1] for r in sel if r[2] == ""]
        batches = [r[3] for r in sel if r[2] == "" and r[3] > 0]
        end = rss_near(samples, hi)
        rows.append({"minute": m + 1, "seconds": round(hi - lo, 3), "requests": len(sel), "ok": len(ok),
                     "errors": len(sel) - len(ok), "requests_per_s": len(sel) / (hi - lo),
                     "p50_ms": percentile(ok, 50), "p99_ms": percentile(ok, 99), "max_ms": max(ok) if ok else None,
                     "mean_batch": (sum(batches) / len(batches)) if batches else None,
                     "rss_end_mib": end["rss_mib"] if end else None, "threads_end": end["threads"] if end else None,
                     "fds_end": end["fds"] if end else None, "loadavg_end": end["loadavg_1m"] if end else None})
    codes: dict[str, int] = {}
    for r in records:
        if r[2]:
            codes[r[2]] = codes.get(r[2], 0) + 1
    mem: dict = {"target_pct": target_pct, "baseline_minute": baseline_min}
    if samples:
        first, last = samples[0], samples[-1]
        mem.update(rss_start_mib=first["rss_mib"], rss_end_mib=last["rss_mib"],
                   rss_peak_mib=max(s["rss_mib"] for s in samples),
                   growth_from_start_pct=100 * (last["rss_mib"] - first["rss_mib"]) / first["rss_mib"])
        if duration_s > 60 * baseline_min + 1e-6:
            base = rss_near(samples, 60 * baseline_min)
            after = [s for s in samples if s["t_s"] >= base["t_s"]]
            growth = 100 * (last["rss_mib"] - base["rss_mib"]) / base["rss_mib"]
            ts, rs = np.array([s["t_s"] for s in after]) / 60, np.array([s["rss_mib"] for s in after])
            slope = float(np.polyfit(ts, rs, 1)[0]) if len(after) >= 3 else None
            mem.update(rss_baseline_mib=base["rss_mib"], rss_baseline_t_s=base["t_s"], growth_pct=growth,
                       peak_after_baseline_mib=max(s["rss_mib"] for s in after),
                       slope_mib_per_min_after_baseline=slope,
                       verdict="met" if growth < target_pct else "NOT met")
        else:
            mem.update(growth_pct=None, verdict=f"not judged: the run must outlast minute {baseline_min:g}")
    all_ok = [r[1] for r in records if r[2] == ""]
    total = {"requests": len(records), "ok": len(all_ok), "errors": len(records) - len(all_ok), "error_codes": codes,
             "requests_per_s": len(records) / duration_s if duration_s else 0.0,
             "p50_ms": percentile(all_ok, 50), "p99_ms": percentile(all_ok, 99), "max_ms": max(all_ok) if all_ok else None}
    return {"minutes": rows, "memory": mem, "total": total}


def fmt(x, spec: str = ".0f") -> str:
    return "-" if x is None else format(x, spec)


def markdown(result: dict) -> str:
    s, mem, tot = result["summary"], result["summary"]["memory"], result["summary"]["total"]
    lines = [f"Command `{result['command']}`, {result['machine']}, torch {result['torch']} "
             f"({result['server_threads']} intra-op threads in the server), commit {result['commit']}, {result['date']}.",
             f"Checkpoint `{result['checkpoint']}` (step {result['global_step']}; {result['checkpoint_source']}), "
             f"{result['observations']}; server `{' '.join(result['server_args'])}`; {result['clients']} clients, "
             f"{result['duration_s'] / 60:g} min, RSS sampled every {result['sample_seconds']:g} s.", "",
             "| minute | requests/s | p50 ms | p99 ms | max ms | errors | mean batch | server RSS at end MiB | threads "
             "| fds | load 1m |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in s["minutes"]:
        lines.append(f"| {r['minute']} | {r['requests_per_s']:.2f} | {fmt(r['p50_ms'])} | {fmt(r['p99_ms'])} | "
                     f"{fmt(r['max_ms'])} | {r['errors']} | {fmt(r['mean_batch'], '.2f')} | {fmt(r['rss_end_mib'], '.1f')} | "
                     f"{fmt(r['threads_end'], 'd')} | {fmt(r['fds_end'], 'd')} | {fmt(r['loadavg_end'], '.2f')} |")
    lines.append(f"| all | {tot['requests_per_s']:.2f} | {fmt(tot['p50_ms'])} | {fmt(tot['p99_ms'])} | {fmt(tot['max_ms'])} | "
                 f"{tot['errors']} | | | | | |")
    lines.append("")
    lines.append(f"{tot['requests']} requests, {tot['ok']} ok, {tot['errors']} errors"
                 + (" (" + ", ".join(f"{k}: {v}" for k, v in sorted(tot["error_codes"].items())) + ")"
                    if tot["error_codes"] else "")
                 + f". Server RSS after warm-up {fmt(mem.get('rss_start_mib'), '.1f')} MiB, peak "
                 f"{fmt(mem.get('rss_peak_mib'), '.1f')} MiB, end {fmt(mem.get('rss_end_mib'), '.1f')} MiB "
                 f"({fmt(mem.get('growth_from_start_pct'), '+.2f')}% from the start).")
    if mem.get("growth_pct") is not None:
        lines.append(f"Memory growth from minute {mem['baseline_minute']:g} ({mem['rss_baseline_mib']:.1f} MiB at "
                     f"{mem['rss_baseline_t_s']:.0f} s) to the end: **{mem['growth_pct']:+.2f}%** (slope "
                     f"{fmt(mem.get('slope_mib_per_min_after_baseline'), '+.3f')} MiB/min, peak after minute "
                     f"{mem['baseline_minute']:g} {mem['peak_after_baseline_mib']:.1f} MiB); target under "
                     f"{mem['target_pct']:g}%: **{mem['verdict']}**.")
    else:
        lines.append(f"Memory growth: {mem.get('verdict')}.")
    if result.get("error"):
        lines += ["", f"**Run failed: {result['error']}**"]
    if result.get("interrupted"):
        lines += ["", "**Interrupted before the end: partial results.**"]
    return "\n".join(lines) + "\n"


def write_results(out: Path, result: dict, records: list[tuple]) -> None:
    from affordvla.utils.io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    data = dict(result)
    data["requests"] = {"columns": ["t_s", "latency_ms", "client", "code", "batch_size"],
                        "rows": [[round(r[0], 3), round(r[1], 2), r[4], r[2], r[3]] for r in records]}
    atomic_write_text(out / "soak.json", json.dumps(data, separators=(",", ":")) + "\n")
    atomic_write_text(out / "soak.md", markdown(result))


class _Stop(Exception):
    pass


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt


# ---- the run ------------------------------------------------------------------------------------
def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=None, help="a .ckpt to serve (default: see below)")
    ap.add_argument("--clients", type=int, default=8, help="stand-in client processes (default 8)")
    ap.add_argument("--minutes", type=float, default=10.0, help="soak length in minutes (default 10)")
    ap.add_argument("--sample-seconds", type=float, default=5.0, help="RSS sampling period (default 5)")
    ap.add_argument("--baseline-minute", type=float, default=2.0,
                    help="memory growth is measured from the end of this minute (default 2)")
    ap.add_argument("--target-pct", type=float, default=5.0, help="memory growth target in percent (default 5)")
    ap.add_argument("--observations", type=int, default=32, help="recorded frames the clients cycle through (default 32)")
    ap.add_argument("--device", default="cpu", help="the server's device (default cpu)")
    ap.add_argument("--serve-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="an extra affordvla.serve setting (repeatable), e.g. max_batch=1")
    ap.add_argument("--startup-timeout", type=float, default=300.0, help="seconds for the server to start (default 300)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "server_soak",
                    help="results folder (default benchmarks/results/server_soak)")
    args = ap.parse_args(argv)
    if not 1 <= args.clients <= 256:
        ap.error(f"--clients {args.clients}: must be in 1..256")
    if not 0 < args.minutes <= 24 * 60:
        ap.error(f"--minutes {args.minutes:g}: must be > 0 and at most 1440 (a day)")
    if not 0.2 <= args.sample_seconds <= min(60.0, args.minutes * 60):
        ap.error(f"--sample-seconds {args.sample_seconds:g}: must be in [0.2, min(60, the run's length in s)]")
    if args.baseline_minute < 0 or args.target_pct <= 0:
        ap.error("--baseline-minute must be >= 0 and --target-pct > 0")
    if args.observations < 1:
        ap.error(f"--observations {args.observations}: must be >= 1")
    for kv in args.serve_arg:
        key = kv.split("=", 1)[0]
        if "=" not in kv or not key:
            ap.error(f"--serve-arg {kv!r}: expected KEY=VALUE (an affordvla.serve setting, e.g. max_batch=1)")
        if key in ("checkpoint", "host", "port", "device"):
            ap.error(f"--serve-arg {kv!r}: {key} is set by the benchmark (use --checkpoint / --device)")
    if args.checkpoint is not None and not args.checkpoint.exists():
        ap.error(f"--checkpoint {args.checkpoint}: no such file")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import psutil

    argv_used = argv if argv is not None else sys.argv[1:]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    server = stop = None
    procs: list = []
    records: list[tuple] = []
    samples: list[dict] = []
    result: dict = {}
    error = None
    interrupted = False
    t0 = None
    duration = args.minutes * 60
    done: set[int] = set()
    results = None

    def drain(block_s: float = 0.0) -> None:
        """Move what the clients sent into ``records`` (times relative to the soak's start)."""
        nonlocal error
        end = time.monotonic() + block_s
        while results is not None:
            try:
                kind, cid, payload = (results.get(timeout=max(0.01, end - time.monotonic())) if block_s
                                      else results.get_nowait())
            except _queue.Empty:
                return
            if kind == "records":
                records.extend((r[0] - t0 if t0 is not None else 0.0, r[1], r[2], r[3], cid) for r in payload)
            elif kind == "done":
                done.add(cid)
            elif kind == "failed":
                error = error or f"client {cid} failed: {payload}"
            if block_s and time.monotonic() >= end:
                return

    try:
        ckpt, ckpt_source = find_checkpoint(args.checkpoint)
        ckpt = Path(ckpt).absolute()
        log_path = out / "server.log"
        server, server_cmd = start_server(ckpt, args.device, args.serve_arg, log_path, args.startup_timeout)
        print(f"[soak] server pid {server.pid}: {' '.join(server_cmd[1:])}", flush=True)
        observations, obs_source, step = observations_for(ckpt, args.observations)  # while the server loads
        import torch

        from affordvla_client import PolicyClient

        url = wait_for_url(server, log_path, args.startup_timeout)
        with PolicyClient(url, timeout=120) as c:  # warm-up
            for o in observations[:4]:
                c.infer(o, noise_seed=0)
        ps_server = psutil.Process(server.pid)
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip() or "?"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                               text=True).stdout.strip()
        result = {"command": "benchmarks/bench_server_soak.py " + " ".join(argv_used), "machine": machine(),
                  "torch": torch.__version__, "server_threads": torch.get_num_threads() if args.device == "cpu" else None,
                  "commit": commit + ("+dirty" if dirty else ""), "date": _dt.datetime.now().isoformat(timespec="seconds"),
                  "checkpoint": rel(ckpt), "checkpoint_source": ckpt_source, "global_step": step,
                  "observations": obs_source, "url": url,
                  "server_args": ["python", "-m", "affordvla.serve", f"checkpoint={rel(ckpt)}", *server_cmd[4:]],
                  "clients": args.clients, "duration_s": duration, "sample_seconds": args.sample_seconds,
                  "nice": os.nice(0)}
        torch.set_num_threads(1)  # the parent only waits from here on

        ctx = mp.get_context("spawn")
        barrier, stop, results = ctx.Barrier(args.clients + 1), ctx.Event(), ctx.Queue()
        procs = [ctx.Process(target=soak_client, args=(c, url, observations, barrier, stop, results, 5.0),
                             name=f"soak-client-{c}", daemon=True) for c in range(args.clients)]
        for p in procs:
            p.start()
        try:
            barrier.wait(timeout=300)
        except Exception:  # noqa: BLE001 - a client failed to connect (it said why) or never started
            drain(2.0)
            raise _Stop(error or "the clients did not all connect within 300 s")
        t0 = time.monotonic()
        samples.append(sample_memory(ps_server, 0.0))
        print(f"[soak] {args.clients} clients on {url} for {args.minutes:g} min; server RSS {samples[0]['rss_mib']:.1f} MiB "
              "after warm-up", flush=True)
        next_sample, next_report, end = t0 + args.sample_seconds, t0 + 60, t0 + duration
        while True:
            now = time.monotonic()
            if server.poll() is not None:
                raise _Stop(f"the server exited with code {server.returncode} at {now - t0:.0f} s:\n{tail(log_path)}")
            dead = [p for c, p in enumerate(procs) if p.exitcode is not None and c not in done]
            if dead:
                drain()
                raise _Stop(error or "client process(es) died: " + ", ".join(f"{p.name} (exit {p.exitcode})" for p in dead))
            if now >= end:
                samples.append(sample_memory(ps_server, now - t0))
                break
            if now >= next_sample:
                samples.append(sample_memory(ps_server, now - t0))
                next_sample += args.sample_seconds
            if now >= next_report:
                drain()
                m = int(round((next_report - t0) / 60))
                recent = [r for r in records if 60 * (m - 1) <= r[0] < 60 * m]
                print(f"[soak] minute {m} (as received so far): {len(recent) / 60:.2f} req/s, "
                      f"p50 {fmt(percentile([r[1] for r in recent if r[2] == ''], 50))} ms, "
                      f"{sum(1 for r in recent if r[2])} errors, RSS {samples[-1]['rss_mib']:.1f} MiB", flush=True)
                next_report += 60
            drain()
            time.sleep(max(0.05, min(next_sample, end, next_report, time.monotonic() + 1.0) - time.monotonic()))
    except KeyboardInterrupt:
        interrupted = True
        print("[soak] interrupted: stopping the clients and the server", file=sys.stderr, flush=True)
    except _Stop as exc:
        error = str(exc)
    except Exception as exc:  # noqa: BLE001 - reported, then everything is stopped
        error = f"{type(exc).__name__}: {exc}"
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not skip the cleanup
        if stop is not None:
            stop.set()
        deadline = time.monotonic() + 150  # a request in flight finishes, then each client flushes and exits
        if procs:
            while time.monotonic() < deadline and (len(done) < len(procs)) and any(p.is_alive() for p in procs):
                drain(0.5)
            drain()
            for p in procs:
                p.join(timeout=max(0.1, deadline - time.monotonic()))
                if p.is_alive():
                    p.terminate()
                    p.join(timeout=5)
                if p.is_alive():
                    p.kill()
                    p.join(timeout=5)
        stop_process(server)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, old_term)

    if not result:
        print(f"bench_server_soak: {error or 'interrupted'}", file=sys.stderr)
        return 130 if interrupted else 1
    measured = min(duration, samples[-1]["t_s"]) if (interrupted or error) and samples else duration
    late = [r for r in records if r[0] > measured]
    records = sorted((r for r in records if r[0] <= measured), key=lambda r: r[0])
    result.update(duration_s=measured, requests_after_end=len(late), samples=samples,
                  summary=summarise(records, samples, measured, args.baseline_minute, args.target_pct))
    if error is None and result["summary"]["total"]["ok"] == 0:
        error = "no request got an ok reply"
    if error:
        result["error"] = error
    if interrupted:
        result["interrupted"] = True
    if server is not None:
        result["server_exit_code"] = server.returncode
    write_results(out, result, records)
    text = markdown(result)
    print(text)
    print(f"[soak] wrote {rel(out / 'soak.json')} and {rel(out / 'soak.md')} (server log: {rel(out / 'server.log')})")
    if error:
        print(f"bench_server_soak: {error}", file=sys.stderr)
        return 1
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
