# PPO baseline (paper Sec. IV-C; recipes/ppo/ppo.py): the DeformNet recipe's config.yaml composed first, so
# every task and preset applies (the budget follows their collect.* keys); the ppo: section there sets PPO.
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
