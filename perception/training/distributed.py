"""Data-parallel detector training over the processes ``torchrun`` starts.

``torchrun --nproc-per-node N -m perception.training.train ...`` (on several machines, with ``--nnodes`` and torchrun's
rendezvous flags) sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; :func:`process_group` joins
the run from them (``env://``; gloo on CPU, nccl on CUDA with each process on GPU LOCAL_RANK). Each step takes
``world_size x batch_size`` samples of the epoch's order, every rank its slice (:meth:`Ranks.shard`), and the
ranks together compute the step one process computes on the whole batch, up to float rounding:

- each loss term is divided by the global batch's count (positive anchors, reconstructed elements:
  :meth:`Ranks.total`), so a rank's loss is its share of the one-process loss, and the gradients are summed
  over the ranks (:meth:`Ranks.sync_gradients`);
- batch norms that train normalise with the global batch's statistics (:class:`SyncBatchNorm`).

Why not ``DistributedDataParallel``: it syncs the gradients of a ``forward`` call, and the detector trains
through ``loss`` / ``loss_from_stages``; it averages where the per-positive normalisation needs sums; and a
parameter some rank's batch does not reach (a fusion when a rank draws only lone egos, the compressor then)
needs ``find_unused_parameters`` and then gets a zero gradient where one process has none, which Adam's weight
decay would still move. One all_reduce of the gradients after backward gives one process's semantics, and
the frozen backbone and cached stages need nothing more (frozen parameters are not trained, so not synced).
Why not ``torch.nn.SyncBatchNorm``: it refuses CPU tensors, so gloo runs could not use it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

__all__ = ["Ranks", "SyncBatchNorm", "process_group", "synchronise_batchnorm", "norm_outputs", "backward_anchor"]


@dataclass(frozen=True)
class Ranks:
    """This process's ``rank`` among the ``world_size`` processes of a run; alone (world_size 1) every method
    is the identity and no collective runs."""

    rank: int = 0
    world_size: int = 1

    @classmethod
    def current(cls) -> Ranks:
        """The default process group's place (:func:`process_group`), or a lone process's."""
        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size())
        return cls()

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes files and logs."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def shard(self, batch: np.ndarray) -> list[int]:
        """This rank's part of a global batch: consecutive samples, the parts' sizes differing by one at most."""
        return np.array_split(np.asarray(batch), self.world_size)[self.rank].tolist()

    def total(self, count: torch.Tensor) -> torch.Tensor:
        """``count`` summed over the ranks (a new tensor): the global batch's count a loss term divides by."""
        count = count.detach().clone()
        dist.all_reduce(count)
        return count

    def summed(self, values: dict[str, torch.Tensor]) -> dict[str, float]:
        """Scalar tensors summed over the ranks in one all_reduce: each rank's share of a loss -> the global loss."""
        stacked = torch.stack([value.detach() for value in values.values()])
        if self.distributed:
            dist.all_reduce(stacked)
        return dict(zip(values, stacked.tolist(), strict=True))

    def sync_gradients(self, parameters: Sequence[torch.Tensor]) -> None:
        """Sum the parameters' gradients over the ranks in one all_reduce; one that no rank's loss reached keeps
        grad None, as in one process (where Adam then leaves it as it is, weight decay included)."""
        if not self.distributed or not parameters:
            return
        reached = torch.tensor([p.grad is not None for p in parameters], dtype=parameters[0].dtype,
                               device=parameters[0].device)
        flat = torch.cat([p.new_zeros(p.numel()) if p.grad is None else p.grad.reshape(-1) for p in parameters]
                         + [reached])
        dist.all_reduce(flat)
        *grads, reached = flat.split([p.numel() for p in parameters] + [len(parameters)])
        for parameter, grad, hit in zip(parameters, grads, reached.tolist(), strict=True):
            parameter.grad = grad.view_as(parameter) if hit else None

    def broadcast(self, value: Any) -> Any:
        """Rank 0's ``value`` (picklable) on every rank."""
        if not self.distributed:
            return value
        box = [value]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def gather(self, value: Any) -> list:
        """Every rank's ``value`` (picklable), by rank."""
        if not self.distributed:
            return [value]
        values = [None] * self.world_size
        dist.all_gather_object(values, value)
        return values

    @contextlib.contextmanager
    def main_first(self) -> Iterator[None]:
        """Run the block on rank 0, then on the others (which find what it wrote: a stage cache, say)."""
        if self.distributed and not self.main:
            dist.barrier()
        yield
        if self.distributed and self.main:
            dist.barrier()


@contextlib.contextmanager
def process_group(device: str) -> Iterator[Ranks]:
    """Join the run torchrun started when WORLD_SIZE > 1 (``env://``: nccl for a CUDA ``device``, this process
    on GPU LOCAL_RANK; gloo otherwise) and leave it at the end; a lone process joins nothing."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        yield Ranks()
        return
    cuda = torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
    dist.init_process_group("nccl" if cuda else "gloo", init_method="env://")
    try:
        yield Ranks.current()
    finally:
        dist.destroy_process_group()


class _Summed(torch.autograd.Function):
    """all_reduce (sum) that autograd sees through: each rank's input gets the sum of every rank's output
    gradient, the gradient of the ranks' summed losses."""

    @staticmethod
    def forward(ctx, tensor: torch.Tensor) -> torch.Tensor:
        tensor = tensor.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(tensor)
        return tensor

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return _Summed.apply(grad)


class SyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm that, training in a process group of several ranks, normalises with the statistics of all
    the ranks' batches together (those of the one-process batch) and moves its running statistics by them;
    otherwise plain batch norm. It holds the tensors of the layer it replaces (:func:`synchronise_batchnorm`),
    so checkpoints do not change. Its backward all-reduces too: see :func:`backward_anchor`."""

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(input)
        self._check_input_dim(input)
        shape, dims = (1, -1) + (1,) * (input.dim() - 2), [0, *range(2, input.dim())]
        sums = _Summed.apply(torch.cat([input.sum(dims), input.new_tensor([input.numel() / input.shape[1]])]))
        count = sums[-1].detach()
        if count <= 1:
            raise ValueError(f"expected more than 1 value per channel when training, got {int(count)}")
        mean = sums[:-1] / count
        centred = input - mean.view(shape)
        var = _Summed.apply((centred * centred).sum(dims)) / count
        if self.track_running_stats:
            self._track(mean.detach(), var.detach() * (count / (count - 1)))
        out = centred * torch.rsqrt(var + self.eps).view(shape)
        return out * self.weight.view(shape) + self.bias.view(shape) if self.affine else out

    @torch.no_grad()
    def _track(self, mean: torch.Tensor, unbiased_var: torch.Tensor) -> None:
        """Move the running statistics as :func:`torch.nn.functional.batch_norm` does."""
        self.num_batches_tracked.add_(1)
        factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        self.running_mean.lerp_(mean, factor)
        self.running_var.lerp_(unbiased_var, factor)


def synchronise_batchnorm(module: nn.Module) -> nn.Module:
    """``module`` with every batch norm in it replaced, in place, by a :class:`SyncBatchNorm` holding the same
    parameters, buffers and mode."""
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm) and not isinstance(child, SyncBatchNorm):
            norm = SyncBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                                 child.track_running_stats)
            norm.weight, norm.bias = child.weight, child.bias
            norm.running_mean, norm.running_var = child.running_mean, child.running_var
            norm.num_batches_tracked = child.num_batches_tracked
            setattr(module, name, norm.train(child.training))
        else:
            synchronise_batchnorm(child)
    return module


@contextlib.contextmanager
def norm_outputs(model: nn.Module) -> Iterator[list[torch.Tensor]]:
    """While inside, the outputs of ``model``'s training :class:`SyncBatchNorm` layers (whose backward
    all-reduces), in call order: the same on every rank, since their forward all-reduces too."""
    outputs: list[torch.Tensor] = []

    def keep(module: nn.Module, _inputs, output: torch.Tensor) -> None:
        if module.training:
            outputs.append(output)

    hooks = [m.register_forward_hook(keep) for m in model.modules() if isinstance(m, SyncBatchNorm)]
    try:
        yield outputs
    finally:
        for hook in hooks:
            hook.remove()


def backward_anchor(loss: torch.Tensor, outputs: Sequence[torch.Tensor]) -> torch.Tensor | None:
    """Zero times the norm ``outputs`` (:func:`norm_outputs`) that another rank's loss depends on and ``loss``
    does not, or None (also for no outputs, alone). A synchronised norm all-reduces in its backward, so when one
    rank runs it all must: a rank whose batch holds only lone egos never uses its compressor's output, say.
    Added to ``loss`` the anchor changes no gradient, and every rank runs the same backward collectives."""
    if not outputs:
        return None
    used = _graph(loss.grad_fn)
    mine = torch.tensor([y.grad_fn is not None and y.grad_fn in used for y in outputs], dtype=torch.int32,
                        device=loss.device)
    anywhere = mine.clone()
    dist.all_reduce(anywhere, op=dist.ReduceOp.MAX)
    missing = [y for y, m, a in zip(outputs, mine.tolist(), anywhere.tolist(), strict=True) if a and not m]
    return sum(y.sum() for y in missing) * 0 if missing else None


def _graph(root) -> set:
    """Every autograd node ``root`` (a ``grad_fn``, or None) depends on, itself included."""
    seen, stack = set(), [root]
    while stack:
        node = stack.pop()
        if node is not None and node not in seen:
            seen.add(node)
            stack.extend(child for child, _ in node.next_functions)
    return seen
