"""Torch Dataset over a split of the sample cache; features and augmentation are computed per item."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from mtpp.data.augment import mirror_sample, mirrored, rotation_angle, scale_factor, scale_patch
from mtpp.data.batch import Batch
from mtpp.data.cache import SampleCache
from mtpp.data.raster import rotate_patch
from mtpp.data.samples import rotate


def motion_features(history: np.ndarray, dt: float) -> np.ndarray:
    """(H, 2) positions -> (H, 6): rel x, rel y, vx, vy, ax, ay by finite differences (first step repeats)."""
    v = np.diff(history, axis=0, prepend=history[:1]) / dt  # (H, 2)
    v[0] = v[1] if len(v) > 1 else 0.0
    a = np.diff(v, axis=0, prepend=v[:1]) / dt
    a[0] = a[1] if len(a) > 1 else 0.0
    return np.concatenate([history, v, a], axis=1)


class SampleDataset(Dataset):
    """Rows `rows` (indices into the cache, may repeat for upsampling) of a SampleCache."""

    def __init__(
        self,
        cache: SampleCache,
        rows: np.ndarray,
        *,
        rotate_aug: bool = False,
        scale_aug: tuple[float, float] | None = None,
        mirror_aug: float = 0.0,
        dt: float = 0.5,
    ):
        self.cache, self.rows, self.rotate_aug, self.dt = cache, np.asarray(rows, np.int64), rotate_aug, dt
        self.scale_aug = scale_aug  # (low, high) of a random spatial scale of training samples, None = off
        self.mirror_aug = float(mirror_aug)  # probability of a mirrored training sample, 0 = off
        self.raster_size = int(cache.meta["process"]["raster_size"])

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int | tuple[int, int]) -> Batch:
        """`i` is a position in `rows`, or a `(position, rotation_draw)` pair (mtpp.data.sampler): the angle of a
        pair comes from its draw; a plain position draws one from torch's global RNG."""
        draw = None
        if isinstance(i, (tuple, list)):
            i, draw = i
        a, row = self.cache.arrays, int(self.rows[int(i)])
        hist, fut, lanes = np.array(a["history"][row]), np.array(a["future"][row]), np.array(a["lanes"][row])
        mask, rot = np.array(a["lane_mask"][row]), float(a["rotation"][row])
        R = self.raster_size
        raster = np.unpackbits(a["raster"][row])[: R * R].reshape(R, R) if R else np.zeros((0, 0), np.uint8)
        label = int(a["lane_label"][row])
        if (self.rotate_aug or self.scale_aug or self.mirror_aug) and draw is None:
            draw = torch.randint(0, 2**31 - 1, ()).item()  # torch's RNG: seeded by seed_everything, per worker
        if self.mirror_aug and mirrored(int(draw), self.mirror_aug):  # training batches only, like the scale
            hist, fut, lanes, mask, label, raster = mirror_sample(hist, fut, lanes, mask, label, raster)
        if self.scale_aug:  # frame coordinates scaled about the agent; only training batches (no world coordinates)
            s = scale_factor(int(draw), *self.scale_aug)
            hist, fut = hist * s, fut * s
            lanes = np.where(mask[:, None, None], lanes * s, 0.0).astype(np.float32)
            raster = scale_patch(raster, s) if R else raster
        if self.rotate_aug:
            ang = rotation_angle(int(draw))
            hist, fut = rotate(hist, ang), rotate(fut, ang)
            lanes = np.where(mask[:, None, None], rotate(lanes, ang), 0.0).astype(np.float32)
            raster = rotate_patch(raster, ang) if R else raster
            rot -= ang  # frame_new = R(ang) frame_old, so world = R(rot - ang) frame_new + origin
        return Batch(
            history=torch.from_numpy(hist.astype(np.float32)),
            features=torch.from_numpy(motion_features(hist, self.dt).astype(np.float32)),
            future=torch.from_numpy(fut.astype(np.float32)),
            lanes=torch.from_numpy(lanes.astype(np.float32)),
            lane_mask=torch.from_numpy(mask),
            lane_label=torch.tensor(label),
            raster=torch.from_numpy(raster.astype(np.float32))[None],
            origin=torch.from_numpy(np.array(a["origin"][row], np.float64)),
            rotation=torch.tensor(rot, dtype=torch.float64),
            index=torch.tensor(row),
        )
