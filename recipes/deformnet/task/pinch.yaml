# @package _global_
task:
  name: pinch
  env_id: DeformNet/Pinch-v0
  metrics: [chamfer_distance, earth_movers_distance, soft_iou]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
collect:
  # The cube, the domain, the fingers and the camera ring are symmetric under quarter turns about z:
  # every trajectory is also stored turned by 90, 180 and 270 degrees (4x the data; measured on the
  # quickstart: 0.95x the No-op cost against 1.67x without, docs/learning.md, "quarter-turn augmentation").
  rotation_augmentation: true
