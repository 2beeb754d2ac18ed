"""Evaluation metrics: ADE/FDE per horizon, min-over-(valid)-paths variants, lane accuracy and recall, off-road rate."""

from mtpp.metrics.displacement import (
    ADE,
    FDE,
    HORIZONS_S,
    STEPS_PER_SECOND,
    LaneAccuracy,
    LaneConfusion,
    MinADE,
    MinFDE,
    displacement_metrics,
    lane_choice_scores,
)
from mtpp.metrics.offroad import OffRoadRate, offroad_flags

__all__ = [
    "ADE",
    "FDE",
    "MinADE",
    "MinFDE",
    "LaneAccuracy",
    "LaneConfusion",
    "lane_choice_scores",
    "displacement_metrics",
    "HORIZONS_S",
    "STEPS_PER_SECOND",
    "OffRoadRate",
    "offroad_flags",
]
