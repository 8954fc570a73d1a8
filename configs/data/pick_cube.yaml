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
sources:
  - root: ${oc.env:AFFORDVLA_PICK_CUBE_ROOT,data/pick_cube}
modality:
  cameras: [observation.images.primary, observation.images.wrist]   # primary, wrist
batch_size: 16
