"""One code path for 1 .. N training processes (``torchrun``, DDP, a distributed sampler).

Launched by ``torchrun`` (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` set), a
process joins the group with NCCL when it has a GPU and gloo otherwise; run as
a plain ``python`` / ``occplan`` process it is rank 0 of 1 and nothing is
initialised. Everything else (sampler, reductions, barriers, DDP wrapping)
goes through :class:`DistContext`, which degrades to no-ops for one process.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Sampler


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the job."""

    rank: int  # global rank, 0 .. world_size - 1
    world_size: int  # number of training processes
    local_rank: int  # rank on this node (selects the GPU)
    device: torch.device  # the device this process trains on
    backend: str | None  # "nccl" / "gloo" when a process group is up, else None

    @property
    def is_main(self) -> bool:
        """True on the process that logs, validates and writes files."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.backend is not None

    def barrier(self) -> None:
        if self.distributed:
            if self.backend == "nccl":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()

    def all_reduce_mean(self, values: dict[str, float]) -> dict[str, float]:
        """Mean of each scalar over all processes (identity for one process)."""
        if not self.distributed or not values:
            return dict(values)
        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t /= self.world_size
        return {k: float(v) for k, v in zip(keys, t.tolist(), strict=True)}

    def all_reduce_sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        """In-place sum over processes (used for metric accumulators' counts)."""
        if self.distributed:
            moved = tensor.to(self.device)
            dist.all_reduce(moved, op=dist.ReduceOp.SUM)
            tensor.copy_(moved.to(tensor.device))
        return tensor

    def wrap(self, module: nn.Module) -> nn.Module:
        """DistributedDataParallel around ``module`` when there are several processes."""
        if not self.distributed:
            return module
        if self.device.type == "cuda":
            return nn.parallel.DistributedDataParallel(
                module, device_ids=[self.device.index], output_device=self.device.index
            )
        return nn.parallel.DistributedDataParallel(module)


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistContext:
    """Set up this process from the ``torchrun`` environment (or as a single process).

    Args:
        device: "auto" (CUDA device ``LOCAL_RANK`` when CUDA is available, else CPU),
            "cpu" or "cuda".
        timeout_s: collective timeout [s].
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = (device == "cuda") or (device == "auto" and torch.cuda.is_available())
    if use_cuda:
        torch.cuda.set_device(local_rank)
        dev = torch.device("cuda", local_rank)
    else:
        dev = torch.device("cpu")
    backend = None
    if world_size > 1 or "TORCHELASTIC_RUN_ID" in os.environ:
        backend = "nccl" if use_cuda else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(
                backend=backend,
                timeout=datetime.timedelta(seconds=timeout_s),
                device_id=dev if use_cuda else None,
            )
    return DistContext(rank, world_size, local_rank, dev, backend)


def shutdown_distributed(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


class ResumableDistributedSampler(Sampler[int]):
    """Shards a per-epoch shuffled order over processes and can start mid-epoch.

    The order of epoch ``e`` is a permutation drawn from a generator seeded with
    ``seed + e`` (identical on every rank), padded by repetition to a multiple of
    ``world_size`` and dealt round-robin, like ``torch.utils.data.DistributedSampler``.
    ``set_epoch(e, start=k)`` skips this rank's first ``k`` indices, which is what
    an exact ``--resume`` needs.
    """

    def __init__(self, num_samples: int, rank: int, world_size: int, seed: int,
                 shuffle: bool = True) -> None:
        if num_samples < 1:
            raise ValueError("ResumableDistributedSampler: the dataset is empty")
        self.num_samples = num_samples
        self.rank = rank
        self.world_size = world_size
        self.seed = seed
        self.shuffle = shuffle
        self.epoch = 0
        self.start = 0
        self.per_rank = -(-num_samples // world_size)  # ceil

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch = epoch
        self.start = start

    def epoch_order(self) -> list[int]:
        """The whole epoch's order of sample indices, the same on every rank."""
        if self.shuffle:
            gen = torch.Generator().manual_seed(self.seed + self.epoch)
            return torch.randperm(self.num_samples, generator=gen).tolist()
        return list(range(self.num_samples))

    def indices(self) -> list[int]:
        """This rank's share of :meth:`epoch_order`: padded by repetition to a multiple of
        ``world_size``, dealt round-robin."""
        order = self.epoch_order()
        total = self.per_rank * self.world_size
        order = (order * (-(-total // len(order))))[:total]
        return order[self.rank::self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return self.per_rank - self.start


def share_counts(shares: tuple[float, ...], total: int) -> list[int]:
    """Split ``total`` draws over classes by ``shares`` (largest remainder, ties to the
    lower class index), so the counts sum to ``total`` exactly."""
    raw = [s * total for s in shares]
    counts = [int(r) for r in raw]
    by_remainder = sorted(range(len(raw)), key=lambda c: (-(raw[c] - counts[c]), c))
    for c in by_remainder[: total - sum(counts)]:
        counts[c] += 1
    return counts


class ClassBalancedSampler(ResumableDistributedSampler):
    """:class:`ResumableDistributedSampler` whose epoch draws each class a set share.

    Sample ``i`` belongs to class ``labels[i]``. An epoch still holds ``len(labels)``
    draws; class ``c`` gets ``shares[c]`` of them (:func:`share_counts`). A class's draws
    walk through a permutation of its samples, permuted anew each time it is used up, so
    a rare class is repeated and a common one subsampled (within an epoch every sample of
    a class is drawn k or k + 1 times). The epoch's draws are then shuffled, padded and
    dealt to the ranks exactly as the uniform sampler's (same generator seeding per
    epoch; only :meth:`epoch_order` differs), so ``set_epoch(e, start=k)`` resumes
    mid-epoch and the shards are disjoint.
    """

    def __init__(self, labels: list[int], shares: tuple[float, ...], rank: int,
                 world_size: int, seed: int) -> None:
        super().__init__(len(labels), rank, world_size, seed, shuffle=True)
        if any(s < 0 for s in shares) or abs(sum(shares) - 1.0) > 1e-6:
            raise ValueError(f"ClassBalancedSampler: shares {shares} must be >= 0 and sum to 1")
        members: list[list[int]] = [[] for _ in shares]
        for i, c in enumerate(labels):
            if not 0 <= c < len(shares):
                raise ValueError(f"ClassBalancedSampler: label {c} of sample {i} is not in "
                                 f"0 .. {len(shares) - 1}")
            members[c].append(i)
        empty = [c for c, s in enumerate(shares) if s > 0 and not members[c]]
        if empty:
            raise ValueError(f"ClassBalancedSampler: classes {empty} have a share but no sample")
        self.members = members
        self.counts = share_counts(tuple(shares), self.num_samples)

    def epoch_order(self) -> list[int]:
        gen = torch.Generator().manual_seed(self.seed + self.epoch)
        draws: list[int] = []
        for members, count in zip(self.members, self.counts, strict=True):
            while count > 0:
                perm = torch.randperm(len(members), generator=gen)[:count].tolist()
                draws.extend(members[j] for j in perm)
                count -= len(perm)
        return [draws[j] for j in torch.randperm(len(draws), generator=gen).tolist()]
