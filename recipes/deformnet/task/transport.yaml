# @package _global_
task:
  name: transport
  env_id: DeformNet/Transport-v0
  metrics: [d2cd]
  table_scale: {d2cd: 100.0}
