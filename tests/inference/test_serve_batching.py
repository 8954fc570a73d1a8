"""Cross-client batching: requests of several clients run as one forward pass, and every reply is
bit for bit what the same request gets from a serialised server (CPU fp32)."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
import torch

from affordvla_client import PolicyClient

# two token lengths, two instructions each: batches group equal lengths (no padding), and a
# request of the other length waits for its own batch
INSTRUCTIONS = ["pick up the red cube", "pick up the blue cube", "grasp the blue block on the left",
                "grasp the green block on the left"]


def _obs(seed: int, size: int = 64):
    rng = np.random.default_rng(seed)
    return {"images": {v: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for v in ("primary", "wrist")},
            "state": rng.normal(size=8).astype(np.float32), "instruction": INSTRUCTIONS[seed % len(INSTRUCTIONS)]}


@pytest.fixture(scope="module")
def servers(tiny_checkpoint):
    """A serialised server and a batching one (a wide window, so concurrent requests do batch)."""
    from affordvla.inference.checkpoint import load_policy_and_step
    from affordvla.inference.server import PolicyServer

    policy, cfg, step = load_policy_and_step(tiny_checkpoint)
    with torch.no_grad():  # a 2-step checkpoint barely conditions on its inputs: make every input matter
        g = torch.Generator().manual_seed(0)
        for p in policy.action_head.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    serial = PolicyServer(policy, cfg, port=0, global_step=step, max_batch=1).start()
    batched = PolicyServer(policy, cfg, port=0, global_step=step, max_batch=8, batch_window_ms=300).start()
    yield serial, batched
    serial.stop()
    batched.stop()


def _concurrently(url: str, jobs: list[tuple[int, int]], clients: int) -> dict[tuple[int, int], dict]:
    """Each of ``clients`` threads sends its share of (observation seed, noise seed) jobs."""
    replies: dict[tuple[int, int], dict] = {}
    barrier = threading.Barrier(clients)
    errors: list[BaseException] = []

    def work(mine):
        try:
            with PolicyClient(url) as client:
                barrier.wait()
                for obs_seed, noise_seed in mine:
                    replies[(obs_seed, noise_seed)] = client.infer(_obs(obs_seed), noise_seed=noise_seed,
                                                                   return_affordance=True)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(jobs[i::clients],)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    return replies


def test_batched_replies_equal_serialised_ones_bit_for_bit(servers):
    serial, batched = servers
    jobs = [(i, 1000 + i) for i in range(16)]
    alone = {job: _concurrently(serial.url, [job], 1)[job] for job in jobs}
    together = _concurrently(batched.url, jobs, clients=8)
    sizes = [r["timing"]["batch_size"] for r in together.values()]
    assert max(sizes) > 1, f"nothing was batched: {sizes}"
    assert {r["timing"]["batch_size"] for r in alone.values()} == {1}
    for job in jobs:
        assert np.array_equal(together[job]["actions"], alone[job]["actions"]), job
        for view in ("primary", "wrist"):
            assert np.array_equal(together[job]["affordance"][view]["probs"], alone[job]["affordance"][view]["probs"])
            assert np.array_equal(together[job]["affordance"][view]["selected"], alone[job]["affordance"][view]["selected"])
    # different observations got different chunks (the comparison above is not vacuous)
    assert not np.array_equal(together[jobs[0]]["actions"], together[jobs[1]]["actions"])
    for r in together.values():
        t = r["timing"]
        assert t["queue_ms"] >= 0 and t["infer_ms"] > 0 and t["server_ms"] >= t["infer_ms"]


def test_unseeded_requests_draw_the_shared_generator_in_arrival_order(servers):
    """Without noise_seed, a batch draws each request's x_0 from the server's generator in order:
    the same draws a serialised server makes for the same sequence of requests."""
    from affordvla.inference.server import _Queued

    serial, batched = servers
    seeds = (0, 1, 4)  # one instruction length
    items = [_Queued(batched._observation({"observation": _obs(i)}), None) for i in seeds]
    batched.generator.manual_seed(5)
    batched._run_batch(items)
    serial.generator.manual_seed(5)
    for i, item in zip(seeds, items):
        alone = _Queued(serial._observation({"observation": _obs(i)}), None)
        serial._run_batch([alone])
        assert torch.equal(item.out["actions"], alone.out["actions"]), i
        assert item.timing["batch_size"] == 3


def test_requests_of_another_image_size_wait_for_their_own_batch(servers):
    _, batched = servers
    replies: dict[int, dict] = {}

    def send(i, size):
        with PolicyClient(batched.url) as client:
            replies[i] = client.infer(_obs(i, size=size), noise_seed=i)

    threads = [threading.Thread(target=send, args=(i, 64 if i < 2 else 48)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(replies) == 4 and all(r["timing"]["batch_size"] <= 2 for r in replies.values())


def test_a_stalled_and_a_malformed_client_do_not_hold_up_the_others(servers):
    """A client that connects and never finishes its handshake, and one that sends garbage, while
    four others are served: the four get their replies, the garbage gets an error reply."""
    _, batched = servers
    host, port = batched.url.removeprefix("ws://").split(":")
    stalled = socket.create_connection((host, int(port)))
    stalled.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")  # and nothing more
    try:
        with PolicyClient(batched.url) as bad:
            bad._ws.send(b"\x93not msgpack")
            err = bad._recv()
        assert err["type"] == "error" and err["code"] == "bad_request"
        t0 = time.perf_counter()
        replies = _concurrently(batched.url, [(i, i) for i in range(4)], clients=4)
        assert len(replies) == 4 and time.perf_counter() - t0 < 60
    finally:
        stalled.close()


def test_batching_options_are_checked(tiny_checkpoint, capsys):
    from affordvla.serve import main

    assert main([f"checkpoint={tiny_checkpoint}", "max_batch=0"]) == 2
    assert "max_batch=0" in capsys.readouterr().err
    assert main([f"checkpoint={tiny_checkpoint}", "batch_window_ms=-1"]) == 2
    assert "batch_window_ms=-1" in capsys.readouterr().err
    assert main([f"checkpoint={tiny_checkpoint}", "dtype=float16"]) == 2
    assert "bfloat16" in capsys.readouterr().err
    assert main([f"checkpoint={tiny_checkpoint}", "noise_scale=1.5"]) == 2
    assert "noise_scale=1.5" in capsys.readouterr().err


def test_without_batch_invariance_every_length_batches_and_agrees_to_rounding(servers):
    """batch_invariant=false (the CUDA default): one batch for every instruction length, the heads
    batched too; replies agree with the serialised ones to float rounding."""
    from affordvla.inference.server import PolicyServer

    serial, batched = servers
    loose = PolicyServer(batched.policy, batched.cfg, port=0, max_batch=8, batch_window_ms=300,
                         batch_invariant=False).start()
    try:
        jobs = [(i, 2000 + i) for i in range(8)]
        together = _concurrently(loose.url, jobs, clients=8)
    finally:
        loose.stop()
    assert max(r["timing"]["batch_size"] for r in together.values()) > 2  # lengths 33 and 35 in one batch
    for job in jobs:
        alone = _concurrently(serial.url, [job], 1)[job]
        np.testing.assert_allclose(together[job]["actions"], alone["actions"], rtol=1e-4, atol=1e-5)


def test_requests_still_queued_at_shutdown_get_an_error_not_a_hang(servers):
    from affordvla.inference.server import PolicyServer, RequestError, _Queued

    _, batched = servers
    server = PolicyServer(batched.policy, batched.cfg, port=0, max_batch=8).start()
    items = [_Queued(server._observation({"observation": _obs(i)}), None) for i in range(2)]
    server._queue.put(None)  # the stop sentinel first: these two stay queued behind it
    for item in items:
        server._queue.put(item)
    server.stop()
    for item in items:
        assert item.done.wait(5) and isinstance(item.error, RequestError) and "shutting down" in str(item.error)
