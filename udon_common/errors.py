"""Exceptions that reach users: each carries a message that says what to change."""


class UdonError(Exception):
    """A user-facing error. CLIs print ``str(err)`` and exit with status 2, never a traceback."""


class ConfigError(UdonError):
    """A configuration file or option is wrong (unknown key, wrong type, missing path)."""


class DataError(UdonError):
    """Input data is missing, unreadable or implausible."""


class DecoderFileError(UdonError):
    """The pretrained decoder file is missing or does not match the configuration."""


class CheckpointError(UdonError):
    """A checkpoint is corrupt or does not match the running configuration."""
