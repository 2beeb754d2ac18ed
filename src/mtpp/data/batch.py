"""The typed batch the DataModule yields and every model consumes."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

NUM_LANES = 3  # left, middle, right
HISTORY_FEATURES = 6  # per step: rel x, rel y, vx, vy, ax, ay (m, m/s, m/s^2)


@dataclass
class Batch:
    """B samples; coordinates in the sample frame (origin = current position, rotated by `rotation`).

    Frame: world_xy = R(rotation) @ frame_xy + origin.
    """

    history: torch.Tensor  # (B, H, 2) float32, past + current positions (current = 0), oldest first
    features: torch.Tensor  # (B, H, F) float32, F = HISTORY_FEATURES
    future: torch.Tensor  # (B, T, 2) float32, T = 12 (6 s at 2 Hz)
    lanes: torch.Tensor  # (B, 3, P, 2) float32, P = 18 points 5 m apart; zeros where padded
    lane_mask: torch.Tensor  # (B, 3) bool, left/middle/right exists
    lane_label: torch.Tensor  # (B,) int64 in {0, 1, 2}, the unmasked lane nearest the future
    raster: torch.Tensor  # (B, 1, R, R) float32 drivable-area occupancy in the sample frame (R may be 0)
    origin: torch.Tensor  # (B, 2) float64, world position of the current point
    rotation: torch.Tensor  # (B,) float64 radians, frame -> world rotation
    index: torch.Tensor  # (B,) int64, row in the split's sample table (scene, instance, keyframe)

    def to(self, device: torch.device | str) -> Batch:
        return Batch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __len__(self) -> int:
        return self.history.shape[0]

    @staticmethod
    def collate(items: list[Batch]) -> Batch:
        """Stack per-sample Batches whose tensors have no batch dimension."""
        return Batch(**{f.name: torch.stack([getattr(b, f.name) for b in items]) for f in fields(Batch)})
