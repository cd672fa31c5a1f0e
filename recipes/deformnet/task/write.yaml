# @package _global_
task:
  name: write
  env_id: DeformNet/Write-v0
  metrics: [soft_iou]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
