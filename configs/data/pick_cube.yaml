# The built-in sim task's expert demos (python -m affordvla.record task=pick_cube episodes=N):
# primary `observation.images.primary` and wrist `observation.images.wrist` cameras (128 px),
# 8-dim state (eef pos, eef axis-angle, 2 finger qpos), 7-dim OSC_POSE delta action (xyz, rpy,
# gripper), ground-truth target masks in `affordance_mask.primary` / `affordance_mask.wrist`
# (PNGs under <root>/sim_masks; meta/affordance.json names that mask root), read as both the
# `masks` and `external_masks` batch keys.
#   root: $AFFORDVLA_PICK_CUBE_ROOT, else data/pick_cube -- relative to the working directory,
#   which is the project root under `make` (no resolver makes it project-root-relative);
#   or data.sources.0.root=/abs/path
name: lerobot
views: [primary, wrist]
image_size: 128
sources:
  - root: ${oc.env:AFFORDVLA_PICK_CUBE_ROOT,data/pick_cube}
modality:
  cameras: [observation.images.primary, observation.images.wrist]   # primary, wrist
  state: observation.state
  action: action
  masks:
    masks: affordance_mask
    external_masks: affordance_mask
val_fraction: 0.1
batch_size: 16
normalization:
  action: min_max
  state: min_max
  action_identity_dims: [-1]
