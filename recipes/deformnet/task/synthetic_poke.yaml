# @package _global_
# Analytic poke task without a simulator (deformnet_envs.synthetic_poke): for tests and quick checks of
# the pipeline, not one of the paper's tasks. Its sizes are its own (task files are applied after the
# size presets): more random data than the Genesis tasks can afford and longer dynamics training, within
# the learning benchmark's budget (the whole run in under 10 min on 2 cores), 20 test episodes.
# Measured (README, "Does it learn?"): with 40 trajectories even a plain MLP from the poke to the next
# embedding did no better than predicting the mean; with 512 fused points instead of 256 the stored
# state nearest to the `front` goal in embedding space is the goal's own state (with 256 it was not);
# 600 random trajectories and no MPC round took DeformNet from 1.15x to 0.77x the No-op cost (561 s);
# 1500 did not help the RSSM further (0.90x) but cost little once collection got 3x faster; with the
# action encoding and the planner below (chosen on the train goals): 0.79x, the oracle 0.36x (432 s).
task:
  name: synthetic_poke
  env_id: DeformNet/SyntheticPoke-v0
  metrics: [chamfer_distance, earth_movers_distance, soft_iou]
  table_scale: {chamfer_distance: 100.0, earth_movers_distance: 100.0}
train_order: sequential   # one re-encoding of the 4,500 frames instead of six (43 s each)
env:
  num_views: 2
  resolution: 32
  max_steps: 3
  num_points: 512
  bounds: [[-0.06, -0.06, 0.001], [0.06, 0.06, 0.05]]
collect:
  random_trajectories: 1500
  rounds: 0                # the budget goes to random data: 600 random trajectories beat 200 + an MPC round
  buffer_size: 4500        # every frame of the random data (3 per trajectory)
representation:
  near: 0.05
  far: 0.3
  updates: 300
dynamics:
  batch_size: 64           # per-update cost is overhead-bound on the CPU: 4x the batch costs about the same
  sequence_length: 2
  updates: 3000
  action_frequencies: 3    # the poke position through a positional encoding: one-step error 18.6 against 23.5 raw
  decode_initial: true     # decode the first posterior too: 0.45x the No-op cost against 0.54-0.56x in the two
                           # runs before without it (seed 0; the option measured first on five Genesis tasks)
planning:                  # chosen on the train goals (docs/learning.md, 120 episodes): best for the RSSM and the ensemble
  horizon: 2               # test's `line` needs two pokes; horizon 1 left it greedy (0.70-0.80x No-op there)
  optim_steps: 20
  num_candidates: 512
  top_k: 32
  init_std: 1.0
  # the stop gate's check stays off here: preset=cpu turned it on in session 55 on Pinch's evidence, not this task's
  stop_check: false
evaluation:
  episodes: 60
diagnostics:
  trajectories: 6
