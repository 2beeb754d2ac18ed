"""Map encoders, one per map input: none (zero-width), drivable-area raster (2D CNN), lanes (1D CNN).

Each takes (raster, lanes, lane_mask) and returns (B, out_dim) features for the fusion layer, plus the per-lane
features (B, 3, map_dim) of the lane encoder (None for the others), so each path's decoder can be conditioned on
its lane.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mtpp.errors import DataError
from mtpp.rules import one_of

MAP_ENCODERS = one_of("none", "map", "lane")  # model.map_encoder


class NoMapEncoder(nn.Module):
    """The "no map" ablation as a real part: contributes a zero-width feature."""

    out_dim = 0

    def forward(
        self, raster: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        return lanes.new_zeros(lanes.shape[0], 0), None  # (B, 0), no per-lane features


class RasterEncoder(nn.Module):
    """2D CNN over the drivable-area raster: 4 conv layers, kernels {5, 5, 5, 3}, strides {2, 2, 1, 1}
    (ReLU, 'same'-style padding k // 2), adaptive average pooling to pool x pool, FC to map_dim."""

    def __init__(
        self,
        raster_size: int = 64,
        map_dim: int = 32,
        channels: tuple[int, ...] = (16, 32, 32, 32),
        kernels: tuple[int, ...] = (5, 5, 5, 3),
        strides: tuple[int, ...] = (2, 2, 1, 1),
        pool: int = 4,
    ) -> None:
        super().__init__()
        self.raster_size, self.out_dim = raster_size, map_dim
        convs, c_in = [], 1
        for c, k, s in zip(channels, kernels, strides):
            convs += [nn.Conv2d(c_in, c, k, s, padding=k // 2), nn.ReLU()]
            c_in = c
        self.cnn = nn.Sequential(*convs)
        self.pool = nn.AdaptiveAvgPool2d(pool)
        self.fc = nn.Linear(c_in * pool * pool, map_dim)

    def forward(
        self, raster: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        # raster: (B, 1, R, R)
        if raster.shape[-1] != self.raster_size or raster.shape[-2] != self.raster_size:
            raise DataError(
                f"map encoder expects rasters of {self.raster_size}x{self.raster_size} cells, "
                f"the batch has {tuple(raster.shape[-2:])}: set data raster size and "
                f"model.raster_size alike (map_encoder=map needs rasters)"
            )
        x = self.pool(self.cnn(raster))  # (B, C, pool, pool)
        return F.relu(self.fc(x.flatten(1))), None  # (B, map_dim)


class LaneEncoder(nn.Module):
    """1D CNN over each lane's centreline points (channels x, y): 1 conv layer kernel 3 stride 2, ReLU,
    flatten, FC to map_dim (ReLU). Shared across the 3 lanes; padded lanes give zero features."""

    def __init__(
        self,
        lane_points: int = 18,
        num_lanes: int = 3,
        map_dim: int = 32,
        channels: int = 32,
        kernel: int = 3,
        stride: int = 2,
    ) -> None:
        super().__init__()
        self.lane_points, self.map_dim = lane_points, map_dim
        self.out_dim = num_lanes * map_dim
        self.conv = nn.Conv1d(2, channels, kernel, stride)
        length = (lane_points - kernel) // stride + 1
        self.fc = nn.Linear(channels * length, map_dim)

    def forward(
        self, raster: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        # lanes: (B, L, P, 2), lane_mask: (B, L)
        b, n, p, _ = lanes.shape
        if p != self.lane_points:
            raise DataError(
                f"lane encoder expects {self.lane_points} points per lane, the batch has {p}: "
                f"set model.lane_points to the data's lane length"
            )
        x = lanes.reshape(b * n, p, 2).transpose(1, 2)  # (B*L, 2, P)
        x = F.relu(self.conv(x))  # (B*L, C, P')
        per_lane = F.relu(self.fc(x.flatten(1))).view(b, n, self.map_dim)  # (B, L, map_dim)
        per_lane = per_lane * lane_mask.unsqueeze(-1).to(per_lane.dtype)  # zero where padded
        return per_lane.flatten(1), per_lane  # (B, L*map_dim), (B, L, map_dim)


def build_map_encoder(kind: str, raster_size: int, lane_points: int, num_lanes: int, map_dim: int) -> nn.Module:
    if kind == "none":
        return NoMapEncoder()
    if kind == "map":
        return RasterEncoder(raster_size, map_dim)
    if kind == "lane":
        return LaneEncoder(lane_points, num_lanes, map_dim)
    raise ValueError(f"model.map_encoder={kind!r}: must be {MAP_ENCODERS.span()}")
