"""The sim-eval callback: checkpoints evaluated in background processes during real (tiny) training.

The evaluator is ``tests/scripts/fake_sim_evaluator.py`` (the contract of ``python -m
affordvla.evaluate``): it loads the checkpoint file, or crashes, hangs, or writes a bad result.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from affordvla.training.trainer import build_callbacks, build_trainer
from affordvla.models.build import build_policy, checkpoint_meta
from affordvla.inference.checkpoint import read_checkpoint
from affordvla.config.schema import SimEvalConfig
from affordvla.errors import ConfigError
from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.training.module import AffordVLAModule
from affordvla.training.sim_eval import SimEvalCallback, SimEvalWarning, _Eval, guarded_argv
from tests.conftest import process_alive, processes_gone, require_sim_python

ROOT = Path(__file__).resolve().parents[2]
FAKE = ROOT / "tests" / "scripts" / "fake_sim_evaluator.py"


def _fake(mode: str, *extra: str) -> list[str]:
    return [sys.executable, str(FAKE), f"--mode={mode}", *extra]


def _sim_eval_overrides(command: list[str] | None, **kw) -> list[str]:
    opts = {**dict(enabled="true", every_n_steps=2, at_end="true", trials=10, workers=1, timeout_s=120, max_concurrent=1), **kw}
    return [f"callbacks.sim_eval.{k}={v}" for k, v in opts.items()] + [f"callbacks.sim_eval.command={json.dumps(command)}"] * bool(command)


def _fit(compose, run_dir: Path, *overrides: str, extra_callbacks=(), checkpointing=False, ckpt_path=None):
    cfg = compose("schedule=one_stage_pred", "trainer.limit_val_batches=0", "logger=csv", *overrides)
    schedule = check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    policy = build_policy(cfg, dm.stats())
    module = AffordVLAModule(policy, schedule, cfg.optim, checkpoint_meta(cfg, policy))
    trainer = build_trainer(cfg, run_dir, extra_callbacks=extra_callbacks, checkpointing=checkpointing)
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    assert trainer.state.finished and trainer.global_step == cfg.trainer.max_steps  # training went on to the end
    return trainer, next(c for c in trainer.callbacks if isinstance(c, SimEvalCallback))


def _records(run_dir: Path) -> list[dict]:
    path = run_dir / "sim_eval" / "results.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _metric_rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "logs" / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


def _ours(warned) -> list[str]:
    return [str(w.message) for w in warned if issubclass(w.category, SimEvalWarning)]


def test_results_are_logged_at_the_checkpoint_step(compose, tmp_path):
    # step 2's evaluation is made slow so that step 4's, running beside it, finishes first
    trainer, cb = _fit(compose, tmp_path, "trainer.max_steps=4",
                       *_sim_eval_overrides(_fake("ok", "--slow-step=2"), max_concurrent=2))
    recs = sorted(_records(tmp_path), key=lambda r: r["step"])
    # steps 2 and 4 (at_end adds no second evaluation of step 4)
    assert [(r["step"], r["status"]) for r in recs] == [(2, "ok"), (4, "ok")]
    assert recs[0]["success_rate"] == 0.2 and recs[1]["success_rate"] == 0.4
    assert cb.evaluated == {2: "ok", 4: "ok"} and cb.pending_steps == []
    for step in (2, 4):
        ckpt = read_checkpoint(tmp_path / "checkpoints" / "sim_eval" / f"step_{step}.ckpt")
        assert ckpt["global_step"] == step and "optimizer_states" not in ckpt  # weights-only eval checkpoint
        assert (tmp_path / "sim_eval" / f"step_{step}" / "eval.log").read_text().startswith(f"# affordvla sim eval of step {step}")
    rows = [r for r in _metric_rows(tmp_path) if r.get("sim_eval/success_rate")]
    got = {int(r["step"]): r for r in rows}
    assert sorted(got) == [2, 4] and len(rows) == 2
    for step, rate in ((2, 0.2), (4, 0.4)):  # the fake's numbers come from the checkpoint's own global_step
        r = got[step]
        assert float(r["sim_eval/success_rate"]) == pytest.approx(rate)
        assert float(r["sim_eval/pick_cube/success_rate"]) == pytest.approx(rate)
        assert float(r["sim_eval/success_ci95_low"]) == pytest.approx(rate - 0.1)
        assert float(r["sim_eval/success_ci95_high"]) == pytest.approx(rate + 0.1)
        assert float(r["sim_eval/episodes"]) == 10
    # the newest step's result, not the last evaluation to finish
    assert float(trainer.callback_metrics["sim_eval/success_rate"]) == pytest.approx(0.4)


@pytest.mark.parametrize("mode,reason", [("crash", "exited with code 1"), ("invalid", "not the evaluated checkpoint's step 2")])
def test_failed_evaluation_is_reported_with_its_log_and_training_finishes(compose, tmp_path, mode, reason):
    with pytest.warns(SimEvalWarning, match=reason) as warned:
        _fit(compose, tmp_path, "trainer.max_steps=2", *_sim_eval_overrides(_fake(mode)))
    (rec,) = _records(tmp_path)
    assert rec["status"] == "failed" and reason in rec["reason"] and "success_rate" not in rec
    (message,) = _ours(warned)
    assert Path(rec["log"]).is_file() and rec["log"] in message
    if mode == "crash":
        assert rec["returncode"] == 1
        assert "simulated crash: CUDA error" in rec["log_tail"] and "simulated crash" in message
    assert not any(k.startswith("sim_eval/") for k in _metric_rows(tmp_path)[0])  # no made-up number


def test_hung_evaluations_are_killed_with_their_process_group_and_queued_ones_still_run(compose, tmp_path):
    cb = SimEvalCallback(SimEvalConfig(every_n_steps=2, at_end=False, trials=2, workers=1, timeout_s=2.0, max_concurrent=1,
                                       command=_fake("hang", "--ignore-term")), tmp_path, kill_grace_s=0.5)
    with pytest.warns(SimEvalWarning, match="timeout"):
        _fit(compose, tmp_path, "trainer.max_steps=4", extra_callbacks=[cb])
    recs = _records(tmp_path)
    assert [(r["step"], r["status"]) for r in recs] == [(2, "timeout"), (4, "timeout")]
    assert all("timeout_s=2" in r["reason"] and r["wall_s"] >= 2.0 for r in recs)
    # step 4 came due while step 2's hung: queued (not dropped), started when step 2's was killed
    assert recs[1]["queued_s"] > 0 and recs[1]["started_unix"] >= recs[0]["finished_unix"]
    assert cb.evaluated == {2: "timeout", 4: "timeout"} and cb.pending_steps == []
    for step in (2, 4):
        evaluator, grandchild = map(int, (tmp_path / "sim_eval" / f"step_{step}" / "pids.txt").read_text().split())
        assert processes_gone(evaluator, grandchild)  # both ignored SIGTERM: SIGKILLed as a group


def test_training_crash_waits_for_the_running_evaluation_and_skips_queued_ones(compose, tmp_path):
    import lightning as L

    class Boom(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if trainer.global_step == 3:
                raise RuntimeError("boom")

    cb = SimEvalCallback(SimEvalConfig(every_n_steps=1, at_end=True, trials=2, workers=1, timeout_s=1.5,
                                       command=_fake("hang")), tmp_path, kill_grace_s=0.5)
    with pytest.warns(SimEvalWarning), pytest.raises(RuntimeError, match="boom"):
        _fit(compose, tmp_path, "trainer.max_steps=6", extra_callbacks=[cb, Boom()])
    recs = {r["step"]: r for r in _records(tmp_path)}
    assert sorted(recs) == [1, 2, 3]  # nothing after the crash, no at_end evaluation
    assert recs[1]["status"] == "timeout" and recs[3]["status"] == "skipped" and "RuntimeError" in recs[3]["reason"]
    assert cb.pending_steps == [] and 3 not in cb.evaluated  # skipped: a resumed run evaluates it again
    for step, rec in recs.items():
        pids = tmp_path / "sim_eval" / f"step_{step}" / "pids.txt"
        if rec["status"] != "skipped" and pids.exists():
            assert processes_gone(*map(int, pids.read_text().split()))


def test_guard_kills_the_evaluation_when_the_trainer_is_killed(tmp_path):
    out = tmp_path / "out"
    argv = guarded_argv(_fake("hang", "--ignore-term", "checkpoint=x", "sim=s", "trials=1", "workers=1", f"out={out}",
                              "seed=0"), parent_pid=-1, grace_s=0.5)
    assert argv[4] == "-1"
    trainer_code = ("import json, os, subprocess, sys, time; argv = json.loads(sys.argv[1]); argv[4] = str(os.getpid()); "
                    "p = subprocess.Popen(argv, start_new_session=True); print(p.pid, flush=True); time.sleep(600)")
    fake_trainer = subprocess.Popen([sys.executable, "-c", trainer_code, json.dumps(argv)], stdout=subprocess.PIPE, text=True)
    try:
        guard = int(fake_trainer.stdout.readline())
        deadline = time.monotonic() + 20
        while not (out / "pids.txt").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        evaluator, grandchild = map(int, (out / "pids.txt").read_text().split())
        assert process_alive(guard) and process_alive(evaluator) and process_alive(grandchild)
    finally:
        fake_trainer.kill()  # SIGKILL: no cleanup code of the trainer runs
        fake_trainer.wait()
    assert processes_gone(guard, evaluator, grandchild, within_s=10)


class _Stub:
    """The parts of a Trainer the callback touches outside a fit."""

    is_global_zero = True
    loggers: list = []

    def __init__(self):
        self.callback_metrics = {}


def test_state_dict_round_trip_and_resume_bookkeeping(tmp_path):
    old, new = tmp_path / "old", tmp_path / "new"
    cb = SimEvalCallback(SimEvalConfig(every_n_steps=2, command=_fake("crash")), old)
    for step in (4, 6):
        cb.checkpoint_path(step).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"global_step": step}, cb.checkpoint_path(step))
    cb._evaluated = {2: "ok"}
    cb._queue = [_Eval(s, cb.checkpoint_path(s), cb.out_dir(s)) for s in (4, 6, 8)]  # 8's checkpoint is gone
    cb.records_path.parent.mkdir(parents=True)
    cb.records_path.write_text("\n".join(json.dumps(r) for r in [{"step": 4, "status": "aborted"}, {"step": 6, "status": "timeout"}]) + "\n")
    state = cb.state_dict()
    torch.save({"state": state}, tmp_path / "state.pt")  # it travels inside Lightning checkpoints
    state = torch.load(tmp_path / "state.pt", weights_only=True)["state"]
    assert state["evaluated"] == [{"step": 2, "status": "ok"}] and [p["step"] for p in state["pending"]] == [4, 6, 8]

    resumed = SimEvalCallback(SimEvalConfig(every_n_steps=2, command=_fake("crash")), new)
    resumed.load_state_dict(state)
    assert resumed.state_dict()["pending"] == state["pending"]  # saved again before on_train_start: kept
    assert resumed._loaded_steps == {2, 4, 6, 8}  # never saved/evaluated again in the resumed run
    stub = _Stub()
    with pytest.warns(SimEvalWarning) as warned:
        resumed.on_train_start(stub, None)  # 6 finished in the old run (records); 4 was aborted: re-run; 8: skipped
        resumed._drain(stub, launch_queued=True)
    assert resumed.evaluated == {2: "ok", 4: "failed", 6: "timeout"}
    assert [(r["step"], r["status"]) for r in _records(new)] == [(8, "skipped"), (4, "failed")]
    assert "is gone" in _ours(warned)[0]
    assert resumed.state_dict()["pending"] == []


def test_resumed_run_does_not_evaluate_a_step_twice(compose, tmp_path):
    sim = _sim_eval_overrides(_fake("crash"))
    with pytest.warns(SimEvalWarning):
        _fit(compose, tmp_path / "a", "trainer.max_steps=2", *sim, checkpointing=True)
    last = tmp_path / "a" / "checkpoints" / "last.ckpt"
    saved = next(v for k, v in read_checkpoint(last)["callbacks"].items() if k.startswith("SimEvalCallback"))
    assert [p["step"] for p in saved["pending"]] == [2]  # saved while step 2's evaluation ran
    with pytest.warns(SimEvalWarning):
        _, cb = _fit(compose, tmp_path / "b", "trainer.max_steps=4", *sim, ckpt_path=str(last))
    assert [r["step"] for r in _records(tmp_path / "b")] == [4]  # step 2's outcome came from a's results.jsonl
    assert cb.evaluated == {2: "failed", 4: "failed"}


def test_config_wiring_and_validation(compose, tmp_path):
    assert not any(isinstance(c, SimEvalCallback) for c in build_callbacks(compose(), tmp_path))
    cfg = compose(*_sim_eval_overrides(["my-eval", "--flag"], sim="pick_cube"), 'callbacks.sim_eval.overrides=["videos=0"]')
    check_fit_config(cfg)
    (cb,) = [c for c in build_callbacks(cfg, tmp_path) if isinstance(c, SimEvalCallback)]
    ev = _Eval(6, cb.checkpoint_path(6), cb.out_dir(6))
    assert cb.eval_command(ev) == ["my-eval", "--flag", f"checkpoint={tmp_path}/checkpoints/sim_eval/step_6.ckpt", "sim=pick_cube",
                                   "trials=10", "workers=1", f"out={tmp_path}/sim_eval/step_6", "seed=1000000", "videos=0"]
    assert SimEvalCallback().command == [sys.executable, "-m", "affordvla.evaluate"]
    for bad, msg in [("callbacks.sim_eval.every_n_steps=0", "every_n_steps=0 must be >= 1"),
                     ("callbacks.sim_eval.trials=0", "trials=0 must be >= 1"),
                     ('callbacks.sim_eval.overrides=["seed=3"]', "set callbacks.sim_eval.seed instead")]:
        with pytest.raises(ConfigError, match=msg):
            check_fit_config(compose("callbacks.sim_eval.enabled=true", bad))
    check_fit_config(compose("callbacks.sim_eval.every_n_steps=0"))  # disabled: not checked


@pytest.mark.slow  # ~15-25 s on 2 cores: the evaluator's imports and a robosuite worker
def test_real_evaluator_on_the_builtin_task(compose, tmp_path):
    """``python -m affordvla.evaluate`` itself (sim workers in .venv-sim) on the built-in pick_cube task."""
    require_sim_python()
    _fit(compose, tmp_path, "trainer.max_steps=2", *_sim_eval_overrides(None, trials=2, timeout_s=300, sim="pick_cube"),
         'callbacks.sim_eval.overrides=["videos=0","protocol.max_steps=4","protocol.execute_steps=4"]')
    (rec,) = _records(tmp_path)
    assert rec["status"] == "ok", rec.get("log_tail")
    res = json.loads((tmp_path / "sim_eval" / "step_2" / "results.json").read_text())
    assert res["global_step"] == 2 and res["episodes"] == 2 and res["lost_episodes"] == []
    assert Path(res["checkpoint"]) == tmp_path / "checkpoints" / "sim_eval" / "step_2.ckpt"
    assert res["config"]["seed"] == 1_000_000 and res["protocol"]["max_steps"] == 4
    (row,) = [r for r in _metric_rows(tmp_path) if r.get("sim_eval/success_rate")]
    assert int(row["step"]) == 2 and float(row["sim_eval/success_rate"]) == res["success_rate"]
    assert float(row["sim_eval/episodes"]) == 2
    per_task = [k for k in row if k.startswith("sim_eval/") and k.endswith("/success_rate") and k.count("/") == 2 and row[k]]
    assert per_task and all(" " not in k for k in per_task)  # instructions made metric-safe
