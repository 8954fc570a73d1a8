# LIBERO in LeRobot format (SPEC.md): primary `observation.images.image`, wrist
# `observation.images.wrist_image`, 8-dim state, 7-dim action (xyz, rpy, gripper), masks in
# `affordance_mask.primary` / `affordance_mask.wrist` (python -m affordvla.annotate).
#   data.sources.0.root=/data/libero   (or env AFFORDVLA_LIBERO_ROOT)
name: lerobot
image_size: 224
sources:
  - root: ${oc.env:AFFORDVLA_LIBERO_ROOT,???}
modality:
  cameras: [observation.images.image, observation.images.wrist_image]   # primary, wrist
val_fraction: 0.02
batch_size: 16
