"""The training batch sampler: reproducible, exactly resumable, DDP-sharded, worker-count independent."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from tp_plugin.train.sampling import SampleRequest, TrainBatchSampler, seed_worker


def epoch_batches(sampler: TrainBatchSampler, epoch: int) -> list[list[SampleRequest]]:
    sampler.set_epoch(epoch)
    return list(sampler)


def test_same_seed_same_batches_and_k() -> None:
    a = TrainBatchSampler(50, 4, seed=3, k_range=(1, 5))
    b = TrainBatchSampler(50, 4, seed=3, k_range=(1, 5))
    assert epoch_batches(a, 2) == epoch_batches(b, 2)
    assert epoch_batches(a, 2) != epoch_batches(a, 3)
    assert epoch_batches(a, 0) != epoch_batches(TrainBatchSampler(50, 4, seed=4, k_range=(1, 5)), 0)
    batches = epoch_batches(a, 1)
    assert len(batches) == len(a) == 12 and all(len(batch) == 4 for batch in batches)
    assert len({r.index for batch in batches for r in batch}) == 48
    assert all(len({r.num_past for r in batch}) == 1 for batch in batches)
    seeds = [r.seed for batch in batches for r in batch]
    assert len(set(seeds)) == len(seeds) and all(0 <= s < 2**63 for s in seeds)


def test_k_stays_in_range_and_covers_it() -> None:
    sampler = TrainBatchSampler(400, 2, seed=0, k_range=(2, 4))
    ks = {batch[0].num_past for epoch in range(2) for batch in epoch_batches(sampler, epoch)}
    assert ks == {2, 3, 4}
    fixed = TrainBatchSampler(20, 5, seed=0, k_range=(0, 0))
    assert {r.num_past for batch in fixed for r in batch} == {0}


def test_set_start_yields_the_tail_of_the_epoch() -> None:
    sampler = TrainBatchSampler(37, 3, seed=7, k_range=(1, 3))
    full = epoch_batches(sampler, 4)
    sampler.set_start(5)
    assert list(sampler) == full[5:]
    sampler.set_epoch(4)  # the same epoch keeps the start
    assert list(sampler) == full[5:]
    sampler.set_epoch(5)  # a new epoch starts from its beginning
    assert sampler.start == 0 and len(list(sampler)) == len(sampler)
    sampler.set_epoch(4)
    sampler.set_start(len(sampler))
    assert list(sampler) == []


def test_state_dict_resumes_exactly() -> None:
    sampler = TrainBatchSampler(40, 4, seed=1, k_range=(1, 4))
    full = epoch_batches(sampler, 2)
    it = iter(sampler)
    for _ in range(3):
        next(it)
    state = sampler.state_dict()
    assert (state["epoch"], state["position"]) == (2, 3)
    resumed = TrainBatchSampler(40, 4, seed=1, k_range=(1, 4))
    resumed.load_state_dict(state)
    resumed.set_epoch(2)
    assert list(resumed) == full[3:]
    resumed.load_state_dict(sampler.state_dict(consumed=1))  # the trainer's step count wins
    assert list(resumed) == full[1:]
    resumed.load_state_dict({"epoch": 2, "position": 9})
    assert list(resumed) == full[9:]
    with pytest.raises(ValueError, match="batch_size"):
        TrainBatchSampler(40, 5, seed=1, k_range=(1, 4)).load_state_dict(state)
    with pytest.raises(ValueError, match="position"):
        resumed.load_state_dict({"epoch": 1})


@pytest.mark.parametrize("drop_last", [True, False])
def test_two_ranks_partition_the_epoch_and_share_k(drop_last: bool) -> None:
    ranks = [TrainBatchSampler(23, 3, seed=5, k_range=(1, 6), rank=r, world_size=2, drop_last=drop_last)
             for r in range(2)]
    assert len(ranks[0]) == len(ranks[1])
    b0, b1 = epoch_batches(ranks[0], 3), epoch_batches(ranks[1], 3)
    i0 = [r.index for batch in b0 for r in batch]
    i1 = [r.index for batch in b1 for r in batch]
    for x, y in zip(b0, b1, strict=True):
        assert x[0].num_past == y[0].num_past
    if drop_last:
        assert not set(i0) & set(i1) and len(i0) == len(i1) == 9  # 11 per rank, 3 full batches of 3
    else:  # DistributedSampler pads 23 to 24 by repeating one index, and the last batch is partial
        assert len(set(i0) | set(i1)) == 23 and len(i0) + len(i1) == 24 and len(b0[-1]) == 3 and len(b0) == 4
    seeds = [r.seed for batch in b0 + b1 for r in batch]
    assert len(set(seeds)) == len(seeds)
    single = TrainBatchSampler(23, 3, seed=5, rank=0, world_size=1, drop_last=False)
    assert len(single) == 8 and len(epoch_batches(single, 0)[-1]) == 2


class _Draws(Dataset):
    """Returns a number drawn from the sample's own generator: what augmentation would do."""

    def __len__(self) -> int:
        return 64

    def __getitem__(self, request: SampleRequest) -> tuple[int, int, float]:
        rng = np.random.default_rng(request.seed)
        return request.index, request.num_past, float(rng.random())


def _collate(batch: list[tuple[int, int, float]]) -> list[tuple[int, int, float]]:
    return batch


def _load(num_workers: int) -> list:
    sampler = TrainBatchSampler(64, 8, seed=2, k_range=(1, 3))
    sampler.set_epoch(1)
    loader = DataLoader(_Draws(), batch_sampler=sampler, num_workers=num_workers, collate_fn=_collate,
                        worker_init_fn=seed_worker, generator=torch.Generator().manual_seed(0))
    return list(loader)


def test_results_do_not_depend_on_the_number_of_workers() -> None:
    assert _load(0) == _load(2)


def test_seed_worker_seeds_every_generator() -> None:
    torch.manual_seed(1234)
    seed_worker(0)
    a = (np.random.random(), torch.rand(1).item())
    torch.manual_seed(1234)
    seed_worker(0)
    assert (np.random.random(), torch.rand(1).item()) == a


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="k_min <= k_max"):
        TrainBatchSampler(10, 2, seed=0, k_range=(3, 1))
    with pytest.raises(ValueError, match="rank"):
        TrainBatchSampler(10, 2, seed=0, rank=2, world_size=2)
    with pytest.raises(ValueError, match="no full batch"):
        TrainBatchSampler(10, 8, seed=0, world_size=2)
    with pytest.raises(ValueError, match="batch_size"):
        TrainBatchSampler(10, 0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        TrainBatchSampler(10, 2, seed=True)
    with pytest.raises(ValueError, match="start batch"):
        TrainBatchSampler(10, 2, seed=0).set_start(6)
