# @package _global_
task:
  name: push
  env_id: DeformNet/Push-v0
  metrics: [chamfer_distance, earth_movers_distance, soft_iou]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
env:
  # The towel lies 2 mm above the table and may be pushed up to 2 cm off its 12 cm square.
  bounds: [[-0.12, -0.12, 0.0005], [0.12, 0.12, 0.05]]
