# @package _global_
task:
  name: transport
  env_id: DeformNet/Transport-v0
  metrics: [d2cd]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
