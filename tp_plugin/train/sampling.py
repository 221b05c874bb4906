"""The training batch sampler: shuffled per epoch, sharded for DDP, exactly resumable mid-epoch.

Per epoch the index order is `DistributedSampler(range(num_samples), world_size, rank, shuffle=True,
seed, drop_last).set_epoch(epoch)`, cut into batches of `batch_size`. Every batch also draws one k in
[k_min, k_max], the number of past scans a TimePillars step warms up on, from a generator seeded by
(seed, epoch, batch): all ranks draw the same k for a batch, so a DDP step has one k. Every sample
carries an integer seed derived from (seed, epoch, batch, its position in the epoch's shuffled order)
for its own numpy generator, so augmentation and subsampling do not depend on the number of
DataLoader workers nor on which worker loads it.

Pass the sampler as DataLoader's `batch_sampler` and `seed_worker` as its `worker_init_fn`.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import DistributedSampler, Sampler

_K_STREAM, _SAMPLE_STREAM = 0, 1  # keep the two seed streams apart


class SampleRequest(NamedTuple):
    """One sample of a batch: the dataset index, the past scans to warm up on and its own RNG seed."""

    # a namedtuple field may shadow tuple.index; mypy reads it as overriding typeshed's tuple.index method
    index: int  # type: ignore[assignment]
    num_past: int
    seed: int


def _int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class TrainBatchSampler(Sampler[list[SampleRequest]]):
    """Batches of SampleRequests for one rank; see the module docstring."""

    def __init__(self, num_samples: int, batch_size: int, *, seed: int, k_range: tuple[int, int] = (1, 1),
                 rank: int = 0, world_size: int = 1, drop_last: bool = True) -> None:
        self.num_samples = _int(num_samples, "num_samples", 1)
        self.batch_size = _int(batch_size, "batch_size", 1)
        self.seed = _int(seed, "seed", 0)
        self.world_size = _int(world_size, "world_size", 1)
        self.rank = _int(rank, "rank", 0)
        if self.rank >= self.world_size:
            raise ValueError(f"rank must be below world_size {self.world_size}, got {rank}")
        if len(k_range) != 2:
            raise ValueError(f"k_range must be (k_min, k_max), got {k_range!r}")
        k_min, k_max = _int(k_range[0], "k_range[0]", 0), _int(k_range[1], "k_range[1]", 0)
        if k_min > k_max:
            raise ValueError(f"k_range must have k_min <= k_max, got {k_range!r}")
        self.k_range = (k_min, k_max)
        self.drop_last = bool(drop_last)
        # torch annotates the dataset as a Dataset, though the sampler only takes its len()
        self._shards: DistributedSampler[int] = DistributedSampler(
            range(self.num_samples), num_replicas=self.world_size, rank=self.rank,  # type: ignore[arg-type]
            shuffle=True, seed=self.seed, drop_last=self.drop_last)
        per_rank = self._shards.num_samples
        self._len = per_rank // self.batch_size if self.drop_last else -(-per_rank // self.batch_size)
        if self._len == 0:
            raise ValueError(f"{self.num_samples} samples over {self.world_size} ranks give no full batch "
                             f"of {self.batch_size}")
        self._epoch = 0
        self._start = 0
        self._yielded = 0

    # -- position -------------------------------------------------------------------------------
    @property
    def epoch(self) -> int:
        return self._epoch

    @property
    def start(self) -> int:
        """The batch the next iteration begins at."""
        return self._start

    def set_epoch(self, epoch: int) -> None:
        """Use epoch `epoch`'s order; a different epoch than the current one also resets the start to 0."""
        epoch = _int(epoch, "epoch", 0)
        if epoch != self._epoch:
            self._start = self._yielded = 0
        self._epoch = epoch

    def set_start(self, batch: int) -> None:
        """Skip the first `batch` batches of the current epoch (resuming mid-epoch)."""
        batch = _int(batch, "batch", 0)
        if batch > self._len:
            raise ValueError(f"start batch must be at most {self._len} (batches per epoch), got {batch}")
        self._start = self._yielded = batch

    def __len__(self) -> int:
        """Batches per full epoch (an iteration after set_start yields len - start)."""
        return self._len

    # -- drawing --------------------------------------------------------------------------------
    def batch_k(self, epoch: int, batch: int) -> int:
        """The k of batch `batch` of epoch `epoch`: the same on every rank."""
        rng = np.random.default_rng([self.seed, epoch, batch, _K_STREAM])
        return int(rng.integers(self.k_range[0], self.k_range[1] + 1))

    def _sample_seed(self, epoch: int, batch: int, position: int) -> int:
        state = np.random.SeedSequence([self.seed, epoch, batch, _SAMPLE_STREAM, position]).generate_state(1, np.uint64)
        return int(state[0] >> np.uint64(1))  # 63 bits: fits numpy, torch and python seeds

    def batches(self, epoch: int, start: int = 0) -> Iterator[list[SampleRequest]]:
        """The batches of `epoch` from batch `start` on, without touching the sampler's position."""
        self._shards.set_epoch(epoch)
        order = list(self._shards)
        for b in range(start, self._len):
            k = self.batch_k(epoch, b)
            first = b * self.batch_size
            chunk = order[first:first + self.batch_size]
            yield [SampleRequest(int(i), k, self._sample_seed(epoch, b, (first + j) * self.world_size + self.rank))
                   for j, i in enumerate(chunk)]

    def __iter__(self) -> Iterator[list[SampleRequest]]:
        self._yielded = self._start
        for b, batch in enumerate(self.batches(self._epoch, self._start), start=self._start):
            self._yielded = b + 1
            yield batch

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self, consumed: int | None = None) -> dict[str, int | list[int]]:
        """Epoch and position (batches of the epoch done), plus the layout checked on load.

        `consumed` defaults to the batches this sampler has yielded, which runs ahead of training
        under DataLoader prefetching: pass the trainer's own count of finished steps.
        """
        position = self._yielded if consumed is None else _int(consumed, "consumed", 0)
        if position > self._len:
            raise ValueError(f"consumed must be at most {self._len} (batches per epoch), got {position}")
        return {"epoch": self._epoch, "position": position, "seed": self.seed, "num_samples": self.num_samples,
                "batch_size": self.batch_size, "world_size": self.world_size, "k_range": list(self.k_range)}

    def load_state_dict(self, state: dict) -> None:
        """Resume at a saved (epoch, position); a saved layout that differs from this sampler's is an error."""
        missing = {"epoch", "position"} - set(state)
        if missing:
            raise ValueError(f"sampler state lacks {', '.join(sorted(missing))}")
        ours = self.state_dict(0)
        for name in ("seed", "num_samples", "batch_size", "world_size", "k_range"):
            if name in state and list(np.atleast_1d(state[name])) != list(np.atleast_1d(ours[name])):
                raise ValueError(f"sampler state has {name}={state[name]!r}, this sampler {ours[name]!r}")
        epoch = _int(state["epoch"], "epoch", 0)
        self._epoch = epoch
        self.set_start(state["position"])

    def __repr__(self) -> str:
        return (f"TrainBatchSampler({self.num_samples} samples, batch_size={self.batch_size}, seed={self.seed}, "
                f"k_range={self.k_range}, rank {self.rank}/{self.world_size}, epoch {self._epoch})")


def seed_worker(worker_id: int) -> None:
    """DataLoader worker_init_fn: seed python `random`, numpy's global RNG and torch from torch.initial_seed()."""
    seed = torch.initial_seed()
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
