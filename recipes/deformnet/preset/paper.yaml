# @package _global_
# The paper's sizes (Sec. IV "Training Details"): 8 views of 256x256 RGB-D for the point clouds and
# 128x128 RGB for the NeRF, 100 random trajectories, iCEM with 50 iterations, new data every 1000 epochs,
# the dynamics model given the representation's latest weights every 50 epochs (Sec. IV-D; train_order:
# interleaved, train_block: 50). Meant for a GPU (device=cuda env.sim_device=cuda).
preset:
  name: paper
env:
  preset: paper
  num_points: 2048
collect:
  random_trajectories: 100
  rounds: 5
  trajectories_per_round: 20
  buffer_size: 100000
representation:
  nerf_hidden_dim: 256
  nerf_layers: 8          # NeRF's depth
  updates: 1000
  batch_size: 8
  num_rays: 4096
  num_samples: 64
  num_fine_samples: 64
dynamics:
  updates: 1000
  batch_size: 50
  sequence_length: 5
planning:
  horizon: 5
  optim_steps: 50
  num_candidates: 300
  top_k: 20
  gradient_steps: 5
  objective: terminal     # eq. (1): the reward head's cost of the final predicted state
evaluation:
  episodes: 100
dreamer:                  # Dreamer-V2's own sizes (Hafner et al. 2021): CNN depth 48, RSSM 600, 32 x 32 latents
  updates: 1000
  batch_size: 16
  cnn_channels: [48, 96, 192, 384]
  hidden_dim: 400
  belief_dim: 600
  num_categoricals: 32
  num_classes: 32
  image_size: 64
  decoder_depth: 48
  decoder_mults: [1, 2, 4, 8]
