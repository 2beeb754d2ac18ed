"""MTPPDataModule: source -> processed cache (once, in prepare_data) -> split datasets -> typed batches."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sized
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from torch.utils.data import DataLoader

from mtpp.data.augment import upsample_indices
from mtpp.data.batch import Batch
from mtpp.data.cache import SampleCache, build_cache, cache_key, input_fingerprint, is_complete, stale_reason
from mtpp.data.dataset import SampleDataset
from mtpp.data.sampler import ResumableDataLoader, ResumableShuffleSampler, ShardSampler
from mtpp.data.samples import ProcessConfig
from mtpp.data.split import make_split
from mtpp.domain import Source
from mtpp.errors import ConfigError, DataError
from mtpp.rules import check_table, integer, number, plain

log = logging.getLogger(__name__)
# the allowed values of the datamodule's numeric settings (data.<name>; data.process.* are ProcessConfig's)
RULES = {
    "batch_size": integer(1),
    "eval_batch_size": integer(1),
    "num_workers": integer(0),  # null = auto (worker_count)
    "process_workers": integer(1),
    "turn_upsampling": integer(1),
    "max_train_samples": integer(1),
    "max_eval_samples": integer(1),
    "mirror": number(0, 1),  # a probability
}


class MTPPDataModule(L.LightningDataModule):
    """Wraps the lane-processed samples of one source.

    Args:
        source: plain config of the source, `{_target_: ..., **kwargs}`; instantiated only when processing.
        dataroot: the data folder (interpolated into `source`; kept for reference).
        process: keyword arguments of `ProcessConfig` (everything that shapes the samples).
        cache_dir: folder holding one sub-folder per cache key.
        split: `{kind: random|challenge, ratios: [0.8, 0.1, 0.1], seed: int}`.
        rotation: random k*15 degree rotation of training samples.
        turn_upsampling: factor by which turning training samples are repeated (1 = off).
        scale: (low, high) of a random log-uniform spatial scale of training samples (None = off, the paper):
            speeds the data lacks, see mtpp.data.augment.
        mirror: probability of a mirrored training sample (y -> -y, left and right lanes swapped; 0 = off, the
            paper): left-hand traffic from a right-hand world.
        seed: seed of the training shuffle and rotation draws (per epoch; see mtpp.data.sampler), so that a run
            resumed mid-epoch from a checkpoint continues with the same batches as an uninterrupted one.
        num_workers: DataLoader worker processes; None = auto (`worker_count`: 0 without a GPU, else a share of
            the CPUs per GPU).
        pin_memory: page-locked batches for faster host-to-GPU copies; None = auto (when CUDA is available).

    Under data parallelism (trainer.strategy=ddp) each process trains on its share of every epoch's shuffle and
    scores its share of val/test (mtpp.data.sampler): Lightning's DistributedSampler is not used
    (trainer.use_distributed_sampler=false), because it pads evaluation splits with repeated samples.
    """

    def __init__(
        self,
        source: dict,
        dataroot: str | None = None,
        process: dict | None = None,
        cache_dir: str = "data/cache",
        split: dict | None = None,
        batch_size: int = 256,
        eval_batch_size: int | None = None,
        num_workers: int | None = 0,
        pin_memory: bool | None = None,
        process_workers: int = 2,
        rotation: bool = True,
        turn_upsampling: int = 6,
        scale: tuple[float, float] | None = None,
        mirror: float = 0.0,
        max_train_samples: int | None = None,
        max_eval_samples: int | None = None,
        seed: int | None = 0,
    ):
        super().__init__()
        counts = dict(batch_size=batch_size, eval_batch_size=eval_batch_size, num_workers=num_workers)
        counts.update(process_workers=process_workers, turn_upsampling=turn_upsampling, mirror=mirror)
        check_table(
            RULES, dict(counts, max_train_samples=max_train_samples, max_eval_samples=max_eval_samples), "data."
        )
        self.dataroot = dataroot
        self.source_cfg = plain(source)
        self.process = ProcessConfig(**plain(process or {}))
        if self.process.leaks_future:
            log.warning(
                "data.process.smoothing=track smooths whole tracks: every sample's inputs depend on its "
                "future (paper-literal, optimistic). Results are labelled choice/leaks_future=true."
            )
        self.cache_dir = Path(cache_dir)
        self.split_cfg = {"kind": "random", "ratios": (0.8, 0.1, 0.1), "seed": 0, **plain(split or {})}
        self.batch_size, self.eval_batch_size = batch_size, eval_batch_size or batch_size
        self.num_workers = worker_count() if num_workers is None else int(num_workers)
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else bool(pin_memory)
        self.process_workers = process_workers
        self.rotation, self.turn_upsampling = rotation, int(turn_upsampling)
        self.scale = None if scale is None else tuple(float(x) for x in plain(scale))
        if self.scale is not None and not (len(self.scale) == 2 and 0 < self.scale[0] <= self.scale[1] <= 10):
            raise ConfigError(f"data.scale={list(self.scale)}: must be null or [low, high] with 0 < low <= high <= 10")
        self.mirror = float(mirror)
        self.max_train_samples, self.max_eval_samples = max_train_samples, max_eval_samples
        self.seed = int(seed or 0)
        self.cache: SampleCache | None = None
        self.rows: dict[str, np.ndarray] = {}

    @property
    def cache_folder(self) -> Path:
        return self.cache_dir / cache_key(self.source_cfg, self.process)

    def prepare_data(self) -> None:
        """Process the source once into the cache; reused while complete, readable and built from the same input
        files (names, sizes, modification times), else rebuilt."""
        folder = self.cache_folder
        stale = None
        if is_complete(folder):
            stale = stale_reason(folder, input_fingerprint(self.source_cfg))
            if stale is None:
                try:
                    SampleCache(folder)
                    return
                except DataError as e:
                    stale = str(e)
            log.warning("rebuilding the cache %s: %s", folder, stale)
        source = instantiate(self.source_cfg)
        if not isinstance(source, Source):
            raise DataError(
                f"data.source._target_={self.source_cfg.get('_target_')}: not a data source (it has no "
                f"scenes() method; see mtpp.domain.Source)"
            )
        total = len(source) if isinstance(source, Sized) else None
        inputs = input_fingerprint(self.source_cfg)  # after instantiating: the synthetic world exists now
        build_cache(
            source.scenes(),
            self.process,
            folder,
            source=self.source_cfg,
            num_workers=self.process_workers,
            total=total,
            inputs=inputs,
            force=stale is not None,
        )

    def setup(self, stage: str | None = None) -> None:
        if self.cache is not None:
            return
        self.cache = SampleCache(self.cache_folder)
        split = self.scene_split()
        names = np.asarray(self.cache.meta["scenes"])
        scene_of = names[np.asarray(self.cache.arrays["scene"])]  # (N,) scene name per sample
        for k, scenes in split.items():
            rows = np.flatnonzero(np.isin(scene_of, scenes))
            cap = self.max_train_samples if k == "train" else self.max_eval_samples
            if cap is not None and len(rows) > cap:
                rows = np.sort(np.random.default_rng(0).choice(rows, cap, replace=False))
            self.rows[k] = rows
        if len(self.rows["train"]) == 0 and stage in (None, "fit"):
            r = self.cache.report
            why = (
                "the source has no vehicle tracks"
                if r.get("tracks_vehicle", 0) == 0
                else "no vehicle has 2 s of history and 6 s of future"
                if r.get("candidates", 0) == 0
                else "every candidate was dropped by lane processing (no usable lanes near the vehicles?)"
                if r.get("kept", 0) == 0
                else "the training split holds no scene with samples"
            )
            raise DataError(
                f"no training samples after processing: {why} (report: {self.cache_folder / 'report.json'})"
            )
        log.info("samples per split: %s; processing report: %s", self.split_sizes(), json.dumps(self.cache.report))

    def check_splits(self, test: bool = True) -> None:
        """Before training: refuse an empty validation split, and an empty test split when `test` (set
        data.split.ratios' test share to 0 and test=false to train without one), naming the split and why."""
        ratios = list(self.split_cfg["ratios"])
        names = {"val": 1, "test": 2}
        for k, i in names.items():
            if k == "test" and not test:
                continue
            if len(self.rows.get(k, ())) > 0:
                continue
            scenes = self.scene_split()[k]
            n = len(self.cache.meta["scenes"])
            if self.split_cfg["kind"] == "random" and ratios[i] == 0:
                why = f"data.split.ratios={ratios} gives it no share"
            elif not scenes:
                why = f"{n} scenes are too few for data.split.ratios={ratios}"
            else:
                shown = ", ".join(scenes[:3]) + (", ..." if len(scenes) > 3 else "")
                why = f"its {len(scenes)} scenes ({shown}) have no samples"
            fix = (
                "or set test=false to train without testing"
                if k == "test"
                else "every epoch is validated and the best checkpoint is chosen on it"
            )
            raise DataError(
                f"the {k} split is empty: {why}; change data.split.ratios or data.split.seed ({fix}); "
                f"samples per split: {self.split_sizes()}"
            )

    def scene_split(self) -> dict[str, list[str]]:
        """Scene names per split, from data.split (kind random | challenge | scenes)."""
        c = self.split_cfg
        val = c.get("val")
        val = val if val is None or isinstance(val, str) else list(val)
        return make_split(
            c["kind"],
            self.cache.meta["scenes"],
            c["ratios"],
            c["seed"],
            test=list(c.get("test") or []),
            val=val,
            counts=self.scene_counts() if val == "fewest" else None,  # only the named validation needs them
        )

    def scene_counts(self) -> dict[str, int]:
        """{scene: processed samples} of the whole cache (every scene, with 0 for one whose samples were dropped)."""
        names = list(self.cache.meta["scenes"])
        counts = np.bincount(np.asarray(self.cache.arrays["scene"], np.int64), minlength=len(names))
        return {n: int(c) for n, c in zip(names, counts)}

    def split_sizes(self) -> dict[str, int]:
        return {k: int(len(v)) for k, v in self.rows.items()}

    @property
    def evaluation_choices(self) -> dict:
        """How inputs and targets were made, for metrics.json: a leaky run must never pass for an honest one."""
        p = self.process
        return {"choice/smoothing": p.smoothing, "choice/target": p.target, "choice/leaks_future": p.leaks_future}

    @property
    def report(self) -> dict:
        """Drop counts of the processing, plus the split sizes."""
        return {**self.cache.report, **{f"samples_{k}": v for k, v in self.split_sizes().items()}}

    def dataset(self, split: str, augment: bool = False) -> SampleDataset:
        rows = self.rows[split]
        if augment:
            rows = upsample_indices(rows, np.asarray(self.cache.arrays["turn"]), self.turn_upsampling)
        return SampleDataset(
            self.cache,
            rows,
            rotate_aug=augment and self.rotation,
            scale_aug=self.scale if augment else None,
            mirror_aug=self.mirror if augment else 0.0,
        )

    def eval_dataloader(self, split: str, shard: tuple[int, int] = (0, 1)) -> DataLoader:
        """The samples of `split` in cache order, unaugmented (val, test, predict, eval.py, compare); `shard`
        (rank, world) gives a rank's share of them, unpadded (every sample is in one share only)."""
        ds = self.dataset(split)
        rank, world = shard
        if world > 1 and len(ds) < world:
            raise DataError(
                f"the {split} split has {len(ds)} samples, fewer than the {world} processes that score it: "
                "use fewer trainer.devices"
            )
        # an own generator: iterating draws the workers' base seed from it, not from torch's global RNG
        return DataLoader(
            ds,
            batch_size=self.eval_batch_size,
            sampler=ShardSampler(len(ds), rank, world) if world > 1 else None,
            shuffle=False,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            generator=torch.Generator().manual_seed(self.seed),
            collate_fn=Batch.collate,
            persistent_workers=False,
            drop_last=False,
        )

    def _batches_trained(self) -> int | None:
        """Batches of the current epoch handed to training_step while fitting (None outside fitting). Lightning's
        fetcher prefetches one batch, so the loader's own count runs ahead of the training step."""
        trainer = getattr(self, "trainer", None)
        if trainer is None or trainer.state.fn != "fit":
            return None
        return int(trainer.fit_loop.epoch_loop.batch_progress.current.ready)

    def shard(self) -> tuple[int, int]:
        """(rank, number of processes) of the attached trainer; (0, 1) without one."""
        trainer = getattr(self, "trainer", None)
        return (0, 1) if trainer is None else (int(trainer.global_rank), int(trainer.world_size))

    def state_dict(self) -> dict:
        """Saved in every checkpoint: torch's global RNG (dropout) of every process, so a run resumed mid-epoch
        continues each stream where the checkpoint was taken instead of from the re-seeded start. Lightning
        builds a checkpoint on every rank (rank 0 writes it), so gathering the ranks' states here is safe."""
        state = torch.get_rng_state()
        return {"torch_rng_state": state, "torch_rng_states": gather(state)}

    def load_state_dict(self, state: dict) -> None:
        trainer = getattr(self, "trainer", None)
        if "torch_rng_state" not in state or trainer is None or trainer.state.fn != "fit":
            return
        rank, world = self.shard()
        states = state.get("torch_rng_states") or [state["torch_rng_state"]]
        torch.set_rng_state(states[rank] if len(states) == world else state["torch_rng_state"])

    def train_dataloader(self) -> DataLoader:
        ds = self.dataset("train", augment=True)
        if self.trainer is not None and self.trainer.overfit_batches:  # debug=overfit: Lightning swaps in its own
            return DataLoader(
                ds,
                batch_size=self.batch_size,
                shuffle=False,  # sequential sampler, so no resumable one
                num_workers=self.num_workers,
                collate_fn=Batch.collate,
            )
        # its own generator: the per-iteration base seed of the workers is then not drawn from the global RNG,
        # whose stream must not depend on when (or how often, after a resume) the loader is iterated
        gen = torch.Generator().manual_seed(self.seed)
        return ResumableDataLoader(
            ds,
            sampler=ResumableShuffleSampler(len(ds), self.seed, *self.shard()),
            consumed=self._batches_trained,
            generator=gen,
            batch_size=self.batch_size,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            collate_fn=Batch.collate,
            persistent_workers=False,
            drop_last=False,
        )

    def val_dataloader(self) -> DataLoader:
        return self.eval_dataloader("val", self.shard())

    def test_dataloader(self) -> DataLoader:
        return self.eval_dataloader("test", self.shard())

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()


def worker_count() -> int:
    """data.num_workers=null: 0 without CUDA (batches are cheap beside a CPU step, and workers compete with it for
    the cores), else the CPUs per visible GPU less one (the training process), at most 8."""
    if not torch.cuda.is_available():
        return 0
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(8, cpus // max(1, torch.cuda.device_count()) - 1))


def gather(obj) -> list:
    """`obj` of every process of the default process group, by rank; `[obj]` without one."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return [obj]
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out
