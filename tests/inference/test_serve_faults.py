"""The server never returns a non-finite action, names every malformed field, and serves beyond
this machine only when told to, with an optional shared token checked before the websocket opens."""
from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from affordvla_client import PolicyClient, PolicyError
from tests.inference.test_serve import _obs

TOKEN = "s3cret-token-for-tests-0123456789"


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    from affordvla.inference.server import server_from_checkpoint

    s = server_from_checkpoint(tiny_checkpoint, port=0, seed=7)
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def token_server(tiny_checkpoint):
    from affordvla.inference.server import server_from_checkpoint

    s = server_from_checkpoint(tiny_checkpoint, port=0, seed=7, token=TOKEN)
    s.start()
    yield s
    s.stop()


def _error(url: str, obs: dict, **extra) -> PolicyError:
    with PolicyClient(url) as client:
        with pytest.raises(PolicyError) as info:
            client._request({"type": "infer", "id": 3, "observation": obs, **extra})
        assert client.ping()  # the connection survives
    return info.value


@pytest.mark.parametrize("mutate, code, needle", [
    # view names sent as bytes: a bad request naming the field, not an internal error
    (lambda o: o.update(images={k.encode(): v for k, v in o["images"].items()}), "bad_request",
     "observation.images keys must be view names (str)"),
    # float64 values that overflow float32 (the model's dtype) are refused after the conversion
    (lambda o: o.update(state=np.full(8, 1e300)), "bad_request", "overflow float32"),
    (lambda o: o.update(state=np.r_[np.zeros(7), -1e39]), "bad_request", "observation.state[7] overflow"),
    # huge but finite float32 values: the chunk would be NaN; an error reply instead of an action reply
    (lambda o: o.update(state=np.full(8, 3e38, np.float32)), "non_finite_action", "non-finite action chunk"),
    (lambda o: o.update(state=[0.0] * 8), "bad_request", "observation.state must be float[8], got list"),
    (lambda o: o.update(instruction=b"pick up the red cube"), "bad_request", "observation.instruction must be"),
    (lambda o: o.update(images=[1, 2]), "bad_request", "observation.images must be a map"),
])
def test_malformed_fields_are_named_and_no_non_finite_action_is_sent(server, mutate, code, needle):
    obs = _obs()
    mutate(obs)
    err = _error(server.url, obs)
    assert err.code == code and needle in str(err), str(err)


def test_an_ordinary_request_still_gets_a_finite_chunk(server):
    with PolicyClient(server.url) as client:
        actions = client.infer(_obs())["actions"]
    assert actions.shape == (server.chunk_size, 7) and np.isfinite(actions).all()


def test_noise_seed_and_type_fields_are_checked(server):
    assert "noise_seed must be a non-negative integer" in str(_error(server.url, _obs(), noise_seed=-1))
    with PolicyClient(server.url) as client:
        with pytest.raises(PolicyError, match="unknown message type 'inferr'"):
            client._request({"type": "inferr"})


def test_a_token_server_refuses_clients_without_it_before_any_inference(token_server):
    before = token_server.stats["requests"]
    for token in (None, "wrong-token-wrong-token-wrong"):
        with pytest.raises(PolicyError) as info:
            PolicyClient(token_server.url, token=token, timeout=20)
        assert info.value.code == "unauthorized"
        assert ("none was sent" if token is None else "the one sent is wrong") in str(info.value)
    assert token_server.stats["requests"] == before and token_server.stats["refused"] >= 2
    with PolicyClient(token_server.url, token=TOKEN) as client:
        assert np.isfinite(client.infer(_obs())["actions"]).all()
    assert token_server.stats["requests"] == before + 1
    with urllib.request.urlopen(f"http://127.0.0.1:{token_server.port}/healthz", timeout=10) as r:
        health = json.loads(r.read())
    assert health["status"] == "ok" and "checkpoint" not in health  # nothing about the policy without the token


def test_the_client_takes_the_token_from_the_environment(token_server, monkeypatch):
    monkeypatch.setenv("AFFORDVLA_SERVE_TOKEN", TOKEN)
    with PolicyClient(token_server.url) as client:
        assert client.ping()


@pytest.mark.parametrize("args, needle", [
    (["host=0.0.0.0"], "allow_remote=true"),
    (["host=192.168.1.7"], "is not a loopback address"),
    (["token_file=/nope/token"], "token_file='/nope/token' does not exist"),
])
def test_remote_binding_and_token_files_are_deliberate(args, needle, capsys, tiny_checkpoint):
    from affordvla.inference.server import main

    assert main([f"checkpoint={tiny_checkpoint}", *args]) == 2
    assert needle in capsys.readouterr().err


def test_a_short_token_is_refused(tmp_path, capsys, tiny_checkpoint):
    from affordvla.inference.server import main

    (tmp_path / "t").write_text("short\n")
    assert main([f"checkpoint={tiny_checkpoint}", f"token_file={tmp_path / 't'}"]) == 2
    assert "use at least 16" in capsys.readouterr().err


def test_serving_every_interface_says_who_can_reach_it_and_needs_the_token(tiny_checkpoint, tmp_path):
    (tmp_path / "token").write_text(TOKEN + "\n")
    proc = subprocess.Popen([sys.executable, "-m", "affordvla.serve", f"checkpoint={tiny_checkpoint}", "port=0",
                             "host=0.0.0.0", "allow_remote=true", f"token_file={tmp_path / 'token'}"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines, deadline = [], time.monotonic() + 120
        while not any("beyond this machine" in x for x in lines) and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "server exited"
            lines.append(line)
        text = "".join(lines)
        assert "every host that can route to this machine" in text and "clients must send the shared token" in text
        port = int(text.split("ws://0.0.0.0:", 1)[1].split()[0])
        with pytest.raises(PolicyError, match="unauthorized"):
            PolicyClient(f"ws://127.0.0.1:{port}", timeout=20)
        with PolicyClient(f"ws://127.0.0.1:{port}", token=TOKEN) as client:
            assert client.infer(_obs())["actions"].shape[1] == 7
    finally:
        proc.terminate()
        proc.wait(timeout=30)
