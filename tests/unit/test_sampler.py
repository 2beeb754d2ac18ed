"""The resumable training shuffle: orders and rotation draws depend only on (seed, epoch, position), and a loader
restored from its state_dict continues with exactly the batches an uninterrupted one would have given."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from mtpp.data.augment import rotation_angle
from mtpp.data.sampler import ResumableDataLoader, ResumableShuffleSampler


class Toy(Dataset):
    """Item = (row, rotation angle) of a `(position, draw)` index, like SampleDataset with rotate_aug."""

    def __init__(self, n: int):
        self.rows = np.arange(100, 100 + n)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):
        pos, draw = i
        return torch.tensor([float(self.rows[pos]), rotation_angle(draw)], dtype=torch.float64)


def loader(n=37, seed=3, num_workers=0, batch_size=4) -> ResumableDataLoader:
    ds = Toy(n)
    return ResumableDataLoader(
        ds, sampler=ResumableShuffleSampler(len(ds), seed), batch_size=batch_size, num_workers=num_workers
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
    assert state == {"epoch": epoch, "batches": k}
    del it

    b = loader(num_workers=num_workers)  # a fresh process would build a fresh loader
    b.load_state_dict(state)
    b.sampler.set_epoch(epoch)  # Lightning sets the epoch again before iterating; the skip stays
    rest = list(b)
    got = first + rest
    assert len(got) == len(full)
    assert all(torch.equal(x, y) for x, y in zip(got, full))  # same rows and same rotation angles
    assert b.state_dict() == {"epoch": epoch, "batches": 10}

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
