"""Training-side control of sim workers (which run in their own venv, see affordvla_sim)."""
from .workers import EpisodeJob, WorkerFailure, WorkerPool, sim_python

__all__ = ["EpisodeJob", "WorkerFailure", "WorkerPool", "sim_python"]
