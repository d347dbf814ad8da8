"""Error types of piezo_fp_control."""

from __future__ import annotations

__all__ = ['ConfigError', 'IdentificationError']


class ConfigError(ValueError):
    """A setting is missing, malformed or out of its allowed range.

    Parameters
    ----------
    field : str
        Dotted name of the offending setting (``'gains.lambda_1'``), or the file.
    message : str
        What is wrong, with the bound that was violated.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.reason = message
        super().__init__(f'{field}: {message}')


class IdentificationError(RuntimeError):
    """The hysteresis identification could not produce an invertible model."""
