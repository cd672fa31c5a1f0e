# @package _global_
# The longer CPU run (under an hour on 2 cores for Pinch): 5x the random data of `cpu`, two MPC rounds,
# about 4x the updates, 10 test episodes.
preset:
  name: cpu_long
env:
  preset: cpu
collect:
  random_trajectories: 30
  rounds: 2
  trajectories_per_round: 5
representation:
  nerf_hidden_dim: 128
  nerf_layers: 3
  updates: 600
  batch_size: 2
dynamics:
  updates: 1200
evaluation:
  episodes: 10
