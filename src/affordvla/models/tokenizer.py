"""Tokenizers: a byte-level BPE built offline for the tiny/small presets, or a local Qwen tokenizer.

Nothing is fetched from a hub. The offline tokenizer is trained deterministically from a fixed
corpus (task words of the built-in tasks plus common instruction vocabulary), so the same
vocabulary is rebuilt everywhere; its SHA-256 is stored in checkpoints and checked on load.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

AFF_TOKEN = "<AFF>"
PAD_TOKEN = "<|endoftext|>"
IM_START, IM_END = "<|im_start|>", "<|im_end|>"
VISION_START, VISION_END = "<|vision_start|>", "<|vision_end|>"
IMAGE_PAD, VIDEO_PAD = "<|image_pad|>", "<|video_pad|>"
# Order fixes the ids 0..7 of the offline tokenizer (pad = 0).
SPECIAL_TOKENS = [PAD_TOKEN, IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD, AFF_TOKEN]

_COLORS = "red green blue yellow purple orange cyan pink white black brown gray grey magenta"
_SHAPES = "square circle triangle cube ball block bowl plate cup mug bottle can box drawer door lid pot microwave"
_VERBS = "pick up grasp move to put place push pull open close turn on off lift stack the a an of in into onto on top left right front back near"
_CORPUS = [
    f"{verb} the {color} {shape}"
    for verb in ("pick up", "grasp", "move to", "put", "place", "push", "open", "close", "lift")
    for color in _COLORS.split()
    for shape in _SHAPES.split()
] + [_VERBS, "user\nassistant\n", "and then, with it; 0 1 2 3 4 5 6 7 8 9"]


def build_offline_tokenizer(vocab_size: int = 512) -> PreTrainedTokenizerFast:
    """A byte-level BPE trained on a fixed corpus (deterministic, < 1 s), Qwen-style specials."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_CORPUS, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=PAD_TOKEN,
        eos_token=IM_END,
        additional_special_tokens=SPECIAL_TOKENS[1:],
    )
    return fast


def load_local_tokenizer(path: str | Path) -> PreTrainedTokenizerBase:
    """Load a tokenizer saved in a local directory (``local_files_only``) and add ``<AFF>``."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"tokenizer directory {str(path)!r} does not exist; set backbone.pretrained_path to a local model folder")
    tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    missing = [t for t in SPECIAL_TOKENS[1:7] if t not in tok.get_vocab()]
    if missing:
        raise ValueError(f"tokenizer at {str(path)!r} lacks Qwen-VL special tokens {missing}; is it a Qwen3-VL tokenizer?")
    if AFF_TOKEN not in tok.get_vocab():
        tok.add_special_tokens({"additional_special_tokens": [AFF_TOKEN]}, replace_extra_special_tokens=False)
    if tok.pad_token is None:
        tok.pad_token = PAD_TOKEN
    return tok


def tokenizer_fingerprint(tok: PreTrainedTokenizerBase) -> str:
    """SHA-256 over the sorted vocabulary; identical vocabularies give identical fingerprints."""
    vocab = sorted(tok.get_vocab().items())
    return hashlib.sha256(json.dumps(vocab).encode()).hexdigest()


def special_token_ids(tok: PreTrainedTokenizerBase) -> dict[str, int]:
    ids = {name: tok.convert_tokens_to_ids(name) for name in SPECIAL_TOKENS}
    bad = [name for name, i in ids.items() if i is None or i == tok.unk_token_id]
    if bad:
        raise ValueError(f"tokenizer has no id for special tokens {bad}")
    return ids
