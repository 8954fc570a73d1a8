# A LeRobot-format dataset (codebase v3.0 or v2.1) from a local folder, or a weighted mixture:
#   data.sources='[{root: /data/a, weight: 2}, {root: /data/b}]'
# Map every view in `views` to a camera feature key in data.modality.cameras.
name: lerobot
views: [primary, wrist]
image_size: null
sources: []
modality:
  cameras: {}
  state: observation.state
  action: action
val_fraction: 0.1
batch_size: 16
