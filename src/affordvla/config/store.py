"""Where configs live, and the registration of experiment files with Hydra.

Layout (repository root): ``configs/`` holds one folder per config group and ``fit.yaml``;
``experiments/`` and ``ablations/`` hold experiment files (``# @package _global_``), both
selected as ``experiment=NAME`` (``*.sweep.yaml`` files there are wandb sweeps, not experiments).
They are registered in Hydra's ConfigStore under the group ``experiment``, so Hydra itself lists
every valid name when one is mistyped.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Sequence

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, OmegaConf

from affordvla.config.schema import FitConfig

EXPERIMENT_DIRS = ("experiments", "ablations")
SWEEP_SUFFIX = ".sweep.yaml"
_REPO_ROOT = Path(__file__).resolve().parents[3]
_PACKAGED_ROOT = Path(__file__).resolve().parents[1] / "_resources"


def project_root() -> Path:
    """The folder holding ``configs/``, ``experiments/`` and ``ablations/``.

    ``AFFORDVLA_ROOT`` wins; then the source checkout this package is installed from (editable);
    then the copy packaged inside a wheel.
    """
    env = os.environ.get("AFFORDVLA_ROOT")
    candidates = [Path(env)] if env else [_REPO_ROOT, _PACKAGED_ROOT]
    for root in candidates:
        if (root / "configs" / "fit.yaml").is_file():
            return root
    raise FileNotFoundError(
        f"no configs/fit.yaml under {', '.join(map(str, candidates))}; set AFFORDVLA_ROOT to the affordvla checkout"
    )


def config_dir() -> Path:
    return project_root() / "configs"


def experiment_files() -> dict[str, Path]:
    """Experiment name -> file, over experiments/ and ablations/; a name defined twice is an error."""
    root = project_root()
    found: dict[str, Path] = {}
    for sub in EXPERIMENT_DIRS:
        for path in sorted((root / sub).glob("*.yaml")):
            if path.name.endswith(SWEEP_SUFFIX):  # wandb sweep files (affordvla.sweep), not experiments
                continue
            if path.stem in found:
                raise ValueError(f"experiment {path.stem!r} is defined twice: {found[path.stem]} and {path}")
            found[path.stem] = path
    return found


def _load_experiment(path: Path) -> DictConfig:
    text = path.read_text()
    if "# @package _global_" not in text.splitlines()[0:3]:
        raise ValueError(f"{path}: experiment files must start with '# @package _global_'")
    cfg = OmegaConf.create(text)
    if not isinstance(cfg, DictConfig):
        raise ValueError(f"{path}: an experiment file must be a mapping")
    return cfg


@lru_cache(maxsize=None)
def register_configs() -> None:
    """Store the schema (``fit_schema``) and every experiment file in Hydra's ConfigStore."""
    cs = ConfigStore.instance()
    cs.store(name="fit_schema", node=FitConfig)
    for name, path in experiment_files().items():
        cs.store(group="experiment", name=name, node=_load_experiment(path), package="_global_", provider=str(path))


def compose_config(overrides: Sequence[str] = (), hydra_node: bool = False) -> DictConfig:
    """The composed ``fit`` config (Hydra's compose API; its errors propagate). ``hydra_node``: keep
    the ``hydra`` section (``hydra.*`` overrides then apply), as the fit command's job runner needs."""
    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3", job_name="fit"):
        return compose("fit", overrides=list(overrides), return_hydra_config=hydra_node)
