#!/usr/bin/env python
"""Serving throughput: batched vs serialised policy serving, 1-8 concurrent clients, in one run.

Part 1, stand-in clients (no simulator): W client processes (W = 1, 2, 4, 8) each send recorded
observations (frames of the checkpoint's own training dataset: its images, states and
instructions) to one policy server for ``--seconds``, one request in flight per client, as a sim
worker does. Three server modes, in rotating order within each W so that load drifts hit all:

* ``serialised``: ``max_batch=1`` (what the server did before batching);
* ``batched``: ``max_batch=8``, the CPU default ``batch_invariant=true`` (equal-length
  instructions batch, the heads run per request, replies bit for bit the serialised ones);
* ``batched_any_length``: ``batch_invariant=false`` (every length batches; the CUDA default).

Reported per (W, mode): requests/s, round-trip latency median / p95 / max, the server-side queue
wait median and the mean batch size. The target (issue 13): at W=8 batched answers >= 2x the
serialised requests/s, with no request's latency above 2x the serialised median.

Part 2, simulators (``--episodes``): ``affordvla.evaluate`` on the built-in pick_cube task with W
sim workers, ``max_batch=1`` vs the default (batched), the same episodes: episodes/min and the
server's busy fraction (its forward passes' share of the wall time: well below 1 means the
simulators, not the policy, are the limit).

Usage (repository root)::

    .venv/bin/python benchmarks/bench_serving.py [--checkpoint PATH] [--workers 1 2 4 8] [--seconds 15]
        [--episodes 8] [--sim-workers 1 2 4] [--device cpu] [--out benchmarks/results/serving]

``--checkpoint`` defaults to the CPU reproduction's top-k ST run (the demo's settings), else the
demo's checkpoint; ``--episodes 0`` skips part 2. On a GPU machine (gpu_check.py) only part 1 runs,
with ``--device cuda``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

MODES = {"serialised": dict(max_batch=1), "batched": dict(max_batch=8, batch_invariant=None),
         "batched_any_length": dict(max_batch=8, batch_invariant=False)}
DEFAULT_CHECKPOINTS = ("runs/ablate/integration_cpu/ablation_afford_vla/seed0/checkpoints/last.ckpt",
                       "runs/quickstart/checkpoints/last.ckpt")


def recorded_observations(policy, cfg, n: int = 32) -> tuple[list[dict], str]:
    """Frames of the checkpoint's training data as client observations (images HWC uint8 per view);
    synthetic frames at the model's image size where that dataset is not on this machine."""
    views = list(policy.view_names)
    try:
        from affordvla.data.datamodule import build_datamodule

        dm = build_datamodule(cfg.data, cfg.action_head)
        obs: list[dict] = []
        for batch in dm.val_dataloader():
            for i in range(len(batch["instruction"])):
                imgs = batch["images"][i].permute(0, 2, 3, 1).contiguous().numpy()
                obs.append({"images": {v: imgs[j] for j, v in enumerate(views)},
                            "state": batch["state"][i].numpy().astype(np.float32), "instruction": batch["instruction"][i]})
                if len(obs) >= n:
                    return obs, f"recorded frames of {cfg.data.get('root') or cfg.data.get('name')}"
        if obs:
            return obs, "recorded frames"
    except Exception as exc:  # noqa: BLE001 - the dataset is not here: synthetic frames instead
        print(f"[bench_serving] no recorded frames ({type(exc).__name__}: {exc}); synthetic observations", flush=True)
    side = int(cfg.data.get("image_size") or 128)
    rng = np.random.default_rng(0)
    words = ["pick up the red cube", "pick up the blue cube", "pick up the green cube", "lift the yellow cube"]
    return [{"images": {v: rng.integers(0, 255, (side, side, 3), dtype=np.uint8) for v in views},
             "state": rng.normal(size=int(cfg.action_head.state_dim)).astype(np.float32),
             "instruction": words[i % len(words)]} for i in range(n)], "synthetic frames"


def collect(procs, results, timeout_s: float, poll_s: float = 0.5, start: bool = False) -> list[dict]:
    """One result per client process from ``results``, waiting at most ``timeout_s`` in all
    (``start``: the processes are started here first). A client that exits without its result (it
    crashed, or was killed) fails the cell at once, naming it and its exit code, instead of the
    wait running to its end; on any exit from here the clients still running are terminated (a
    time-out, an error, the GPU check's section deadline)."""
    import queue

    out, deadline = [], time.monotonic() + timeout_s
    try:
        if start:
            for p in procs:
                p.start()
        while len(out) < len(procs):
            try:
                out.append(results.get(timeout=poll_s))
                continue
            except queue.Empty:
                pass
            dead = [(i, p.exitcode) for i, p in enumerate(procs) if p.exitcode is not None and p.exitcode != 0]
            if dead:
                raise RuntimeError(f"stand-in client(s) {', '.join(f'#{i} (exit code {c})' for i, c in dead)} died "
                                   f"without a result; {len(out)} of {len(procs)} results came back")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(procs) - len(out)} of {len(procs)} stand-in clients sent no result in "
                                   f"{timeout_s:.0f} s")
        return out
    finally:
        for p in procs:
            if p.pid is None:  # never started
                continue
            p.join(timeout=0 if len(out) < len(procs) else 30)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
            if p.is_alive():
                p.kill()


def measure(server, observations, clients: int, seconds: float, client=None) -> dict:
    """``clients`` stand-in client processes (``client``: the function each runs, default
    serving_client.run_client) against ``server`` for ``seconds``. The observations reach the
    clients as a file (a 4B model's 32 two-view frames are ~10 MB: as process arguments each start
    would block until that child had imported everything and read them, one client after another);
    the clients are daemons, started inside the try, so whatever stops this (an error, a time-out,
    the GPU check's deadline) leaves none behind."""
    import pickle
    import tempfile

    from serving_client import run_client

    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(clients), ctx.Queue()
    procs = []
    with tempfile.TemporaryDirectory(prefix="bench-serving-") as tmp:
        obs_path = os.path.join(tmp, "observations.pkl")
        with open(obs_path, "wb") as fh:
            pickle.dump(observations, fh, protocol=pickle.HIGHEST_PROTOCOL)
        procs = [ctx.Process(target=client or run_client, args=(server.url, obs_path, seconds, c, barrier, results),
                             daemon=True) for c in range(clients)]
        # the clients' start (spawn), the run, then a margin for the last replies
        out = collect(procs, results, timeout_s=seconds + 60 + 5 * clients, start=True)
    lat = [x for r in out for x in r["latency_ms"]]
    sizes = [x for r in out for x in r["batch_size"]]
    waits = [x for r in out for x in r["queue_ms"]]
    elapsed = max(r["elapsed_s"] for r in out)
    return {"clients": clients, "requests": len(lat), "requests_per_s": len(lat) / elapsed,
            "latency_ms": {"median": statistics.median(lat), "p95": float(np.percentile(lat, 95)), "max": max(lat)},
            "queue_ms_median": statistics.median(waits), "mean_batch_size": sum(sizes) / len(sizes)}


def stand_in_clients(policy, cfg, workers: list[int], seconds: float, rows: list | None = None,
                     on_row=None, modes: tuple[str, ...] | None = None) -> tuple[list[dict], str]:
    """Part 1's rows, appended to ``rows`` (a new list by default) as each cell ends, ``on_row(row)``
    called after each (the GPU check saves its JSON there); ``modes``: a subset of MODES."""
    from affordvla.inference.server import PolicyServer

    observations, source = recorded_observations(policy, cfg)
    rows = [] if rows is None else rows
    for w_i, w in enumerate(workers):
        order = list(modes or MODES)
        order = order[w_i % len(order):] + order[: w_i % len(order)]  # rotate which mode goes first
        for mode in order:
            server = PolicyServer(policy, cfg, port=0, **MODES[mode]).start()
            try:
                from affordvla_client import PolicyClient

                with PolicyClient(server.url) as c:  # warm-up
                    for o in observations[:2]:
                        c.infer(o, noise_seed=0)
                row = {"mode": mode, **measure(server, observations, w, seconds)}
            finally:
                server.stop()
            rows.append(row)
            if on_row is not None:
                on_row(row)
            print(f"[bench_serving] W={w} {mode:>19}: {row['requests_per_s']:.2f} req/s, median "
                  f"{row['latency_ms']['median']:.0f} ms, max {row['latency_ms']['max']:.0f} ms, "
                  f"mean batch {row['mean_batch_size']:.2f}", flush=True)
    return rows, source


def simulators(checkpoint: Path, sim_workers: list[int], episodes: int, out_dir: Path) -> list[dict]:
    from affordvla.evaluation.runner import compose_eval_config, evaluate

    rows = []
    for w in sim_workers:
        for mode, max_batch in (("serialised", 1), ("batched", None)):
            argv = [f"checkpoint={checkpoint}", f"workers={w}", f"trials={episodes}", "videos=0", "overlay_frames=0",
                    f"out={out_dir / 'evaluate' / f'w{w}-{mode}'}", "overwrite=true"]
            if max_batch is not None:
                argv.append(f"max_batch={max_batch}")
            report = evaluate(compose_eval_config(argv), progress=False)
            srv = report["server"]
            rows.append({"sim_workers": w, "mode": mode, "episodes": report["episodes"],
                         "successes": report["successes"], "episodes_per_min": report["episodes_per_min"],
                         "server_busy_fraction": srv["busy_fraction"],
                         "mean_batch_size": srv["requests"] / max(srv["batches"], 1)})
            print(f"[bench_serving] sims W={w} {mode:>10}: {rows[-1]['episodes_per_min']:.2f} episodes/min, server busy "
                  f"{srv['busy_fraction']:.0%}, mean batch {rows[-1]['mean_batch_size']:.2f}", flush=True)
    return rows


def markdown(result: dict) -> str:
    lines = [f"Checkpoint `{result['checkpoint']}` (step {result['global_step']}), {result['observations']}, "
             f"{result['seconds']} s per cell, device {result['device']}, {result['machine']}.", "",
             "| clients | mode | requests/s | vs serialised | latency median ms | p95 | max | queue median ms | mean batch |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    base = {r["clients"]: r for r in result["stand_in"] if r["mode"] == "serialised"}
    for r in result["stand_in"]:
        ratio = r["requests_per_s"] / base[r["clients"]]["requests_per_s"]
        lat = r["latency_ms"]
        lines.append(f"| {r['clients']} | {r['mode']} | {r['requests_per_s']:.2f} | {ratio:.2f}x | {lat['median']:.0f} | "
                     f"{lat['p95']:.0f} | {lat['max']:.0f} | {r['queue_ms_median']:.1f} | {r['mean_batch_size']:.2f} |")
    t = result.get("target")
    if t:
        lines += ["", f"Target at 8 clients: batched >= 2x serialised requests/s -> {t['speedup']:.2f}x "
                      f"({'met' if t['speedup_met'] else 'NOT met'}); every batched request's latency <= 2x the serialised "
                      f"median ({t['serial_median_ms']:.0f} ms): batched max {t['batched_max_ms']:.0f} ms "
                      f"({'met' if t['latency_met'] else 'NOT met'})."]
    if result.get("simulators"):
        lines += ["", "| sim workers | mode | episodes | successes | episodes/min | server busy | mean batch |",
                  "|---:|---|---:|---:|---:|---:|---:|"]
        for r in result["simulators"]:
            lines.append(f"| {r['sim_workers']} | {r['mode']} | {r['episodes']} | {r['successes']} | "
                         f"{r['episodes_per_min']:.2f} | {r['server_busy_fraction']:.0%} | {r['mean_batch_size']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--episodes", type=int, default=8, help="episodes per simulator cell (0: skip part 2)")
    ap.add_argument("--sim-workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="auto")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "serving")
    args = ap.parse_args(argv)
    from affordvla.inference.checkpoint import load_policy_and_step

    ckpt = args.checkpoint or next((ROOT / c for c in DEFAULT_CHECKPOINTS if (ROOT / c).exists()), None)
    if ckpt is None or not Path(ckpt).exists():
        print(f"bench_serving: no checkpoint: pass --checkpoint PATH (or run make demo); looked for {DEFAULT_CHECKPOINTS}",
              file=sys.stderr)
        return 2
    policy, cfg, step = load_policy_and_step(ckpt, device=args.device, dtype=args.dtype)
    rows, source = stand_in_clients(policy, cfg, args.workers, args.seconds)
    result = {"checkpoint": str(Path(ckpt).relative_to(ROOT) if Path(ckpt).is_relative_to(ROOT) else ckpt),
              "global_step": step, "observations": source, "seconds": args.seconds, "device": args.device,
              "dtype": str(next(policy.parameters()).dtype).replace("torch.", ""),
              "machine": f"{platform.node()} {os.cpu_count()} cpu(s), torch {torch.__version__}, "
                         f"{torch.get_num_threads()} intra-op threads"
                         + (f", {torch.cuda.get_device_name()}" if args.device.startswith("cuda") else ""),
              "date": _dt.datetime.now().isoformat(timespec="seconds"), "stand_in": rows,
              "command": "benchmarks/bench_serving.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    by = {(r["clients"], r["mode"]): r for r in rows}
    if (8, "serialised") in by and (8, "batched") in by:
        s, b = by[(8, "serialised")], by[(8, "batched")]
        result["target"] = {"speedup": b["requests_per_s"] / s["requests_per_s"],
                            "speedup_met": b["requests_per_s"] >= 2 * s["requests_per_s"],
                            "serial_median_ms": s["latency_ms"]["median"], "batched_max_ms": b["latency_ms"]["max"],
                            "latency_met": b["latency_ms"]["max"] <= 2 * s["latency_ms"]["median"]}
    if args.episodes > 0 and args.device == "cpu":
        del policy
        result["simulators"] = simulators(Path(ckpt), args.sim_workers, args.episodes, args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "serving.json").write_text(json.dumps(result, indent=1))
    (args.out / "serving.md").write_text(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
