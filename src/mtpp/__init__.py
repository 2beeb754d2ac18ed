"""mtpp: Multi-modal Transformer Path Prediction, as a Lightning/Hydra experiment framework."""

from mtpp._version import __version__ as __version__


def __getattr__(name: str):
    """Lazy `mtpp.Predictor`: importing mtpp does not import torch."""
    if name == "Predictor":
        from mtpp.predictor import Predictor

        return Predictor
    raise AttributeError(f"module 'mtpp' has no attribute {name!r}")
