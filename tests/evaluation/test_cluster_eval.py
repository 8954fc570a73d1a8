"""tools/cluster's sharded evaluation (no sbatch here, as for the train scripts): the array's
per-task command (slurm_eval.sbatch) for 2 shards with the SLURM variables faked, the merge job's
command (slurm_eval_merge.sbatch) over them, and the submitter (submit_eval.sh): its DRY_RUN
commands, and its two sbatch calls against a fake sbatch."""
from __future__ import annotations

import json
import os
import shlex
import subprocess
from pathlib import Path

import pytest

from tests.conftest import require_sim_python

ROOT = Path(__file__).resolve().parents[2]
CLUSTER = ROOT / "tools" / "cluster"


def _env(**extra: str) -> dict[str, str]:
    """This environment without any SLURM_* / SHARD_* / DEVICE of the shell running the tests."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "SHARD_")) and k != "DEVICE"}
    env.update(HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", TOKENIZERS_PARALLELISM="false", OMP_NUM_THREADS="1")
    env.update(extra)
    return env


def _bash(script: str, *args: str, env: dict[str, str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(CLUSTER / script), *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _array_task(i: int, n: int, **extra: str) -> dict[str, str]:
    """What SLURM sets in array task i of ``sbatch --array=0-(n-1)`` (one GPU each)."""
    return _env(SLURM_JOB_ID=str(4200 + i), SLURM_ARRAY_JOB_ID="4200", SLURM_ARRAY_TASK_ID=str(i),
                SLURM_ARRAY_TASK_COUNT=str(n), SLURM_ARRAY_TASK_MIN="0", SLURM_ARRAY_TASK_MAX=str(n - 1),
                SLURM_SUBMIT_DIR=str(ROOT), SLURMD_NODENAME="gpu07", CUDA_VISIBLE_DEVICES=str(i), **extra)


def test_array_tasks_and_merge_cover_every_episode_once(tiny_checkpoint, tmp_path):
    """2 array tasks (pick_cube, 5 episodes, CPU policy servers), then the dependent merge job's command."""
    require_sim_python()
    out = tmp_path / "eval"
    keys = [f"checkpoint={tiny_checkpoint}", "trials=5", "max_steps=4", "workers=1", "videos=0", "overlay_frames=2"]
    # shard 0 takes its device from DEVICE, shard 1 from a device= argument (which wins over DEVICE)
    runs = [_bash("slurm_eval.sbatch", *keys, f"out={out}", env=_array_task(0, 2, DEVICE="cpu"), timeout=240),
            _bash("slurm_eval.sbatch", *keys, "device=cpu", f"out={out}", env=_array_task(1, 2, DEVICE="cuda"), timeout=240)]
    for i, p in enumerate(runs):
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
        assert f"[slurm_eval] shard {i}/2 on gpu07, device=cpu (CUDA_VISIBLE_DEVICES={i}) -> {out}/shard{i}" in p.stdout
    shards = [json.loads((out / f"shard{i}" / "results.json").read_text()) for i in range(2)]
    assert [s["shard"]["spec"] for s in shards] == ["0/2", "1/2"]
    assert [s["shard"]["episode_ids"] for s in shards] == [[0, 2, 4], [1, 3]]
    assert all(s["config"]["device"] == "cpu" and s["plan"]["episodes_total"] == 5 for s in shards)

    merge = _bash("slurm_eval_merge.sbatch", "shards=2", f"out={out}", env=_env(SLURM_JOB_ID="4202"), timeout=120)
    assert merge.returncode == 0, merge.stdout[-2000:] + merge.stderr[-4000:]
    assert "merged from 2 shards" in merge.stdout
    merged = json.loads((out / "results.json").read_text())
    # every episode of the plan exactly once
    ids = [i for s in shards for i in s["shard"]["episode_ids"]]
    assert sorted(ids) == list(range(5)) and len(set(ids)) == 5
    assert merged["episodes"] == 5 and merged["lost_episodes"] == [] and "shard" not in merged
    assert [(m["shard"], m["episodes"]) for m in merged["merged_from"]] == [("0/2", 3), ("1/2", 2)]
    assert merged["seeds"] == [merged["config"]["seed"] + i for i in range(5)]
    # ... and what the shards report, episode by episode
    per_episode = {int(k): r for s in shards for k, r in s["shard"]["episode_results"].items()}
    assert sorted(per_episode) == list(range(5))
    assert merged["successes"] == sum(bool(r["success"]) for r in per_episode.values()) \
        == sum(s["successes"] for s in shards)
    assert merged["sim_steps"] == sum(r["steps"] for r in per_episode.values()) == sum(s["sim_steps"] for s in shards)
    for task, t in merged["per_task"].items():
        assert t["n"] == sum(s["per_task"].get(task, {}).get("n", 0) for s in shards)
        assert t["successes"] == sum(s["per_task"].get(task, {}).get("successes", 0) for s in shards)
    assert sum(t["n"] for t in merged["per_task"].values()) == 5
    for key in ("checkpoint", "global_step", "sim", "task", "protocol", "spec", "plan"):
        assert merged[key] == shards[0][key] == shards[1][key], key

    # the merge lists OUT/shard0..n-1 itself: a missing shard is named, and an existing result is kept
    again = _bash("slurm_eval_merge.sbatch", "shards=3", f"out={tmp_path / 'eval'}", "overwrite=true", env=_env(), timeout=120)
    assert again.returncode == 2 and f"{out}/shard2/results.json does not exist" in again.stderr


@pytest.mark.parametrize("script, env, args, needle", [
    ("slurm_eval.sbatch", {}, ["checkpoint=x.ckpt", "out=e"], "no shard index: submit as a job array"),
    ("slurm_eval.sbatch", {"SHARD_INDEX": "0"}, ["checkpoint=x.ckpt", "out=e"], "no shard count"),
    ("slurm_eval.sbatch", {"SHARD_INDEX": "2", "SHARD_COUNT": "2"}, ["checkpoint=x.ckpt", "out=e"], "need 0 <= shard index < shard count"),
    ("slurm_eval.sbatch", {"SHARD_INDEX": "0", "SHARD_COUNT": "2"}, ["checkpoint=x.ckpt"], "out=DIR is required"),
    ("slurm_eval.sbatch", {"SHARD_INDEX": "0", "SHARD_COUNT": "2"}, ["out=e"], "checkpoint=PATH is required"),
    ("slurm_eval.sbatch", {"SHARD_INDEX": "0", "SHARD_COUNT": "2"}, ["checkpoint=x.ckpt", "out=e", "shard=0/2"], "shard= is set by the array"),
    ("slurm_eval.sbatch", {"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2", "SLURM_ARRAY_TASK_MIN": "1",
                           "SLURM_ARRAY_TASK_MAX": "2"}, ["checkpoint=x.ckpt", "out=e"], "the array must be --array=0-1"),
    ("slurm_eval_merge.sbatch", {}, ["out=e"], "shards=N (or SHARD_COUNT) is required"),
    ("slurm_eval_merge.sbatch", {"SHARD_COUNT": "2"}, [], "out=DIR is required"),
    ("submit_eval.sh", {"DRY_RUN": "1"}, [], "usage: bash tools/cluster/submit_eval.sh N"),
    ("submit_eval.sh", {"DRY_RUN": "1"}, ["2", "checkpoint=x.ckpt"], "out=DIR is required"),
    ("submit_eval.sh", {"DRY_RUN": "1"}, ["two", "checkpoint=x.ckpt", "out=e"], "the shard count must be an integer >= 1"),
])
def test_missing_or_bad_variables_fail_with_a_clear_message(script, env, args, needle):
    p = _bash(script, *args, env=_env(**env), timeout=30)
    assert p.returncode == 2 and needle in p.stderr, (p.returncode, p.stderr)
    assert "[slurm_eval" not in p.stdout  # nothing was started


def test_array_task_command_line(tmp_path):
    """What an array task runs (PYTHON=echo prints it): the keys as given, then shard, device and
    out; a rerun of some shards takes n from SHARD_COUNT and the index from the array."""
    def cmd(env, *args):
        p = _bash("slurm_eval.sbatch", *args, env={**env, "PYTHON": "echo"})
        assert p.returncode == 0, p.stderr
        return p.stdout.strip().splitlines()[-1].split(" "), p.stderr

    line, err = cmd(_array_task(1, 4), "checkpoint=c.ckpt", "sim=libero", "suite=all", "out=e")
    assert line == ["-m", "affordvla.evaluate", "checkpoint=c.ckpt", "sim=libero", "suite=all",
                    "shard=1/4", "device=cuda", "out=e/shard1"] and err == ""
    # sbatch --array=3,7 --export=ALL,SHARD_COUNT=16: only those shards of 16, again
    rerun = _env(SLURM_JOB_ID="77", SLURM_ARRAY_TASK_ID="7", SLURM_ARRAY_TASK_COUNT="2", SLURM_ARRAY_TASK_MIN="3",
                 SLURM_ARRAY_TASK_MAX="7", SHARD_COUNT="16", CUDA_VISIBLE_DEVICES="0")
    line, _ = cmd(rerun, "checkpoint=c.ckpt", "device=cuda:0", "out=e")
    assert line[-3:] == ["shard=7/16", "device=cuda:0", "out=e/shard7"]
    # a SLURM task on cuda without a GPU of its own: a warning (the task's GPU is CUDA_VISIBLE_DEVICES)
    no_gpu = {k: v for k, v in _array_task(0, 2).items() if k != "CUDA_VISIBLE_DEVICES"}
    _, err = cmd(no_gpu, "checkpoint=c.ckpt", "out=e")
    assert "SLURM set no CUDA_VISIBLE_DEVICES" in err


def _fake_sbatch(tmp_path: Path) -> tuple[dict[str, str], Path]:
    """An sbatch on PATH that logs its arguments (one JSON list a line) and answers like --parsable."""
    bin_dir, log = tmp_path / "bin", tmp_path / "sbatch.log"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(
        "#!/usr/bin/env bash\n"
        f"python3 -c 'import json, sys; print(json.dumps(sys.argv[1:]))' \"$@\" >> {shlex.quote(str(log))}\n"
        f"n=$(wc -l < {shlex.quote(str(log))}); echo \"$((9000 + n));cluster1\"\n")
    (bin_dir / "sbatch").chmod(0o755)
    return _env(PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}"), log


def test_submit_dry_run_prints_the_array_and_the_dependent_merge(tmp_path):
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"")  # the pre-check validates the keys and that the checkpoint exists; it does not load it
    out = tmp_path / "eval dir"  # a space: the printed commands are shell-quoted
    keys = [f"checkpoint={ckpt}", "sim=pick_cube", "trials=7", "max_steps=3", "protocol.execute_steps=4", f"out={out}"]
    p = _bash("submit_eval.sh", "3", *keys,
              env=_env(DRY_RUN="1", PARALLEL="2", SBATCH_ARGS="--partition=gpu --account=lab", ARRAY_ARGS="--time=2:00:00"))
    assert p.returncode == 0, p.stderr
    first, second = p.stdout.strip().splitlines()
    assert first.startswith("ARRAY_JOB_ID=$(") and first.endswith(")")
    array = shlex.split(first[len("ARRAY_JOB_ID=$("):-1])
    assert array == ["sbatch", "--parsable", "--array=0-2%2", "--partition=gpu", "--account=lab", "--time=2:00:00",
                     str(CLUSTER / "slurm_eval.sbatch"), *keys]
    merge = shlex.split(second)
    assert merge == ["sbatch", "--parsable", "--dependency=afterok:$ARRAY_JOB_ID", "--kill-on-invalid-dep=yes",
                     "--partition=gpu", "--account=lab", str(CLUSTER / "slurm_eval_merge.sbatch"), "shards=3", f"out={out}"]

    # for real (a fake sbatch): the array's job id, read from --parsable's "id;cluster", is the merge's dependency
    env, log = _fake_sbatch(tmp_path)
    p = _bash("submit_eval.sh", "3", *keys, env=env)
    assert p.returncode == 0, p.stderr
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert calls == [["--parsable", "--array=0-2", str(CLUSTER / "slurm_eval.sbatch"), *keys],
                     ["--parsable", "--dependency=afterok:9001", "--kill-on-invalid-dep=yes",
                      str(CLUSTER / "slurm_eval_merge.sbatch"), "shards=3", f"out={out}"]]
    assert "submitted array job 9001: 3 shards" in p.stdout and "submitted merge job 9002" in p.stdout


@pytest.mark.parametrize("bad, needle", [
    ("trails=3", "unknown key 'trails'; did you mean 'trials'?"),
    ("trials=0", "trials=0: need at least 1 episode"),
    ("shard=0/3", "shard= is set per array task"),
    ("checkpoint=/nonexistent/last.ckpt", "does not exist"),
    ("checkpoint=DEEPSPEED", "is a DeepSpeed folder, which each of the 3 tasks would consolidate"),
])
def test_submit_checks_the_keys_before_queueing_anything(tmp_path, bad, needle):
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"")
    if bad == "checkpoint=DEEPSPEED":  # what fit writes with trainer=deepspeed_*: last.ckpt/checkpoint/*.pt
        folder = tmp_path / "ds" / "last.ckpt"
        (folder / "checkpoint").mkdir(parents=True)
        (folder / "checkpoint" / "mp_rank_00_model_states.pt").write_bytes(b"")
        bad = f"checkpoint={folder}"
    env, log = _fake_sbatch(tmp_path)
    keys = [k for k in (f"checkpoint={ckpt}", f"out={tmp_path / 'eval'}") if k.split("=")[0] != bad.split("=")[0]]
    p = _bash("submit_eval.sh", "3", *keys, bad, env=env)
    assert p.returncode == 2 and needle in p.stderr, (p.returncode, p.stderr)
    assert not log.exists()  # sbatch never called
