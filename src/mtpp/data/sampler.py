"""A seeded, resumable shuffle of the training rows, and a DataLoader whose position in an epoch can be saved.

Epoch `e` visits the positions in the order `np.random.default_rng((seed, e)).permutation(n)`, and each position
also gets a rotation draw from that same generator, so the augmentation angle of a sample depends only on
(seed, epoch, position): not on torch's global RNG, the worker it was loaded in, or how often the run was resumed.
The sampler yields `(position, draw)` tuples, which `SampleDataset.__getitem__` accepts.

Under data parallelism (`world` processes), every rank draws the same permutation and takes every `world`-th
position of it, from its `rank`: the epoch's order padded at its end with its own first positions, as torch's
`DistributedSampler` pads, so every rank has the same number of batches (DDP needs it). A position keeps its draw,
so the augmentation of a sample does not depend on how many ranks train. `ShardSampler` splits an evaluation split
over the ranks without padding: each sample is scored exactly once.

`ResumableDataLoader` is stateful in Lightning's sense (`state_dict` / `load_state_dict`): Lightning stores its
state in the checkpoint (`loops.fit_loop.state_dict.combined_loader`) and loads it before iterating again when it
resumes mid-epoch, and the next iteration then skips the batches of that epoch already trained on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
from torch.utils.data import DataLoader, Sampler

from mtpp.errors import ConfigError

DRAW_HIGH = 2**31 - 1  # draws are uniform in [0, DRAW_HIGH)


class ResumableShuffleSampler(Sampler):
    """Shuffles `n` positions per epoch from `(seed, epoch)`; yields `(position, rotation_draw)` tuples: rank
    `rank`'s share of `world` (see the module's docstring)."""

    def __init__(self, n: int, seed: int = 0, rank: int = 0, world: int = 1):
        self.n, self.seed = int(n), int(seed)
        self.rank, self.world = int(rank), int(world)
        if not 0 <= self.rank < self.world:
            raise ValueError(f"rank {rank} of {world} processes")
        self.epoch = 0
        self._skip = 0  # samples of `self.epoch` to skip on the next iteration (set when resuming)

    def __len__(self) -> int:
        return -(-self.n // self.world)  # ceil: the padded share

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning at every epoch start. A pending skip only applies to the epoch it was set for."""
        if int(epoch) != self.epoch:
            self._skip = 0
        self.epoch = int(epoch)

    def skip(self, samples: int) -> None:
        """Make the next iteration start `samples` positions into this epoch's order."""
        self._skip = max(0, int(samples))

    def order(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions, draws) of `epoch` for this rank, both (len(self),); all of them for one process."""
        rng = np.random.default_rng((self.seed, int(epoch)))
        perm, draws = rng.permutation(self.n), rng.integers(0, DRAW_HIGH, size=self.n)
        if self.world == 1:
            return perm, draws
        padded = np.resize(np.arange(self.n), len(self) * self.world)  # (len * world,) wraps to the start
        share = padded[self.rank :: self.world]
        return perm[share], draws[share]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        perm, draws = self.order(self.epoch)
        start, self._skip = self._skip, 0
        for i in range(start, len(perm)):
            yield int(perm[i]), int(draws[i])


class ShardSampler(Sampler):
    """Positions `rank, rank + world, ...` of `n`, in order and unpadded: each rank scores its share of an
    evaluation split, and the shares together hold every sample once."""

    def __init__(self, n: int, rank: int = 0, world: int = 1):
        self.n, self.rank, self.world = int(n), int(rank), int(world)

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world))

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.n, self.world))


class ResumableDataLoader(DataLoader):
    """A DataLoader over a `ResumableShuffleSampler` whose `state_dict()` is `{epoch, batches, world}`: the epoch,
    the number of its batches delivered to the consumer (by each rank) and the number of ranks. Batches are
    counted as the main process hands them on, so batches prefetched by worker processes are not counted.

    `consumed`, when given and returning an int, overrides that count: Lightning's fetcher takes one batch ahead of
    the training step, so the DataModule passes the trainer's count of batches handed to `training_step`.
    """

    def __init__(
        self, dataset, *, sampler: ResumableShuffleSampler, consumed: Callable[[], int | None] | None = None, **kwargs
    ):
        if not isinstance(sampler, ResumableShuffleSampler):
            raise ConfigError(
                f"the training DataLoader got a {type(sampler).__name__}, not mtpp's ResumableShuffleSampler: "
                "under data parallelism keep trainer.use_distributed_sampler=false (mtpp shards its own data)"
            )
        super().__init__(dataset, sampler=sampler, **kwargs)
        self._consumed = consumed
        self._delivered = 0  # batches of the current iteration's epoch handed on (including skipped ones)
        self._resume_batches, self._resume_epoch = 0, 0  # set by load_state_dict, applied by the next __iter__

    def state_dict(self) -> dict:
        n = self._consumed() if self._consumed is not None else None
        batches = int(self._delivered if n is None else n)
        return {"epoch": int(self.sampler.epoch), "batches": batches, "world": self.sampler.world}

    def load_state_dict(self, state: dict) -> None:
        world = int(state.get("world", 1))  # states saved before data parallelism were one process's
        if world != self.sampler.world and 0 < int(state["batches"]) < len(self):
            raise ConfigError(
                f"resuming mid-epoch (epoch {state['epoch']}, batch {state['batches']}) with {self.sampler.world} "
                f"training processes, but the checkpoint was taken with {world}: each process's share of the "
                f"epoch would change; resume with trainer.devices giving {world} processes"
            )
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
