"""Typed configs: composition, loud failures on typos, and consistency checks before any work."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import OmegaConf

from affordvla.config.schema import FitConfig
from affordvla.config.store import experiment_files
from affordvla.errors import ConfigError
from affordvla.training.checks import check_fit_config

ROOT = Path(__file__).resolve().parents[2]


def test_default_config_is_typed_and_valid(compose):
    cfg = compose(scale=False)
    assert OmegaConf.get_type(cfg) is FitConfig
    schedule = check_fit_config(cfg)
    assert [s.name for s in schedule.stages] == ["affordance_warmup", "joint"]
    assert cfg.pooling.name == "topk_st" and cfg.affordance.source == "internal"


def test_ablation_pooling_soft_selects_dense_soft_pooling(compose):
    cfg = compose("experiment=ablation_pooling_soft", scale=False)
    assert cfg.pooling.name == "soft"
    assert cfg.affordance.source == "internal"
    assert cfg.schedule.name == "two_stage"
    assert cfg.name == "ablation_pooling_soft"


@pytest.mark.parametrize(
    "name, source, schedule, pooling",
    [
        ("ablation_pooling_hard", "internal", "two_stage", "hard"),
        ("ablation_afford_vla", "internal", "two_stage", "topk_st"),
        ("ablation_training_one_stage_gt", "internal", "one_stage_gt", "topk_st"),
        ("ablation_training_one_stage_pred", "internal", "one_stage_pred", "topk_st"),
        ("ablation_no_affordance", "none", "one_stage_pred", None),
        ("ablation_implicit", "implicit", "two_stage", None),
        ("ablation_external", "external", "one_stage_pred", None),
        ("ablation_pooling_hard", "internal", "two_stage", "hard"),
        ("ablation_afford_vla", "internal", "two_stage", "topk_st"),
    ],
)
def test_ablation_rows_select_their_components(compose, name, source, schedule, pooling):
    cfg = compose(f"experiment={name}", scale=False)
    assert cfg.affordance.source == source
    assert cfg.schedule.name == schedule
    if pooling:
        assert cfg.pooling.name == pooling


def test_every_paper_ablation_row_has_a_file():
    names = set(experiment_files())
    expected = {
        "ablation_pooling_hard", "ablation_pooling_soft", "ablation_afford_vla",
        "ablation_training_one_stage_gt", "ablation_training_one_stage_pred", "ablation_afford_vla",
        "ablation_no_affordance", "ablation_implicit", "ablation_external",
        "ablation_pooling_hard", "ablation_afford_vla",
    }
    assert expected <= names


def test_unknown_experiment_lists_valid_choices(compose):
    with pytest.raises(MissingConfigException) as err:
        compose("experiment=ablation_pooling_sofft")
    msg = str(err.value)
    assert "ablation_pooling_sofft" in msg and "ablation_pooling_soft" in msg and "ablation_afford_vla" in msg


def test_unknown_group_option_lists_valid_choices(compose):
    with pytest.raises(MissingConfigException) as err:
        compose("pooling=sof")
    msg = str(err.value)
    assert "hard" in msg and "soft" in msg and "topk_st" in msg


def test_unknown_key_fails(compose):
    with pytest.raises(ConfigCompositionException) as err:
        compose("pooling.kk=3")
    assert "pooling.kk" in str(err.value)


def test_wrong_type_fails(compose):
    with pytest.raises(ConfigCompositionException) as err:
        compose("pooling.k=many")
    assert "pooling.k" in str(err.value)


def test_unknown_key_inside_a_yaml_file_fails(tmp_path, monkeypatch):
    """A typo inside a group file (not only on the command line) is rejected by the schema."""
    import shutil

    from affordvla.config.store import compose_config

    for sub in ("configs", "experiments", "ablations"):
        shutil.copytree(ROOT / sub, tmp_path / sub)
    (tmp_path / "configs" / "pooling" / "typo.yaml").write_text("name: topk_st\nkk: 3\n")
    monkeypatch.setenv("AFFORDVLA_ROOT", str(tmp_path))
    with pytest.raises(ConfigCompositionException) as err:
        compose_config(["pooling=typo"])
    assert "kk" in str(err.value.__cause__ or err.value)


def test_cli_typo_experiment_exits_with_the_list():
    proc = subprocess.run(
        [sys.executable, "-m", "affordvla.fit", "experiment=ablation_pooling_sofft"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    assert proc.returncode != 0
    assert "Could not find 'experiment/ablation_pooling_sofft'" in proc.stderr
    assert "ablation_pooling_soft" in proc.stderr and "synthetic_afford_vla" in proc.stderr


@pytest.mark.parametrize(
    "overrides, needle",
    [
        (["pooling=topk_st", "pooling.k=17"], "pooling.k=17 must lie in [1, 16]"),
        (["optim.warmup_ratio=null", "optim.warmup_steps=50", "trainer.max_steps=100"], "not shorter than stage 'affordance_warmup'"),
        (["data.mask_keys=[]"], "needs mask keys ['masks']"),
        (["affordance=external", "affordance.mask_key=external_masks", "schedule=one_stage_pred", "data.mask_keys=[masks]"], "needs mask keys ['external_masks']"),
        (["affordance=none"], "no affordance head to warm up"),
        (["pooling.name=mean"], "pooling.name='mean' is not a valid choice; valid choices: hard, soft, topk_st"),
        (["affordance.source=magic"], "valid choices: external, gt, implicit, internal, none"),
        (["backbone=qwen3vl_4b", "backbone.pretrained_path=null"], "backbone.pretrained_path"),
        (["backbone.image.resize_to=[100,100]"], "multiples of patch_size*merge_size=32"),
        (["schedule.stages.0.pool_with=oracle"], "pool_with='oracle'"),
        (["schedule.stages.0.freeze=[vlm,brain]"], "unknown freeze targets ['brain']"),
        (["schedule=two_stage", "schedule.stages.0.fraction=null", "schedule.stages.0.steps=500", "trainer.max_steps=300"], "trainer.max_steps"),
        (["action_head.hidden_dim=30"], "action_head.hidden_dim=30 must be divisible"),
    ],
)
def test_inconsistent_combinations_fail_with_a_clear_message(compose, overrides, needle):
    cfg = compose(*overrides)
    with pytest.raises(ConfigError) as err:
        check_fit_config(cfg)
    assert needle in str(err.value)


def test_baseline_does_not_need_masks(compose):
    cfg = compose("experiment=ablation_no_affordance", "data.mask_keys=[]")
    check_fit_config(cfg)  # no error: the true baseline uses no masks at all


def test_schedule_names_must_match_their_stages(compose):
    """A named schedule promises its stage shape; custom stages take their own name."""
    with pytest.raises(ConfigError, match=r"schedule.name='two_stage' promises stages pooling with \['gt', 'predicted'\]"):
        check_fit_config(compose("schedule=two_stage", "schedule.stages=[{name: main, pool_with: predicted}]"))
    with pytest.raises(ConfigError, match="schedule.name='one_stage_gt'"):
        check_fit_config(compose("schedule=one_stage_gt", "schedule.stages.0.pool_with=predicted"))
    check_fit_config(compose("schedule.name=my_schedule", "schedule.stages=[{name: main, pool_with: predicted}]"))


def test_pooling_without_effect_is_named_once(compose, caplog):
    import affordvla.training.checks as V

    V._WARNED.clear()
    with caplog.at_level("WARNING", logger="affordvla"):
        for _ in range(2):
            check_fit_config(compose("affordance=none", "schedule=one_stage_pred", "pooling=soft"))
        check_fit_config(compose("pooling=soft"))  # internal: the pooling matters, no warning
    msgs = [r.getMessage() for r in caplog.records if "has no effect" in r.getMessage()]
    assert msgs == ["pooling=soft has no effect: affordance.source=none does not condition the action head on a "
                    "pooled mask (the pooling keys are carried in the config only)"], msgs
