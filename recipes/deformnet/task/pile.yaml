# @package _global_
task:
  name: pile
  env_id: DeformNet/Pile-v0
  metrics: [chamfer_distance, earth_movers_distance, soft_iou]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
representation:
  cd_alignment:
    # the encoder's distances made proportional to the stored states' CD beside the NeRF loss: at cpu_long, test goals,
    # 10 episodes each, 0.86x, 0.93x and 0.89x the No-op cost at seeds 0, 1 and 2, against 1.08x, 1.00x and 1.10x
    # without it (rules R and S fixed beforehand; docs/learning.md, "The CD alignment in training"); on Push it made
    # the plans far worse (2.15x against 1.00x at seed 2), so only Pile sets it. Measured at cpu_long only.
    weight: 0.001
