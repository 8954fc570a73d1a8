"""A stand-in for ``python -m affordvla.evaluate`` in the sim-eval callback tests.

    python fake_sim_evaluator.py --mode=MODE checkpoint=PATH sim=NAME trials=N workers=W out=DIR seed=S [...]

Modes: ``ok`` loads the checkpoint with :func:`affordvla.checkpoint.read_checkpoint` (so the file
must exist and be complete) and writes a ``results.json`` of the evaluator's contract whose numbers
come from the checkpoint (successes = min(global_step, trials)); ``crash`` prints a message and
exits 1; ``invalid`` exits 0 after writing a ``results.json`` for another step; ``hang`` starts a
grandchild, writes both pids to ``DIR/pids.txt`` and sleeps (``--ignore-term``: ignoring SIGTERM).
``--slow-step=N`` makes an ``ok`` evaluation of step N take 4 s longer (out-of-order finishes).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    mode = "ok"
    args: dict[str, str] = {}
    ignore_term = False
    slow_step = None
    for a in argv:
        if a.startswith("--mode="):
            mode = a.split("=", 1)[1]
        elif a.startswith("--slow-step="):
            slow_step = int(a.split("=", 1)[1])
        elif a == "--ignore-term":
            ignore_term = True
        else:
            key, _, value = a.partition("=")
            args[key] = value
    for key in ("checkpoint", "sim", "trials", "workers", "out", "seed"):
        if key not in args:
            print(f"fake evaluator: missing {key}=", file=sys.stderr)
            return 2
    out = Path(args["out"])
    out.mkdir(parents=True, exist_ok=True)
    print(f"fake evaluator ({mode}) on {args['checkpoint']}", flush=True)

    if mode == "crash":
        print("fake evaluator: simulated crash: CUDA error: an illegal memory access", file=sys.stderr, flush=True)
        return 1
    if mode == "hang":
        if ignore_term:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # inherited by the grandchild through exec
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        (out / "pids.txt").write_text(f"{os.getpid()} {child.pid}\n")
        while True:
            time.sleep(1)
    if mode == "invalid":
        (out / "results.json").write_text(json.dumps({"global_step": -1, "success_rate": 0.5, "success_ci95": [0.1, 0.9],
                                                      "episodes": 4}))
        return 0

    from affordvla.inference.checkpoint import read_checkpoint

    t0 = time.monotonic()
    ckpt = read_checkpoint(args["checkpoint"])
    assert any(k.startswith("policy.") for k in ckpt["state_dict"]), "no policy weights in the checkpoint"
    step = int(ckpt["global_step"])
    if step == slow_step:  # finish after evaluations of later steps
        time.sleep(4.0)
    trials = int(args["trials"])
    successes = min(step, trials)
    rate = successes / trials
    results = {
        "checkpoint": args["checkpoint"],
        "global_step": step,
        "sim": args["sim"],
        "success_rate": rate,
        "success_ci95": [max(0.0, rate - 0.1), min(1.0, rate + 0.1)],
        "episodes": trials,
        "successes": successes,
        "per_task": {"pick_cube": {"success_rate": rate, "ci95": [max(0.0, rate - 0.1), min(1.0, rate + 0.1)], "n": trials,
                                   "successes": successes}},
        "lost_episodes": [],
        "worker_failures": [],
        "protocol": {"seed": int(args["seed"]), "workers": int(args["workers"]), "fake": True},
        "wall_s": time.monotonic() - t0,
    }
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "results.md").write_text(f"# fake sim eval\n\nsuccess rate {rate:.2f} at step {step}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
