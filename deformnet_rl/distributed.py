"""Multi-process training on ``torch.distributed``: data-parallel updates, rank-0-only side effects.

Under ``torchrun`` (``WORLD_SIZE > 1`` in the environment) :meth:`DistributedContext.from_environment`
joins the process group (gloo on CPU, NCCL on CUDA); :meth:`~DistributedContext.wrap` puts a loss module
in :class:`torch.nn.parallel.DistributedDataParallel`, so every rank computes the loss on its share of the
global batch and the gradients are averaged before the optimizer step: the parameters stay equal on every
rank and equal those of one process stepping on the whole batch (``tests/test_distributed.py``). Without
``torchrun`` the context is a single process and every method is a no-op, so the same loop runs either way.

    torchrun --standalone --nproc-per-node=2 your_training_script.py

(the recipe's command is in the README, "Scaling out"). The recipe lets rank 0 alone collect, checkpoint, log, evaluate and write results; the other ranks read
the buffer rank 0 wrote (:meth:`~DistributedContext.barrier` between the two) and only train.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["DistributedContext"]


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands among the ranks of a ``torchrun`` job (``world_size == 1``: alone).

    Examples:
        >>> ctx = DistributedContext()          # one process: nothing to join
        >>> ctx.is_main, ctx.local_batch_size(16, "dynamics.batch_size")
        (True, 16)
        >>> import torch
        >>> ctx.wrap(torch.nn.Linear(2, 2)).__class__.__name__   # unwrapped when alone
        'Linear'
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @classmethod
    def from_environment(cls, device: str = "cpu", timeout_s: float = 7200.0) -> DistributedContext:
        """Join the process group ``torchrun`` set up (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
        ``MASTER_ADDR``/``MASTER_PORT`` in the environment); a single process when ``WORLD_SIZE`` is unset or 1.

        Args:
            device: the models' device; ``cuda`` becomes ``cuda:<LOCAL_RANK>`` (one GPU per rank, NCCL),
                anything else uses gloo.
            timeout_s: how long a collective (a rank waiting at a barrier while rank 0 collects or
                evaluates) may wait before it fails with an error.
        """
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls(device=device)
        missing = [k for k in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
        if missing:
            raise RuntimeError(f"WORLD_SIZE={world} but {missing} are not set: start the ranks with torchrun "
                               "(torchrun --standalone --nproc-per-node=N ...)")
        rank, local_rank = int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"])
        cuda = torch.device(device).type == "cuda"
        if cuda:
            if torch.cuda.device_count() <= local_rank:
                raise RuntimeError(f"rank {rank}: device={device} but this machine has {torch.cuda.device_count()} "
                                   f"CUDA device(s) for LOCAL_RANK={local_rank}")
            device = f"cuda:{local_rank}"
            torch.cuda.set_device(local_rank)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if cuda else "gloo", timeout=timedelta(seconds=float(timeout_s)))
        return cls(rank=rank, world_size=world, local_rank=local_rank, device=device)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that collects, checkpoints, logs and writes results."""
        return self.rank == 0

    def wrap(self, module: nn.Module) -> nn.Module:
        """``module`` in ``DistributedDataParallel`` (its parameters broadcast from rank 0 now, gradients
        averaged over the ranks at every backward); ``module`` itself when alone."""
        if not self.enabled:
            return module
        device_ids = [self.local_rank] if torch.device(self.device).type == "cuda" else None
        return nn.parallel.DistributedDataParallel(module, device_ids=device_ids)

    def local_batch_size(self, global_batch: int, name: str) -> int:
        """This rank's share of a global batch of ``global_batch`` (config key ``name``, for the error)."""
        if global_batch % self.world_size:
            raise ValueError(f"{name}={global_batch} is the global batch and must divide among the "
                             f"{self.world_size} ranks; use a multiple of {self.world_size}")
        return global_batch // self.world_size

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank (any picklable object; what the others pass is ignored)."""
        if not self.enabled:
            return obj
        box = [obj if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def check_in_sync(self, *modules: nn.Module, what: str = "parameters") -> None:
        """Raise if the ranks' ``modules`` (parameters and buffers) are not bit-for-bit equal: DDP keeps
        them so, unless a rank stepped on its own (a missed collective, a rank-local update)."""
        if not self.enabled:
            return
        digest = hashlib.sha256()
        for module in modules:
            for name, value in module.state_dict().items():
                digest.update(name.encode())
                digest.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
        digests: list[str | None] = [None] * self.world_size
        dist.all_gather_object(digests, digest.hexdigest())
        differ = [r for r, d in enumerate(digests) if d != digests[0]]
        if differ:
            raise RuntimeError(f"the {what} of rank(s) {differ} differ from rank 0's")

    def close(self) -> None:
        """Leave the group together: a barrier (every rank waits, up to ``timeout_s``, for the slowest),
        then ``destroy_process_group``. Drop the :meth:`wrap` ped modules first: a DDP reducer freed after
        its group was destroyed hung its process at exit at times (gloo, 2 CPU ranks)."""
        if self.enabled and dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()
