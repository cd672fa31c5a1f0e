# Dreamer-V2 baseline (paper Sec. IV-C; recipes/dreamer_v2/dreamer_v2.py): the DeformNet recipe's config.yaml
# composed first, so every task and preset applies: collect.* for the budget (random trajectories, then
# rounds collected by the actor), the dreamer: section for the world model and the actor-critic.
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
