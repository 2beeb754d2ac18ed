"""The resumable training shuffle: orders and rotation draws depend only on (seed, epoch, position), and a loader
restored from its state_dict continues with exactly the batches an uninterrupted one would have given."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from mtpp.data.augment import rotation_angle
from mtpp.data.sampler import ResumableDataLoader, ResumableShuffleSampler, ShardSampler
from mtpp.errors import ConfigError


class Toy(Dataset):
    """Item = (row, rotation angle) of a `(position, draw)` index, like SampleDataset with rotate_aug."""

    def __init__(self, n: int):
        self.rows = np.arange(100, 100 + n)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):
        pos, draw = i
        return torch.tensor([float(self.rows[pos]), rotation_angle(draw)], dtype=torch.float64)


def loader(n=37, seed=3, num_workers=0, batch_size=4, rank=0, world=1) -> ResumableDataLoader:
    ds = Toy(n)
    return ResumableDataLoader(
        ds,
        sampler=ResumableShuffleSampler(len(ds), seed, rank, world),
        batch_size=batch_size,
        num_workers=num_workers,
    )


def test_order_depends_on_seed_and_epoch_only():
    s = ResumableShuffleSampler(20, seed=5)
    s.set_epoch(1)
    a = list(s)
    torch.manual_seed(123), np.random.seed(9)  # the global RNGs play no part
    assert list(s) == a and sorted(p for p, _ in a) == list(range(20))
    s.set_epoch(2)
    assert list(s) != a
    assert list(ResumableShuffleSampler(20, seed=6)) != list(ResumableShuffleSampler(20, seed=5))


@pytest.mark.parametrize("num_workers", [0, 2])
@pytest.mark.parametrize("epoch,k", [(0, 3), (1, 0), (1, 5), (2, 9)])
def test_state_roundtrip_continues_the_uninterrupted_sequence(epoch, k, num_workers):
    ref = loader()
    ref.sampler.set_epoch(epoch)
    full = list(ref)
    assert len(full) == 10  # 37 samples in batches of 4, the last one partial

    a = loader(num_workers=num_workers)
    a.sampler.set_epoch(epoch)
    it = iter(a)
    first = [next(it) for _ in range(k)]  # workers prefetch ahead; only delivered batches count
    state = a.state_dict()
    assert state == {"epoch": epoch, "batches": k, "world": 1}
    del it

    b = loader(num_workers=num_workers)  # a fresh process would build a fresh loader
    b.load_state_dict(state)
    b.sampler.set_epoch(epoch)  # Lightning sets the epoch again before iterating; the skip stays
    rest = list(b)
    got = first + rest
    assert len(got) == len(full)
    assert all(torch.equal(x, y) for x, y in zip(got, full))  # same rows and same rotation angles
    assert b.state_dict() == {"epoch": epoch, "batches": 10, "world": 1}

    # the skip applies once: the next epoch is complete and matches a fresh loader's
    b.sampler.set_epoch(epoch + 1)
    ref.sampler.set_epoch(epoch + 1)
    assert all(torch.equal(x, y) for x, y in zip(list(b), list(ref)))


def test_skip_is_dropped_when_the_epoch_changes():
    a = loader()
    a.load_state_dict({"epoch": 1, "batches": 4})
    a.sampler.set_epoch(2)
    ref = loader()
    ref.sampler.set_epoch(2)
    assert all(torch.equal(x, y) for x, y in zip(list(a), list(ref)))


def test_sample_dataset_takes_the_draw_from_a_tuple_index(tmp_path):
    from test_samples import CFG, straight_scene

    from mtpp.data.cache import SampleCache, build_cache
    from mtpp.data.dataset import SampleDataset

    cache = SampleCache(build_cache(iter([straight_scene()]), CFG, tmp_path / "c", source={}, num_workers=1))
    ds = SampleDataset(cache, np.arange(len(cache)), rotate_aug=True)
    plain = SampleDataset(cache, np.arange(len(cache)))[1]
    a, b = ds[(1, 25)], ds[(1, 25)]  # 25 -> one 15 degree step
    assert torch.equal(a.future, b.future) and int(a.index) == int(plain.index)
    assert float(a.rotation) == pytest.approx(float(plain.rotation) - np.deg2rad(15.0))
    assert torch.equal(ds[(1, 0)].future, plain.future)
    assert SampleDataset(cache, np.arange(len(cache)), rotate_aug=False)[(1, 25)].future.equal(plain.future)


@pytest.mark.parametrize("n,world", [(37, 2), (37, 3), (36, 4), (5, 2)])
def test_ranks_share_one_permutation_and_keep_each_positions_draw(n, world):
    whole = ResumableShuffleSampler(n, seed=4)
    whole.set_epoch(2)
    draw_of = dict(whole)  # position -> its rotation draw with one process
    shares = []
    for rank in range(world):
        s = ResumableShuffleSampler(n, seed=4, rank=rank, world=world)
        s.set_epoch(2)
        shares.append(list(s))
    per_rank = -(-n // world)
    assert all(len(share) == per_rank for share in shares)  # equal batch counts on every rank (DDP needs it)
    visited = [p for share in shares for p, _ in share]
    assert sorted(set(visited)) == list(range(n))  # every sample in the epoch ...
    assert len(visited) - n == per_rank * world - n  # ... and only the padding twice
    assert all(draw == draw_of[p] for share in shares for p, draw in share)  # the same augmentation as 1 process
    # rank r takes every world-th entry of the (padded) one-process order
    order = [p for p, _ in whole]
    padded = (order * 2)[: per_rank * world]
    assert [p for p, _ in shares[1]] == padded[1::world]


@pytest.mark.parametrize("k", [0, 2, 4])
def test_a_mid_epoch_resume_is_exact_on_every_rank(k):
    for rank in range(2):
        full = list(loader(rank=rank, world=2))
        a = loader(rank=rank, world=2)
        it = iter(a)
        first = [next(it) for _ in range(k)]
        state = a.state_dict()
        assert state == {"epoch": 0, "batches": k, "world": 2}
        b = loader(rank=rank, world=2)
        b.load_state_dict(state)
        got = first + list(b)
        assert len(got) == len(full) == 5  # 19 of 37 samples per rank, in batches of 4
        assert all(torch.equal(x, y) for x, y in zip(got, full))


def test_resuming_mid_epoch_with_another_process_count_is_refused():
    state = {"epoch": 1, "batches": 3, "world": 2}
    with pytest.raises(ConfigError, match="checkpoint was taken with 2"):
        loader().load_state_dict(state)
    loader().load_state_dict({"epoch": 1, "batches": 0, "world": 2})  # at an epoch boundary: nothing to split
    old = loader(rank=1, world=2)
    with pytest.raises(ConfigError, match="taken with 1"):
        old.load_state_dict({"epoch": 1, "batches": 3})  # a state saved before data parallelism: one process


def test_shards_of_an_evaluation_split_hold_every_sample_once():
    n = 11
    shares = [list(ShardSampler(n, rank, 3)) for rank in range(3)]
    assert [len(s) for s in shares] == [4, 4, 3]  # unpadded: the last rank has fewer
    assert sorted(p for s in shares for p in s) == list(range(n))
    assert list(ShardSampler(n)) == list(range(n))


def test_lightnings_distributed_sampler_is_refused_with_the_setting_to_change():
    from torch.utils.data import DistributedSampler

    ds = Toy(8)
    with pytest.raises(ConfigError, match="use_distributed_sampler=false"):
        ResumableDataLoader(ds, sampler=DistributedSampler(ds, num_replicas=2, rank=0), batch_size=4)
