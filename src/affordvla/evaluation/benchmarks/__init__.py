"""One module per sim benchmark (its plan, protocol facts, table columns); single-task sims use the
base. ``benchmark_for(task)`` is what ``affordvla.evaluate`` and shard merging call."""
from affordvla.evaluation.benchmarks.base import BENCHMARKS, PLAN_KEYS, Benchmark, benchmark_for, write_tables
from affordvla.evaluation.benchmarks import libero, libero_plus, simpler  # each registers its benchmark

__all__ = ["BENCHMARKS", "PLAN_KEYS", "Benchmark", "benchmark_for", "write_tables", "libero", "libero_plus", "simpler"]
