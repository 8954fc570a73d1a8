"""The policy-server protocol: round trips, bad-input replies, health, and the serve CLI."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
import torch

from affordvla_client import PolicyClient, PolicyError, ProtocolError, pack, unpack
from affordvla_client.protocol import PROTOCOL_VERSION


def _obs(size=64, state_dim=8, seed=0):
    rng = np.random.default_rng(seed)
    return {"images": {v: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for v in ("primary", "wrist")},
            "state": rng.normal(size=state_dim).astype(np.float32), "instruction": "pick up the red cube"}


# ---- wire format --------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["bool", "uint8", "int16", "int32", "int64", "float16", "float32", "float64"])
def test_arrays_round_trip_exactly(dtype):
    arr = (np.arange(24).reshape(2, 3, 4) % 3).astype(dtype)
    msg = unpack(pack({"type": "x", "nested": {"a": [arr, 1.5, "s"]}, "empty": np.zeros((0, 3), dtype)}))
    out = msg["nested"]["a"][0]
    assert out.dtype == arr.dtype and out.shape == arr.shape and np.array_equal(out, arr)
    assert msg["empty"].shape == (0, 3) and msg["nested"]["a"][1:] == [1.5, "s"]


def test_big_endian_arrays_arrive_little_endian():
    arr = np.arange(5, dtype=">f4")
    out = unpack(pack({"type": "x", "a": arr}))["a"]
    assert out.dtype == np.dtype("<f4") and np.array_equal(out, arr)


def test_unsafe_or_malformed_messages_are_refused():
    with pytest.raises(ProtocolError, match="dtype object"):
        pack({"type": "x", "a": np.array([object()], dtype=object)})
    with pytest.raises(ProtocolError, match="not a msgpack message"):
        unpack(b"\xc1garbage")
    with pytest.raises(ProtocolError, match="map with a string 'type'"):
        unpack(pack([1, 2]))
    bad = {"type": "x", "a": {"__ndarray__": True, "dtype": "<f4", "shape": [4], "data": b"\0" * 12}}
    with pytest.raises(ProtocolError, match="needs 16 bytes, got 12"):
        unpack(pack(bad))
    bad["a"].update(dtype="|O", data=b"\0" * 32)
    with pytest.raises(ProtocolError, match="not allowed"):
        unpack(pack(bad))
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        unpack(pack({"type": "x", "a": b"\0" * 100}), max_bytes=50)


# ---- the server ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def served(tiny_checkpoint):
    from affordvla.inference.server import server_from_checkpoint

    server = server_from_checkpoint(tiny_checkpoint, port=0, seed=7, max_request_bytes=2 * 1024 * 1024)
    server.start()
    yield server
    server.stop()


def test_metadata_on_connect_describes_the_checkpoint(served, tiny_checkpoint):
    from affordvla.inference.checkpoint import checkpoint_config, read_checkpoint

    cfg = checkpoint_config(read_checkpoint(tiny_checkpoint))
    with PolicyClient(served.url) as client:
        m = client.metadata
    assert m["protocol"] == PROTOCOL_VERSION and m["views"] == list(cfg.data.views)
    assert (m["state_dim"], m["action_dim"], m["chunk_size"]) == (8, 7, cfg.action_head.chunk_size)
    assert m["global_step"] == 2 and m["checkpoint"] == str(tiny_checkpoint)
    assert m["affordance_source"] == "internal" and m["pooling"] == "topk_st"


def test_actions_equal_the_in_process_policy_in_env_units(served, tiny_checkpoint):
    """The served chunk is predict_action's, un-normalised, for the same noise seed."""
    from affordvla.inference.checkpoint import load_policy

    policy, _ = load_policy(tiny_checkpoint)
    obs = _obs()
    served.generator.manual_seed(123)
    with PolicyClient(served.url) as client:
        reply = client.infer(obs, return_affordance=True)
    ref = policy.predict_action(
        {"images": torch.from_numpy(np.stack([obs["images"][v] for v in ("primary", "wrist")])).permute(0, 3, 1, 2),
         "state": torch.from_numpy(obs["state"]), "instruction": obs["instruction"]},
        generator=torch.Generator().manual_seed(123))
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (served.chunk_size, 7)
    np.testing.assert_allclose(reply["actions"], ref["actions"][0].numpy(), rtol=1e-4, atol=1e-5)
    assert reply["timing"]["infer_ms"] > 0 and reply["timing"]["server_ms"] >= reply["timing"]["infer_ms"]
    for v in ("primary", "wrist"):
        a = reply["affordance"][v]
        probs = torch.sigmoid(ref["affordance_logits"][0, ("primary", "wrist").index(v)]).numpy()
        np.testing.assert_allclose(a["probs"].astype(np.float32), probs, atol=2e-3)
        assert 0 < len(a["selected"]) <= a["probs"].size


@pytest.mark.parametrize("mutate, code, needle", [
    (lambda o: o.update(state=np.zeros(5, np.float32)), "bad_request", "state must be float[8]"),
    (lambda o: o.update(state=np.full(8, np.nan, np.float32)), "bad_request", "NaN"),
    (lambda o: o["images"].pop("wrist"), "bad_request", "missing ['wrist']"),
    (lambda o: o["images"].update(extra=o["images"]["primary"]), "bad_request", "unexpected ['extra']"),
    (lambda o: o["images"].update(wrist=np.zeros((64, 64), np.uint8)), "bad_request", "uint8[H, W, 3]"),
    (lambda o: o["images"].update(wrist=np.zeros((32, 32, 3), np.uint8)), "bad_request", "share one image size"),
    (lambda o: o.update(instruction=""), "bad_request", "non-empty string"),
    (lambda o: o["images"].update(primary=np.zeros((700, 700, 3), np.uint8),
                                  wrist=np.zeros((700, 700, 3), np.uint8)), "too_large", "max_request_bytes"),
])
def test_bad_requests_get_error_replies_and_the_connection_survives(served, mutate, code, needle):
    obs = _obs()
    mutate(obs)
    with PolicyClient(served.url) as client:
        with pytest.raises(PolicyError) as info:
            client._request({"type": "infer", "id": 1, "observation": obs})
        assert info.value.code == code and needle in str(info.value)
        assert client.ping()
        assert client.infer(_obs())["actions"].shape == (served.chunk_size, 7)


def test_far_oversized_frames_close_that_connection_only(served):
    """Frames over twice the limit are refused by the websocket layer (close 1009) unbuffered."""
    from websockets.exceptions import ConnectionClosed

    with PolicyClient(served.url) as other:
        with PolicyClient(served.url) as client:
            with pytest.raises(ConnectionClosed) as info:
                client._ws.send(b"\0" * (5 * 1024 * 1024))
                client._ws.recv(timeout=30)
            assert info.value.rcvd is not None and info.value.rcvd.code == 1009
        assert other.infer(_obs())["actions"].shape == (served.chunk_size, 7)


def test_garbage_text_and_unknown_types_get_error_replies(served):
    with PolicyClient(served.url) as client:
        for raw in (b"\xc1\xc1", "a text frame", pack({"type": "launch"}), pack({"no": "type"})):
            client._ws.send(raw)
            reply = unpack(client._ws.recv(timeout=30))
            assert reply["type"] == "error" and reply["code"] == "bad_request", reply
        assert client.ping()


def test_one_bad_client_does_not_disturb_another(served):
    errors, done = [], threading.Event()

    def spam():
        with PolicyClient(served.url) as bad:
            while not done.is_set():
                bad._ws.send(b"\xc1")
                if unpack(bad._ws.recv(timeout=30))["type"] != "error":
                    errors.append("bad client got a non-error reply")

    t = threading.Thread(target=spam)
    t.start()
    try:
        with PolicyClient(served.url) as good:
            for i in range(3):
                assert good.infer(_obs(seed=i))["actions"].shape == (served.chunk_size, 7)
    finally:
        done.set()
        t.join(timeout=30)
    assert not errors


def test_health_check(served):
    with urllib.request.urlopen(f"http://127.0.0.1:{served.port}/healthz", timeout=10) as r:
        body = json.loads(r.read())
        assert r.status == 200
    assert body["status"] == "ok" and body["checkpoint"] == served.metadata["checkpoint"]


def test_serve_cli_binds_localhost_and_answers(tiny_checkpoint):
    proc = subprocess.Popen([sys.executable, "-m", "affordvla.serve", f"checkpoint={tiny_checkpoint}", "port=0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "ws://" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "server exited"
        url = line.split(" on ", 1)[1].split()[0]
        assert url.startswith("ws://127.0.0.1:")
        with PolicyClient(url) as client:
            assert client.infer(_obs())["actions"].shape[1] == 7
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize("args, needle", [
    (["checkpoint=/nope.ckpt"], "does not exist"),
    (["chekpoint=x"], "unknown key 'chekpoint'"),
    (["checkpoint=x", "port=abc"], "port=abc: expected int"),
    ([], "checkpoint is required"),
])
def test_serve_cli_bad_arguments_exit_2(args, needle, capsys):
    from affordvla.inference.server import main

    assert main(args) == 2
    assert needle in capsys.readouterr().err
