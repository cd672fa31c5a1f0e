"""NeRF-dy baseline: the DeformNet pipeline with a deterministic MLP forward model in the encoder's latent.

    python -m deformnet_recipes.nerf_dy.nerf_dy task=synthetic_poke [key=value ...]
    deformnet-rl train method=nerf_dy task=synthetic_poke [key=value ...]

Collection, the NeRF-supervised encoder, relabeling, iCEM MPC, diagnostics, checkpoints, resume and the
evaluation (No-op, Random, oracle rows) are DeformNet's (:mod:`deformnet_recipes.deformnet.deformnet`); only
``dynamics.model`` differs (``nerf_dy.yaml``). What the paper changed from the original NeRF-dy, and this
recipe keeps: iCEM instead of MPPI (``planner=mppi`` restores MPPI) and no time-contrastive loss.
"""
from __future__ import annotations

import hydra
from omegaconf import DictConfig

from deformnet_recipes.deformnet import deformnet


@hydra.main(config_path=".", config_name="nerf_dy", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    return deformnet.main(cfg)


if __name__ == "__main__":
    main()
