"""Process-group plumbing for ``torchrun --nproc_per_node N rolls train ...`` (DDP).

One process per device. ``torchrun`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the
rendezvous address; without them the run is a single process and every collective here is
the identity, so the loop has no ``if distributed`` branches beyond :func:`setup`.
Backend: ``nccl`` on CUDA, ``gloo`` on CPU.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as td
from torch import nn

from ..errors import RollsError


@dataclass
class Dist:
    """This process's place in the run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    owns_group: bool = False  # this run created the process group and must destroy it

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that logs, plots and saves."""
        return self.rank == 0

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        """Sum of ``t`` over all processes (a detached copy; ``t`` itself is unchanged)."""
        t = t.detach().clone()
        if self.world > 1:
            td.all_reduce(t, op=td.ReduceOp.SUM)
        return t

    def share(self, n_local: torch.Tensor) -> torch.Tensor:
        """Rescale factor that turns a mean over this process's ``n_local`` elements into its share
        of the mean over all processes' elements: ``n_local * world / n_total``.

        DDP averages gradients over processes, so a loss term ``S_r / n_r`` (a masked mean with
        a count that differs per process) becomes, after multiplying by this factor,
        ``world * S_r / N`` and DDP's average gives exactly ``sum_r S_r / N``, the single-process
        mean over the global batch. 1 in a single process.
        """
        n_local = n_local.detach().to(torch.float64)
        total = self.sum(n_local)
        return (n_local * self.world / total.clamp_min(1.0)).to(torch.float32)

    def barrier(self) -> None:
        if self.world > 1:
            td.barrier()


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` | ``cpu`` | ``cuda`` -> the torch device of this process."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise RollsError("device: cuda requested but torch sees no CUDA device")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def setup(device_name: str) -> Dist:
    """Join the process group ``torchrun`` describes (if any) and pick this process's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    device = resolve_device(device_name, local_rank)
    if world == 1:
        return Dist(device=device)
    owns = not td.is_initialized()
    if owns:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        td.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Dist(rank=td.get_rank(), world=td.get_world_size(), local_rank=local_rank, device=device,
                owns_group=owns)


def teardown(dist: Dist) -> None:
    if dist.owns_group and td.is_initialized():
        td.destroy_process_group()


class _AllReduceSum(torch.autograd.Function):
    """Differentiable sum over processes: the gradient of a sum shared by all is the sum of
    every process's gradient."""

    @staticmethod
    def forward(ctx, t: torch.Tensor) -> torch.Tensor:
        t = t.clone()
        td.all_reduce(t, op=td.ReduceOp.SUM)
        return t

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        grad = grad.clone()
        td.all_reduce(grad, op=td.ReduceOp.SUM)
        return grad


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are taken over the global batch of all processes.

    torch's ``SyncBatchNorm`` refuses CPU tensors, and per-process statistics would make a
    2-process run differ from a single process on the same global batch. The per-channel sums
    are all-reduced with a differentiable sum (its backward sums the gradients of every
    process), in float64 so the one-pass variance ``E[x^2] - E[x]^2`` matches the
    single-process BatchNorm to float32 rounding. Same parameters and buffers as
    ``nn.BatchNorm*d``, so state dicts load either way. In eval mode it is plain BatchNorm.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or not td.is_initialized() or td.get_world_size() == 1:
            return super().forward(x)
        C = x.shape[1]
        dims = [0] + list(range(2, x.dim()))
        x64 = x.to(torch.float64)
        count = x64.new_full((1,), x.numel() // C)
        stats = _AllReduceSum.apply(torch.cat([x64.sum(dims), (x64 * x64).sum(dims), count]))
        n = stats[-1]
        mean = stats[:C] / n
        var = (stats[C:2 * C] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = var * n / (n - 1).clamp_min(1.0)
                self.running_mean.mul_(1 - m).add_(m * mean.to(self.running_mean.dtype))
                self.running_var.mul_(1 - m).add_(m * unbiased.to(self.running_var.dtype))
        shape = [1, C] + [1] * (x.dim() - 2)
        y = ((x64 - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)).to(x.dtype)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y


def sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """Make every BatchNorm of ``model`` use global-batch statistics across processes:
    torch's ``SyncBatchNorm`` on CUDA (fused kernels), :class:`GlobalBatchNorm` on CPU."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)

    def convert(module: nn.Module) -> nn.Module:
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, GlobalBatchNorm):
            new = GlobalBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                                  module.track_running_stats)
            new.load_state_dict(module.state_dict())
            new.train(module.training)
            return new.to(device)
        for name, child in module.named_children():
            module.add_module(name, convert(child))
        return module

    return convert(model)
