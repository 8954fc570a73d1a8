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
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from affordvla_client.protocol import PROTOCOL_VERSION, ProtocolError, pack, unpack

from affordvla import cli
from affordvla.config.checks import check_noise_scale
from affordvla.errors import ConfigError
from affordvla.models.invariance import batch_invariant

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
    dtype: str = cli.option("auto", "parameter dtype: auto (bfloat16 on CUDA, float32 on CPU), float32, bfloat16",
                            choices=("auto", "float32", "bfloat16"))
    max_batch: int = cli.option(8, "requests from different clients run as one forward pass, up to this many (1: serialised)")
    batch_window_ms: float = cli.option(2.0, "after the first queued request, wait up to this long for more to batch with it")
    batch_invariant: Optional[bool] = cli.option(None, "replies bit for bit a lone request's: batch only equal-length "
                                                       "instructions, heads per request (null: true on CPU, false on CUDA)")
    num_steps: Optional[int] = cli.option(None, "flow-matching integration steps (null: the checkpoint's action_head.num_inference_steps)")
    noise_scale: Optional[float] = cli.option(None, "the flow's starting noise is scaled by this, in [0, 1] (null: the checkpoint's action_head.noise_scale)")
    max_request_mb: float = cli.option(16.0, "requests above this size get a too_large error reply")
    seed: int = cli.option(0, "seed of the flow-matching noise generator")
    log_every: int = cli.option(100, "log timing every N requests")


class RequestError(ValueError):
    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


@dataclass
class _Queued:
    """One validated infer request waiting for the batcher."""

    obs: dict[str, Any]
    generator: Optional[torch.Generator]  # None: the server's shared generator
    enqueued: float = field(default_factory=time.perf_counter)
    done: threading.Event = field(default_factory=threading.Event)
    out: Optional[dict[str, Any]] = None
    error: Optional[BaseException] = None
    timing: dict[str, Any] = field(default_factory=dict)


class PolicyServer:
    """Serves one policy to any number of clients. Each connection has its own thread, which reads
    and validates its requests; validated requests go to one batcher thread, which runs the requests
    that arrived within ``batch_window_ms`` of each other (up to ``max_batch``, same image size) as
    one forward pass. A request's reply is what it alone would get: its x_0 is drawn from its own
    generator (``noise_seed``) or, in arrival order, from the server's. With ``batch_invariant``
    (the default on CPU) a batch holds instructions of one token length only (no padding) and the
    layers that read a few rows per request run request by request (:mod:`affordvla.models.invariance`),
    so batched and serialised replies agree bit for bit; on CUDA everything runs batched (cuBLAS
    picks kernels by shape anyway) and replies agree to float rounding. A slow or malformed client holds up only its own thread."""

    def __init__(self, policy, cfg, checkpoint: str | Path = "", host: str = "127.0.0.1", port: int = 0,
                 num_steps: int | None = None, max_request_bytes: int = 16 * 1024 * 1024, seed: int = 0,
                 noise_scale: float | None = None, global_step: int | None = None, log_every: int = 100, token: str | None = None,
                 max_batch: int = 8, batch_window_ms: float = 2.0, batch_invariant: Optional[bool] = None):
        if int(max_batch) < 1:
            raise ConfigError(f"max_batch={max_batch}: must be >= 1 (1 serialises inference)")
        if not 0 <= float(batch_window_ms) <= 1000:
            raise ConfigError(f"batch_window_ms={batch_window_ms}: must be in [0, 1000]")
        self.max_batch, self.batch_window_s = int(max_batch), float(batch_window_ms) / 1e3
        self.policy = policy
        self.token = token or None
        self.cfg = cfg
        self.host, self.port = host, port
        self.num_steps = num_steps
        check_noise_scale(noise_scale)
        self.noise_scale = None if noise_scale is None else float(noise_scale)
        self.max_request_bytes = int(max_request_bytes)
        self.views = list(policy.view_names)
        ah = cfg.action_head
        self.state_dim, self.action_dim, self.chunk_size = int(ah.state_dim), int(ah.action_dim), int(ah.chunk_size)
        self.device = next(policy.parameters()).device
        self.dtype = next(policy.parameters()).dtype
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.batch_invariant = self.device.type == "cpu" if batch_invariant is None else bool(batch_invariant)
        self._queue: queue.Queue[_Queued | None] = queue.Queue()
        self._batcher: threading.Thread | None = None
        self.log_every = log_every
        self.stats = {"requests": 0, "errors": 0, "infer_ms_total": 0.0, "clients": 0, "batches": 0}
        self._stats_lock = threading.Lock()
        self._connected = 0  # open connections: a batch closes early once each has a request queued
        self.metadata = {
            "type": "metadata", "protocol": PROTOCOL_VERSION, "server": "affordvla.serve",
            "checkpoint": str(checkpoint), "global_step": global_step, "views": self.views,
            "image_size": list(cfg.backbone.image.resize_to) if cfg.backbone.image.resize_to else None,
            "state_dim": self.state_dim, "action_dim": self.action_dim, "chunk_size": self.chunk_size,
            "affordance": cfg.affordance.source != "none",
            "affordance_source": cfg.affordance.source, "pooling": cfg.pooling.name,
            "max_request_bytes": self.max_request_bytes, "experiment": cfg.get("name"),
            "max_batch": self.max_batch, "batch_window_ms": float(batch_window_ms), "dtype": str(self.dtype).replace("torch.", ""),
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

    def _batch_key(self, item: _Queued) -> tuple:
        """Requests batch together when their keys are equal: the same image size and, for bit-exact
        batching, the same sequence length (a padded row goes through other attention kernels than
        an unpadded one, and its hidden states differ from the lone request's in the last bits)."""
        obs = item.obs
        if "length" not in obs:
            obs["length"] = self.policy.backbone.row_length(obs["instruction"]) if self.batch_invariant else None
        return (tuple(obs["images"].shape), obs["length"])

    def infer(self, msg: dict) -> dict[str, Any]:
        obs = self._observation(msg)
        noise_seed = msg.get("noise_seed")
        if noise_seed is not None and (isinstance(noise_seed, bool) or not isinstance(noise_seed, int) or noise_seed < 0):
            raise RequestError(f"noise_seed must be a non-negative integer, got {noise_seed!r}")
        gen = None if noise_seed is None else torch.Generator(device=self.device).manual_seed(noise_seed)
        item = _Queued(obs, gen)
        if self._batcher is None:  # not started (in-process use): this thread is the batcher
            self._run_batch([item])
        else:
            self._queue.put(item)
            item.done.wait()
        if item.error is not None:
            raise item.error
        out = item.out
        actions = out["actions"].float().cpu().numpy().astype(np.float32)
        if not np.isfinite(actions).all():  # never an action reply with NaN/inf in it
            s = obs["state"]
            raise RequestError(f"the policy produced a non-finite action chunk ({int((~np.isfinite(actions)).sum())} of "
                               f"{actions.size} values) for this observation (state range [{float(s.min()):.3g}, "
                               f"{float(s.max()):.3g}]); check the state's units against the training data's",
                               code="non_finite_action")
        reply: dict[str, Any] = {"type": "action", "id": msg.get("id"), "actions": actions, "timing": dict(item.timing)}
        if msg.get("return_affordance") and "affordance_logits" in out:
            probs = torch.sigmoid(out["affordance_logits"]).cpu().numpy()
            sel = out.get("selection")
            aff = {}
            for i, v in enumerate(self.views):
                entry = {"probs": probs[i].astype(np.float16)}
                if sel is not None:
                    w = sel[i].cpu().numpy()
                    idx = np.flatnonzero(w > 0)
                    entry["selected"] = idx[np.argsort(-w[idx], kind="stable")][:256].astype(np.int32)
                else:
                    entry["selected"] = np.zeros((0,), np.int32)
                aff[v] = entry
            reply["affordance"] = aff
        return reply

    # ---- batching ---------------------------------------------------------------------------
    def _batches(self) -> None:
        """The batcher thread: a batch opens with the first queued request and closes after
        ``batch_window_ms``, at ``max_batch``, or once every open connection has a request queued
        (sim workers have one request in flight each: waiting longer gains nothing). Requests with
        another key (:meth:`_batch_key`) wait, oldest first, for a batch of their own."""
        held: list[_Queued] = []
        while True:
            first = held.pop(0) if held else self._queue.get()
            if first is None:
                break
            batch, deadline, stop = [first], time.perf_counter() + self.batch_window_s, False
            key = self._batch_key(first)
            for other in list(held):
                if len(batch) < self.max_batch and self._batch_key(other) == key:
                    held.remove(other)
                    batch.append(other)
            while len(batch) < self.max_batch:
                if len(batch) + len(held) >= self._connected:  # every client's request is here: no point waiting
                    break
                wait = deadline - time.perf_counter()
                try:
                    item = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
                (batch if self._batch_key(item) == key else held).append(item)
            self._run_batch(batch)
            if stop:
                break
        while True:  # stopped with requests still queued: each gets an error reply, none waits forever
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                held.append(item)
        for item in held:
            item.error = RequestError("the server is shutting down", code="internal")
            item.done.set()

    def _run_batch(self, batch: list[_Queued]) -> None:
        start = time.perf_counter()
        try:
            try:
                outs = self._forward(batch)
            except Exception:  # noqa: BLE001 - a failing batch: each request alone, so one cannot sink the rest
                if len(batch) == 1:
                    raise
                log.exception("a batch of %d failed; running its requests one by one", len(batch))
                outs = []
                for item in batch:
                    try:
                        outs.append(self._forward([item])[0])
                    except Exception as exc:  # noqa: BLE001
                        outs.append(exc)
        except Exception as exc:  # noqa: BLE001
            outs = [exc]
        infer_ms = (time.perf_counter() - start) * 1e3
        with self._stats_lock:
            self.stats["batches"] += 1
            self.stats["infer_ms_total"] += infer_ms
        for item, out in zip(batch, outs):
            item.timing = {"queue_ms": (start - item.enqueued) * 1e3, "infer_ms": infer_ms, "batch_size": len(batch)}
            if isinstance(out, BaseException):
                item.error = out
            else:
                item.out = out
            item.done.set()

    def _forward(self, batch: list[_Queued]) -> list[dict[str, torch.Tensor]]:
        """One forward pass over ``batch``; per request its outputs (batch dim removed)."""
        noise = torch.cat([torch.randn(1, self.chunk_size, self.action_dim, device=self.device, dtype=torch.float32,
                                       generator=item.generator or self.generator) for item in batch])
        obs = {"images": torch.stack([item.obs["images"] for item in batch]),
               "state": torch.stack([item.obs["state"] for item in batch]),
               "instruction": [item.obs["instruction"] for item in batch]}
        with torch.inference_mode(), batch_invariant(len(batch) if self.batch_invariant else 1):
            out = self.policy.predict_action(obs, num_steps=self.num_steps, noise=noise, noise_scale=self.noise_scale)
        return [{k: v[i] for k, v in out.items()} for i in range(len(batch))]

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
                with self._stats_lock:
                    self.stats["requests"] += 1
                    n = self.stats["requests"]
                if self.log_every and n % self.log_every == 0:
                    log.info("served %d requests in %d batches, mean %.1f ms per batch", n, self.stats["batches"],
                             self.stats["infer_ms_total"] / max(self.stats["batches"], 1))
            elif kind == "metadata":
                reply = dict(self.metadata)
            elif kind == "ping":
                reply = {"type": "pong", "id": msg_id}
            else:
                raise RequestError(f"unknown message type {kind!r}; expected infer, metadata or ping")
        except (RequestError, ProtocolError) as exc:
            with self._stats_lock:
                self.stats["errors"] += 1
            reply = {"type": "error", "id": msg_id, "code": getattr(exc, "code", "bad_request"), "error": str(exc)}
        except Exception as exc:  # a bug or a model failure: report it, keep serving
            with self._stats_lock:
                self.stats["errors"] += 1
            log.exception("request failed")
            reply = {"type": "error", "id": msg_id, "code": "internal", "error": f"{type(exc).__name__}: {exc}"}
        reply.setdefault("timing", {})
        if isinstance(reply["timing"], dict):
            reply["timing"]["server_ms"] = (time.perf_counter() - t0) * 1e3
        return reply

    def _connection(self, ws) -> None:
        with self._stats_lock:
            self.stats["clients"] += 1
            self._connected += 1
        try:
            ws.send(pack(self.metadata))
            for data in ws:
                ws.send(pack(self.handle(data)))
        except ConnectionClosed:
            pass
        finally:
            with self._stats_lock:
                self._connected -= 1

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
        self._batcher = threading.Thread(target=self._batches, name="policy-batcher", daemon=True)
        self._batcher.start()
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
        if self._batcher is not None:
            self._queue.put(None)
            self._batcher.join(timeout=30)
            self._batcher = None

    def __enter__(self) -> PolicyServer:
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


def server_from_checkpoint(path: str | Path, host: str = "127.0.0.1", port: int = 0, device: str = "cpu",
                           num_steps: int | None = None, max_request_bytes: int = 16 * 1024 * 1024,
                           seed: int = 0, token: str | None = None, dtype: str = "auto", max_batch: int = 8,
                           batch_window_ms: float = 2.0, batch_invariant: bool | None = None,
                           noise_scale: float | None = None) -> PolicyServer:
    """A server for any checkpoint form ``load_policy`` reads (read once)."""
    # lazy: inference.checkpoint adds transformers (+2.4 s) to `serve --help` (1.9 s)
    from affordvla.inference.checkpoint import load_policy_and_step

    policy, cfg, step = load_policy_and_step(path, device=device, dtype=dtype)
    return PolicyServer(policy, cfg, checkpoint=str(path), host=host, port=port, num_steps=num_steps,
                        max_request_bytes=max_request_bytes, seed=seed, global_step=step, token=token,
                        max_batch=max_batch, batch_window_ms=batch_window_ms, batch_invariant=batch_invariant,
                        noise_scale=noise_scale)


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
    if cfg.max_batch < 1:
        raise ConfigError(f"max_batch={cfg.max_batch}: must be >= 1 (1 serialises inference)")
    if not 0 <= cfg.batch_window_ms <= 1000:
        raise ConfigError(f"batch_window_ms={cfg.batch_window_ms}: must be in [0, 1000]")
    check_noise_scale(cfg.noise_scale)
    remote = not is_loopback(cfg.host)
    if remote and not cfg.allow_remote:
        raise ConfigError(f"host={cfg.host!r} is not a loopback address: other machines could send this policy "
                          "observations and drive a robot with its actions; pass allow_remote=true to mean it (and "
                          "token_file=... so that only your clients get answers), or host=127.0.0.1")
    token = read_token(cfg.token_file)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    server = server_from_checkpoint(cfg.checkpoint, cfg.host, cfg.port, cfg.device, cfg.num_steps,
                                    int(cfg.max_request_mb * 1024 * 1024), cfg.seed, token=token, dtype=cfg.dtype,
                                    max_batch=cfg.max_batch, batch_window_ms=cfg.batch_window_ms,
                                    batch_invariant=cfg.batch_invariant, noise_scale=cfg.noise_scale)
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
