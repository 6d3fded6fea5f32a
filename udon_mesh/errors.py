"""The user-facing exceptions, for code inside udon_mesh (defined in udon_common.errors, below transport too)."""

from udon_common.errors import CheckpointError, ConfigError, DataError, DecoderFileError, UdonError

__all__ = ["CheckpointError", "ConfigError", "DataError", "DecoderFileError", "UdonError"]
