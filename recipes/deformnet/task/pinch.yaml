# @package _global_
task:
  name: pinch
  env_id: DeformNet/Pinch-v0
  metrics: [chamfer_distance, earth_movers_distance, soft_iou]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
