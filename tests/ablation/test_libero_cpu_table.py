"""benchmarks/libero_cpu_table.py: the LIBERO CPU table from finished runs, with schedule variants."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from affordvla.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def _table_module():
    spec = importlib.util.spec_from_file_location("libero_cpu_table", ROOT / "benchmarks" / "libero_cpu_table.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("libero_cpu_table", mod)
    spec.loader.exec_module(mod)
    return mod


def _run(folder: Path, successes: list[int], stages: list[tuple[str, int, int]], train_s: float) -> Path:
    """A committed run report: results.json (LIBERO, 10 per task), metrics.json, phases.json."""
    folder.mkdir(parents=True)
    per_task = {f"task{i}": {"instruction": f"task {i}", "successes": s, "n": 10} for i, s in enumerate(successes)}
    (folder / "results.json").write_text(json.dumps({
        "sim": "libero", "trials": 10, "episodes": 10 * len(successes), "successes": sum(successes),
        "per_task": per_task}))
    (folder / "metrics.json").write_text(json.dumps({"val/action_mse": 0.005, "val/mask_iou": 0.9}))
    phases = {f"stage{i + 1}": {"name": n, "steps": [a, b]} for i, (n, a, b) in enumerate(stages)}
    phases["train"] = {"seconds": train_s, "steps": stages[-1][2]}
    (folder / "phases.json").write_text(json.dumps(phases))
    return folder


def test_variants_stay_out_of_the_paper_table_and_are_summarised_with_their_schedule(tmp_path):
    mod = _table_module()
    base = _run(tmp_path / "base0", [4, 5], [("affordance_warmup", 0, 1200), ("joint", 1200, 6000)], 1900.0)
    short = _run(tmp_path / "short0", [9, 8], [("affordance_warmup", 0, 168), ("joint", 168, 6000)], 1500.0)
    short1 = _run(tmp_path / "short1", [7, 10], [("affordance_warmup", 0, 168), ("joint", 168, 6000)], 1400.0)
    out = tmp_path / "out"
    args = mod.TableArgs(table="training_strategy", out=str(out), runs=[
        f"ablation_afford_vla:0:{base}", f"ablation_afford_vla@warmup168:0:{short}",
        f"ablation_afford_vla@warmup168:1:{short1}"])
    assert mod.build(args) == 0
    payload = json.loads((out / "results.json").read_text())
    # the paper's row holds only the run without a variant; the variant's two seeds are pooled apart
    assert [r["successes"] for r in payload["rows"]["ablation_afford_vla"]] == [9]
    assert [r["successes"] for r in payload["variants"]["ablation_afford_vla@warmup168"]] == [17, 17]
    paper_row = next(ln for ln in (out / "table.md").read_text().splitlines() if "Two-Stage" in ln)
    assert "45.0 [25.8, 65.8] | 20 |" in paper_row
    runs = (out / "runs.md").read_text()
    line = next(ln for ln in runs.splitlines() if ln.startswith("| ablation_afford_vla@warmup168 |"))
    assert "affordance_warmup 0-168, joint 168-6000" in line
    assert "**34/40 = 85.0%**" in line and "1500, 1400" in line and "85.0, 85.0" in line
    assert "ablation_afford_vla@warmup168 seed 1" in (out / "per_task.md").read_text()


@pytest.mark.parametrize("entry, message", [
    ("ablation_afford_vla@:0:{d}", "EXPERIMENT@VARIANT:SEED:FOLDER"),
    ("ablation_pooling_hard@x:0:{d}", "ablation_pooling_hard"),
])
def test_bad_entries_name_the_entry(tmp_path, entry, message):
    mod = _table_module()
    d = _run(tmp_path / "r", [5], [("main", 0, 6000)], 100.0)
    with pytest.raises(ConfigError, match=message):
        mod.build(mod.TableArgs(table="training_strategy", out=str(tmp_path / "out"), runs=[entry.format(d=d)]))
