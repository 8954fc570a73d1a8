# The built-in task (robosuite, Panda): pick up the cube the instruction names among distractors.
# Evaluation protocol; every field is written into each result. Override on the command line,
# e.g. `python -m affordvla.evaluate checkpoint=... sim=pick_cube protocol.execute_steps=4`.
task: pick_cube
spec: {}                 # task spec overrides (affordvla_sim.tasks.pick_cube.PickCubeSpec), e.g. spec.num_objects=2
protocol:
  max_steps: 60          # control steps (10 Hz) before an episode counts as failed
  wait_steps: 0          # no-op steps (gripper open) before the policy is first queried
  execute_steps: 8       # actions executed from each predicted chunk before re-querying (null: all)
  rotate_180: false      # image transform applied by the worker before sending (LIBERO-style cameras)
  views:                 # policy view -> sim camera
    primary: primary
    wrist: wrist
