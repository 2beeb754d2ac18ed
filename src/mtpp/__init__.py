"""mtpp: Multi-modal Transformer Path Prediction, as a Lightning/Hydra experiment framework."""

__version__ = "0.1.0"


def __getattr__(name: str):
    """Lazy `mtpp.Predictor`: importing mtpp does not import torch."""
    if name == "Predictor":
        from mtpp.predictor import Predictor

        return Predictor
    raise AttributeError(f"module 'mtpp' has no attribute {name!r}")
