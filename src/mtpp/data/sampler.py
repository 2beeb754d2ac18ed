"""A seeded, resumable shuffle of the training rows, and a DataLoader whose position in an epoch can be saved.

Epoch `e` visits the positions in the order `np.random.default_rng((seed, e)).permutation(n)`, and each position
also gets a rotation draw from that same generator, so the augmentation angle of a sample depends only on
(seed, epoch, position): not on torch's global RNG, the worker it was loaded in, or how often the run was resumed.
The sampler yields `(position, draw)` tuples, which `SampleDataset.__getitem__` accepts.

`ResumableDataLoader` is stateful in Lightning's sense (`state_dict` / `load_state_dict`): Lightning stores its
state in the checkpoint (`loops.fit_loop.state_dict.combined_loader`) and loads it before iterating again when it
resumes mid-epoch, and the next iteration then skips the batches of that epoch already trained on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
from torch.utils.data import DataLoader, Sampler

DRAW_HIGH = 2**31 - 1  # draws are uniform in [0, DRAW_HIGH)


class ResumableShuffleSampler(Sampler):
    """Shuffles `n` positions per epoch from `(seed, epoch)`; yields `(position, rotation_draw)` tuples."""

    def __init__(self, n: int, seed: int = 0):
        self.n, self.seed = int(n), int(seed)
        self.epoch = 0
        self._skip = 0  # samples of `self.epoch` to skip on the next iteration (set when resuming)

    def __len__(self) -> int:
        return self.n

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning at every epoch start. A pending skip only applies to the epoch it was set for."""
        if int(epoch) != self.epoch:
            self._skip = 0
        self.epoch = int(epoch)

    def skip(self, samples: int) -> None:
        """Make the next iteration start `samples` positions into this epoch's order."""
        self._skip = max(0, int(samples))

    def order(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions, draws) of `epoch`, both (n,)."""
        rng = np.random.default_rng((self.seed, int(epoch)))
        return rng.permutation(self.n), rng.integers(0, DRAW_HIGH, size=self.n)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        perm, draws = self.order(self.epoch)
        start, self._skip = self._skip, 0
        for i in range(start, self.n):
            yield int(perm[i]), int(draws[i])


class ResumableDataLoader(DataLoader):
    """A DataLoader over a `ResumableShuffleSampler` whose `state_dict()` is `{epoch, batches}`: the epoch and
    the number of its batches delivered to the consumer. Batches are counted as the main process hands them on,
    so batches prefetched by worker processes are not counted.

    `consumed`, when given and returning an int, overrides that count: Lightning's fetcher takes one batch ahead of
    the training step, so the DataModule passes the trainer's count of batches handed to `training_step`.
    """

    def __init__(
        self, dataset, *, sampler: ResumableShuffleSampler, consumed: Callable[[], int | None] | None = None, **kwargs
    ):
        if not isinstance(sampler, ResumableShuffleSampler):
            raise TypeError("ResumableDataLoader needs a ResumableShuffleSampler")
        super().__init__(dataset, sampler=sampler, **kwargs)
        self._consumed = consumed
        self._delivered = 0  # batches of the current iteration's epoch handed on (including skipped ones)
        self._resume_batches, self._resume_epoch = 0, 0  # set by load_state_dict, applied by the next __iter__

    def state_dict(self) -> dict:
        n = self._consumed() if self._consumed is not None else None
        return {"epoch": int(self.sampler.epoch), "batches": int(self._delivered if n is None else n)}

    def load_state_dict(self, state: dict) -> None:
        self.sampler.set_epoch(int(state["epoch"]))
        self._resume_batches, self._resume_epoch = int(state["batches"]), int(state["epoch"])
        self._delivered = self._resume_batches

    def __iter__(self):
        start, self._resume_batches = self._resume_batches, 0
        if self._resume_epoch != self.sampler.epoch:  # a state saved in another epoch: start this one afresh
            start = 0
        if start:
            self.sampler.skip(start * self.batch_size)
        self._delivered = start
        inner = super().__iter__()

        def counting():
            for batch in inner:
                self._delivered += 1  # counted as it is handed on, before the consumer resumes
                yield batch

        return counting()
