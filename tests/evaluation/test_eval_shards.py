"""Sharded evaluation: ``shard=i/n`` splits the episode list, ``merge=[...]`` puts the shards
together into what one run gives, and refuses shards that do not fit together."""
from __future__ import annotations

import json
import shutil

import pytest

from affordvla.errors import ConfigError as EvalConfigError
from affordvla.evaluation.runner import compose_eval_config, main, check_eval_config
from affordvla.evaluation.shards import parse_shard
from tests.conftest import require_sim_python

SUMMARY_KEYS = ("episodes", "successes", "success_rate", "success_ci95", "per_task", "lost_episodes", "seeds",
                "sim_steps", "plan", "protocol", "spec", "checkpoint", "global_step")


def test_shard_spec_parsing():
    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4) and parse_shard(None) is None
    for bad in ("4/4", "-1/2", "1", "a/b", "0/0"):
        with pytest.raises(EvalConfigError, match="shard="):
            parse_shard(bad)
    with pytest.raises(EvalConfigError, match="shard="):
        check_eval_config(compose_eval_config(["checkpoint=x", "shard=2/2"]))


@pytest.fixture(scope="module")
def runs(tiny_checkpoint, tmp_path_factory):
    """pick_cube, 5 episodes: one run, and the same as 2 shards."""
    require_sim_python()
    root = tmp_path_factory.mktemp("shards")
    common = [f"checkpoint={tiny_checkpoint}", "trials=5", "videos=1", "protocol.max_steps=6", "workers=1"]
    assert main([*common, f"out={root / 'one'}"]) == 0
    for i in range(2):
        assert main([*common, f"shard={i}/2", f"out={root / f's{i}'}"]) == 0
    return root


def test_shards_merge_into_the_single_run(runs, capsys):
    s0 = json.loads((runs / "s0" / "results.json").read_text())
    assert s0["shard"]["episode_ids"] == [0, 2, 4] and s0["shard"]["spec"] == "0/2" and s0["episodes"] == 3
    assert s0["plan"]["episodes_total"] == 5
    assert main([f"merge=[{runs / 's0'},{runs / 's1'}]", f"out={runs / 'merged'}"]) == 0
    assert "merged from 2 shards" in capsys.readouterr().out
    one = json.loads((runs / "one" / "results.json").read_text())
    merged = json.loads((runs / "merged" / "results.json").read_text())
    for k in SUMMARY_KEYS:
        assert merged[k] == one[k], k
    assert [m["shard"] for m in merged["merged_from"]] == ["0/2", "1/2"] and "shard" not in merged
    # per episode too: the policy noise is seeded per episode, so who ran it does not matter
    for i in range(5):
        a = json.loads((runs / "one" / "episodes" / f"{i:06d}.json").read_text())
        b = json.loads((runs / f"s{i % 2}" / "episodes" / f"{i:06d}.json").read_text())
        assert (a["seed"], a["success"], a["steps"], a["instruction"]) == (b["seed"], b["success"], b["steps"], b["instruction"])
    # a glob works as well
    assert main([f"merge={runs}/s*", f"out={runs / 'merged2'}"]) == 0
    assert json.loads((runs / "merged2" / "results.json").read_text())["per_task"] == one["per_task"]


def _copy(runs, src, name, edit=None):
    dst = runs / name
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(runs / src, dst)
    if edit is not None:
        r = json.loads((dst / "results.json").read_text())
        edit(r)
        (dst / "results.json").write_text(json.dumps(r))
    return dst


@pytest.mark.parametrize("case, needle", [
    ("missing", "missing shards: 1/2"),
    ("duplicate", "is in two shards"),
    ("protocol", "disagree on protocol"),
    ("checkpoint", "disagree on checkpoint"),
    ("not_a_shard", "is not a shard's result"),
    ("exists", "results.json exists"),
])
def test_merge_refuses_shards_that_do_not_fit(runs, case, needle, capsys):
    s0, s1 = runs / "s0", runs / "s1"
    out = runs / f"bad-{case}"
    if case == "missing":
        args = [f"merge=[{s0}]"]
    elif case == "duplicate":
        args = [f"merge=[{s0},{s1},{_copy(runs, 's0', 's0-copy')}]"]
    elif case == "protocol":
        args = [f"merge=[{s0},{_copy(runs, 's1', 's1-p', lambda r: r['protocol'].update(max_steps=7))}]"]
    elif case == "checkpoint":
        args = [f"merge=[{s0},{_copy(runs, 's1', 's1-c', lambda r: r.update(checkpoint='/other.ckpt'))}]"]
    elif case == "not_a_shard":
        args = [f"merge=[{s0},{runs / 'one'}]"]
    else:
        out = runs / "one"
        args = [f"merge=[{s0},{s1}]"]
    assert main([*args, f"out={out}"]) == 2
    assert needle in capsys.readouterr().err
    assert case == "exists" or not (out / "results.json").exists()
