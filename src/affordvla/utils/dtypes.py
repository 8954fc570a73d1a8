"""fp32 islands that survive a whole-model cast.

DeepSpeed's bf16 mode and Lightning's ``bf16-true`` turn every floating tensor of the model into
bf16 with ``module.bfloat16()`` / ``module.to(dtype)``. Some buffers must not follow: the
normalisation stats (a bf16 min/max moves every normalised state and action target by up to
0.4% of its range) and fixed position tables (``2**k * pi`` in bf16 is off in the third digit).
"""

from __future__ import annotations

import torch
from torch import nn


class Fp32Buffers(nn.Module):
    """A module whose fp32 buffers stay fp32 (at full precision) through dtype casts; device moves
    still apply. Parameters are unaffected."""

    def _apply(self, fn, recurse: bool = True):
        before = {name: buf for name, buf in self._buffers.items() if buf is not None and buf.dtype == torch.float32}
        super()._apply(fn, recurse)
        for name, buf in before.items():
            now = self._buffers[name]
            if now is not None and now.dtype != torch.float32:
                self._buffers[name] = buf.to(device=now.device)  # from the fp32 original, not the cast
        return self


__all__ = ["Fp32Buffers"]
