"""wandb sweep files of the ablation tables, and the offline sweep runner (affordvla.sweep)."""

from __future__ import annotations

import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from affordvla.ablation import sweep as S
from affordvla.ablation.ablate import load_preset, preset_overrides
from affordvla.config.store import experiment_files
from affordvla.reporting.tables import ABLATIONS

ROOT = Path(__file__).resolve().parents[2]
TABLES = list(ABLATIONS)
SWEEP_FILES = {t: ROOT / "ablations" / f"{t}.sweep.yaml" for t in TABLES}
FIT = ["/usr/bin/env", "python", "-m", "affordvla.fit"]


def _write(tmp_path: Path, text: str, name: str = "bad.sweep.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


GOOD = """\
method: grid
program: affordvla.fit
parameters:
  experiment: {values: [ablation_pooling_hard]}
  seed: {values: [0, 1]}
command: ["${env}", "${interpreter}", -m, "${program}", "${args_no_hyphens}"]
"""


def test_table_names_are_the_four_sweep_files():
    assert TABLES == ["pooling", "training_strategy", "integration", "integration_cpu", "main_ablation"]
    assert sorted(p.name for p in (ROOT / "ablations").glob("*.sweep.yaml")) == sorted(p.name for p in SWEEP_FILES.values())


@pytest.mark.parametrize("table", TABLES)
def test_sweep_file_is_a_grid_over_the_tables_rows_and_seeds(table):
    path = SWEEP_FILES[table]
    raw = yaml.safe_load(path.read_text())
    sw = S.load_sweep(path)
    assert raw["method"] == "grid"
    assert raw["parameters"]["experiment"]["values"] == ABLATIONS[table].experiments
    assert raw["parameters"]["seed"]["values"] == [0, 1, 2]
    assert "${args_no_hyphens}" in raw["command"] and "logger=wandb" in raw["command"]
    assert raw["program"] == "affordvla.fit"
    # wandb's grid order: parameters by name (experiment, seed), the last varying fastest
    assert [tuple(r.items()) for r in sw.runs] == [
        (("experiment", e), ("seed", s)) for e in ABLATIONS[table].experiments for s in (0, 1, 2)]
    header = path.read_text().split("\nname:")[0]
    assert f"wandb sweep ablations/{table}.sweep.yaml" in header and "wandb agent ENTITY/PROJECT/ID" in header
    assert f"python -m affordvla.sweep ablations/{table}.sweep.yaml" in header


def test_sweep_files_are_not_registered_as_experiments():
    names = set(experiment_files())
    assert not any(n.endswith(".sweep") for n in names)
    assert set(ABLATIONS["pooling"].experiments) <= names


@pytest.fixture
def paper_env(monkeypatch, tmp_path):
    """What the paper preset needs to validate: a (here empty) weights folder and LIBERO root."""
    (tmp_path / "qwen").mkdir()
    (tmp_path / "libero").mkdir()
    monkeypatch.setenv("AFFORDVLA_QWEN3VL_4B", str(tmp_path / "qwen"))
    monkeypatch.setenv("AFFORDVLA_LIBERO_ROOT", str(tmp_path / "libero"))
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):  # the four suites train jointly
        (tmp_path / "libero" / suite).mkdir()
    monkeypatch.setenv("AFFORDVLA_LIBERO_DATA", str(tmp_path / "libero"))


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_every_sweep_run_composes_and_validates_with_the_preset(preset, paper_env):
    """Every run of every sweep file, with the preset's overrides appended, is a valid fit config.

    Runs of one row differ only in seed=<k>: each row is composed and validated once (seed 0), and
    the last run of the last sweep (seed 2) too; every other run is checked to be the same
    overrides with its own seed."""
    from affordvla.training.checks import check_fit_config
    from affordvla.config.store import compose_config

    p = load_preset(preset)
    for table, path in SWEEP_FILES.items():
        sw, runs = S.plan(S.SweepArgs(str(path), preset=preset))
        assert len(runs) == 3 * len(ABLATIONS[table].rows)
        by_row: dict[str, list[str]] = {}
        for params, argv in runs:
            assert argv[:4] == FIT
            overrides = argv[4:]
            exp, seed = params["experiment"], params["seed"]
            assert overrides[:2] == [f"experiment={exp}", f"seed={seed}"]
            assert overrides[-len(preset_overrides(p, exp)):] == preset_overrides(p, exp)
            generic = [o if o != f"seed={seed}" else "seed=K" for o in overrides]
            if exp not in by_row:
                by_row[exp] = generic
                cfg = compose_config(overrides)
                check_fit_config(cfg)
                assert cfg.name == exp and cfg.seed == seed
                assert cfg.run_dir == f"runs/ablate/{table}/{exp}/seed{seed}"  # the layout affordvla.ablate collects
                assert cfg.logger.name == "wandb"  # the sweep file's; a preset selects only the scale (and row extras)
            else:
                assert generic == by_row[exp]
    params, argv = runs[-1]
    assert params["seed"] == 2
    cfg = compose_config(argv[4:])
    check_fit_config(cfg)
    assert cfg.seed == 2


def test_runs_are_written_as_wandb_writes_them_with_macros(tmp_path, monkeypatch):
    monkeypatch.setenv("AFFVLA_TEST_VAR", "from-env")
    p = _write(tmp_path, """\
        method: grid
        program: train.py
        parameters:
          zeta: {values: [1, 2]}
          alpha: {values: [x, "y z"]}
          const: {value: 0.5}
          flag: {values: [true]}
        command: ["${env}", "${interpreter}", "${program}", "--tag=${envvar:AFFVLA_TEST_VAR}", "${args_no_hyphens}", "${args}", "${args_override_hydra}", "${args_no_boolean_flags}"]
        """)
    sw = S.load_sweep(p)
    assert [list(r.items()) for r in sw.runs][:2] == [
        [("alpha", "x"), ("const", 0.5), ("flag", True), ("zeta", 1)],
        [("alpha", "x"), ("const", 0.5), ("flag", True), ("zeta", 2)],
    ]
    assert len(sw.runs) == 4 and sw.runs[2]["alpha"] == "y z"
    argv = S.run_command(sw, sw.runs[0], ["extra=1"])
    assert argv == ["/usr/bin/env", "python", "train.py", "--tag=from-env",
                    "alpha=x", "const=0.5", "flag=True", "zeta=1",
                    "--alpha=x", "--const=0.5", "--flag=True", "--zeta=1",
                    "++alpha=x", "++const=0.5", "++flag=True", "++zeta=1",
                    "--alpha=x", "--const=0.5", "--flag", "--zeta=1", "extra=1"]


@pytest.mark.parametrize(
    "text, key, needle",
    [
        (GOOD + "learning_rate: 3\n", "learning_rate", "unknown top-level key"),
        (GOOD.replace("method: grid", "method: random"), "method", "wandb server"),
        (GOOD.replace("method: grid", "method: bayes"), "method", "wandb server"),
        (GOOD.replace("method: grid", "method: sweepy"), "method", "not a wandb sweep method"),
        (GOOD.replace("seed: {values: [0, 1]}", "seed: {min: 0, max: 3}"), "parameters.seed", "has no values"),
        (GOOD.replace("seed: {values: [0, 1]}", "seed: {values: []}"), "parameters.seed.values", "non-empty list"),
        (GOOD.replace("${args_no_hyphens}", "${args}"), "command", "lacks ${args_no_hyphens}"),
        (GOOD.replace("[ablation_pooling_hard]", "[ablation_pooling_hardd]"), "parameters.experiment.values",
         "no experiment 'ablation_pooling_hardd'"),
        (GOOD.replace("program: affordvla.fit\n", ""), "program", "program is missing"),
        (GOOD.replace('"${env}", ', '"${bogus}", '), "command", "unknown macro ${bogus}"),
    ],
)
def test_malformed_sweep_files_fail_naming_file_and_key(tmp_path, capsys, text, key, needle):
    p = _write(tmp_path, text)
    with pytest.raises(S.ConfigError) as err:
        S.load_sweep(p)
    msg = str(err.value)
    assert str(p) in msg and key in msg and needle in msg, msg
    assert S.main([str(p), "dry_run=true"]) == 2
    assert needle in capsys.readouterr().err


def test_bad_runner_arguments_exit_2(tmp_path, capsys):
    p = _write(tmp_path, GOOD)
    assert S.main([str(p), "max_runs=0"]) == 2
    assert "max_runs" in capsys.readouterr().err
    assert S.main([str(p), "dry_run=perhaps"]) == 2
    assert "dry_run" in capsys.readouterr().err
    assert S.main([str(tmp_path / "missing.sweep.yaml")]) == 2
    assert "no such sweep file" in capsys.readouterr().err
    assert S.main([str(p), "preset=nope"]) == 2
    assert "preset" in capsys.readouterr().err


def test_dry_run_prints_the_agents_commands(capsys):
    path = SWEEP_FILES["pooling"]
    assert S.main([str(path), "dry_run=true", "max_runs=4", "--", "trainer.max_steps=3"]) == 0
    out = capsys.readouterr().out
    cmds = [line.split(": ", 1)[1] for line in out.splitlines() if line.startswith("[sweep] run ")]
    expected = [
        shlex.join([*FIT, f"experiment={e}", f"seed={s}", "logger=wandb", f"run_dir=runs/ablate/pooling/${{name}}/seed${{seed}}",
                    "trainer.max_steps=3"])
        for e, s in [("ablation_pooling_hard", 0), ("ablation_pooling_hard", 1), ("ablation_pooling_hard", 2),
                     ("ablation_pooling_soft", 0)]
    ]
    assert cmds == expected
    assert "4 run(s) of 9 in the grid (dry run)" in out


def test_runner_continues_past_failed_runs_and_summarises(tmp_path, capsys):
    """Exit codes come from the runs (a stand-in program, no training): a failure does not stop the sweep."""
    p = _write(tmp_path, """\
        method: grid
        parameters:
          code: {values: [3, 0]}
        command: ["${env}", "${interpreter}", -c, "import sys; sys.exit(int(sys.argv[1].split('=')[1]))", "${args_no_hyphens}"]
        """)
    assert S.main([str(p)]) == 1
    out = capsys.readouterr().out
    assert "run 1/2 FAILED (exit 3" in out and "run 2/2 ok" in out
    assert "| 1 | code=3 | 3 |" in out and "| 2 | code=0 | 0 |" in out
    assert "1/2 run(s) succeeded; failed: runs 1" in out


def test_interpreter_is_this_venvs_python(tmp_path):
    p = _write(tmp_path, """\
        method: grid
        parameters:
          out: {values: [OUT]}
        command: ["${env}", "${interpreter}", -c, "import sys, pathlib; pathlib.Path(sys.argv[1].split('=')[1]).write_text(sys.executable)", "${args_no_hyphens}"]
        """.replace("OUT", str(tmp_path / "exe.txt")))
    assert S.main([str(p)]) == 0
    assert Path((tmp_path / "exe.txt").read_text()).parent == Path(sys.executable).parent


def test_sweep_with_two_real_tiny_runs(tmp_path, capsys):
    """The pooling sweep's first two runs (hard, seeds 0 and 1) for real: 2 steps each on the default
    synthetic data, csv logger (overriding the file's logger=wandb), no sim, run dirs under tmp_path."""
    from tests.conftest import TEST_SCALE

    runs = tmp_path / "runs"
    extra = [*TEST_SCALE, "trainer.max_steps=2", "trainer.val_check_interval=2", "trainer.limit_val_batches=1",
             "logger=csv", f"run_dir={runs}/${{name}}/seed${{seed}}"]
    rc = S.main([str(SWEEP_FILES["pooling"]), "max_runs=2", "--", *extra])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "2/2 run(s) succeeded" in out
    for seed in (0, 1):
        d = runs / "ablation_pooling_hard" / f"seed{seed}"
        assert (d / "metrics.json").is_file() and (d / "checkpoints" / "last.ckpt").is_file()
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        assert cfg["seed"] == seed and cfg["pooling"]["name"] == "hard" and cfg["logger"]["name"] == "csv"
    assert not (runs / "ablation_pooling_soft").exists()


def test_cli_entry_point_dry_run():
    r = subprocess.run([sys.executable, "-m", "affordvla.sweep", str(SWEEP_FILES["main_ablation"]), "dry_run=true"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("[sweep] run ") == 12
    assert "experiment=ablation_afford_vla seed=2 logger=wandb" in r.stdout
