# A LeRobot-format dataset (codebase v3.0 or v2.1) from a local folder, or a weighted mixture:
#   data.sources='[{root: /data/a, weight: 2}, {root: /data/b}]'
# data.modality.cameras lists the camera feature key of each view in `views`, in order.
name: lerobot
views: [primary, wrist]
image_size: null
sources: []
modality:
  cameras: []
  state: observation.state
  action: action
val_fraction: 0.1
batch_size: 16
