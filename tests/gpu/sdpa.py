"""Which scaled-dot-product-attention backend ran, from the profiler's ATen operator names.

The dispatcher's operator names say it unambiguously: ``aten::scaled_dot_product_attention``
dispatches to exactly one of the operators below. Kernel names do not (plain GEMM kernels are
called ``cutlass_*`` or carry "efficient"), so they are not looked at.
"""

from __future__ import annotations

from typing import Iterable

#: ATen operator -> backend (CUDA and CPU)
SDPA_OPS = {
    "aten::_scaled_dot_product_flash_attention": "flash",
    "aten::_scaled_dot_product_flash_attention_for_cpu": "flash_cpu",
    "aten::_scaled_dot_product_efficient_attention": "mem_efficient",
    "aten::_scaled_dot_product_cudnn_attention": "cudnn",
    "aten::_scaled_dot_product_fused_attention_overrideable": "fused_overrideable",
    "aten::_scaled_dot_product_attention_math": "math",
    "aten::_scaled_dot_product_attention_math_for_mps": "math",
}
FUSED = {"flash", "flash_cpu", "mem_efficient", "cudnn", "fused_overrideable"}


def sdpa_backends(events: Iterable) -> dict[str, int]:
    """Calls per backend among profiler events (``prof.events()`` or ``key_averages()``: anything
    with ``.key`` / ``.name`` and, for averages, ``.count``), or among plain operator names."""
    counts: dict[str, int] = {}
    for e in events:
        name = e if isinstance(e, str) else getattr(e, "key", None) or getattr(e, "name", "")
        backend = SDPA_OPS.get(name)
        if backend is not None:
            counts[backend] = counts.get(backend, 0) + (1 if isinstance(e, str) else int(getattr(e, "count", 1)))
    return counts


def fused_only(counts: dict[str, int]) -> bool:
    """Every attention call ran a fused backend, and there was at least one."""
    return bool(counts) and all(k in FUSED for k in counts)
