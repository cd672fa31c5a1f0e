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
evaluation:
  episodes: 4
diagnostics:
  planner_episodes: 1
