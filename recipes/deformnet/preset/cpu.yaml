# @package _global_
# Fits a 2-core CPU machine: the whole recipe on Pinch in under 15 minutes.
preset:
  name: cpu
env:
  preset: cpu
collect:
  random_trajectories: 16
  rounds: 1
  trajectories_per_round: 2
representation:
  nerf_hidden_dim: 128
  nerf_layers: 3
  updates: 200
  batch_size: 2
dynamics:
  updates: 1000
  # decode_initial stays false (eq. (4) as written): with it the train goals' cost rose at seeds 0 and 1 (0.66x ->
  # 0.70x the No-op's, 10 episodes each; the test goals fell, 0.83x -> 0.79x, and do not decide; docs/learning.md,
  # "Decoding the first posterior in the quickstart")
planning:
  # the gate's check, as cpu_long: also ask the reward head and stop when either head expects no gain. Decided on the
  # train goals of the session-54 quickstart model (10 episodes, seed 0: 0.86x -> 0.71x the No-op cost; docs/learning.md,
  # "The quickstart's gate check")
  stop_check: true
evaluation:
  # 10, as cpu_long: with 4 the recipe's own row was decided by the draws (one model 1.04x the No-op cost on 4
  # episodes in the run, 0.65x on 16 in a fresh process; docs/history.md); about 10 s per episode pair
  episodes: 10
diagnostics:
  planner_episodes: 1
