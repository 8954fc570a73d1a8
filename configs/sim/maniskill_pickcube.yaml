# ManiSkill3's PickCube-v1 (Panda with a wrist camera), asset-free: the ManiSkill path end to end on
# any machine (tests, smoke evaluations), in .venv-maniskill (`bash tools/setup_maniskill_venv.sh`).
#   python -m affordvla.evaluate checkpoint=... sim=maniskill_pickcube trials=10
# Actions: pd_ee_delta_pose, normalised (+-0.1 m / +-0.1 rad per 20 Hz step), gripper -1 open /
# +1 closed; state (8): EE position + axis-angle + 2 finger positions; success: the env's
# info["success"] (cube at the goal, robot static). See affordvla_sim.tasks.maniskill.
task: maniskill_pickcube
venv: maniskill          # workers run in .venv-maniskill ($AFFORDVLA_MANISKILL_PYTHON overrides)
trials: 10
spec: {}                 # affordvla_sim.tasks.maniskill.ManiSkillSpec overrides, e.g. spec.camera_size=224
protocol:
  max_steps: 50          # PickCube-v1's registered max_episode_steps (2.5 s at 20 Hz)
  wait_steps: 0
  execute_steps: 8       # actions executed from each predicted chunk before re-querying
  rotate_180: false      # ManiSkill's frames are top row first
  image_size: null       # as rendered (spec.camera_size)
  gripper: none          # the policy's gripper in [-1, 1]: -1 open, +1 closed
  views:                 # policy view -> ManiSkill camera
    primary: base_camera
    wrist: hand_camera
