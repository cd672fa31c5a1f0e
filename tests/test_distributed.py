"""Data-parallel training over 2 CPU ranks (gloo): the parameters after K updates equal one process's.

Each rank is a real process (``torch.multiprocessing.spawn``) joined through the same environment
variables ``torchrun`` sets, so :meth:`DistributedContext.from_environment` is the path under test.

* For a loss without random draws (the NeRF-dy ensemble's), 2 ranks on halves of the global batch must give
  the parameters of one process stepping on the whole batch.
* The NeRF and RSSM losses draw inside (rays, stratified samples, categorical latents): 2 ranks must give
  the parameters of one process that steps on the same global batch as the mean of the same two halves'
  losses with the same draws (what a global-batch step means when the draws are per sample).

Tolerance: 1e-6 absolute on every parameter after K plain SGD steps (float32 sums in another order give
about 1e-8). SGD, not the recipe's Adam: Adam's step hardly depends on the gradient's scale, so ranks that
summed instead of averaged would pass, and it turns rounding in near-zero gradients into 1e-5 differences.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from tensordict import TensorDict

from deformnet_rl.cameras import intrinsics_from_fov, look_at
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.distributed import DistributedContext
from deformnet_rl.latent_dynamics import LatentDynamicsEnsemble, LatentDynamicsLoss
from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
from deformnet_rl.objectives import DeformNetDynamicsLoss, NeRFLoss
from deformnet_rl.world_model import DeformNetWorldModel

WORLD, STEPS, TOL = 2, 3, 1e-6


def _loss_and_batch(kind: str):
    """A freshly initialised loss module (same weights in every process) and a global batch of 4."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(123)
    if kind == "ensemble":
        loss = LatentDynamicsLoss(LatentDynamicsEnsemble(embedding_dim=6, action_dim=2, members=3, hidden_dim=16))
    elif kind == "rssm":
        loss = DeformNetDynamicsLoss(DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
                                                         num_categoricals=4, num_classes=4))
    else:
        encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), deformation_dim=8, appearance_dim=4)
        field = ConditionalNeRF(hidden_dim=16, feature_dim=16, color_hidden_dim=8, num_density_layers=2,
                                deformation_dim=8, appearance_dim=4)
        loss = NeRFLoss(encoder, NeRFRenderer(field, num_samples=8), num_rays=32)
        eyes = torch.tensor([[0.6, 0.0, 0.2], [-0.6, 0.0, 0.2]])
        return loss, TensorDict(
            point_cloud=torch.rand(4, 100, 6, generator=g) * 0.1,
            rgb=torch.randint(0, 256, (4, 2, 8, 8, 3), dtype=torch.uint8, generator=g),
            intrinsics=intrinsics_from_fov(0.8, 8, 8).expand(4, 2, 3, 3),
            extrinsics=look_at(eyes, torch.zeros(2, 3)).expand(4, 2, 4, 4),
            batch_size=[4],
        )
    return loss, TensorDict({
        "embedding": torch.randn(4, 3, 6, generator=g), "action": torch.rand(4, 3, 2, generator=g) * 2 - 1,
        "goal_embedding": torch.randn(4, 3, 6, generator=g),
        "next": {"embedding": torch.randn(4, 3, 6, generator=g), "reward": -torch.rand(4, 3, 1, generator=g)},
    }, [4, 3])


def _total(losses) -> torch.Tensor:
    return sum(v for k, v in losses.items() if k.startswith("loss_"))


def _rank(rank: int, port: int, kind: str, out_dir: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    ctx = DistributedContext.from_environment("cpu", timeout_s=120)
    try:
        loss, batch = _loss_and_batch(kind)
        model = ctx.wrap(loss)
        optim = torch.optim.SGD(loss.parameters(), lr=0.1)
        share = ctx.local_batch_size(batch.shape[0], "batch")
        local = batch[rank * share:(rank + 1) * share]
        for step in range(STEPS):
            torch.manual_seed(1000 * step + rank)  # this rank's draws at this step
            optim.zero_grad()
            _total(model(local)).backward()
            optim.step()
        torch.save({k: v.detach().clone() for k, v in loss.state_dict().items()}, f"{out_dir}/rank{rank}.pt")
        ctx.check_in_sync(loss)  # equal: passes
        if rank == 1:
            with torch.no_grad():
                next(loss.parameters()).add_(1e-6)  # one rank steps on its own
        try:
            ctx.check_in_sync(loss, what="loss parameters")
        except RuntimeError as err:
            (Path(out_dir) / f"rank{rank}.err").write_text(str(err))
        del model  # the DDP reducer goes before the group it belongs to (freed after it, it could hang)
    finally:
        ctx.close()


def _one_process(kind: str, split: bool) -> dict:
    """One process on the global batch: the mean of the halves' losses with the ranks' draws (``split``) or
    the loss of the whole batch at once."""
    loss, batch = _loss_and_batch(kind)
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    share = batch.shape[0] // WORLD
    for step in range(STEPS):
        optim.zero_grad()
        if split:
            for rank in range(WORLD):
                torch.manual_seed(1000 * step + rank)
                (_total(loss(batch[rank * share:(rank + 1) * share])) / WORLD).backward()
        else:
            _total(loss(batch)).backward()
        optim.step()
    return loss.state_dict()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("kind", ["ensemble", "rssm", "nerf"])
def test_two_ranks_step_like_one_process_on_the_global_batch(kind, tmp_path):
    mp.spawn(_rank, args=(_free_port(), kind, str(tmp_path)), nprocs=WORLD, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(WORLD)]
    references = [_one_process(kind, split=True)]
    if kind == "ensemble":  # no draws: the halves' mean is the whole batch's loss
        references.append(_one_process(kind, split=False))
    initial = _loss_and_batch(kind)[0].state_dict()
    for name, value in ranks[0].items():
        assert torch.equal(value, ranks[1][name]), f"{kind}: {name} differs between the ranks"
        for ref in references:
            assert torch.allclose(value, ref[name], atol=TOL, rtol=0), \
                f"{kind}: {name} off by {float((value - ref[name]).abs().max()):.2e} from one process"
    for r in range(WORLD):  # both ranks see the drift of rank 1
        assert (tmp_path / f"rank{r}.err").read_text() == "the loss parameters of rank(s) [1] differ from rank 0's"
    moved = [n for n, v in ranks[0].items() if v.is_floating_point() and not torch.equal(v, initial[n])]
    assert len(moved) > 0.5 * len(ranks[0]), f"{kind}: only {len(moved)} parameters changed in {STEPS} steps"


def test_a_single_process_context_changes_nothing():
    ctx = DistributedContext.from_environment("cpu") if "WORLD_SIZE" not in os.environ else DistributedContext()
    layer = torch.nn.Linear(2, 2)
    assert ctx.wrap(layer) is layer and ctx.is_main and not ctx.enabled
    assert ctx.broadcast({"a": 1}) == {"a": 1}
    ctx.barrier()


def test_a_global_batch_that_does_not_divide_among_the_ranks_is_an_error():
    with pytest.raises(ValueError, match="dynamics.batch_size=15.*multiple of 2"):
        DistributedContext(world_size=2, rank=1).local_batch_size(15, "dynamics.batch_size")


def test_world_size_without_the_rest_of_torchrun_environment_is_an_error(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    for key in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(RuntimeError, match="start the ranks with torchrun"):
        DistributedContext.from_environment("cpu")


def _torchrun(tmp_path, *extra, timeout=300):
    from test_recipe import TINY

    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
           "-m", "deformnet_recipes.cli", "train", *TINY, f"output_dir={tmp_path}", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "HYDRA_FULL_ERROR": "1"})


def test_the_recipe_under_torchrun_trains_on_two_ranks_and_rank_0_alone_writes(tmp_path):
    done = _torchrun(tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    # the global schedule, once: 3 random + 1 MPC trajectory, 6 + 6 updates per round over 2 rounds
    assert state["progress"]["collected"] == 4 and state["buffer_len"] == 4 * 3
    assert state["progress"]["rep_updates"] == 12 and state["progress"]["dyn_updates"] == 12
    assert (tmp_path / "metrics.json").exists()
    rank1 = tmp_path / "ranks" / "1"
    assert rank1.is_dir() and not list(rank1.glob("*.json")) and not list(rank1.glob("*.pt"))
    assert done.stdout.count("synthetic_poke (cpu preset)") == 1  # one results table, from rank 0


def test_fewer_trajectories_than_ranks_is_an_error_under_torchrun(tmp_path):
    # (a global batch that does not divide among the ranks: test_a_global_batch_that_does_not_divide...)
    done = _torchrun(tmp_path, "collect.random_trajectories=1", "collect.rounds=0")
    assert done.returncode != 0
    assert "2 ranks but the buffer holds 1 trajectories" in done.stderr + done.stdout


# rank 0 alone measures the diagnostics: the held-out rho below is patched there, the same sequence as
# tests/test_recipe.py's single-process run of representation.rounds=best
_PATCHED_RHO = """
import sys
from deformnet_recipes.deformnet import deformnet
from deformnet_recipes.cli import main

real, rhos = deformnet.measure_rungs, iter([0.5, 0.7, 0.6, 0.1])

def measure(*args, **kwargs):
    rung = real(*args, **kwargs)
    rung["encoder/embedding_cd_spearman"] = next(rhos)
    return rung

deformnet.measure_rungs = measure
sys.exit(main(sys.argv[1:]))
"""


def test_representation_rounds_best_under_torchrun_restores_the_best_round_on_every_rank(tmp_path):
    """Rank 0 measures rho (0.5, 0.7, then 0.6: worse than round 1); both ranks go back to round 1's encoder and
    NeRF and re-fit the dynamics together. The recipe checks after each round that the ranks' models are
    bit-for-bit equal, so a rank that kept its own weights, or skipped the re-fit, fails the run."""
    from test_recipe import TINY

    script = tmp_path / "patched_train.py"
    script.write_text(_PATCHED_RHO)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", str(script),
           "train", *TINY, f"output_dir={run}", "representation.rounds=best", "collect.rounds=2",
           "evaluation.episodes=1", "evaluation.compare_random=false", "evaluation.compare_oracle=false",
           "diagnostics.planner_episodes=0"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    state = load_checkpoint(run / "checkpoint.pt")
    progress = state["progress"]
    assert progress["round"] == 3 and progress["rep_frozen_at"] == 1
    assert progress["rep_best"] == {"round": 1, "rho": 0.7, "rep_updates": 12}
    assert progress["rep_updates"] == 12 and progress["dyn_updates"] == 3 * 6 + 6 and progress["dyn_refit"] == 6
    assert [r["representation/round"] for r in state["diagnostics"]] == [0.0, 1.0, 1.0]
    assert done.stdout.count("back to round 1's encoder and NeRF") == 1  # printed by rank 0 alone
