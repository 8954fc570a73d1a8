# SimplerEnv WidowX/Bridge (the paper's SimplerEnv table: put spoon on towel, put carrot on plate,
# stack green block on yellow block, put eggplant in yellow basket) through ManiSkill3's digital
# twins: PutSpoonOnTableClothInScene-v1, PutCarrotOnPlateInScene-v1,
# StackGreenCubeOnYellowCubeBakedTexInScene-v1, PutEggplantInBasketScene-v1
# (affordvla_sim.tasks.maniskill). Needs .venv-maniskill (`bash tools/setup_maniskill_venv.sh`) and
# ManiSkill's Bridge assets, a hub download: without them the workers fail at start, naming the
# command that fetches them on a networked machine. Every field is written into each result.
#   python -m affordvla.evaluate checkpoint=... sim=simpler_bridge
#   python -m affordvla.evaluate checkpoint=... sim=simpler_bridge spec.tasks=[put_carrot_on_plate] trials=4
task: simpler_bridge
venv: maniskill          # workers run in .venv-maniskill ($AFFORDVLA_MANISKILL_PYTHON overrides)
# Episodes per task: episode_id 0..trials-1 walks each env's fixed scene configurations (object
# positions x orientations: 24 for spoon, carrot and stack; eggplant has 64, 24 of them are used),
# SimplerEnv's visual-matching protocol: 4 x 24 = 96 episodes. Episode i has seed seed+i.
trials: 24
max_steps: null          # overrides every task's horizon (smoke runs; not the protocol)
spec:                    # affordvla_sim.tasks.maniskill.SimplerBridgeSpec
  tasks: [put_spoon_on_towel, put_carrot_on_plate, stack_green_block_on_yellow_block, put_eggplant_in_yellow_basket]
  image_size: 256        # the 640x480 camera frame squashed to 256x256, as BridgeData V2 stores its frames
  render_backend: auto   # gpu where torch sees CUDA, else SAPIEN on the CPU (lavapipe)
protocol:
  # Horizons: each env's registered max_episode_steps, per episode (60 steps at 5 Hz = 12 s;
  # eggplant 120), set by the task's episode plan; max_steps here is the fallback only.
  max_steps: 60
  wait_steps: 0          # none, as SimplerEnv (the worker's no-op would close the Bridge gripper)
  execute_steps: 4       # our choice: half of the paper's 8-action chunk, 0.8 s open loop at 5 Hz
  rotate_180: false      # ManiSkill's frames are top row first
  image_size: null       # sent at spec.image_size; the policy resizes to its own input size
  gripper: none          # the task maps BridgeData's gripper (1 open, 0 closed; binarised at 0.5) itself
  views:                 # policy view -> ManiSkill camera; the Bridge envs have one, the real eval
    primary: 3rd_view_camera   # camera. A 2-view Bridge policy (configs/data/bridge.yaml) also needs
                               # protocol.views.secondary=3rd_view_camera (the same frame twice)
# Actions (SimplerEnv's convention): a[:3] EE delta in metres, a[3:6] roll/pitch/yaw delta in
# radians (converted to axis-angle), a[6] BridgeData V2's gripper command; the controller is
# arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos. State (7): EE position, roll/pitch/yaw
# in BridgeData's gripper frame, gripper opening in [0, 1]. Success: the env's info["success"]
# (the first step it holds ends the episode).
