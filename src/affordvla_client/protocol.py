"""The wire format between a policy server and its clients (version 1).

Transport: a websocket; every message is one binary frame holding one msgpack map. numpy arrays
travel as ``{"__ndarray__": true, "dtype": "<f4", "shape": [..], "data": <bytes>}`` (C order,
little-endian, numeric and bool dtypes only); nothing is ever pickled. Messages:

server -> client, right after the connection opens:
    {"type": "metadata", "protocol": 1, "views": [...], "image_size": [H, W] | null,
     "state_dim": S, "action_dim": A, "chunk_size": T, "checkpoint": path, "global_step": n,
     "affordance": bool, "max_request_bytes": n, ...}
client -> server:
    {"type": "infer", "id": any, "observation": {"images": {view: uint8[H, W, 3]},
     "state": float[S], "instruction": str}, "return_affordance": bool (optional)}
    {"type": "metadata"}             -> the metadata message again
    {"type": "ping", "id": any}      -> {"type": "pong", "id": any}
server -> client, per request:
    {"type": "action", "id": any, "actions": float32[T, A],
     "timing": {"infer_ms": float, "server_ms": float},
     "affordance": {view: {"probs": float16[gh, gw], "selected": int32[k]}}   (when asked)}
    {"type": "error", "id": any | null, "code": "bad_request" | "too_large" | "internal",
     "error": "what was wrong and how to fix it"}

An error reply never closes the connection; the server keeps serving this and other clients.
HTTP ``GET /healthz`` on the same port answers 200 with a JSON body while the server is up.
"""
from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
ALLOWED_DTYPES = frozenset(
    np.dtype(t).str for t in ("bool", "u1", "i1", "<u2", "<i2", "<u4", "<i4", "<i8", "<u8", "<f2", "<f4", "<f8")
)
_ND = "__ndarray__"


class ProtocolError(ValueError):
    """A message that is not valid protocol: the text says what is wrong."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        if arr.dtype.str not in ALLOWED_DTYPES:
            raise ProtocolError(f"arrays of dtype {arr.dtype} cannot be sent; use a numeric or bool dtype")
        return {_ND: True, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} in a protocol message")


def _decode(obj: dict) -> Any:
    if obj.get(_ND) is not True:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in ALLOWED_DTYPES:
        raise ProtocolError(f"array dtype {dtype!r} is not allowed; allowed: {sorted(ALLOWED_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ProtocolError(f"array shape {shape!r} must be a list of non-negative ints")
    if not isinstance(data, bytes):
        raise ProtocolError("array data must be bytes")
    dt = np.dtype(dtype)
    expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if expected != len(data):
        raise ProtocolError(f"array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


def pack(message: dict) -> bytes:
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(data: bytes, max_bytes: int | None = None) -> dict:
    """Decode one message; raises ProtocolError for anything malformed (never executes code)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("messages must be binary websocket frames holding msgpack, not text")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        msg = msgpack.unpackb(bytes(data), object_hook=_decode, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several types for garbage
        raise ProtocolError(f"not a msgpack message: {exc}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise ProtocolError("a message must be a map with a string 'type'")
    return msg
