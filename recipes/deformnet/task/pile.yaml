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
dynamics:
  # NeRF-dy's deterministic MLP ensemble (5 members) instead of DeformNet's RSSM, and plans penalised by the members'
  # disagreement (below): at cpu_long, on 20 balanced test episodes each, 0.86x (+0.14 [+0.07, +0.21]) and 0.80x
  # (+0.20 [+0.13, +0.25]) the No-op cost at seeds 1 and 2 (rule Z2, session 57), where the RSSM's balanced figures
  # were 0.97x and 0.96x with intervals reaching below zero; without the penalty the same models ended at 0.99x and
  # 0.88x. docs/learning.md, "Pile with NeRF-dy's ensemble and its disagreement penalty". At the cpu preset (20
  # episodes, session 58): 0.92x, 0.94x and 0.91x at seeds 0, 1 and 2 (intervals +0.08 [-0.02, +0.18], +0.06 [-0.01,
  # +0.13], +0.09 [+0.01, +0.18]); the RSSM at seed 0: 1.26x. dynamics.model=rssm restores the paper's model.
  model: ensemble
planning:
  # each imagined step's reward less 2x the members' disagreement (chosen on the train goals in session 53)
  disagreement_penalty: 2.0
