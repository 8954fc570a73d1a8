# LIBERO (the real benchmark: hf-libero's BDDL tasks, fixed init states and success predicates,
# robosuite 1.4, Panda, OSC_POSE at 20 Hz), in the LIBERO venv: `bash tools/setup_libero_venv.sh`.
# The reference evaluation protocol (shared/SPEC.md "Evaluation protocol (reference LIBERO)");
# every field is written into each result. Override on the command line, e.g.
#   python -m affordvla.evaluate checkpoint=... sim=libero suite=libero_object trials=50 workers=2
#   python -m affordvla.evaluate checkpoint=... sim=libero suite=all tasks=[0,3] trials=1 max_steps=40
task: libero
venv: libero             # workers run in .venv-libero ($AFFORDVLA_LIBERO_PYTHON overrides)
suite: all               # a suite, a list ([libero_goal,libero_10]) or all = spatial, object, goal, 10;
                         # libero_90 only when named
tasks: null              # task ids of each suite (LIBERO's task order 0); null: all (10, libero_90: 90)
trials: 50               # episodes per task: the suite's fixed init states 0..trials-1 (it has 50)
max_steps: null          # overrides every suite's max_steps (smoke runs; not the protocol)
episode_timeout_s: 1800  # a worker that finishes no episode for this long is restarted
videos: 1                # rollouts saved as video (every step rendered: ~0.2 s a frame on CPU)
spec:                    # affordvla_sim.tasks.libero.LiberoSpec
  camera_size: 256       # rendered side (LIBERO's LeRobot datasets are 256x256 renders)
  env_seed: 0            # env.seed() once per built env (the init state fixes the scene)
protocol:
  max_steps: 520         # only for a suite missing from max_steps_per_suite
  max_steps_per_suite:   # policy steps (20 Hz) after the wait steps, before an episode counts as failed
    libero_spatial: 220
    libero_object: 280
    libero_goal: 300
    libero_10: 520
    libero_90: 400       # not in SPEC.md; the value the common LIBERO evaluation scripts use for libero_90
  wait_steps: 10         # no-op steps (zero motion, gripper open) while the objects settle
  execute_steps: 8       # actions executed open-loop from each predicted chunk before re-querying
  rotate_180: true       # LIBERO renders bottom row first; the LeRobot datasets are rotated 180 degrees
  image_size: model      # resize to the checkpoint's data.image_size (224 for the paper's run; SPEC: 224)
  gripper: binarize_01   # the policy's gripper in [0, 1] -> {-1 open, +1 close} (>= 0.5 closes)
  views:                 # policy view -> LIBERO camera
    primary: agentview
    wrist: robot0_eye_in_hand
