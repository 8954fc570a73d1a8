# LIBERO-Object recorded here by the scripted expert (python -m affordvla.record task=libero
# suite=libero_object ...; scale=cpu_libero records it on first use into data/libero_object):
# LIBERO's own env, controller and cameras, the LeRobot LIBERO layout of shared/SPEC.md -- primary
# `observation.images.image` (agentview), wrist `observation.images.wrist_image` (eye-in-hand),
# frames turned 180 degrees as in the hub's datasets, 8-dim state, 7-dim action, the task's
# instruction as each frame's task -- plus ground-truth masks of the object the instruction names
# (MuJoCo's segmentation render) in `affordance_mask.primary` / `affordance_mask.wrist` under
# <root>/sim_masks (meta/affordance.json names that mask root).
#   root: $AFFORDVLA_LIBERO_OBJECT_ROOT, else data/libero_object (relative to the working directory)
# The hub's LeRobot LIBERO datasets use the same camera keys: point data.sources.0.root at one
# (with masks from python -m affordvla.annotate) and the same experiment trains on it.
name: lerobot
sources:
  - root: ${oc.env:AFFORDVLA_LIBERO_OBJECT_ROOT,data/libero_object}
modality:
  cameras: [observation.images.image, observation.images.wrist_image]   # primary, wrist
batch_size: 32
