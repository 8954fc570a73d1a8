"""The scale group (configs/scale/: paper, cpu, tiny, smoke) and the ablation rows: a row file holds
only the method's axes and runs at the paper's scale unless told otherwise; no two rows are copies."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from affordvla.config.store import config_dir, experiment_files
from affordvla.reporting.tables import ABLATIONS

ROOT = Path(__file__).resolve().parents[2]
AXES = {"affordance", "schedule", "pooling"}
ROWS = {n: p for n, p in experiment_files().items() if p.parent.name == "ablations"}


def _defaults(path: Path) -> dict[str, str]:
    out = {}
    for d in yaml.safe_load(path.read_text()).get("defaults", []):
        ((k, v),) = d.items()
        assert k.startswith("override /"), f"{path.name}: {d}"
        out[k.removeprefix("override /")] = v
    return out


def test_scales_are_the_documented_four_and_name_themselves(compose):
    scales = sorted(p.stem for p in (config_dir() / "scale").glob("*.yaml"))
    assert scales == ["cpu", "cpu_libero", "cpu_libero_object", "paper", "smoke", "tiny"]
    for s in scales:
        cfg = compose(f"scale={s}", scale=False)
        assert cfg.scale.name == s and cfg.scale.description
    assert compose(scale=False).scale.name == "smoke"  # fit's default: seconds


@pytest.mark.parametrize("name", sorted(ROWS))
def test_a_row_file_holds_only_its_axes_at_the_paper_scale(name):
    text = yaml.safe_load(ROWS[name].read_text())
    assert set(text) == {"defaults", "name"} and text["name"] == name, f"{name}: leaves belong to a scale"
    d = _defaults(ROWS[name])
    assert d.pop("scale") == "paper" and set(d) == AXES


def test_no_two_rows_are_the_same_configuration(compose):
    seen: dict[str, str] = {}
    for name in sorted(ROWS):
        cfg = OmegaConf.to_container(compose(f"experiment={name}"), resolve=True)
        cfg.pop("name")
        key = yaml.safe_dump(cfg, sort_keys=True)
        assert key not in seen, f"{name} is the same configuration as {seen.get(key)}: reuse that file"
        seen[key] = name


def test_every_row_file_is_in_a_table_and_every_table_row_has_one():
    used = {r.experiment for t in ABLATIONS.values() for r in t.rows}
    assert used == set(ROWS)


def test_cli_scale_beats_the_rows_default_and_leaves_the_axes_alone(compose):
    paper = compose("experiment=ablation_pooling_soft", scale=False)
    cpu = compose("experiment=ablation_pooling_soft", "scale=cpu", scale=False)
    assert paper.backbone.preset == "qwen3vl_4b" and paper.data.name == "lerobot" and paper.trainer.max_steps == 144000
    assert cpu.backbone.preset == "tiny" and cpu.record.task == "pick_cube" and cpu.trainer.max_steps == 2500
    for c in (paper, cpu):
        assert (c.affordance.source, c.schedule.name, c.pooling.name) == ("internal", "two_stage", "soft")
    # stage 1 follows the scale: the paper freezes its pretrained VLM, the random-init CPU model trains it
    assert paper.schedule.stages[0].steps == 4000 and "vlm" in paper.schedule.stages[0].freeze
    assert cpu.schedule.stages[0].fraction == 0.16 and "vlm" not in cpu.schedule.stages[0].freeze
    # a stage key set on the command line still wins over the scale's
    assert compose("experiment=ablation_pooling_soft", "scale=cpu", "schedule.stages.0.fraction=0.3",
                   scale=False).schedule.stages[0].fraction == 0.3


def test_paper_scale_without_weights_stops_before_any_work_naming_scale_cpu(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("AFFORDVLA_QWEN3VL_4B", "AFFORDVLA_LIBERO_DATA")}
    run_dir = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "affordvla.fit", "experiment=ablation_pooling_soft", f"run_dir={run_dir}"],
                       capture_output=True, text=True, timeout=180, env=env, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "backbone.pretrained_path" in r.stderr and "scale=cpu" in r.stderr and "Traceback" not in r.stderr
    assert not run_dir.exists()
    # with weights but no LIBERO folders: the data error, with the same way out
    (tmp_path / "w").mkdir()
    r = subprocess.run([sys.executable, "-m", "affordvla.fit", "experiment=ablation_pooling_soft", f"run_dir={run_dir}",
                        f"backbone.pretrained_path={tmp_path / 'w'}"], capture_output=True, text=True, timeout=180,
                       env={**env, "AFFORDVLA_LIBERO_DATA": str(tmp_path / "nothing")}, cwd=tmp_path)
    assert r.returncode == 2 and "libero_spatial" in r.stderr and "is not a directory" in r.stderr
    assert "scale=cpu" in r.stderr and not run_dir.exists()


def test_presets_and_sweeps_select_a_scale_not_override_lists():
    for p in sorted((config_dir() / "ablate").glob("*.yaml")):
        preset = yaml.safe_load(p.read_text())
        assert preset["scale"] in ("paper", "cpu", "cpu_libero", "cpu_libero_object", "tiny", "smoke"), p.name
        assert not preset.get("fit"), f"{p.name}: a preset selects a scale; its settings live in configs/scale/"
    cpu = yaml.safe_load((ROOT / "ablations" / "integration_cpu.sweep.yaml").read_text())
    assert "scale=cpu" in cpu["command"]
    for f in sorted((ROOT / "ablations").glob("*.sweep.yaml")):
        command = yaml.safe_load(f.read_text())["command"]
        assert not [c for c in command if str(c).split("=")[0] in ("backbone", "data", "trainer.max_steps")], f.name
