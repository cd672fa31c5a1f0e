# NeRF-RL baseline (paper Sec. IV-C; recipes/nerf_rl/nerf_rl.py): the DeformNet recipe's config.yaml composed
# first, so every task and preset applies: collect.random_trajectories for the image encoder's data,
# representation.* for its NeRF, the ppo: section for the PPO on its frozen latent.
defaults:
  - config          # the DeformNet recipe's config.yaml (found through the search path below)
  - _self_

evaluation:
  compare_oracle: false   # the oracle row belongs to the model-based cells

hydra:
  searchpath:
    - pkg://deformnet_recipes.deformnet
  run:
    dir: ${output_dir}/hydra
