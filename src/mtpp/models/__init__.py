"""The MTPP model: layers -> parts (encoders, map encoders, decoder, CV-residual head) -> MTPPNet -> MTPPModule."""

from mtpp.models.decoders import MotionDecoder
from mtpp.models.encoders import MotionEncoder
from mtpp.models.map_encoders import LaneEncoder, NoMapEncoder, RasterEncoder, build_map_encoder
from mtpp.models.module import FINETUNE_ONLY, MTPPModule
from mtpp.models.network import ModelOutput, MTPPNet
from mtpp.models.residual import CVResidual

__all__ = [
    "MotionEncoder",
    "NoMapEncoder",
    "RasterEncoder",
    "LaneEncoder",
    "build_map_encoder",
    "MotionDecoder",
    "CVResidual",
    "FINETUNE_ONLY",
    "MTPPNet",
    "ModelOutput",
    "MTPPModule",
]
