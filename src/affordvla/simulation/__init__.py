"""The simulator side of the training stack, shared by evaluation and recording: the sim venvs and
the pool of sim worker processes (:mod:`affordvla.simulation.workers`). What runs inside those
venvs is the separate package ``affordvla_sim``."""
