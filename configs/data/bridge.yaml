# BridgeData V2 (WidowX) in LeRobot format, for the SimplerEnv WidowX/Bridge evaluation. Camera and
# state keys differ between conversions: check yours with `python -m affordvla.validate` and set
# data.modality.* to match. Masks: `python -m affordvla.annotate` (affordance_mask.<view> columns).
#   data.sources.0.root=/data/bridge   (or env AFFORDVLA_BRIDGE_ROOT)
name: lerobot
views: [primary, secondary]
image_size: 224
sources:
  - root: ${oc.env:AFFORDVLA_BRIDGE_ROOT,/data/bridge}
modality:
  cameras: [observation.images.image_0, observation.images.image_1]   # primary, secondary third-person views
val_fraction: 0.01
batch_size: 16
