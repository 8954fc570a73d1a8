"""The LIBERO scripted expert's success without rendering (physics only, ~8 s an episode), at the
placement seeds ``affordvla.record task=libero episodes=20`` uses (episode i of task t: seed t*20 + i).
Runs in the LIBERO venv; prints one line per task, then the JSON:

    .venv-libero/bin/python benchmarks/libero_expert_rate.py libero_object 5    # 5 per task
"""
import json, sys, time, numpy as np
sys.path.insert(0, "/work/main/src")
from affordvla_sim.tasks import make_task, make_spec, make_expert
suite, n, per_task = sys.argv[1], int(sys.argv[2]), 20
t = make_task("libero", make_spec("libero", {"renderer": "fast", "camera_size": 128}))
out = {}
t0 = time.time()
for tid in range(10):
    res = []
    for i in range(n):
        seed = tid * per_task + i
        t.reset(seed, suite=suite, task_id=tid, placement_seed=seed)
        for _ in range(10): t.step(np.r_[np.zeros(6), -1.0])
        ex = make_expert("libero", t)
        after = -1
        for k in range(300):
            t.step(ex.act())
            after = after + 1 if t.success() else -1
            if after >= 3: break
        res.append([bool(t.success()), ex.phase, k + 1])
    out[tid] = {"instruction": t.instruction, "successes": sum(r[0] for r in res), "episodes": n,
                "failed_phases": [r[1] for r in res if not r[0]], "steps": [r[2] for r in res]}
    print(tid, out[tid]["successes"], "/", n, out[tid]["failed_phases"], t.instruction, flush=True)
print(json.dumps({"suite": suite, "wall_s": time.time() - t0, "tasks": out}))
