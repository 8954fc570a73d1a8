"""Batch-invariant per-sample layers, for a server that batches requests bit-exactly.

A Linear on ``[B, C]`` (one vector per sample) is one GEMM with M = B; CPU BLAS picks other
kernels, and another summation order, for M = 1 than for M = 5, so a request's result would
depend in its last bits on which requests shared its batch. Inside :func:`batch_invariant` (n
requests), the layers that read a few rows per sample (the action head's time and state encoders and AdaLN
projections, the affordance head's query path and mask MLP, ``W_aff``) run once per request on
that request's rows: the lone request's call exactly. Token-level layers (M = tokens x B, tens
to hundreds of rows) already agree, and stay batched. Outside the context, and for n = 1,
nothing changes: one call, as always.
"""

from __future__ import annotations

import contextvars
from contextlib import contextmanager
from typing import Callable, Iterator

import torch

_REQUESTS = contextvars.ContextVar("affordvla_batch_invariant_requests", default=1)


@contextmanager
def batch_invariant(requests: int) -> Iterator[None]:
    """Inside: the batch stacks ``requests`` requests along dim 0, each with the same row count."""
    token = _REQUESTS.set(max(int(requests), 1))
    try:
        yield
    finally:
        _REQUESTS.reset(token)


def per_sample(fn: Callable[..., torch.Tensor], *xs: torch.Tensor) -> torch.Tensor:
    """``fn(*xs)``; inside :func:`batch_invariant` with n > 1 requests, ``fn`` applied to each
    request's rows (every x split into n equal parts along dim 0) and the results concatenated."""
    if torch.compiler.is_compiling():  # compiled training graphs: never inside batch_invariant
        return fn(*xs)
    n = _REQUESTS.get()
    if n <= 1 or any(x.shape[0] % n for x in xs):
        return fn(*xs)
    parts = zip(*(x.chunk(n) for x in xs))
    return torch.cat([fn(*p) for p in parts])


__all__ = ["batch_invariant", "per_sample"]
