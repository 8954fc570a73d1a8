"""The ``fit`` command's plumbing (``validate`` shares its parser): Hydra's composition as the
parser, its errors as :class:`ConfigError` naming the key and the valid keys or options, and the
run handed to Hydra's job runner (the run folder, ``.hydra/``, ``fit.log``) with the config composed
once and validated once. Hydra's own flags (``-m/--multirun``, ``--cfg``, ...) go to Hydra's main,
whose launcher composes each job itself."""

from __future__ import annotations

import os
import re
import sys
import textwrap
from pathlib import Path
from typing import Sequence

import hydra
# Hydra's private Callbacks (pinned hydra-core 1.3): hydra.main builds the same context for run_job
from hydra._internal.callbacks import Callbacks
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.utils import run_job
from hydra.errors import HydraException
from hydra.types import HydraContext, RunMode
from omegaconf import DictConfig, open_dict
from omegaconf.errors import OmegaConfBaseException

from affordvla import cli
from affordvla.config.schema import FitConfig
from affordvla.config.store import compose_config, config_dir, experiment_files, register_configs
from affordvla.training.checks import check_fit_config
from affordvla.training.fit import rank_zero, run
from affordvla.errors import CheckpointWriteError, ConfigError, InputError, TrainingDiverged


MULTIRUN_FLAGS = {"-m", "--multirun"}


def compose_checked(argv: Sequence[str], hydra_node: bool = False) -> DictConfig:
    """The composed fit config for command-line overrides, Hydra's errors as :class:`ConfigError`
    (exit 2). Without ``hydra_node`` (``validate``) the ``hydra.*`` keys are dropped, with it they
    apply; Hydra's flags are never overrides."""
    overrides = [a for a in argv if not a.startswith("-") and (hydra_node or not a.lstrip("+~").startswith("hydra."))]
    try:
        if MULTIRUN_FLAGS & set(argv):  # a sweep is checked at its first value of each swept key
            overrides = [_first_value(o) for o in OverridesParser.create().parse_overrides(overrides)]
        return compose_config(overrides, hydra_node=hydra_node)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(hydra_message(exc)) from None


def _first_value(o) -> str:
    if not o.is_sweep_override():
        return o.input_line
    return f"{o.get_key_element()}={next(iter(o.sweep_string_iterator()))}"


def hydra_message(exc: BaseException) -> str:
    """Hydra's composition error in one paragraph: an unknown key as the shared runner words it
    (did-you-mean, the valid keys of its section), a bad value with the converter's reason, a bad
    group option with Hydra's list of the available ones."""
    msg = str(exc)
    cause = str(exc.__cause__ or "").strip().splitlines()
    m = re.search(r"Could not override '([^']+)'", msg)
    if m:
        key = m.group(1).lstrip("+~")
        known = key.startswith("hydra.") or any(k.key == key or k.key.endswith(".KEY") and key.startswith(k.key[:-3])
                                                for k in cli.keys(FitConfig))
        if not known:
            return cli.unknown_key_message(FitConfig, key)
    m = re.search(r"Error merging override (\S+)", msg)
    if m and cause:
        return f"{m.group(1)}: {cause[0]}"
    msg = msg.split("Config search path:")[0]
    lines = [ln.strip() for ln in msg.strip().splitlines() if ln.strip() and not ln.startswith("See https://hydra.cc")]
    return " ".join(lines) + (f" ({cause[0]})" if cause and cause[0] not in msg else "")


def groups_help() -> str:
    """The config groups and their options, and the experiment names (``--help``'s epilog)."""
    groups = sorted(p for p in config_dir().iterdir() if p.is_dir() and p.name != "ablate")
    lines = ["config groups (group=option; fit.yaml's defaults in configs/fit.yaml):"]
    for g in groups:
        lines.append(f"  {g.name:<16} " + ", ".join(sorted(x.stem for x in g.glob("*.yaml"))))
    lines += textwrap.wrap(", ".join(sorted(experiment_files())), 110, initial_indent=f"  {'experiment':<16} ",
                           subsequent_indent=" " * 19)
    lines.append("Hydra's flags pass through (-m/--multirun, --cfg job, hydra.run.dir=...).")
    return "\n".join(lines)


def fit_command(name: str, doc: str | None, body=None, hydra_node: bool = False) -> cli.Command:
    """fit's and validate's command: the FitConfig schema, Hydra's composition as the parser."""
    def parse(argv: Sequence[str]) -> DictConfig:
        return compose_checked(argv, hydra_node=hydra_node)

    return cli.Command(name, FitConfig, doc or "", parser=parse, epilog=groups_help, body=body)


def _hydra_flags(args: Sequence[str]) -> bool:
    return any(a.startswith("-") for a in args)


def _fit(cfg: DictConfig, args: Sequence[str]) -> int:
    """One run: validate the composed config once, then train it inside Hydra's job runner."""
    sys.argv = [sys.argv[0], *args]  # Lightning's DDP launcher re-runs the command from sys.argv
    if _hydra_flags(args):  # multirun, --cfg, --info: Hydra's main and launcher compose each job
        if not any(a.startswith("hydra.job.name=") for a in args):
            sys.argv.append("hydra.job.name=fit")  # the log file stays fit.log
        _hydra_main()
        return 0
    schedule = None if cfg.dry_run else check_fit_config(cfg)  # before the run folder exists
    with open_dict(cfg.hydra):
        cfg.hydra.mode = RunMode.RUN
    ret = run_job(task_function=lambda task_cfg: _task(task_cfg, schedule), config=cfg, job_dir_key="hydra.run.dir",
                  job_subdir_key=None, hydra_context=HydraContext(config_loader=None, callbacks=Callbacks(cfg)))
    return ret.return_value  # re-raises what the run raised


def _task(cfg: DictConfig, schedule) -> int:
    try:
        result = run(cfg, Path(HydraConfig.get().runtime.output_dir), schedule=schedule)
    except InputError as exc:
        print(f"affordvla.fit: {exc}", file=sys.stderr)
        sys.exit(2)
    except (TrainingDiverged, CheckpointWriteError) as exc:  # named, with the way on: no traceback
        print(f"affordvla.fit: {exc}", file=sys.stderr)
        sys.exit(1)
    if result.get("preempted") is not None:  # the checkpoint is written; the message was printed
        sys.exit(result["preempted"].code)
    if result.get("dry_run") is not None:
        print(f"[affordvla] dry run written to {result['run_dir']}/dry_run.json")
        return 0
    if rank_zero():
        print(f"[affordvla] finished: {result['run_dir']}  checkpoint: {result['checkpoint']}")
    if result.get("report"):
        print(f"[affordvla] report: {result['report']}")
    return 0


def _hydra_main() -> None:
    register_configs()

    @hydra.main(config_path=str(config_dir()), config_name="fit", version_base="1.3")
    def main(cfg: DictConfig) -> None:
        _task(cfg, None)

    main()


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    args = sys.argv[1:] if argv is None else list(argv)
    return cli.run(COMMAND, lambda cfg: _fit(cfg, args), args)


FIT_DOC = """``python -m affordvla.fit experiment=NAME [overrides]``: compose, validate, train.

Everything is checked before any model or data is built: Hydra rejects unknown keys, group
options and experiment names (listing the valid ones), and :func:`affordvla.training.checks.check_fit_config`
rejects inconsistent combinations. The resolved config is written to ``<run_dir>/config.yaml``
and into every checkpoint, together with the normalisation stats (``<run_dir>/norm_stats.json``).
"""

COMMAND = fit_command("fit", FIT_DOC, hydra_node=True)
