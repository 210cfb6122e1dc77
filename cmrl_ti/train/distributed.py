"""Training under ``torchrun``: one process (rank) per GPU, or several CPU processes.

rsl-rl's PPO does the distributed work itself once a process group exists: it broadcasts rank 0's weights,
averages gradients and the KL estimate over ranks, and only rank 0 logs. Its runner, however, insists on
NCCL and on ``cuda:<local_rank>``; :class:`DistributedRunner` keeps everything else of the runner and sets
up the group this module made instead (NCCL on CUDA, Gloo on the CPU), so the same path runs on two CPU
processes in a test and on N GPUs for real.

Each rank simulates ``num_envs / world_size`` environments with its own seed (``seed + 7919 * rank``); rank 0
runs the stages that are not PPO (collection, representation, export), evaluates, and writes checkpoints and
artifacts, while the other ranks wait for its results (:func:`broadcast`). On CUDA each rank sees only its own GPU
(``CUDA_VISIBLE_DEVICES`` is narrowed before CUDA starts), so Taichi and torch both use ``cuda:0`` of it.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch

#: How long a rank waits for the others at a collective: rank 0 may meanwhile collect, train the VAE and
#: LSTM, or wait for another job's lock on a shared stage.
TIMEOUT = datetime.timedelta(days=2)


@dataclass(frozen=True)
class Ranks:
    """This process's place in a ``torchrun`` job (``world_size`` 1 outside one)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> Ranks:
        """From ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK`` (torchrun); one process when unset."""
        return cls(int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0")),
                   int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def distributed(self) -> bool:
        """More than one process."""
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Rank 0, the one that writes files."""
        return self.rank == 0


def current() -> Ranks:
    """The ranks of the running job (from the process group once it exists, else the environment)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return Ranks(torch.distributed.get_world_size(), torch.distributed.get_rank(),
                     int(os.environ.get("LOCAL_RANK", "0")))
    return Ranks.from_env()


def setup(device: str) -> Ranks:
    """Under ``torchrun``, pin this rank to its GPU (``device == "cuda"``) and join the process group.

    Call before the runtime initialises CUDA. A no-op outside ``torchrun``.
    """
    ranks = Ranks.from_env()
    if not ranks.distributed:
        return ranks
    if device == "cuda":
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        ids = visible.split(",") if visible else [str(i) for i in range(ranks.local_rank + 1)]
        if ranks.local_rank >= len(ids):
            raise ValueError(f"local rank {ranks.local_rank} has no GPU (CUDA_VISIBLE_DEVICES={visible!r})")
        os.environ["CUDA_VISIBLE_DEVICES"] = ids[ranks.local_rank]
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device == "cuda" else "gloo", timeout=TIMEOUT,
                                             rank=ranks.rank, world_size=ranks.world_size)
    return ranks


def broadcast(value: Any) -> Any:
    """Rank 0's ``value`` on every rank (any picklable object)."""
    if not current().distributed:
        return value
    box = [value]
    torch.distributed.broadcast_object_list(box, src=0)
    return box[0]


def gather(value: Any) -> list[Any] | None:
    """Every rank's ``value``, in rank order, on rank 0 (None elsewhere)."""
    ranks = current()
    if not ranks.distributed:
        return [value]
    out: list[Any] | None = [None] * ranks.world_size if ranks.main else None
    torch.distributed.gather_object(value, out, dst=0)
    return out


def split_envs(num_envs: int, ranks: Ranks) -> int:
    """Environments of one rank: ``num_envs`` shared out evenly."""
    if num_envs % ranks.world_size:
        raise ValueError(f"num_envs={num_envs} does not split evenly across {ranks.world_size} ranks; "
                         f"pick a multiple of {ranks.world_size}")
    return num_envs // ranks.world_size


def runner_class():
    """rsl-rl's ``OnPolicyRunner`` joined to this module's process group (any backend, any device)."""
    from rsl_rl.runners import OnPolicyRunner

    class DistributedRunner(OnPolicyRunner):
        def _configure_multi_gpu(self) -> None:  # rsl-rl's own version hard-codes NCCL and cuda:<local_rank>
            ranks = current()
            self.gpu_world_size, self.is_distributed = ranks.world_size, ranks.distributed
            self.gpu_local_rank, self.gpu_global_rank = ranks.local_rank, ranks.rank
            self.cfg["multi_gpu"] = ({"global_rank": ranks.rank, "local_rank": ranks.local_rank,
                                      "world_size": ranks.world_size} if ranks.distributed else None)
            if ranks.distributed and not torch.distributed.is_initialized():
                raise RuntimeError("distributed training needs cmrl_ti.train.distributed.setup() first")

    return DistributedRunner
