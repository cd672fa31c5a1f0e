"""Fresh dynamics models trained on a finished run's data, for the scripts that ask other models than the run's.

``scripts/ensemble_gate.py`` trains extra RSSMs of the run's config (an ensemble to gate and plan with);
``scripts/imagined_ranking.py --dynamics ensemble`` trains NeRF-dy's MLP ensemble on the same embeddings. Both need
what the recipe's dynamics stage does (its update, its goal relabeling) on the run's buffer, without writing to the
run's folder.
"""
from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet import dynamics_update, make_relabeler, update_goal_pool
from deformnet_recipes.deformnet.deformnet_utils import (
    make_losses,
    make_replay_buffer,
    make_world_model,
    refresh_embeddings,
)


def train_on_run_buffer(cfg: DictConfig, state: dict, run_dir: Path, encoder, renderer, env, seeds: list[int], *,
                        updates: int | None = None, same_encoder: bool = True) -> list:
    """One fresh ``dynamics.model`` of ``cfg`` per seed, trained on a scratch copy of the run's buffer.

    The buffer is re-encoded with ``encoder`` (the run's: the embeddings its dynamics trained on; checked
    unchanged), each model is trained for ``updates`` (default: as many as the run's model had) of the recipe's
    dynamics update with its goal relabeling (seeded by the model's seed), and returned in eval mode. The run's own
    files are only read, and ``encoder`` is left as it was given. ``SystemExit`` names a buffer that does not match the checkpoint.
    ``same_encoder=False`` is for another encoder than the run's (one fine-tuned from it): the buffer is re-encoded
    with it after refitting its standardisation, as the recipe does after a representation block, and the refit is
    kept in ``encoder``.
    """
    updates = int(state["progress"]["dyn_updates"]) if updates is None else updates
    with run_buffer(cfg, state, run_dir) as sequences:
        kept = {k: v.clone() for k, v in encoder.state_dict().items()}
        was = encoder.training
        refresh_embeddings(sequences, encoder)  # refits the standardisation on the same clouds: unchanged
        if same_encoder:
            for key, value in encoder.state_dict().items():
                if not torch.allclose(value, kept[key], atol=1e-5):
                    raise SystemExit(f"re-encoding the buffer changed the encoder's {key!r}: the buffer is not the "
                                     "one the run's model last trained on")
            encoder.load_state_dict(kept)  # the refit agrees to rounding; the caller goes on with the run's own
        encoder.train(was)
        lr = cfg.dynamics.ensemble.lr if cfg.dynamics.model == "ensemble" else cfg.dynamics.lr
        models = []
        for k, seed in enumerate(seeds):
            torch.manual_seed(seed)
            relabeler, pool = make_relabeler(cfg, env, seed=seed, pool_seed=seed, verbose=k == 0)
            if relabeler.fraction > 0:  # as the recipe does
                update_goal_pool(relabeler, sequences.storage, pool)
            model = make_world_model(cfg, encoder, env).train()
            _, loss = make_losses(cfg, encoder, renderer, model)
            optim = torch.optim.Adam(model.parameters(), lr=lr)
            for _ in tqdm(range(updates), desc=f"model {k + 1}/{len(seeds)} ({cfg.dynamics.model})", unit="update"):
                dynamics_update(cfg, sequences, relabeler, loss, optim, model)
            models.append(model.eval())
        return models


@contextlib.contextmanager
def run_buffer(cfg: DictConfig, state: dict, run_dir: Path):
    """The run's replay buffer, loaded from a scratch copy (the run's files are only read; the copy is removed on
    exit). ``SystemExit`` names a buffer whose length is not the checkpoint's."""
    scratch = Path(tempfile.mkdtemp(prefix="ensemble_gate."))
    try:
        shutil.copytree(run_dir / "buffer", scratch / "buffer")
        sequences, _ = make_replay_buffer(cfg, scratch)
        sequences.loads(scratch / "buffer")
        if len(sequences) != state["buffer_len"]:
            raise SystemExit(f"{run_dir / 'buffer'}: holds {len(sequences)} transitions, the checkpoint "
                             f"{state['buffer_len']}: the run did not end cleanly; resume it first")
        yield sequences
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def nerf_dy_model(cfg: DictConfig, state: dict, checkpoint: Path, encoder, renderer, env):
    """NeRF-dy's MLP ensemble (``dynamics.model=ensemble`` with the run's ``dynamics.ensemble`` settings and action
    encoding) on the run's embeddings: loaded from ``<run>/imagined_ranking/ensemble.pt``, or trained by
    :func:`train_on_run_buffer` (seed ``seed + 1``) and saved there. In eval mode."""
    cfg = OmegaConf.merge(cfg, {"dynamics": {"model": "ensemble"}})
    saved = Path(checkpoint).parent / "imagined_ranking" / "ensemble.pt"
    if saved.exists():
        model = make_world_model(cfg, encoder, env)
        model.load_state_dict(torch.load(saved, weights_only=True))
        return model.eval()
    with torch.enable_grad():
        (model,) = train_on_run_buffer(cfg, state, Path(checkpoint).parent, encoder, renderer, env, [cfg.seed + 1])
    saved.parent.mkdir(exist_ok=True)
    torch.save(model.state_dict(), saved)
    return model
