"""Evaluation: a checkpoint in sim workers (:mod:`.runner`, ``python -m affordvla.evaluate``; the
worker pool in the sim venvs is :mod:`affordvla.simulation.workers`), shards and their merge
(:mod:`.shards`), summaries with intervals and the benchmark entries of the paper's tables
(:mod:`.summary`)."""
