"""Inference, with no Lightning import: checkpoints and exported policy folders (:mod:`.checkpoint`)
and the policy server (:mod:`.server`, ``python -m affordvla.serve``)."""
