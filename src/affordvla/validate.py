"""``python -m affordvla.validate [fit overrides]``: check a config and its data without training.

Runs exactly the checks ``affordvla.fit`` runs first: the typed config, cross-field consistency,
and the data's start-up pass (schema, dims, NaN/inf, empty episodes, mask columns and files,
video frame counts). Prints a summary; exit code 0 when valid, 2 otherwise.
"""

from __future__ import annotations

import sys

from affordvla import cli
from affordvla.config.store import compose_config
from affordvla.data.datamodule import build_datamodule
from affordvla.training.checks import check_fit_config
from affordvla.training.command import fit_command


def check(overrides: list[str]) -> str:
    """Compose and validate; returns the summary text or raises ConfigError / DatasetFormatError."""
    return summary(compose_config(overrides))


def summary(cfg) -> str:
    """Validate a composed fit config and its data; returns the summary text."""
    schedule = check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    dm.check_data()
    lines = [f"config ok: experiment name {cfg.name!r}, schedule " + ", ".join(f"{s.name}[{s.start}:{s.end}]" for s in schedule.stages)]
    for reader, (train, val), rep in zip(getattr(dm, "readers", []), getattr(dm, "splits", []), getattr(dm, "reports", []) or []):
        lines.append(
            f"data ok: {reader.root} (codebase {reader.version}, {reader.num_episodes} episodes, {reader.num_frames} frames, "
            f"{reader.fps:g} fps); train/val episodes {len(train)}/{len(val)}; bad frames skipped: {len(rep.bad_rows)}"
        )
    if cfg.data.name != "lerobot":
        lines.append(f"data ok: {cfg.data.name} (generated)")
    return "\n".join(lines)


def _validate(cfg) -> int:
    print(summary(cfg))  # the config the runner composed (and checked) once
    return 0


COMMAND = fit_command("validate", __doc__, body=_validate)
main = COMMAND.main


if __name__ == "__main__":
    sys.exit(main())
