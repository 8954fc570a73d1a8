"""``python -m affordvla.serve checkpoint=PATH [host=127.0.0.1] [port=8000] [key=value ...]``

A policy server: loads a checkpoint (weights, resolved config, normalisation stats) and answers
observation -> action chunk in the env's action space (un-normalised) over the protocol in
:mod:`affordvla_client.protocol` (msgpack over a websocket). Binds 127.0.0.1 unless told
otherwise (another host needs ``allow_remote=true``; ``token_file=`` makes every client send a
shared token, compared in constant time before the websocket opens); sends metadata on connect; every reply carries its timing; ``GET /healthz`` answers
while it is up. A malformed, oversized or wrongly shaped request gets an error reply naming what
was wrong; the connection stays open and other clients are unaffected.
"""
from __future__ import annotations

import hmac
import http
import ipaddress
import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from affordvla_client.protocol import PROTOCOL_VERSION, ProtocolError, pack, unpack

from affordvla import cli
from affordvla.errors import ConfigError

log = logging.getLogger("affordvla.serve")

MAX_IMAGE_SIDE = 4096
MAX_INSTRUCTION_CHARS = 2000


@dataclass
class ServeConfig:
    checkpoint: str = cli.option(help="a .ckpt written by affordvla.fit, an exported policy folder or a DeepSpeed folder")
    host: str = cli.option("127.0.0.1", "interface to bind; anything but loopback needs allow_remote=true")
    allow_remote: bool = cli.option(False, "bind a non-loopback host (0.0.0.0: every interface); set a token too")
    token_file: Optional[str] = cli.option(None, "a file whose first line is the shared token clients must send (or env "
                                                 "AFFORDVLA_SERVE_TOKEN); null and no env: no token")
    port: int = cli.option(8000, "TCP port (0: any free port)")
    device: str = cli.option("cpu", "torch device of the policy (cpu, cuda, cuda:1)")
    num_steps: Optional[int] = cli.option(None, "flow-matching integration steps (null: the checkpoint's action_head.num_inference_steps)")
    max_request_mb: float = cli.option(16.0, "requests above this size get a too_large error reply")
    seed: int = cli.option(0, "seed of the flow-matching noise generator")
    log_every: int = cli.option(100, "log timing every N requests")


class RequestError(ValueError):
    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


class PolicyServer:
    """Serves one policy to any number of clients (inference is serialised by a lock)."""

    def __init__(self, policy, cfg, checkpoint: str | Path = "", host: str = "127.0.0.1", port: int = 0,
                 num_steps: int | None = None, max_request_bytes: int = 16 * 1024 * 1024, seed: int = 0,
                 global_step: int | None = None, log_every: int = 100, token: str | None = None):
        self.policy = policy
        self.token = token or None
        self.cfg = cfg
        self.host, self.port = host, port
        self.num_steps = num_steps
        self.max_request_bytes = int(max_request_bytes)
        self.views = list(policy.view_names)
        ah = cfg.action_head
        self.state_dim, self.action_dim, self.chunk_size = int(ah.state_dim), int(ah.action_dim), int(ah.chunk_size)
        self.device = next(policy.parameters()).device
        self.dtype = next(policy.parameters()).dtype
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.lock = threading.Lock()
        self.log_every = log_every
        self.stats = {"requests": 0, "errors": 0, "infer_ms_total": 0.0, "clients": 0}
        self.metadata = {
            "type": "metadata", "protocol": PROTOCOL_VERSION, "server": "affordvla.serve",
            "checkpoint": str(checkpoint), "global_step": global_step, "views": self.views,
            "image_size": list(cfg.backbone.image.resize_to) if cfg.backbone.image.resize_to else None,
            "state_dim": self.state_dim, "action_dim": self.action_dim, "chunk_size": self.chunk_size,
            "affordance": cfg.affordance.source != "none",
            "affordance_source": cfg.affordance.source, "pooling": cfg.pooling.name,
            "max_request_bytes": self.max_request_bytes, "experiment": cfg.get("name"),
            "observation": {"images": {v: "uint8[H, W, 3]" for v in self.views},
                            "state": f"float32[{self.state_dim}]", "instruction": "str"},
        }
        self._server = None
        self._thread: threading.Thread | None = None
        self.started = time.time()

    # ---- request handling -------------------------------------------------------------------
    def _observation(self, msg: dict) -> dict[str, Any]:
        obs = msg.get("observation")
        if not isinstance(obs, dict):
            raise RequestError("an infer request needs an 'observation' map with images, state, instruction")
        images = obs.get("images")
        if not isinstance(images, dict):
            raise RequestError(f"observation.images must be a map view -> uint8[H, W, 3] for views {self.views}")
        not_names = [k for k in images if not isinstance(k, str)]
        if not_names:
            raise RequestError(f"observation.images keys must be view names (str) from {self.views}; got "
                               f"{', '.join(f'{type(k).__name__} {k!r}' for k in not_names[:4])}")
        missing = [v for v in self.views if v not in images]
        extra = [v for v in images if v not in self.views]
        if missing or extra:
            raise RequestError(f"observation.images has views {sorted(images)}; the policy needs exactly {self.views}"
                               + (f" (missing {missing})" if missing else "") + (f" (unexpected {extra})" if extra else ""))
        arrays = []
        for v in self.views:
            img = images[v]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                desc = f"{img.dtype}{list(img.shape)}" if isinstance(img, np.ndarray) else type(img).__name__
                raise RequestError(f"observation.images.{v} must be uint8[H, W, 3], got {desc}")
            if not (1 <= img.shape[0] <= MAX_IMAGE_SIDE and 1 <= img.shape[1] <= MAX_IMAGE_SIDE):
                raise RequestError(f"observation.images.{v} has size {img.shape[:2]}; sides must be 1..{MAX_IMAGE_SIDE}")
            arrays.append(img)
        if len({a.shape for a in arrays}) != 1:
            raise RequestError(f"all views must share one image size, got {[a.shape[:2] for a in arrays]}")
        state = obs.get("state")
        if not isinstance(state, np.ndarray) or state.dtype.kind != "f" or state.shape != (self.state_dim,):
            desc = f"{state.dtype}{list(state.shape)}" if isinstance(state, np.ndarray) else type(state).__name__
            raise RequestError(f"observation.state must be float[{self.state_dim}], got {desc}")
        if not np.isfinite(state).all():
            raise RequestError("observation.state has NaN or inf values")
        with np.errstate(over="ignore"):
            model_state = torch.from_numpy(state.astype(np.float32)).to(self.dtype)
        if not torch.isfinite(model_state).all():  # float64 beyond the model's dtype becomes inf
            bad = [i for i, ok in enumerate(torch.isfinite(model_state).tolist()) if not ok]
            raise RequestError(f"observation.state{bad} overflow {str(self.dtype).replace('torch.', '')} "
                               f"(|value| up to {float(np.abs(state).max()):.3g}); send the robot's state in its units")
        instr = obs.get("instruction")
        if not isinstance(instr, str) or not instr.strip():
            raise RequestError("observation.instruction must be a non-empty string")
        if len(instr) > MAX_INSTRUCTION_CHARS:
            raise RequestError(f"observation.instruction has {len(instr)} characters; the limit is {MAX_INSTRUCTION_CHARS}")
        return {"images": torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2).contiguous(),
                "state": model_state.float(), "instruction": instr}

    def infer(self, msg: dict) -> dict[str, Any]:
        obs = self._observation(msg)
        noise_seed = msg.get("noise_seed")
        if noise_seed is not None and (isinstance(noise_seed, bool) or not isinstance(noise_seed, int) or noise_seed < 0):
            raise RequestError(f"noise_seed must be a non-negative integer, got {noise_seed!r}")
        with self.lock:
            t0 = time.perf_counter()
            gen = self.generator if noise_seed is None else torch.Generator(device=self.device).manual_seed(noise_seed)
            with torch.inference_mode():
                out = self.policy.predict_action(obs, num_steps=self.num_steps, generator=gen)
            infer_ms = (time.perf_counter() - t0) * 1e3
        actions = out["actions"][0].float().cpu().numpy().astype(np.float32)
        if not np.isfinite(actions).all():  # never an action reply with NaN/inf in it
            s = obs["state"]
            raise RequestError(f"the policy produced a non-finite action chunk ({int((~np.isfinite(actions)).sum())} of "
                               f"{actions.size} values) for this observation (state range [{float(s.min()):.3g}, "
                               f"{float(s.max()):.3g}]); check the state's units against the training data's",
                               code="non_finite_action")
        reply: dict[str, Any] = {"type": "action", "id": msg.get("id"), "actions": actions,
                                 "timing": {"infer_ms": infer_ms}}
        if msg.get("return_affordance") and "affordance_logits" in out:
            probs = torch.sigmoid(out["affordance_logits"][0]).cpu().numpy()
            sel = out.get("selection")
            aff = {}
            for i, v in enumerate(self.views):
                entry = {"probs": probs[i].astype(np.float16)}
                if sel is not None:
                    w = sel[0, i].cpu().numpy()
                    idx = np.flatnonzero(w > 0)
                    entry["selected"] = idx[np.argsort(-w[idx], kind="stable")][:256].astype(np.int32)
                else:
                    entry["selected"] = np.zeros((0,), np.int32)
                aff[v] = entry
            reply["affordance"] = aff
        self.stats["infer_ms_total"] += infer_ms
        return reply

    def handle(self, data: Any) -> dict[str, Any]:
        """One message in, one reply out; never raises."""
        t0 = time.perf_counter()
        msg_id = None
        try:
            if isinstance(data, (bytes, bytearray)) and len(data) > self.max_request_bytes:
                raise RequestError(f"request of {len(data)} bytes exceeds max_request_bytes={self.max_request_bytes}; "
                                   "send smaller images (the policy resizes to "
                                   f"{self.metadata['image_size']})", code="too_large")
            msg = unpack(data)
            if not isinstance(msg, dict):
                raise RequestError(f"a request must be a map with a 'type' (infer, metadata, ping), got {type(msg).__name__}")
            msg_id = msg.get("id")
            kind = msg.get("type")
            if not isinstance(kind, str):
                raise RequestError(f"a request needs 'type': infer, metadata or ping (got {kind!r})")
            if kind == "infer":
                reply = self.infer(msg)
                self.stats["requests"] += 1
                if self.log_every and self.stats["requests"] % self.log_every == 0:
                    log.info("served %d requests, mean inference %.1f ms", self.stats["requests"],
                             self.stats["infer_ms_total"] / self.stats["requests"])
            elif kind == "metadata":
                reply = dict(self.metadata)
            elif kind == "ping":
                reply = {"type": "pong", "id": msg_id}
            else:
                raise RequestError(f"unknown message type {kind!r}; expected infer, metadata or ping")
        except (RequestError, ProtocolError) as exc:
            self.stats["errors"] += 1
            reply = {"type": "error", "id": msg_id, "code": getattr(exc, "code", "bad_request"), "error": str(exc)}
        except Exception as exc:  # a bug or a model failure: report it, keep serving
            self.stats["errors"] += 1
            log.exception("request failed")
            reply = {"type": "error", "id": msg_id, "code": "internal", "error": f"{type(exc).__name__}: {exc}"}
        reply.setdefault("timing", {})
        if isinstance(reply["timing"], dict):
            reply["timing"]["server_ms"] = (time.perf_counter() - t0) * 1e3
        return reply

    def _connection(self, ws) -> None:
        self.stats["clients"] += 1
        try:
            ws.send(pack(self.metadata))
            for data in ws:
                ws.send(pack(self.handle(data)))
        except ConnectionClosed:
            pass

    def _health(self, connection, request):
        if request.path.rstrip("/") in ("/healthz", "/health"):
            health = {"status": "ok", "uptime_s": round(time.time() - self.started, 1),
                      "requests": self.stats["requests"], "errors": self.stats["errors"]}
            if self.token is None:  # with a token, nothing about the policy to an unauthenticated caller
                health["checkpoint"] = self.metadata["checkpoint"]
            return connection.respond(http.HTTPStatus.OK, json.dumps(health) + "\n")
        if self.token is not None:  # refused before the websocket opens: no inference, no metadata
            sent = request.headers.get("Authorization", "")
            if not hmac.compare_digest(sent.encode(), f"Bearer {self.token}".encode()):
                self.stats["refused"] = self.stats.get("refused", 0) + 1
                log.warning("refused a client without the token (%s)", "no Authorization header" if not sent else "wrong token")
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "the server needs its token: "
                                          "PolicyClient(url, token=...) or env AFFORDVLA_SERVE_TOKEN\n")
        return None

    # ---- lifecycle --------------------------------------------------------------------------
    def start(self) -> PolicyServer:
        """Bind and serve in a background thread (port 0 picks a free port)."""
        # Frames a bit above the limit still reach `handle`, which replies too_large; far larger
        # ones are refused by the websocket layer itself (close code 1009) before being buffered.
        self._server = serve(self._connection, self.host, self.port, process_request=self._health,
                             max_size=max(2 * self.max_request_bytes, 1 << 20), compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        return self

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            if self._thread is not None:
                self._thread.join(timeout=10)
            self._server = None

    def __enter__(self) -> PolicyServer:
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


def server_from_checkpoint(path: str | Path, host: str = "127.0.0.1", port: int = 0, device: str = "cpu",
                           num_steps: int | None = None, max_request_bytes: int = 16 * 1024 * 1024,
                           seed: int = 0, token: str | None = None) -> PolicyServer:
    from affordvla.inference.checkpoint import checkpoint_summary, load_policy

    policy, cfg = load_policy(path, device=device)
    step = checkpoint_summary(path)[1]
    return PolicyServer(policy, cfg, checkpoint=str(path), host=host, port=port, num_steps=num_steps,
                        max_request_bytes=max_request_bytes, seed=seed, global_step=step, token=token)


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: loopback only if it is one of the above
        return False


def read_token(token_file: str | None) -> str | None:
    """The shared token: the first line of ``token_file``, else env AFFORDVLA_SERVE_TOKEN, else None."""
    if token_file is not None:
        path = Path(token_file).expanduser()
        if not path.is_file():
            raise ConfigError(f"token_file={token_file!r} does not exist (a file whose first line is the token)")
        lines = path.read_text().splitlines()
        token = lines[0].strip() if lines else ""
        if len(token) < 16:
            raise ConfigError(f"token_file={token_file!r}: the token on its first line has {len(token)} characters; "
                              "use at least 16 (e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')")
        return token
    return os.environ.get("AFFORDVLA_SERVE_TOKEN") or None


def _serve(cfg: ServeConfig) -> int:
    if not Path(cfg.checkpoint).exists():
        raise ConfigError(f"checkpoint={cfg.checkpoint!r} does not exist (a .ckpt written by affordvla.fit)")
    if cfg.max_request_mb <= 0:
        raise ConfigError(f"max_request_mb={cfg.max_request_mb}: must be > 0")
    remote = not is_loopback(cfg.host)
    if remote and not cfg.allow_remote:
        raise ConfigError(f"host={cfg.host!r} is not a loopback address: other machines could send this policy "
                          "observations and drive a robot with its actions; pass allow_remote=true to mean it (and "
                          "token_file=... so that only your clients get answers), or host=127.0.0.1")
    token = read_token(cfg.token_file)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    server = server_from_checkpoint(cfg.checkpoint, cfg.host, cfg.port, cfg.device, cfg.num_steps,
                                    int(cfg.max_request_mb * 1024 * 1024), cfg.seed, token=token)
    server.log_every = cfg.log_every
    server.start()
    m = server.metadata
    print(f"affordvla.serve: {cfg.checkpoint} (step {m['global_step']}) on {server.url}  views={m['views']} "
          f"state_dim={m['state_dim']} action_dim={m['action_dim']} chunk={m['chunk_size']}  "
          f"health: http://{server.host}:{server.port}/healthz", flush=True)
    if remote:
        who = ("every host that can route to this machine" if cfg.host in ("0.0.0.0", "::")
               else f"every host that can reach {cfg.host}")
        print(f"affordvla.serve: listening beyond this machine: {who} on port {server.port} can connect; "
              + ("clients must send the shared token" if token else "NO token is set: anyone who connects gets actions"),
              flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


COMMAND = cli.Command("serve", ServeConfig, __doc__, body=_serve)
main = COMMAND.main


if __name__ == "__main__":
    sys.exit(main())
