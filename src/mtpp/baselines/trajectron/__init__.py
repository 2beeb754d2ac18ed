"""Trajectron++ baseline through the PyPI `trajectron` package (0.1.3): conversion of our scenes,
training with the official nuScenes vehicle hyperparameters, most-likely predictions in our format,
and an import path for predictions made elsewhere.

Importing this package does not import `trajectron`; `compat.load()` does (raising
`compat.TrajectronUnavailable` with the install command when it is missing).
"""

from mtpp.baselines.trajectron.external import load_external_predictions, validate_predictions, write_predictions

__all__ = ["load_external_predictions", "validate_predictions", "write_predictions"]
