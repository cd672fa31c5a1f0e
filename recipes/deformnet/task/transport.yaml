# @package _global_
task:
  name: transport
  env_id: DeformNet/Transport-v0
  metrics: [d2cd]
  table_scale: {d2cd: 100.0}
planning:
  # The goal is a region (D2CD), so the embedding distance to one goal observation (the recipe's default)
  # measures the wrong thing: at cpu_long it brought the grains to 0.47-0.56x the No-op's CD to the goal
  # state and no closer to the region. The reward head is trained on the task's own -D2CD. Chosen on the
  # train goals (10 episodes each, two cpu_long models): 0.87x and 0.71x the No-op D2CD against 2.30x and
  # 1.95x for the embedding distance. Test goals afterwards: 1.31x against 1.11x (30 random trajectories),
  # 0.92x against 1.01x (60). README "Does it learn?". It also applies under preset=paper (whose other
  # tasks plan on eq. (1), planning.objective=terminal; pass that for the paper's setting).
  objective: sum
