"""affordvla_sim: simulator workers that run in their own venv (``.venv-sim``).

Nothing here imports the training stack (torch, transformers, lightning, affordvla; LIBERO's own
package imports torch, in its venv ``.venv-libero``, to read its init states): a worker
talks to a policy server through :mod:`affordvla_client` (msgpack over a websocket), and writes
episodes and results as files the training side reads. Simulator packages (robosuite, mujoco) are
imported lazily, so the training side may import the task registry and specs to validate a
config before any worker starts.
"""

__version__ = "0.1.0"
