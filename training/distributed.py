"""Training on several processes (torch DistributedDataParallel), the same command as on one.

    torchrun --standalone --nproc-per-node 2 -m training.train --preset cpu --out runs/ddp ...

``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``; without them training runs in
one process as before. Every process draws the same global batch from the same seeded
stream (the simulation is cheap next to a training step, and so a run's data does not depend
on how many processes share it) and takes its own equal slice of the rows; DDP averages the
gradients, so a step equals the single-process step on the whole batch up to the order of
float sums. Decisions that depend on the clock (stop, decay, time-based schedules) follow
process 0's clock, so all processes stop at the same iteration; only process 0 validates,
checkpoints and exports. Backend: ``nccl`` on GPUs (one per process, ``cuda:LOCAL_RANK``),
``gloo`` on CPUs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0
    device: str = "cpu"  # where the process group's collectives take their tensors

    @property
    def main(self) -> bool:
        """The process that validates, checkpoints, exports and prints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def join(device: torch.device) -> World:
    """The world ``torchrun`` started this process in (one process without it); initialises
    the process group (``nccl`` for CUDA devices, else ``gloo``)."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return World()
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device.type == "cuda"
    world = World(int(os.environ["RANK"]), size, local, f"cuda:{local}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return world


def device_of(world: World, requested: torch.device) -> torch.device:
    """A CUDA process's own GPU (``cuda:LOCAL_RANK``); any other device as requested."""
    if world.distributed and requested.type == "cuda":
        return torch.device("cuda", world.local_rank)
    return requested


def rows(world: World, batch: int) -> slice:
    """This process's equal share of a global batch of ``batch`` rows."""
    if batch % world.size:
        raise ValueError(f"--batch-size {batch} must be a multiple of the {world.size} "
                         "processes (each takes an equal share of the rows)")
    n = batch // world.size
    return slice(world.rank * n, (world.rank + 1) * n)


def agreed_time(world: World, now: float) -> float:
    """Process 0's clock, on every process (a float64 broadcast; one process: ``now``)."""
    if not world.distributed:
        return now
    t = torch.tensor([now], dtype=torch.float64, device=world.device)
    dist.broadcast(t, src=0)
    return float(t.item())


def leave(world: World) -> None:
    if world.distributed and dist.is_initialized():
        dist.destroy_process_group()
