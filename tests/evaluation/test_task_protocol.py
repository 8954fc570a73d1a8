"""Every sim task keeps the one contract the worker relies on (affordvla_sim.protocol), and every
benchmark owns its plan keys, report keys and table (affordvla.evaluation.benchmarks). No simulator."""
from __future__ import annotations

import inspect

import pytest

from affordvla.evaluation.benchmarks import BENCHMARKS, PLAN_KEYS, Benchmark, benchmark_for
from affordvla.evaluation.runner import compose_eval_config, sim_presets, check_eval_config
from affordvla.errors import ConfigError
from affordvla_sim.protocol import EXPERT_METHODS, TASK_METHODS
from affordvla_sim.tasks import TASKS, task_names


def _params(fn) -> list[str]:
    return [p for p in inspect.signature(fn).parameters if p != "self"]


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_task_and_expert_class_keeps_the_protocol(name):
    spec_cls, task_cls, expert_cls = TASKS[name]
    assert isinstance(task_cls.action_dim, int) and isinstance(task_cls.state_dim, int)
    for method, args in TASK_METHODS.items():
        fn = getattr(task_cls, method, None)
        assert callable(fn), f"{task_cls.__name__} lacks {method}()"
        assert _params(fn)[: len(args)] == list(args), f"{task_cls.__name__}.{method}{inspect.signature(fn)}"
    assert "cameras" in {f for f in spec_cls.__dataclass_fields__}, f"{spec_cls.__name__} names no cameras"
    for method in EXPERT_METHODS:
        assert callable(getattr(expert_cls, method, None)) or not getattr(expert_cls, "scripted", True)
    if getattr(expert_cls, "scripted", True):  # recordable: masks beside the frames
        assert callable(getattr(task_cls, "target_masks", None)), f"{task_cls.__name__} is recordable without masks"


def test_recordable_tasks_are_those_with_a_scripted_expert():
    assert task_names(recordable=True) == ["libero", "pick_cube"]  # LIBERO: libero_spatial, libero_object


def test_libero_plus_extends_libero_instead_of_redeclaring_it():
    from affordvla_sim.tasks.libero import LiberoTask
    from affordvla_sim.tasks.libero_plus import LiberoPlusTask

    assert issubclass(LiberoPlusTask, LiberoTask)
    own = {k for k, v in vars(LiberoPlusTask).items() if callable(v) and not k.startswith("__")}
    assert {"state", "success", "close", "init_states", "observe_next_step"}.isdisjoint(own)  # LIBERO's, inherited
    for method in ("reset", "step", "render", "metadata"):  # what it specialises calls LIBERO's
        if method in own:
            assert "super()." in inspect.getsource(getattr(LiberoPlusTask, method)), method


def test_each_benchmark_is_a_registered_task_and_names_its_keys():
    assert BENCHMARKS.names() == ["libero", "libero_plus", "simpler_bridge"]
    for name in BENCHMARKS.names():
        bench = benchmark_for(name)
        assert name in TASKS and set(bench.plan_keys) <= set(PLAN_KEYS) and bench.report_keys
    assert type(benchmark_for("pick_cube")) is Benchmark  # single-task sims share the base


@pytest.mark.parametrize("key, value", [("suite", "libero_goal"), ("tasks", "[1]"), ("categories", "[camera]"),
                                        ("tasks_per_category", "2")])
def test_single_task_sims_refuse_a_benchmarks_plan_keys_naming_its_owner(key, value):
    cfg = compose_eval_config(["checkpoint=x", "sim=pick_cube", f"{key}={value}"])
    with pytest.raises(ConfigError, match=f"{key}=.*sim=libero.*'pick_cube' has none"):
        check_eval_config(cfg)


def test_libero_refuses_libero_plus_keys_and_the_plans_name_their_runs():
    with pytest.raises(ConfigError, match="categories=.*sim=libero_plus"):
        check_eval_config(compose_eval_config(["checkpoint=x", "sim=libero", "categories=[camera]"]))
    libero = compose_eval_config(["checkpoint=x", "sim=libero", "suite=[libero_goal,libero_10]"])
    b = benchmark_for("libero")
    assert b.run_name(libero, b.plan(libero)) == "libero-goal+10"
    plus = compose_eval_config(["checkpoint=x", "sim=libero_plus", "categories=[camera,noise]"])
    p = benchmark_for("libero_plus")
    plan = p.plan(plus)
    assert p.run_name(plus, plan) == "libero_plus-camera+noise" and plan["categories"] == ["camera", "noise"]
    assert "sim_presets" and set(sim_presets()) >= {"pick_cube", "libero", "libero_plus", "simpler_bridge"}


def test_benchmark_tables_come_from_their_entries():
    summary = {"per_suite": {"libero_goal": {"n": 2, "successes": 1, "success_rate": 0.5, "ci95": [0.09, 0.91]}}}
    entries = benchmark_for("libero").entries(summary, [], {})
    assert list(entries) == ["libero"] and list(entries["libero"]) == ["goal"]
    md = benchmark_for("libero").tables({"task": "libero", **entries}, "markdown")
    assert len(md) == 1 and "50.0" in md[0]
    assert benchmark_for("pick_cube").tables({"task": "pick_cube"}, "markdown") == []
