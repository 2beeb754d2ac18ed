"""mtpp: Multi-modal Transformer Path Prediction, as a Lightning/Hydra experiment framework."""

__version__ = "0.1.0"
