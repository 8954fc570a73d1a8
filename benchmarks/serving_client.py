"""A stand-in client for bench_serving.py: sends recorded observations to a policy server as fast
as its replies come back, for a fixed time, and reports every request's round-trip latency.
Kept free of torch so that each client process starts in a fraction of a second."""

from __future__ import annotations

import time


def run_client(url: str, observations: list, seconds: float, seed: int, barrier, results) -> None:
    from affordvla_client import PolicyClient

    if isinstance(observations, str):  # a pickle file written by bench_serving.measure
        import pickle

        with open(observations, "rb") as fh:
            observations = pickle.load(fh)
    latencies, waits, sizes = [], [], []
    with PolicyClient(url, timeout=120) as client:
        barrier.wait(timeout=120)  # a sibling that died before the start breaks the barrier: no hang
        start = time.perf_counter()
        i = 0
        while time.perf_counter() - start < seconds:
            t0 = time.perf_counter()
            reply = client.infer(observations[i % len(observations)], noise_seed=seed * 1_000_000 + i)
            latencies.append((time.perf_counter() - t0) * 1e3)
            timing = reply["timing"]
            waits.append(timing.get("queue_ms", 0.0))
            sizes.append(timing.get("batch_size", 1))
            i += 1
        elapsed = time.perf_counter() - start
    results.put({"latency_ms": latencies, "queue_ms": waits, "batch_size": sizes, "elapsed_s": elapsed})
