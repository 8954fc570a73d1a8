"""A tiny synchronous client for the policy server (numpy, msgpack, websockets only)."""
from __future__ import annotations

import itertools
import os
from typing import Any

import numpy as np
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from .protocol import PROTOCOL_VERSION, ProtocolError, pack, unpack


class PolicyError(RuntimeError):
    """The server answered a request with an error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"policy server error ({code}): {message}")
        self.code = code


class PolicyClient:
    """``PolicyClient("ws://host:port")``: metadata on connect, then ``infer(observation)``."""

    def __init__(self, url: str, timeout: float = 60.0, max_message_bytes: int = 64 * 1024 * 1024,
                 token: str | None = None):
        self.url = url
        self.timeout = timeout
        token = token if token is not None else os.environ.get("AFFORDVLA_SERVE_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            self._ws = connect(url, open_timeout=timeout, max_size=max_message_bytes, compression=None,
                               additional_headers=headers)
        except InvalidStatus as exc:
            if exc.response.status_code == 401:
                raise PolicyError("unauthorized", f"{url} refused the connection: it needs its shared token "
                                  f"({'the one sent is wrong' if token else 'none was sent'}; "
                                  "PolicyClient(url, token=...) or env AFFORDVLA_SERVE_TOKEN)") from None
            raise
        self._ids = itertools.count()
        meta = self._recv()
        if meta.get("type") != "metadata":
            raise ProtocolError(f"expected metadata on connect from {url}, got {meta.get('type')!r}")
        if meta.get("protocol") != PROTOCOL_VERSION:
            raise ProtocolError(
                f"server at {url} speaks protocol {meta.get('protocol')}, this client {PROTOCOL_VERSION}"
            )
        self.metadata: dict[str, Any] = meta

    def _recv(self) -> dict:
        return unpack(self._ws.recv(timeout=self.timeout))

    def _request(self, message: dict) -> dict:
        self._ws.send(pack(message))
        reply = self._recv()
        if reply.get("type") == "error":
            raise PolicyError(str(reply.get("code")), str(reply.get("error")))
        return reply

    def infer(self, observation: dict[str, Any], return_affordance: bool = False,
              noise_seed: int | None = None) -> dict[str, Any]:
        """``observation``: images {view: uint8[H, W, 3]}, state float[S], instruction str.
        ``noise_seed``: seeds the policy's sampling noise for this request only (reproducible actions
        whatever else the server is serving); None: the server's shared generator.
        Returns the action reply: ``actions`` float32[T, A] in env units, ``timing``, maybe ``affordance``."""
        obs = dict(observation)
        obs["images"] = {k: np.asarray(v, dtype=np.uint8) for k, v in obs["images"].items()}
        obs["state"] = np.asarray(obs["state"], dtype=np.float32)
        msg = {"type": "infer", "id": next(self._ids), "observation": obs, "return_affordance": bool(return_affordance)}
        if noise_seed is not None:
            msg["noise_seed"] = int(noise_seed)
        return self._request(msg)

    def ping(self) -> bool:
        return self._request({"type": "ping", "id": next(self._ids)}).get("type") == "pong"

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
