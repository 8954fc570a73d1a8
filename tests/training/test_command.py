"""The fit command composes its config once and validates it once, runs inside Hydra's job runner
(the run folder's ``.hydra/`` and ``fit.log``), and passes Hydra's multirun through."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]

# counts the compositions and validations of one `fit` command, in a fresh process
_COUNTING = """
import json, sys
import affordvla.training.command as command
import affordvla.training.fit as fit
calls = {"compose": 0, "validate": 0}
def counted(name, f):
    def wrapper(*a, **k):
        calls[name] += 1
        return f(*a, **k)
    return wrapper
command.compose_config = counted("compose", command.compose_config)
command.check_fit_config = counted("validate", command.check_fit_config)
fit.check_fit_config = counted("validate", fit.check_fit_config)
rc = command.main(sys.argv[1:])
print("CALLS " + json.dumps(calls))
sys.exit(rc)
"""


def _fit(args: list[str], tmp_path: Path, code: str | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "affordvla.fit", *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_one_run_composes_once_and_validates_once(tmp_path):
    run_dir = tmp_path / "run"
    r = _fit([f"run_dir={run_dir}", "trainer.max_steps=2", "trainer.enable_progress_bar=false"], tmp_path, _COUNTING)
    assert r.returncode == 0, r.stderr[-3000:]
    calls = json.loads(r.stdout.split("CALLS ")[-1])
    assert calls == {"compose": 1, "validate": 1}
    # Hydra's job runner made the folder: its record of the job and the log file, beside ours
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()
    assert "trainer.max_steps=2" in (run_dir / ".hydra" / "overrides.yaml").read_text()
    assert "parameters" in (run_dir / "fit.log").read_text()
    assert (run_dir / "checkpoints" / "last.ckpt").exists()


def test_multirun_sweeps_each_value(tmp_path):
    sweep = tmp_path / "sweep"
    r = _fit(["-m", "seed=3,4", "dry_run=true", f"hydra.sweep.dir={sweep}"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    seeds = sorted(sorted(yaml.safe_load((sweep / str(i) / ".hydra" / "overrides.yaml").read_text())) for i in (0, 1))
    assert seeds == [["dry_run=True", "seed=3"], ["dry_run=True", "seed=4"]], seeds  # as the launcher writes them
    assert all((sweep / str(i) / "dry_run.json").is_file() for i in (0, 1))


def test_a_bad_swept_value_fails_before_any_job(tmp_path):
    sweep = tmp_path / "sweep"
    r = _fit(["-m", "seed=3,4", "pooling=topk_stt", f"hydra.sweep.dir={sweep}"], tmp_path)
    assert r.returncode == 2
    assert "topk_st" in r.stderr and not sweep.exists()
