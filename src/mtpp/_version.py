"""The package version, in a module of its own: any module can read it without importing the package root,
whose lazy `mtpp.Predictor` imports most of mtpp (an import circle otherwise). pyproject.toml states the same."""

__version__ = "0.1.0"
