# NeRF-dy baseline (Li et al. 2021, as the DeformNet paper ran it, Sec. IV-C): DeformNet's pipeline with the
# same NeRF-supervised PointNet encoder, but a deterministic MLP forward model and reward head in its latent
# (deformnet_rl.latent_dynamics) instead of the categorical RSSM. Like the paper, it plans with our iCEM
# (NeRF-dy used MPPI; planner=mppi restores that) and has no time-contrastive loss. Every key, preset and
# task of the DeformNet recipe applies (its config.yaml, composed first); this file only sets the model.
defaults:
  - config          # the DeformNet recipe's config.yaml (found through the search path below)
  - _self_

dynamics:
  model: ensemble
  ensemble:
    members: 1             # NeRF-dy's single MLP; members=5 is the ensemble measured in the README
planning:
  stop_margin: null        # NeRF-dy plans every step, as published (the stop gate works with its model too: set a margin)
  stop_check: false        # part of that gate (preset=cpu_long turns it on for DeformNet)

hydra:
  searchpath:
    - pkg://deformnet_recipes.deformnet
  run:
    dir: ${output_dir}/hydra
