"""Evaluation metrics: ADE/FDE per horizon, min-over-(valid)-paths variants, lane accuracy, off-road rate."""

from mtpp.metrics.displacement import (
    ADE,
    FDE,
    HORIZONS_S,
    STEPS_PER_SECOND,
    LaneAccuracy,
    MinADE,
    MinFDE,
    displacement_metrics,
)
from mtpp.metrics.offroad import OffRoadRate, offroad_flags

__all__ = [
    "ADE",
    "FDE",
    "MinADE",
    "MinFDE",
    "LaneAccuracy",
    "displacement_metrics",
    "HORIZONS_S",
    "STEPS_PER_SECOND",
    "OffRoadRate",
    "offroad_flags",
]
