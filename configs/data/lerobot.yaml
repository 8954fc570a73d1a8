# A LeRobot-format dataset (codebase v3.0 or v2.1) from a local folder, or a weighted mixture:
#   data.sources='[{root: /data/a, weight: 2}, {root: /data/b}]'
# data.modality.cameras lists the camera feature key of each view in `views`, in order.
name: lerobot
image_size: null
batch_size: 16
