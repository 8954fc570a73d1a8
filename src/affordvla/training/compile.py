"""``trainer.compile``: ``torch.compile`` of chosen parts of the policy for training.

Each chosen module's ``forward`` (the action head: its network) is replaced by its compiled form in place (inductor: C++ kernels
on CPU, Triton on GPU), so parameter names, state-dict keys and checkpoints are those of the eager
model, and a checkpoint trained compiled serves eagerly. Parts (:data:`PARTS`):

* ``action_head``: the flow-matching DiT network (``_velocity``: training and Euler sampling alike;
  the draws of noise and time stay eager). On the tiny CPU model most small kernels are here.
* ``language_model``: every decoder layer of the VLM's language model.
* ``vision``: every block of the vision encoder, and the image preprocessing before it
  (normalise + patchify: one fused kernel instead of a 9-d strided copy; the same values).
* ``affordance_head``: the two-way affordance decoder.

Compiled code runs only where autograd records (training steps); validation, sampling and
anything under ``no_grad`` run the eager code. Dynamo recompiles once when a batch's sequence length first differs (instruction lengths vary)
and then treats it as dynamic. The time spent compiling is read from dynamo's own counters
(:func:`compile_seconds`) and written to ``phases.json`` as ``compile`` (it is part of the
training time, not added to it).
"""

from __future__ import annotations

from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import logging
import os

import torch
from torch import nn

try:
    from torch._dynamo import utils as _dynamo_utils
except ImportError:  # pragma: no cover - torch without dynamo
    _dynamo_utils = None

from affordvla.config.schema import COMPILE_MODES, COMPILE_PARTS

#: part -> the (module, method) pairs compiled. The action head's network (``_velocity``) is compiled,
#: not its ``forward``: the noise and flow times are drawn eagerly, from the same generator as
#: without compilation, so a compiled run trains on exactly the draws an eager one does.
PARTS: Dict[str, Callable[[nn.Module], List[Tuple[nn.Module, str]]]] = {
    "action_head": lambda p: [(p.action_head, "_velocity")],
    "language_model": lambda p: [(m, "forward") for m in p.backbone.language_model.layers],
    "vision": lambda p: [(p.backbone, "pixel_values"), *((m, "forward") for m in p.backbone.visual.blocks)],
    "affordance_head": lambda p: [] if p.affordance_head is None else [(p.affordance_head, "forward")],
}
assert tuple(PARTS) == COMPILE_PARTS, "affordvla.config.schema.COMPILE_PARTS names the parts PARTS builds"
_COMPILED = "_affordvla_compiled"
log = logging.getLogger("affordvla")


def _cpu_only(policy: nn.Module) -> bool:
    return all(p.device.type == "cpu" for p in policy.parameters())


def compile_parts(policy: nn.Module, parts: Sequence[str], mode: Optional[str] = None,
                  dynamic: Optional[bool] = None, when: str = "training") -> List[str]:
    """Compile the ``forward`` of every module of ``parts`` in place; returns the compiled parts
    (a part the policy lacks, e.g. no affordance head, is skipped). Idempotent.

    ``when="training"``: the compiled code runs only where autograd records (see the module's
    docstring); ``"always"``: under ``no_grad`` / inference mode too (inference latency: the GPU
    check's compiled ``predict_action``)."""
    if when not in ("training", "always"):
        raise ValueError(f"compile_parts: when={when!r}; valid: training, always")
    forced = os.environ.get("ATEN_CPU_CAPABILITY")
    if forced and _cpu_only(policy):
        # inductor's C++ kernels follow the CPU's own ISA, ATen's the forced one: with torch 2.13 the
        # compiled training step then fails ("tuple args required") or computes garbage (transformers:
        # "Image features and image tokens do not match, tokens: 0"); train eagerly instead
        log.warning("trainer.compile=%s: not compiling, ATEN_CPU_CAPABILITY=%s is set (inductor's CPU kernels and "
                    "ATen's forced ones do not mix in this torch); training runs eager", list(parts), forced)
        return []
    bad = [p for p in parts if p not in PARTS]
    if bad:
        raise ValueError(f"trainer.compile: unknown part(s) {bad}; valid: {', '.join(PARTS)}")
    if mode is not None and mode not in COMPILE_MODES:
        raise ValueError(f"trainer.compile_mode={mode!r}; valid: {', '.join(COMPILE_MODES)} (or null: default)")
    done = []
    for part in dict.fromkeys(parts):
        targets = PARTS[part](policy)
        for m, method in targets:
            flag = f"{_COMPILED}_{method}"
            if not getattr(m, flag, False):
                eager = getattr(m, method)
                setattr(m, method, _training_only(eager, mode, dynamic) if when == "training"
                        else _always(eager, mode, dynamic))
                setattr(m, flag, True)
        if targets:
            done.append(part)
    return done


def _training_only(eager: Callable, mode: Optional[str], dynamic: Optional[bool]) -> Callable:
    """``eager`` compiled where autograd records (training steps); under no_grad / inference mode
    (validation, the report, stage-1's unlogged action loss) the eager function runs, so those do
    not compile a second set of graphs."""
    compiled = torch.compile(eager, mode=None if mode == "default" else mode, dynamic=dynamic)

    def call(*args, **kwargs):
        return compiled(*args, **kwargs) if torch.is_grad_enabled() else eager(*args, **kwargs)

    call.__wrapped__ = eager  # type: ignore[attr-defined]
    return call


def _always(eager: Callable, mode: Optional[str], dynamic: Optional[bool]) -> Callable:
    compiled = torch.compile(eager, mode=None if mode == "default" else mode, dynamic=dynamic)
    compiled.__wrapped__ = eager  # type: ignore[attr-defined]
    return compiled


def is_compiled(module: nn.Module, method: str = "forward") -> bool:
    return bool(getattr(module, f"{_COMPILED}_{method}", False))


def compile_seconds() -> float:
    """Seconds dynamo and inductor spent compiling in this process so far (forward graphs and the
    backward graphs compiled at their first backward)."""
    if _dynamo_utils is None:  # pragma: no cover - torch without dynamo
        return 0.0
    compilation_time_metrics = _dynamo_utils.compilation_time_metrics
    keys: Iterable[str] = ("_compile.compile_inner", "backward._backward_impl")
    return float(sum(sum(compilation_time_metrics.get(k, ())) for k in keys))
