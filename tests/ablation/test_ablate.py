"""The paper's tables (affordvla.tables) and the ablation driver (affordvla.ablate)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from affordvla.ablation import ablate as A
from affordvla.reporting import tables as T
from affordvla.config.store import experiment_files
from affordvla.utils.stats import wilson_interval

ROOT = Path(__file__).resolve().parents[2]
FAST_PRESET = ROOT / "tests" / "fixtures" / "ablate" / "fast_synthetic.yaml"


def _ci(s: int, n: int) -> str:
    lo, hi = wilson_interval(s, n)
    return f"{100 * s / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


# ============================================================================ paper data
def test_ablation_numbers_match_the_spec():
    """SPEC.md's ablation numbers (paper, LIBERO avg success %)."""
    got = {k: [r.libero for r in t.rows] for k, t in T.ABLATIONS.items()}
    assert got == {
        "pooling": [91.3, 96.0, 97.4],
        "training_strategy": [94.4, 96.4, 97.4],
        "integration": [95.4, 95.9, 96.5, 91.3, 97.4],
        "integration_cpu": [95.4, 95.9, 91.3, 96.0, 97.4],
        "main_ablation": [95.4, 96.5, 95.9, 97.4],
    }
    assert [t.rows[-1].ours for t in T.ABLATIONS.values()] == [True] * 5


def test_benchmark_numbers_match_the_spec():
    assert T.LIBERO.paper("Afford-VLA (paper)") == {"spatial": 97.8, "object": 99.6, "goal": 97.6, "long": 94.6,
                                                    "average": 97.4}
    assert T.SIMPLER.paper_row.values[-1] == 58.1
    assert T.LIBERO_PLUS.paper_row.values[-1] == 78.1 and len(T.LIBERO_PLUS.keys) == 7


def test_ablation_rows_are_the_row_files_with_their_paper_numbers():
    """Each row's experiment file exists and its header comment names the row's paper number (a file
    shared by several tables' rows names each)."""
    files = experiment_files()
    for t in T.ABLATIONS.values():
        for r in t.rows:
            text = files[r.experiment].read_text().split("\ndefaults:")[0]
            numbers = [float(x) for x in re.findall(r"\(paper LIBERO avg ([\d.]+)\)", text)]
            assert r.libero in numbers, (r.experiment, r.libero, numbers)


@pytest.mark.parametrize("table", [T.LIBERO, T.SIMPLER])
def test_published_averages_are_the_mean_of_their_columns(table):
    """A transcription check: the Average column is the mean of the others to rounding, except
    where the paper's own number differs (listed in PAPER_AVERAGE_EXCEPTIONS)."""
    for r in table.rows:
        assert len(r.values) == len(table.columns)
        mean = sum(r.values[:-1]) / len(table.keys)
        exc = T.PAPER_AVERAGE_EXCEPTIONS.get((table.key, r.method))
        if exc is not None:
            assert mean == pytest.approx(exc) and abs(mean - r.values[-1]) > 0.05
        else:
            assert abs(mean - r.values[-1]) <= 0.0501, (r.method, mean, r.values[-1])


def test_libero_plus_totals_lie_within_their_categories():
    for r in T.LIBERO_PLUS.rows:
        assert len(r.values) == 8
        assert min(r.values[:-1]) <= r.values[-1] <= max(r.values[:-1]), r.method


@pytest.mark.parametrize("table", list(T.BENCHMARKS.values()), ids=list(T.BENCHMARKS))
def test_paper_highlights_are_the_best_and_second_best_values(table):
    """Each column has one best (its maximum); the second-best marks are exactly the rows holding the
    largest remaining value (the paper marks none in SimplerEnv's Put Eggplant column)."""
    for c in range(len(table.columns)):
        col = [r.values[c] for r in table.rows]
        best = [r for r in table.rows if c in r.best]
        assert len(best) == 1 and best[0].values[c] == max(col), (table.key, table.columns[c])
        rest = max(v for v in col if v != max(col))
        second = {r.method for r in table.rows if c in r.second}
        if (table.key, table.columns[c]) == ("simpler", "Put Eggplant"):
            assert not second
        else:
            assert second == {r.method for r in table.rows if r.values[c] == rest}, (table.key, table.columns[c])


# ============================================================================ rendering (render-only)
def test_render_only_libero_markdown_marks_missing_suites_and_averages_over_present():
    """Render-only: results.json-shaped dicts built here (not from a run)."""
    md = T.libero_table({"libero_spatial": {"successes": 7, "episodes": 10}, "goal": {"status": "assets missing"},
                         "object": {"success_rate": 0.5, "episodes": 10}})
    lines = md.splitlines()
    assert "| LIBERO: method | Spatial | Object | Goal | Long | Average |" in lines
    assert "| π0 | _96.8_ | _98.8_ | _95.8_ | 85.2 | 94.2 |" in lines
    assert "| **Afford-VLA (paper)** | **97.8** | **99.6** | **97.6** | **94.6** | **97.4** |" in lines
    ours = next(x for x in lines if x.startswith("| **Ours (this repo)**"))
    cells = [c.strip() for c in ours.strip("|").split("|")]
    assert cells[1] == f"{_ci(7, 10)} (n=10)"
    assert cells[2] == f"{_ci(5, 10)} (n=10)"
    assert cells[3] == "assets missing" and cells[4] == "not evaluated"
    assert cells[5] == f"{_ci(12, 20)} (n=20) (mean of 2/4: spatial, object)"
    # the 15 compared methods, in the paper's order
    assert [x.split("|")[1].strip() for x in lines if x.startswith("| ") and "method" not in x][:15] == \
        [r.method if not r.ours else f"**{r.method}**" for r in T.LIBERO.rows]


def test_render_only_complete_results_have_an_unlabelled_average():
    res = {k: {"successes": i + 1, "episodes": 10} for i, k in enumerate(T.LIBERO.keys)}
    cells = T.ours_cells(T.LIBERO, res)
    assert cells[-1] == f"{_ci(10, 40)} (n=40)"
    unequal = dict(res, long={"successes": 1, "episodes": 20})
    assert T.ours_cells(T.LIBERO, unequal)[-1] == f"{100 * (0.1 + 0.2 + 0.3 + 0.05) / 4:.1f} (mean; unequal n)"
    assert T.ours_cells(T.LIBERO, None) == ["not evaluated"] * 5
    with pytest.raises(ValueError, match="unknown entry 'spatail'.*spatial, object, goal, long"):
        T.ours_cells(T.LIBERO, {"spatail": {}})


def test_render_only_libero_plus_pools_present_categories_and_latex_layout():
    res = {"camera": {"successes": 3, "episodes": 10}, "robot": {"successes": 9, "episodes": 30},
           "light": {"status": "assets missing"}, "layout": {"status": "assets missing"}}
    md = T.libero_plus_table(res)
    ours = next(x for x in md.splitlines() if x.startswith("| **Ours"))
    assert "assets missing" in ours and f"{_ci(12, 40)} (n=40) (pooled over 2/7: camera, robot)" in ours
    tex = T.libero_plus_table(res, fmt="latex")
    assert tex.count(r"\toprule") == 1 and tex.count(r"\bottomrule") == 1 and r"\midrule" in tex
    assert r"\begin{tabular}{lcccccccc}" in tex
    lo, hi = wilson_interval(3, 10)
    assert rf"30.0\,{{\scriptsize[{100 * lo:.1f}, {100 * hi:.1f}], n=10}}" in tex
    assert r"OpenVLA-OFT\_w" in tex and r"$\pi_0$-Fast & \cellcolor{blue!25}\textbf{65.1}" in tex
    assert "Total is over all tasks" in tex


def test_render_only_benchmark_table_has_both_blocks():
    tex = T.benchmark_table(simpler={"put_spoon": {"successes": 1, "episodes": 24}}, fmt="latex")
    assert r"\begin{table*}" in tex and r"\textbf{LIBERO} & &" in tex and r"\textbf{SimplerEnv (WidowX / Bridge)} & &" in tex
    assert tex.count(r"\textit{Ours (this repo)}") == 2
    md = T.benchmark_table()
    assert "| SimplerEnv (WidowX / Bridge): method | Put Spoon | Put Carrot | Stack Block | Put Eggplant | Average |" in md
    assert md.count("not evaluated") == 10


def test_render_only_ablation_markers_and_pooling():
    """Render-only: SeedResults built here. Seeds pool (successes, episodes summed); failed seeds and
    rows keep their reason; absent rows are 'not run'; no sim -> 'not evaluated'."""
    res = {
        "hard": [T.SeedResult(0, "ok", sim="ok", successes=3, episodes=10, metrics={"val/mask_iou": 0.25, "val/action_mse": 0.5}),
                 T.SeedResult(1, "ok", sim="ok", successes=5, episodes=10, metrics={"val/mask_iou": 0.75, "val/action_mse": 0.25})],
        "ablation_pooling_soft": [T.SeedResult(0, "failed", "exit 1: RuntimeError: out of memory")],
    }
    md = T.ablation_table("pooling", res)
    lines = md.splitlines()
    assert lines[2] == ("| Pooling Design | Differentiable | Localized Focus | LIBERO (paper) | Ours: pick_cube success % [95% CI] "
                        "| n | Mask IoU | Action MSE | seeds ok | status |")
    assert f"| Hard Region Pooling | ✗ | ✓ | 91.3 | {_ci(8, 20)} | 20 | 0.500 | 0.3750 | 2/2 | ok |" in lines
    assert "| Dense Soft Mask Pooling | ✓ | ✗ | 96.0 | failed | — | — | — | 0/1 | failed |" in lines
    assert "| **Sparse Top-K ST Patch Pooling** | ✓ | ✓ | **97.4** | not run | — | not run | not run | — | not run |" in lines
    assert "- Dense Soft Mask Pooling: seed 0: training failed: exit 1: RuntimeError: out of memory" in lines
    no_sim = T.ablation_table("pooling", {"hard": [T.SeedResult(0, "ok", metrics={"val/action_mse": 0.1})]}, sim=None)
    assert "| Hard Region Pooling | ✗ | ✓ | 91.3 | not evaluated | — | — | 0.1000 | 1/1 | ok |" in no_sim
    tex = T.ablation_table("pooling", res, fmt="latex", setting="tiny preset")
    assert r"\begin{tabular}{l cc c rrrrcl}" in tex
    assert r"\cmidrule(lr){2-3}\cmidrule(lr){4-4}\cmidrule(lr){5-10}" in tex
    lo, hi = wilson_interval(8, 20)
    assert (rf"Hard Region Pooling & $\times$ & \checkmark & 91.3 & 40.0\,{{\scriptsize[{100 * lo:.1f}, {100 * hi:.1f}]}} "
            r"& 20 & 0.500 & 0.3750 & 2/2 & ok \\") in tex
    assert r"\textbf{Sparse Top-$K$ ST Patch Pooling} & \checkmark & \checkmark & \textbf{97.4} & not run" in tex
    assert "RuntimeError: out of memory" in tex and r"\bottomrule" in tex


# ============================================================================ ablate CLI: arguments
@pytest.mark.parametrize(
    "args, needles",
    [
        (["table=poolin"], ["table='poolin'", "pooling, training_strategy, integration, integration_cpu, main_ablation"]),
        (["table=pooling", "bogus=1"], ["bogus", "valid keys: table, preset, seeds, launch"]),
        (["table=pooling", "launch=sometimes"], ["launch='sometimes'", "missing, never, all"]),
        (["table=pooling", "evaluate=maybe"], ["evaluate='maybe'", "missing, never, all"]),
        (["table=pooling", "seeds=[-1]"], ["seeds=[-1]"]),
        (["table=pooling", "seeds=abc"], ["seeds"]),
        (["table=pooling", "trials=0"], ["trials=0"]),
        (["table=pooling", "rows=[hardd]"], ["rows=['hardd']", "hard, soft, topk_st"]),
        (["table=pooling", "preset=nope"], ["preset='nope'", "paper", "tiny"]),
        ([], ["table is required"]),
        (["pooling"], ["key=value"]),
    ],
)
def test_bad_arguments_exit_2_naming_key_and_options(capsys, tmp_path, args, needles):
    assert A.main([*args, f"runs_dir={tmp_path}"] if args and "=" in args[0] else args) == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, err
    assert not any(tmp_path.iterdir())


def test_bad_preset_exits_2_naming_key(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("fit: []\nsimm: pick_cube\n")
    assert A.main(["table=pooling", f"preset={bad}"]) == 2
    err = capsys.readouterr().err
    assert "simm" in err and "valid keys" in err
    bad.write_text("sim: libero_nope\n")
    assert A.main(["table=pooling", f"preset={bad}"]) == 2
    assert "sim='libero_nope'" in capsys.readouterr().err
    bad.write_text("fit: [seed=3]\n")
    assert A.main(["table=pooling", f"preset={bad}"]) == 2
    assert "sets seed" in capsys.readouterr().err


def test_invalid_row_config_exits_2_before_any_run(tmp_path, capsys, monkeypatch):
    """The composed config of every run to launch is validated first (one invalid row stops all)."""
    preset = tmp_path / "p.yaml"
    preset.write_text(FAST_PRESET.read_text() + "rows:\n  ablation_pooling_soft: [trainer.max_steps=0]\n")
    monkeypatch.setattr(A, "run_logged", lambda *a, **k: pytest.fail("launched a run"))
    assert A.main(["table=pooling", f"preset={preset}", f"runs_dir={tmp_path / 'runs'}"]) == 2
    err = capsys.readouterr().err
    assert "ablation_pooling_soft seed 0: invalid configuration" in err and "max_steps" in err


def test_cli_exits_2_on_unknown_key():
    r = subprocess.run([sys.executable, "-m", "affordvla.ablate", "table=pooling", "bogus=1"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "bogus" in r.stderr and "valid keys" in r.stderr


def test_dry_run_prints_the_fit_commands(tmp_path, capsys):
    assert A.main(["table=training_strategy", "preset=tiny", "seeds=[0,2]", f"runs_dir={tmp_path}", "dry_run=true",
                   "overrides=[trainer.max_steps=50]"]) == 0
    out = capsys.readouterr().out
    assert out.count("[ablate] ") == 6
    d = tmp_path.absolute() / "training_strategy" / "ablation_training_one_stage_gt" / "seed2"
    assert f"experiment=ablation_training_one_stage_gt seed=2 run_dir={d} scale=tiny" in out
    assert "callbacks.sim_eval.trials=10" in out and out.rstrip().endswith("trainer.max_steps=50")
    assert not any(tmp_path.iterdir())


def test_presets_produce_valid_configs_for_every_row_of_every_table(tmp_path, monkeypatch):
    """tiny and paper (with stand-in weights / dataset folders): every row composes and validates;
    affordance=none rows keep their one-stage schedule, two-stage rows get the paper's 4K warmup."""
    from affordvla.training.checks import check_fit_config
    from affordvla.config.store import compose_config

    (tmp_path / "w").mkdir()
    monkeypatch.setenv("AFFORDVLA_QWEN3VL_4B", str(tmp_path / "w"))
    monkeypatch.setenv("AFFORDVLA_LIBERO_ROOT", str(tmp_path))
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
        (tmp_path / suite).mkdir(exist_ok=True)
    monkeypatch.setenv("AFFORDVLA_LIBERO_DATA", str(tmp_path))
    # (every row with both presets: tests/ablation/test_sweeps.py, through the sweep files; here ablate's own
    # commands, with the callback's sim settings and run dirs: the rows of each schedule / affordance
    # source and the external rows' extra overrides)
    rows = {"tiny": ["ablation_pooling_hard", "ablation_training_one_stage_gt", "ablation_no_affordance",
                     "ablation_external", "ablation_implicit"],
            "paper": ["ablation_no_affordance", "ablation_afford_vla"],
            # the LIBERO presets pass the sim's overrides (items holding '=') as one list value
            "cpu_libero": ["ablation_no_affordance", "ablation_afford_vla"],
            "cpu_libero_object": ["ablation_afford_vla"]}
    for name, experiments in rows.items():
        s = A.settings_from(A.parse_args(["table=pooling", f"preset={name}"]))
        for exp in experiments:
            table = next(k for k, t in T.ABLATIONS.items() if exp in t.experiments)
            cfg_args = A.parse_args([f"table={table}", f"preset={name}", f"runs_dir={tmp_path}", f"rows=[{exp}]"])
            for job in A.jobs_for(cfg_args):
                cfg = compose_config(s.fit_overrides(job))
                schedule = check_fit_config(cfg)
                assert cfg.run_dir == str(job.run_dir) and cfg.name == job.experiment
                if cfg.affordance.source == "none":
                    assert len(schedule.stages) == 1
                if name == "paper" and len(schedule.stages) == 2:
                    assert (schedule.stages[0].length, schedule.stages[1].length) == (4000, 140000)
                if name.startswith("cpu_libero"):
                    suite = "libero_object" if name.endswith("object") else "libero_spatial"
                    assert cfg.callbacks.sim_eval.sim == "libero" and cfg.callbacks.sim_eval.trials == 10
                    assert list(cfg.callbacks.sim_eval.overrides) == [f"suite={suite}", "spec.renderer=fast",
                                                                      "spec.camera_size=128"]
                if name == "tiny":
                    assert cfg.record.enabled and cfg.data.name == "lerobot" and cfg.trainer.max_steps == 120
                    assert cfg.callbacks.sim_eval.enabled and cfg.callbacks.sim_eval.trials == 10
                    if cfg.affordance.source == "external":
                        assert cfg.affordance.segmenter == "color_prompt" and list(cfg.data.mask_keys) == ["masks"]


# ============================================================================ ablate: fake subprocesses
def _fake_runs(monkeypatch, fail_rows=(), eval_successes=4):
    """Stand-ins for the fit and evaluate subprocesses: fit writes metrics.json + last.ckpt (or fails
    for rows in fail_rows); evaluate writes a results.json into out=."""
    calls: list[list[str]] = []

    def fake(cmd, log_path, timeout_s, echo, env=None):
        calls.append(list(cmd))
        args = dict(a.split("=", 1) for a in cmd[3:] if "=" in a)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        if cmd[2] == "affordvla.fit":
            if args["experiment"] in fail_rows:
                log_path.write_text("Traceback ...\nRuntimeError: fake failure\n")
                return 1, False, 0.1
            d = Path(args["run_dir"])
            (d / "checkpoints").mkdir(parents=True, exist_ok=True)
            (d / "checkpoints" / "last.ckpt").write_bytes(b"x")
            (d / "metrics.json").write_text(json.dumps({"val/mask_iou": 0.5, "val/action_mse": 0.125}))
            return 0, False, 0.1
        out = Path(args["out"])
        out.mkdir(parents=True, exist_ok=True)
        n = int(args["trials"])
        (out / "results.json").write_text(json.dumps({"sim": args["sim"], "episodes": n, "successes": eval_successes,
                                                      "seeds": list(range(n))}))
        return 0, False, 0.1

    monkeypatch.setattr(A, "run_logged", fake)
    monkeypatch.setattr(A, "check_configs", lambda *a, **k: None)
    return calls


def test_failed_rows_are_marked_not_dropped_and_sim_results_pooled(tmp_path, capsys, monkeypatch):
    preset = tmp_path / "p.yaml"
    preset.write_text("fit: [logger=csv]\nsim: pick_cube\ntrials: 5\nworkers: 1\n")
    calls = _fake_runs(monkeypatch, fail_rows=("ablation_pooling_soft",))
    rc = A.main(["table=pooling", f"preset={preset}", "seeds=[0,1]", f"runs_dir={tmp_path / 'runs'}"])
    assert rc == 1
    md = (tmp_path / "runs" / "pooling" / "table.md").read_text()
    assert f"| Hard Region Pooling | ✗ | ✓ | 91.3 | {_ci(8, 10)} | 10 | 0.500 | 0.1250 | 2/2 | ok |" in md
    assert "| Dense Soft Mask Pooling | ✓ | ✗ | 96.0 | failed |" in md
    assert "seed 0: training failed: exit 1: RuntimeError: fake failure" in md
    assert [c[2] for c in calls].count("affordvla.fit") == 6 and [c[2] for c in calls].count("affordvla.evaluate") == 4
    status = json.loads((tmp_path / "runs" / "pooling" / "ablation_pooling_soft" / "seed1" / "ablate.json").read_text())
    assert status["train"] == "failed" and "fake failure" in status["reason"]
    results = json.loads((tmp_path / "runs" / "pooling" / "results.json").read_text())
    assert results["rows"]["ablation_pooling_hard"][1]["successes"] == 4
    # launch=never: the failure is shown again from ablate.json, nothing runs; finished runs reuse their evaluation
    calls.clear()
    assert A.main(["table=pooling", f"preset={preset}", "seeds=[0,1]", f"runs_dir={tmp_path / 'runs'}",
                   "launch=never"]) == 1
    assert calls == []
    assert (tmp_path / "runs" / "pooling" / "table.md").read_text() == md
    capsys.readouterr()


def test_parallel_runs_train_n_at_once_with_their_share_of_the_threads(tmp_path, monkeypatch):
    """parallel=2: two fits at a time (never more), each with OMP/MKL threads = cores // 2 unless the
    caller set them; results stay in row x seed order and ablate.json records the environment."""
    calls = _fake_runs(monkeypatch)
    inner = A.run_logged
    lock = threading.Lock()
    live, peak, envs = [0], [0], []

    def slow(cmd, log_path, timeout_s, echo, env=None):
        with lock:
            live[0] += 1
            peak[0] = max(peak[0], live[0])
            envs.append(env)
        time.sleep(0.2)
        try:
            return inner(cmd, log_path, timeout_s, echo, env=env)
        finally:
            with lock:
                live[0] -= 1

    monkeypatch.setattr(A, "run_logged", slow)
    monkeypatch.setattr(A.os, "cpu_count", lambda: 4)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    preset = tmp_path / "p.yaml"
    preset.write_text("fit: [logger=csv]\nsim: pick_cube\ntrials: 5\nworkers: 1\n")
    runs = tmp_path / "runs"
    assert A.main(["table=pooling", f"preset={preset}", "seeds=[0,1]", f"runs_dir={runs}", "parallel=2"]) == 0
    assert peak[0] == 2 and len([c for c in calls if c[2] == "affordvla.fit"]) == 6
    assert all(e["OMP_NUM_THREADS"] == "2" and e["MKL_NUM_THREADS"] == "3" for e in envs)  # the caller's MKL kept
    status = json.loads((runs / "pooling" / "ablation_pooling_hard" / "seed1" / "ablate.json").read_text())
    assert status["parallel"] == 2 and status["env"] == {"OMP_NUM_THREADS": "2"}
    results = json.loads((runs / "pooling" / "results.json").read_text())
    assert [[r["seed"] for r in v] for v in results["rows"].values()] == [[0, 1]] * 3
    # parallel=1 (the default): one at a time, the environment inherited untouched
    calls.clear(), envs.clear()
    peak[0] = 0
    assert A.main(["table=pooling", f"preset={preset}", "seeds=[0,1]", f"runs_dir={runs}", "launch=all"]) == 0
    assert peak[0] == 1 and envs and all(e is None for e in envs)


def test_an_interrupted_run_is_resumed_from_its_checkpoint_not_retrained(tmp_path, capsys, monkeypatch):
    """A run folder with checkpoints/last.ckpt but no metrics.json (stopped by Ctrl-C or SIGTERM)
    is continued with resume=auto, its folder and old log kept; launch=all trains it from step 0."""
    calls = _fake_runs(monkeypatch)
    preset = tmp_path / "p.yaml"
    preset.write_text("fit: [logger=csv]\nsim: pick_cube\ntrials: 5\nworkers: 1\n")
    run = tmp_path / "runs" / "pooling" / "ablation_pooling_hard" / "seed0"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"step 2045")
    (run / "ablate_fit.log").write_text("the interrupted run's log\n")
    (run / "marker").write_text("kept")
    argv = ["table=pooling", f"preset={preset}", "seeds=[0]", f"runs_dir={tmp_path / 'runs'}", "rows=[hard]"]
    assert A.main(argv + ["dry_run=true"]) == 0
    assert "resume (resume=auto" in capsys.readouterr().out
    assert A.main(argv) == 0
    fits = [c for c in calls if c[2] == "affordvla.fit"]
    assert len(fits) == 1 and fits[0][-1] == "resume=auto"
    assert (run / "marker").is_file()
    old_logs = list(run.glob("ablate_fit.*.log"))
    assert len(old_logs) == 1 and old_logs[0].read_text() == "the interrupted run's log\n"
    # launch=all: the folder is removed and the run trained from step 0
    calls.clear()
    assert A.main(argv + ["launch=all"]) == 0
    assert [c[-1] for c in calls if c[2] == "affordvla.fit"] != ["resume=auto"] and not (run / "marker").exists()
    capsys.readouterr()


def test_parallel_resumes_compose_one_at_a_time(tmp_path, monkeypatch):
    """parallel=2 with two interrupted runs: each thread composes its job's config to compare it with
    the stored one; Hydra allows one composition at a time, so they take turns (_COMPOSE_LOCK)."""
    calls = _fake_runs(monkeypatch)
    from affordvla.config import store

    inner, live, peak = store.compose_config, [0], [0]

    def counted(*a, **k):
        live[0] += 1
        peak[0] = max(peak[0], live[0])
        try:
            time.sleep(0.1)
            return inner(*a, **k)
        finally:
            live[0] -= 1

    monkeypatch.setattr(store, "compose_config", counted)
    preset = tmp_path / "p.yaml"
    preset.write_text("fit: [logger=csv]\nsim: pick_cube\ntrials: 5\nworkers: 1\n")
    for seed in (0, 1):
        run = tmp_path / "runs" / "pooling" / "ablation_pooling_hard" / f"seed{seed}"
        (run / "checkpoints").mkdir(parents=True)
        (run / "checkpoints" / "last.ckpt").write_bytes(b"x")
        (run / "config.yaml").write_text("{}\n")  # a config of another version: no key to compare
    assert A.main(["table=pooling", f"preset={preset}", "seeds=[0,1]", f"runs_dir={tmp_path / 'runs'}",
                   "rows=[hard]", "parallel=2"]) == 0
    assert [c[-1] for c in calls if c[2] == "affordvla.fit"] == ["resume=auto"] * 2
    assert peak[0] == 1


def test_thread_env_divides_the_cores_and_keeps_what_the_caller_set(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    assert A.thread_env(1, cpus=2) == {}
    assert A.thread_env(2, cpus=2) == {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    assert A.thread_env(3, cpus=2) == {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # never 0
    assert A.thread_env(2, cpus=16) == {"OMP_NUM_THREADS": "8", "MKL_NUM_THREADS": "8"}
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    assert A.thread_env(2, cpus=16) == {"MKL_NUM_THREADS": "8"}


def test_training_callback_result_is_reused_when_it_matches(tmp_path, monkeypatch):
    """A run whose sim_eval callback evaluated the same sim and number of episodes is not evaluated again."""
    calls = _fake_runs(monkeypatch, eval_successes=1)
    preset = tmp_path / "p.yaml"
    preset.write_text("sim: pick_cube\ntrials: 4\n")
    runs = tmp_path / "runs"
    for seed, episodes in ((0, 4), (1, 3)):  # seed 1's callback ran another number of trials: evaluated anew
        d = runs / "pooling" / "ablation_pooling_hard" / f"seed{seed}"
        (d / "checkpoints").mkdir(parents=True)
        (d / "checkpoints" / "last.ckpt").write_bytes(b"x")
        (d / "metrics.json").write_text("{}")
        out = d / "sim_eval" / "step_9"
        out.mkdir(parents=True)
        (out / "results.json").write_text(json.dumps({"sim": "pick_cube", "episodes": episodes, "successes": 3,
                                                      "seeds": list(range(episodes))}))
        (d / "sim_eval" / "results.jsonl").write_text(json.dumps({"step": 9, "status": "ok", "out": str(out)}) + "\n")
    assert A.main(["table=pooling", f"preset={preset}", "seeds=[0,1]", "rows=[hard]", f"runs_dir={runs}",
                   "launch=never"]) == 0
    assert [c[2] for c in calls] == ["affordvla.evaluate"] and "ablation_pooling_hard/seed1" in " ".join(calls[0])
    md = (runs / "pooling" / "table.md").read_text()
    assert f"| Hard Region Pooling | ✗ | ✓ | 91.3 | {_ci(4, 8)} | 8 |" in md
    res = json.loads((runs / "pooling" / "results.json").read_text())["rows"]["ablation_pooling_hard"]
    assert "training callback" in " ".join(res[0]["notes"]) and res[1]["successes"] == 1


def test_a_moved_run_folder_still_reuses_its_callback_result(tmp_path, monkeypatch):
    """results.jsonl names its evaluation folder by absolute path; a run folder moved (or renamed to a
    new experiment name) still finds it under itself, and is not evaluated again."""
    calls = _fake_runs(monkeypatch)
    preset = tmp_path / "p.yaml"
    preset.write_text("sim: pick_cube\ntrials: 4\n")
    old = tmp_path / "old" / "seed0"
    (old / "checkpoints").mkdir(parents=True)
    (old / "checkpoints" / "last.ckpt").write_bytes(b"x")
    (old / "metrics.json").write_text("{}")
    out = old / "sim_eval" / "step_9"
    out.mkdir(parents=True)
    (out / "results.json").write_text(json.dumps({"sim": "pick_cube", "episodes": 4, "successes": 3, "seeds": [0, 1, 2, 3]}))
    (old / "sim_eval" / "results.jsonl").write_text(json.dumps({"step": 9, "status": "ok", "out": str(out)}) + "\n")
    runs = tmp_path / "runs"
    (runs / "pooling" / "ablation_pooling_hard").mkdir(parents=True)
    old.rename(runs / "pooling" / "ablation_pooling_hard" / "seed0")
    assert A.main(["table=pooling", f"preset={preset}", "seeds=[0]", "rows=[hard]", f"runs_dir={runs}",
                   "launch=never", "evaluate=never"]) == 0
    assert calls == []
    res = json.loads((runs / "pooling" / "results.json").read_text())["rows"]["ablation_pooling_hard"][0]
    assert res["successes"] == 3 and res["episodes"] == 4


# ============================================================================ ablate end to end
@pytest.fixture(scope="module")
def fast_table(tmp_path_factory):
    """affordvla.ablate for real on the pooling table: each row trains 2 steps on synthetic data in a
    subprocess (the fast test preset, no sim)."""
    runs = tmp_path_factory.mktemp("ablate_runs")
    rc = A.main(["table=pooling", f"preset={FAST_PRESET}", "seeds=[0]", f"runs_dir={runs}"])
    return rc, runs


def test_ablate_end_to_end_trains_each_row_and_renders_metrics(fast_table):
    rc, runs = fast_table
    assert rc == 0
    out = runs / "pooling"
    md = (out / "table.md").read_text()
    tex = (out / "table.tex").read_text()
    for row in T.ABLATIONS["pooling"].rows:
        d = out / row.experiment / "seed0"
        assert (d / "metrics.json").is_file() and (d / "checkpoints" / "last.ckpt").is_file()
        metrics = json.loads((d / "metrics.json").read_text())
        line = next(x for x in md.splitlines() if row.label in x)
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[3] == (f"**{row.libero:.1f}**" if row.ours else f"{row.libero:.1f}")
        assert cells[4] == "not evaluated" and cells[5] == "—"
        assert cells[6] == f"{metrics['val/mask_iou']:.3f}" and cells[7] == f"{metrics['val/action_mse']:.4f}"
        assert cells[8:] == ["1/1", "ok"]
        assert json.loads((d / "ablate.json").read_text())["train"] == "ok"
    assert "no sim evaluation in this setting" in md
    assert r"\toprule" in tex and "not evaluated" in tex and r"\label{tab:ours_pooling}" in tex
    assert set(json.loads((out / "results.json").read_text())["rows"]) == set(T.ABLATIONS["pooling"].experiments)


def test_collecting_existing_runs_does_not_relaunch(fast_table, monkeypatch, capsys):
    rc, runs = fast_table
    assert rc == 0
    before = (runs / "pooling" / "table.md").read_text()
    ckpts = {p: p.stat().st_mtime_ns for p in (runs / "pooling").glob("*/seed0/checkpoints/last.ckpt")}
    monkeypatch.setattr(A, "run_logged", lambda *a, **k: pytest.fail("relaunched a finished run"))
    for launch in ("never", "missing"):
        assert A.main(["table=pooling", f"preset={FAST_PRESET}", "seeds=[0]", f"runs_dir={runs}", f"launch={launch}"]) == 0
        assert (runs / "pooling" / "table.md").read_text() == before
    assert {p: p.stat().st_mtime_ns for p in ckpts} == ckpts
    # a seed that was never run is "not run" under launch=never, beside the collected one
    assert A.main(["table=pooling", f"preset={FAST_PRESET}", "seeds=[0,1]", f"runs_dir={runs}", "launch=never"]) == 0
    md = (runs / "pooling" / "table.md").read_text()
    assert "| 1/2 | partial |" in md and "seed 1: not run (launch=never)" in md
    capsys.readouterr()


def test_collect_from_an_empty_folder_marks_every_row_not_run(tmp_path, capsys):
    assert A.main(["table=main_ablation", f"preset={FAST_PRESET}", f"runs_dir={tmp_path}", "launch=never"]) == 0
    md = (tmp_path / "main_ablation" / "table.md").read_text()
    assert md.count("| not run | — | not run | not run | — | not run |") == 4
    assert "not run" in (tmp_path / "main_ablation" / "table.tex").read_text()
    capsys.readouterr()


@pytest.mark.slow
def test_ablate_with_real_sim_evaluation(tmp_path, capsys):
    """One row, trained 2 steps on synthetic data (the task's state/action spaces), evaluated on 2
    pick_cube episodes by python -m affordvla.evaluate in the sim venv."""
    from tests.conftest import require_sim_python

    require_sim_python()
    preset = tmp_path / "sim.yaml"
    preset.write_text(FAST_PRESET.read_text().replace("sim: null", "sim: pick_cube\ntrials: 2\nworkers: 1\n"
                                                      "eval_overrides: [videos=0, protocol.max_steps=8]"))
    rc = A.main(["table=pooling", f"preset={preset}", "rows=[topk_st]", f"runs_dir={tmp_path}"])
    out = capsys.readouterr().out
    assert rc == 0, out
    res = json.loads((tmp_path / "pooling" / "results.json").read_text())["rows"]["ablation_afford_vla"][0]
    assert res["sim"] == "ok" and res["episodes"] == 2
    line = next(x for x in (tmp_path / "pooling" / "table.md").read_text().splitlines() if "Sparse Top-K" in x)
    assert f"{_ci(res['successes'], 2)} | 2 |" in line


def _resolved(cfg, drop=()):
    d = OmegaConf.to_container(cfg, resolve=True)
    for key in drop:
        node = d
        *path, last = key.split(".")
        for k in path:
            node = node[k]
        node.pop(last)
    return d


def test_the_paper_experiment_is_the_full_method_row_at_paper_scale(compose, monkeypatch):
    """experiments/libero_afford_vla.yaml and the ablation row ablation_afford_vla (whose default scale
    is the paper's) are one configuration under two names; the paper preset adds only scale=paper."""
    from affordvla.ablation.ablate import load_preset, preset_overrides

    monkeypatch.setenv("AFFORDVLA_QWEN3VL_4B", "/models/qwen")
    exp = compose("experiment=libero_afford_vla", scale=False)
    row = compose("experiment=ablation_afford_vla", scale=False)
    assert _resolved(exp, ["name", "run_dir"]) == _resolved(row, ["name", "run_dir"])
    preset = load_preset("paper")
    assert preset_overrides(preset, "ablation_afford_vla") == ["scale=paper"]
    assert row.scale.name == "paper" and row.schedule.stages[0].steps == 4000 and row.schedule.stages[0].warmup_steps == 400


def test_cpu_preset_is_the_demo(compose):
    """configs/ablate/cpu.yaml (make reproduce-cpu) runs every row at scale=cpu, the scale of
    experiments/quickstart.yaml: its top-k ST row is the demo's configuration (bar the demo's report and
    progress bar) and every row composes and validates."""
    from affordvla.ablation.ablate import load_preset, preset_overrides
    from affordvla.training.checks import check_fit_config

    demo = compose("experiment=quickstart", scale=False)
    preset = load_preset("cpu")
    assert preset.scale == "cpu" and not preset.fit and not preset.rows
    row = compose("experiment=ablation_afford_vla", *preset_overrides(preset, "ablation_afford_vla"), scale=False)
    drop = ["name", "run_dir", "report", "trainer.enable_progress_bar"]
    assert _resolved(demo, drop) == _resolved(row, drop)
    assert preset.trials == demo.callbacks.sim_eval.trials == 50 and preset.sim == demo.callbacks.sim_eval.sim
    assert [r.experiment for r in T.ABLATIONS["integration_cpu"].rows][-1] == "ablation_afford_vla"
    for r in T.ABLATIONS["integration_cpu"].rows:
        check_fit_config(compose(f"experiment={r.experiment}", *preset_overrides(preset, r.experiment), scale=False))


def test_ablation_figure_draws_rows_with_results_and_skips_without(tmp_path):
    from affordvla.reporting.figures import ablation_figure
    from affordvla.reporting.tables import ABLATIONS, SeedResult

    table = ABLATIONS["integration_cpu"]
    res = {"ablation_afford_vla": [SeedResult(seed=0, train="ok", sim="ok", successes=40, episodes=50),
                                   SeedResult(seed=1, train="ok", sim="ok", successes=45, episodes=50)],
           "ablation_no_affordance": [SeedResult(seed=0, train="ok")]}  # trained, not evaluated
    path = tmp_path / "figure.png"
    assert ablation_figure(table, res, path, sim="libero", setting="test")
    from PIL import Image

    with Image.open(path) as im:
        assert im.size[0] > 400 and im.size[1] > 200
    assert not ablation_figure(table, {"ablation_no_affordance": [SeedResult(seed=0, train="ok")]},
                               tmp_path / "none.png", sim="libero")
    assert not (tmp_path / "none.png").exists()
