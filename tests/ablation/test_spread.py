"""affordvla.spread: arguments, the run plan and its commands, kernel environments, the probe of
kernel paths (real subprocesses), and the table's per-run rows, mean and minimum."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from affordvla.ablation import spread
from affordvla.errors import ConfigError
from tests.conftest import TEST_SCALE


def test_bad_arguments_name_the_key_and_the_choices():
    with pytest.raises(ConfigError, match="'avx3' not valid; valid choices: default, avx2"):
        spread.parse_args(["kernels=[default,avx3]"])
    with pytest.raises(ConfigError, match="did you mean 'seeds'"):
        spread.parse_args(["seed=[0]"])
    with pytest.raises(ConfigError, match="distinct"):
        spread.parse_args(["seeds=[1,1]"])
    with pytest.raises(ConfigError, match="sets seed, which spread sets per run"):
        spread.parse_args(["overrides=[seed=3]"])
    with pytest.raises(ConfigError, match="not an experiment; valid:.*quickstart"):
        spread.parse_args(["experiment=quikstart"])


def test_kernel_env_sets_the_path_and_clears_the_other_switches():
    base = {"PATH": "/bin", "ATEN_CPU_CAPABILITY": "avx512", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}
    assert spread.kernel_env("default", base)["PATH"] == "/bin"
    assert not {"ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS"} & set(spread.kernel_env("default", base))
    env = spread.kernel_env("onednn_avx2", base)
    assert env["ONEDNN_MAX_CPU_ISA"] == "AVX2" and "ATEN_CPU_CAPABILITY" not in env


def test_dry_run_prints_every_run_with_its_environment(tmp_path, capsys):
    rc = spread.main(["seeds=[0,2]", "kernels=[default,avx2]", f"runs_dir={tmp_path}", "dry_run=true",
                      "--", "trainer.max_steps=10"])
    out = capsys.readouterr().out
    assert rc == 0
    assert out.count("[spread]") == 4
    assert f"{tmp_path}/quickstart/avx2/seed2" in out
    line = next(x for x in out.splitlines() if "ATEN_CPU_CAPABILITY=avx2" in x)
    assert "experiment=quickstart seed=0" in line and "trainer.max_steps=10" in line


def test_the_experiment_must_evaluate_its_final_checkpoint():
    with pytest.raises(ConfigError, match="callbacks.sim_eval must evaluate the final checkpoint"):
        spread.eval_settings(spread.parse_args(["experiment=synthetic_afford_vla"]))


def _run(kernel, seed, succ, iou, fails):
    r = spread.Run(kernel, seed, spread.Path(f"/r/{kernel}/{seed}"), status="ok", successes=succ, episodes=50,
                   outcomes={"success": succ, **fails}, grasp_err_cm={"missed_grasp": 4.2} if "missed_grasp" in fails else {},
                   metrics={"val/mask_iou/primary": iou, "val/mask_iou/wrist": 0.9, "val/action_mse": 0.005},
                   phases={"record": 100.0, "stage1": 60.0, "stage2": 400.0, "train": 460.0, "sim_eval": 50.0})
    return r


def test_table_lists_every_run_then_mean_and_minimum():
    runs = [_run("default", 0, 40, 0.8, {"missed_grasp": 10}), _run("avx2", 0, 30, 0.7, {"wrong_cube": 20}),
            spread.Run("avx2", 1, spread.Path("/r/avx2/1"), status="failed", reason="exit 1: boom")]
    s = spread.summary(runs)
    assert s["evaluated"] == 2 and s["mean"] == pytest.approx(0.7) and s["min"] == pytest.approx(0.6)
    assert s["successes"] == 70 and s["episodes"] == 100
    cfg = spread.parse_args([])
    probe = {"default": {"loss": "0.5", "grad_norm": "1.0", "cpu_capability": "AVX512"},
             "avx2": {"loss": "0.50001", "grad_norm": "1.0", "cpu_capability": "AVX2", "changes_numbers": True}}
    md = spread.render(cfg, runs, probe, {"cpu": "Test CPU", "torch": "2.x", "threads": 2, "commit": "abc",
                                          "sim": "pick_cube", "trials": 50})
    assert "| default | 0 | 40/50 = 80% |" in md
    assert "10 missed grasp (4.2 cm)" in md and "20 wrong cube" in md
    assert "| avx2 | 1 | failed | exit 1: boom |" in md
    assert "| **mean** | 2 runs | **70%** | pooled 70/100" in md
    assert "| **min** | | **60%** |" in md
    assert "| avx2 | ATEN_CPU_CAPABILITY=avx2 | AVX2 | 0.50001 | 1.0 | yes |" in md
    assert "| 510 |" in md  # train + sim_eval seconds, not record or the per-stage double count


def test_probe_prints_the_first_step_to_every_digit_and_repeats_it():
    """The probe runs in a fresh process per kernel path; the same path twice gives the same digits
    (so a difference between paths is the kernels, not noise)."""
    cmd = [sys.executable, "-m", "affordvla.ablation.kernel_probe", "experiment=synthetic_afford_vla", *TEST_SCALE]
    outs = []
    for _ in range(2):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=spread.kernel_env("default"))
        assert r.returncode == 0, r.stderr[-2000:]
        line = next(x for x in r.stdout.splitlines() if x.startswith("KERNEL_PROBE "))
        outs.append(json.loads(line[len("KERNEL_PROBE "):]))
    assert outs[0]["loss"] == outs[1]["loss"] and outs[0]["grad_norm"] == outs[1]["grad_norm"]
    assert float(outs[0]["loss"]) > 0 and len(outs[0]["loss"]) > 8


def test_rescore_repeats_the_callbacks_evaluation_with_only_the_given_keys_changed(tmp_path):
    """The re-scoring command composes to the callback's own evaluate config, key by key, except the
    rescore keys, the output folder and videos; keys that would change the episodes are refused."""
    from affordvla.evaluation.runner import compose_eval_config
    from omegaconf import OmegaConf

    original = compose_eval_config(["checkpoint=/x/step_2000.ckpt", "trials=50", "workers=2", f"out={tmp_path / 'a'}",
                                    "protocol.execute_steps=4"])
    result = {"config": OmegaConf.to_container(original, resolve=True)}
    args = spread.rescore_args(result, ["noise_scale=0.5"])
    again = OmegaConf.to_container(compose_eval_config([*args, f"out={tmp_path / 'b'}"]), resolve=True)
    before = dict(result["config"])
    changed = {k for k in before if before[k] != again[k]}
    assert changed == {"noise_scale", "out", "videos"}, changed
    assert again["noise_scale"] == 0.5 and again["protocol"]["execute_steps"] == 4 and again["seed"] == before["seed"]
    assert spread.rescore_tag(["noise_scale=0.5", "num_steps=8"]) == "noise_scale-0.5_num_steps-8"
    with pytest.raises(ConfigError, match="sets seed: .* stay the training callback's"):
        spread.parse_args(["rescore=[seed=5]"])
    with pytest.raises(ConfigError, match="not key=value"):
        spread.parse_args(["rescore=[noise_scale]"])


def test_collect_reports_the_rescored_evaluation(tmp_path):
    """With rescore keys a run's success comes from its re-scoring, and a run without one fails by name."""
    run = spread.Run("default", 0, tmp_path / "default" / "seed0")
    d = run.run_dir
    (d / "checkpoints").mkdir(parents=True)
    (d / "checkpoints" / "last.ckpt").write_bytes(b"x")
    (d / "metrics.json").write_text(json.dumps({"val/action_mse": 0.005}))
    cb = d / "sim_eval" / "step_10"
    cb.mkdir(parents=True)
    (cb / "results.json").write_text(json.dumps({"sim": "pick_cube", "episodes": 4, "successes": 1, "trials": 4,
                                                 "config": {"sim": "pick_cube"}}))
    (d / "sim_eval" / "results.jsonl").write_text(json.dumps({"status": "ok", "step": 10, "out": str(cb)}) + "\n")
    assert spread.collect(run, "pick_cube", 4).successes == 1
    missing = spread.collect(spread.Run("default", 0, d), "pick_cube", 4, ["noise_scale=0.5"])
    assert missing.status == "failed" and "no re-scored pick_cube result" in missing.reason
    out = spread.rescore_dir_of(run, ["noise_scale=0.5"])
    out.mkdir(parents=True)
    (out / "results.json").write_text(json.dumps({"sim": "pick_cube", "episodes": 4, "successes": 3, "trials": 4,
                                                  "wall_s": 12.5}))
    got = spread.collect(spread.Run("default", 0, d), "pick_cube", 4, ["noise_scale=0.5"])
    assert (got.status, got.successes, got.phases.get("sim_eval")) == ("ok", 3, 12.5)


def _finished_run(d, config_yaml: str):
    (d / "checkpoints").mkdir(parents=True)
    (d / "checkpoints" / "last.ckpt").write_bytes(b"x")
    (d / "metrics.json").write_text(json.dumps({"val/action_mse": 0.005}))
    (d / "config.yaml").write_text(config_yaml)
    cb = d / "sim_eval" / "step_10"
    cb.mkdir(parents=True)
    (cb / "results.json").write_text(json.dumps({"sim": "pick_cube", "episodes": 50, "successes": 40, "trials": 50,
                                                 "config": {"sim": "pick_cube"}}))
    (d / "sim_eval" / "results.jsonl").write_text(json.dumps({"status": "ok", "step": 10, "out": str(cb)}) + "\n")


def test_a_run_trained_with_another_config_is_stale_not_collected(tmp_path, capsys):
    """A finished run whose resolved config differs from what the spread composes now (a recipe
    changed since it trained) is retrained by launch=missing and reported failed by launch=never,
    with the keys that differ; where the run and its data live does not count."""
    from omegaconf import OmegaConf

    from affordvla.config.store import compose_config

    cfg = spread.parse_args([f"runs_dir={tmp_path}", "seeds=[0]", "kernels=[default]", "probe=false"])
    run = spread.plan(cfg)[0]
    composed = compose_config(spread.fit_overrides(cfg, run))
    # as fit writes it, from another folder (a copied run) and with an absolute data root
    composed.run_dir, composed.trainer.enable_progress_bar = "/elsewhere/run", True
    composed.data.sources[0].root = "/abs/data/pick_cube"
    _finished_run(run.run_dir, OmegaConf.to_yaml(composed, resolve=True))
    assert spread.stale(cfg, run).changes == []
    assert spread.finished(run, "pick_cube", 50)
    assert spread.collect(run, "pick_cube", 50).successes == 40

    composed.trainer.max_steps = 1234
    (run.run_dir / "config.yaml").write_text(OmegaConf.to_yaml(composed, resolve=True))
    run = spread.stale(cfg, spread.plan(cfg)[0])
    assert len(run.changes) == 1 and run.changes[0].startswith("trainer.max_steps: 1234 -> ")
    assert not spread.finished(run, "pick_cube", 50)
    got = spread.collect(run, "pick_cube", 50)
    assert got.status == "failed" and "trained with another config (trainer.max_steps: 1234" in got.reason
    assert spread.main([f"runs_dir={tmp_path}", "seeds=[0]", "kernels=[default]", "probe=false", "dry_run=true"]) == 0
    assert "train (" in capsys.readouterr().out
    # the same check in ablate: the job is not done, and launch=never reports why
    from affordvla.ablation import ablate

    acfg = ablate.parse_args(["table=integration_cpu", "preset=cpu", "seeds=[0]", "rows=[ablation_afford_vla]",
                              f"runs_dir={tmp_path / 'ab'}", "launch=never"])
    settings = ablate.settings_from(acfg)
    job = ablate.jobs_for(acfg)[0]
    _finished_run(job.run_dir, OmegaConf.to_yaml(composed, resolve=True))
    assert not settings.done(job) and any(c.startswith("trainer.max_steps: 1234") for c in settings.stale(job))
    res = ablate.Runner(settings, log=lambda *_: None).train(job, "never")
    assert res.train == "failed" and "trained with another config" in res.train_reason
