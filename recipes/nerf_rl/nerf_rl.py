"""NeRF-RL baseline (paper Sec. IV-C; Driess et al. 2022): a NeRF-trained image encoder, frozen, then PPO.

    python -m deformnet_recipes.nerf_rl.nerf_rl task=synthetic_poke [key=value ...]
    deformnet-rl train method=nerf_rl task=synthetic_poke [key=value ...]

1. DeformNet's random trajectories (``collect.random_trajectories``, through the same ``collect``; no
   quarter-turn augmentation: it turns the cameras, not the images an image encoder reads).
2. A multi-view 2-D CNN (:class:`deformnet_rl.modules.MultiViewCNNEncoder`) trained with this project's
   conditional NeRF decoder and ``NeRFLoss`` (sized by ``representation.*``, the same number of updates as
   DeformNet's representation over all its rounds), then frozen.
3. PPO (:mod:`deformnet_recipes.ppo.ppo`, SB3's defaults) on the frozen latents of the current views and of
   the goal views.

Budget: PPO gets the PPO row's frames (DeformNet's environment steps on this config, ``ppo.total_frames``);
the random trajectories of step 1 come on top of them, so NeRF-RL uses more environment steps than the other
rows (both counts are in ``metrics.json`` under ``stages.nerf_rl``). ``resume=true`` skips a finished encoder
(``encoder.pt``) and continues PPO from its last batch.
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule
from torch import nn
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet import Periodic, collect, nerf_frames
from deformnet_recipes.deformnet.deformnet_utils import (
    load_resume_checkpoint,
    make_nerf_loss,
    make_replay_buffer,
    make_representation,
    round_updates,
)
from deformnet_recipes.ppo.ppo import (
    evaluate_and_write,
    make_ppo_modules,
    start_ppo_run,
    train_ppo,
)
from deformnet_rl.checkpoint import save_checkpoint
from deformnet_rl.modules import MultiViewCNNEncoder

__all__ = ["GoalViewFeatures", "main"]


class GoalViewFeatures(nn.Module):
    """``(rgb, goal_rgb) -> [e(rgb) | e(goal_rgb)]`` with a frozen image encoder (its full embedding)."""

    def __init__(self, encoder: MultiViewCNNEncoder):
        super().__init__()
        self.encoder = encoder.requires_grad_(False).eval()

    def train(self, mode: bool = True):  # the encoder stays in eval mode (frozen), whatever PPO's modules do
        super().train(mode)
        self.encoder.eval()
        return self

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor, goal_rgb: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.encoder(rgb)[0], self.encoder(goal_rgb)[0]], dim=-1)


def _train_encoder(cfg: DictConfig, env, out: Path, logger) -> tuple[MultiViewCNNEncoder, dict]:
    r = cfg.representation
    num_views = int(env.observation_spec["rgb"].shape[-4])
    encoder = MultiViewCNNEncoder(num_views, deformation_dim=r.deformation_dim, appearance_dim=r.appearance_dim)
    _, renderer = make_representation(cfg, env)  # the conditional NeRF decoder, sized as DeformNet's
    encoder_path = out / "encoder.pt"
    if cfg.resume and encoder_path.exists():
        state = load_resume_checkpoint(encoder_path)
        encoder.load_state_dict(state["encoder"])
        print(f"resumed: the encoder of {encoder_path} ({state['info']['updates']} NeRF updates)")
        return encoder, state["info"]
    t0 = time.perf_counter()
    sequences, frames = make_replay_buffer(cfg, out)
    progress = {"collected": 0, "next_traj_id": 0}
    collect(env, None, cfg.collect.random_trajectories, cfg.collect.random_steps or cfg.env.max_steps, sequences,
            encoder.embedding_dim, progress, "collect (random)", Periodic(lambda: None, 1e9))
    collected = time.perf_counter() - t0
    module = TensorDictModule(encoder, in_keys=["rgb"], out_keys=["embedding", "deformation_latent",
                                                                  "appearance_latent"])
    loss = make_nerf_loss(cfg, module, renderer)
    optim = torch.optim.Adam(loss.parameters(), lr=r.lr)
    # DeformNet's representation updates over all its rounds (with representation.epochs, counted on the random data
    # for every round: NeRF-RL collects no MPC data)
    updates = (cfg.collect.rounds + 1) * round_updates(cfg, "representation", len(sequences))
    t0 = time.perf_counter()
    for step in tqdm(range(updates), desc="NeRF (image encoder)", unit="update"):
        losses = loss(nerf_frames(frames.sample(), r.train_on_next))
        optim.zero_grad()
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        optim.step()
        if logger is not None and (step + 1) % r.log_every == 0:
            logger.log_scalar("nerf_rl/psnr", float(losses["psnr"]), step=step + 1)
    info = {"random_frames": len(sequences), "updates": updates, "last_psnr": float(losses["psnr"]),
            "seconds_collect": collected, "seconds_nerf": time.perf_counter() - t0}
    save_checkpoint({"encoder": encoder.state_dict(), "renderer": renderer.state_dict(), "info": info,
                     "config": OmegaConf.to_container(cfg, resolve=True)}, encoder_path)
    return encoder, info


@hydra.main(config_path=".", config_name="nerf_rl", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    if OmegaConf.select(cfg, "representation.cd_alignment.weight", default=0) > 0:
        # the alignment is a loss on DeformNet's point-cloud embedding; NeRF-RL's encoder reads images
        raise SystemExit("nerf_rl: representation.cd_alignment.weight > 0 is DeformNet's option (a loss on its "
                         "point-cloud encoder); NeRF-RL's image encoder trains on the NeRF loss alone, as published")
    budget, env, out, logger = start_ppo_run(cfg)
    encoder, info = _train_encoder(cfg, env, out, logger)
    features = TensorDictModule(GoalViewFeatures(encoder), in_keys=["rgb", "goal_rgb"], out_keys=["features"])
    actor, critic = make_ppo_modules(cfg, env.action_spec, features=features, feature_dim=2 * encoder.embedding_dim)
    progress, stages = train_ppo(cfg, env, actor, critic, out, logger, budget=budget)
    stages.update(collect_random=info["seconds_collect"], representation=info["seconds_nerf"])
    env.close()
    return evaluate_and_write(cfg, out, actor, "NeRF-RL", logger, stages,
                              {"frames": progress["frames"], "budget": budget, "updates": progress["updates"],
                               "random_frames": info["random_frames"], "nerf_updates": info["updates"],
                               "env_steps": progress["frames"] + info["random_frames"]},
                              fixed_goal=cfg.ppo.fixed_goal)


if __name__ == "__main__":
    main()
