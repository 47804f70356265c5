"""Where a run executes: the device, mixed precision and the DistributedDataParallel group.

Under ``torchrun`` (WORLD_SIZE > 1) :func:`init_distributed` joins the process group (gloo on
the CPU, nccl on GPUs); :class:`Dist` is this process's place in it and the few collective
operations the trainer needs, each a no-op in a single process.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch

from cnsdata.errors import UserError

from ..recipe import TrainRecipe


@dataclass
class Dist:
    """This process's rank among ``world_size`` (1: no process group) and its local GPU."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs and starts collectors."""
        return self.rank == 0

    def mean_(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` averaged over the ranks, in place."""
        if self.world_size > 1:
            import torch.distributed as tdist

            tdist.all_reduce(t)
            t /= self.world_size
        return t

    def main_decides(self, flag: bool) -> bool:
        """Rank 0's ``flag``, on every rank (so all stop at the same step)."""
        if self.world_size == 1:
            return flag
        import torch.distributed as tdist

        t = torch.tensor([1.0 if flag else 0.0])
        tdist.broadcast(t, 0)
        return bool(t.item())

    def barrier(self) -> None:
        if self.world_size > 1:
            import torch.distributed as tdist

            tdist.barrier()


def init_distributed(device: torch.device) -> Dist:
    """Join the process group ``torchrun`` describes (WORLD_SIZE, LOCAL_RANK), if any."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as tdist

    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(tdist.get_rank(), tdist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(recipe: TrainRecipe) -> torch.device:
    """``train.device``: "cuda" (this rank's LOCAL_RANK GPU; a UserError without one), "cpu",
    or "auto" (CUDA when available)."""
    want = recipe.train.device
    if want == "cuda" or (want == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise UserError("train.device = 'cuda' but no CUDA device is available")
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def autocast_for(recipe: TrainRecipe, device: torch.device):
    """The context of ``train.amp`` on ``device``: none ("off"), bf16 or fp16 autocast; fp16
    off CUDA is a UserError."""
    amp = recipe.train.amp
    if amp == "off":
        return contextlib.nullcontext()
    if amp == "fp16" and device.type != "cuda":
        raise UserError("train.amp = 'fp16' needs a CUDA device (use 'bf16' on the CPU)")
    return torch.autocast(device.type, dtype=torch.bfloat16 if amp == "bf16" else torch.float16)
