"""Specific exceptions: every failure a user can meet names the file, record or key at fault."""


class MTPPError(Exception):
    """Base class. The CLI prints the message on one line and exits with code 2."""


class DataError(MTPPError):
    """Input data is missing, malformed or inconsistent (names the file/record/key)."""


class ConfigError(MTPPError):
    """A configuration combination that cannot work."""


class SettingError(ConfigError, ValueError):
    """A constructor argument outside its allowed values (ProcessConfig, NetConfig, the CV-residual head): a
    ConfigError for the CLIs and callers catching MTPPError, a ValueError for Python callers as before."""


class TrainingError(MTPPError):
    """Training cannot go on (for example a non-finite loss)."""


class NonFiniteLossError(TrainingError):
    """A loss of `stage` (train | val | test) is NaN or infinite (MTPPModule.model_step)."""

    def __init__(self, message: str, stage: str) -> None:
        super().__init__(message)
        self.stage = stage
