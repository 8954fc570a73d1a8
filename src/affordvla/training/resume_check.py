"""A resumed run must be the run it continues: its composed config is compared with the one stored
in the checkpoint, key by key, before any data or model is built.

Keys in :data:`~affordvla.config.schema.RESUMABLE_KEYS` (the step limit, logging, evaluation,
checkpoint cadence, speed settings) may change; any other difference, or a different dataset
(``fingerprint()`` of the data module, checked once the data is opened), is refused with a
:class:`~affordvla.errors.ConfigError` listing each key with its stored and its new value, unless
the user names the key (or a section prefix) in ``resume.allow_changes=[...]``. A changed step
limit that moves the boundaries of the schedule's stages (stage lengths given as fractions) is a
change of ``schedule`` and refused the same way.
"""

from __future__ import annotations

import fnmatch
import logging
from typing import Any, Iterable, Sequence

from affordvla.config.schema import RESUMABLE_KEYS
from affordvla.errors import ConfigError

log = logging.getLogger("affordvla")

#: the name resume.allow_changes takes for the dataset's identity
DATA_KEY = "data.fingerprint"


def flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted keys -> leaf values; lists of mappings are indexed (data.sources.0.root), other lists
    are one value."""
    out: dict[str, Any] = {}
    if isinstance(node, dict):
        for k, v in node.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(node, list) and node and all(isinstance(x, dict) for x in node):
        for i, v in enumerate(node):
            out.update(flatten(v, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = node
    return out


def covered(key: str, patterns: Iterable[str]) -> bool:
    """``key`` is one of ``patterns`` or lies in a section one of them names (``*`` matches one part)."""
    parts = key.split(".")
    for pat in patterns:
        pp = str(pat).split(".")
        if len(pp) <= len(parts) and all(fnmatch.fnmatchcase(a, b) for a, b in zip(parts, pp)):
            return True
    return False


def short_repr(v: Any, limit: int = 80) -> str:
    """``repr(v)``, cut to ``limit`` characters (ending in ``...``): a config value in one line."""
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def changed_values(stored: dict, current: dict) -> list[tuple[str, Any, Any]]:
    """(dotted key, stored value, current value) for every leaf whose value differs, sorted by key;
    keys one side lacks (a config written by another version) are not compared."""
    a, b = flatten(stored), flatten(current)
    return [(key, a[key], b[key]) for key in sorted(set(a) & set(b)) if a[key] != b[key]]


def config_differences(stored: dict, current: dict, allowed: Sequence[str] = ()) -> tuple[list[str], list[str]]:
    """(refused, accepted) lines ``key: stored -> current`` for every key whose value differs
    (:func:`changed_values`)."""
    refused, accepted = [], []
    for key, was, now in changed_values(stored, current):
        line = f"{key}: {short_repr(was)} in the checkpoint, {short_repr(now)} now"
        (accepted if covered(key, (*RESUMABLE_KEYS, *allowed)) else refused).append(line)
    return refused, accepted


def _refuse(ckpt: str, lines: list[str], what: str) -> ConfigError:
    keys = sorted({ln.split(":", 1)[0] for ln in lines})
    return ConfigError(
        f"resuming from {ckpt}: {what}:\n  " + "\n  ".join(lines) + "\nResume with the checkpoint's values, start a new "
        f"run (another run_dir, resume=never), or accept the change with resume.allow_changes=[{','.join(keys)}]")


def _stage_at(stages: list[dict], step: int) -> dict:
    for st in stages:
        if step < st["end"]:
            return st
    return stages[-1]


def check_resume_config(cfg_dict: dict, stored: dict | None, ckpt: str, schedule=None, step: int | None = None) -> list[str]:
    """Raise :class:`ConfigError` if the composed config ``cfg_dict`` differs from the checkpoint's
    ``stored`` metadata's config in a key a resume may not change; returns the accepted differences
    (logged). With ``schedule`` (the new resolved :class:`~affordvla.training.schedule.TrainingSchedule`) and the checkpoint's
    ``step``: a new step limit that puts that step in another stage than the stored schedule did
    (stage lengths given as fractions) is refused too; one that only moves the current stage's
    bounds (and with them its LR curve) is what extending a run means, and accepted."""
    if not stored or not isinstance(stored.get("config"), dict):
        log.warning("resume: %s holds no config; its settings cannot be compared with this run's", ckpt)
        return []
    allowed = list((cfg_dict.get("resume") or {}).get("allow_changes") or [])
    refused, accepted = config_differences(stored["config"], cfg_dict, allowed)
    old_stages = stored.get("schedule")
    if schedule is not None and old_stages and step is not None and not covered("schedule", allowed):
        was, now = _stage_at(old_stages, step), schedule.stage_at(step)
        if was["index"] != now.index:
            refused.append(
                f"schedule: the stage at step {step} is {was['name']!r} [{was['start']}:{was['end']}] in the checkpoint, "
                f"{now.name!r} [{now.start}:{now.end}] now (stage lengths given as fractions move with "
                "trainer.max_steps; give them in steps with schedule.stages.N.steps=...)")
    if refused:
        raise _refuse(ckpt, refused, "the config differs from the checkpoint's in keys a resume may not change")
    for line in accepted:
        log.info("resume: accepted change %s", line)
    return accepted


def check_resume_data(stored_fp: str | None, current_fp: str, allowed: Sequence[str], ckpt: str, roots: str) -> None:
    """Refuse a resume on a dataset other than the checkpoint's (unless ``data.fingerprint`` is allowed)."""
    if stored_fp is None or stored_fp == current_fp:
        return
    if covered(DATA_KEY, allowed):
        log.warning("resume: the dataset differs from the checkpoint's (fingerprint %s -> %s), accepted by "
                    "resume.allow_changes", stored_fp, current_fp)
        return
    raise _refuse(ckpt, [f"{DATA_KEY}: {stored_fp!r} in the checkpoint, {current_fp!r} now ({roots})"],
                  "the training data differs from the checkpoint's (re-recorded, converted or edited)")


__all__ = ["check_resume_config", "check_resume_data", "config_differences", "flatten", "covered", "changed_values", "short_repr", "DATA_KEY"]
