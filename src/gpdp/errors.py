"""The library's own error types: every expected failure is one of these, with a one-line message."""


class GPDPError(Exception):
    """Base class for errors the CLI reports as a one-line message and a non-zero exit."""


class DatasetError(GPDPError):
    """A dataset file is missing, unreadable or invalid."""


class CheckpointError(GPDPError):
    """A checkpoint is missing, unreadable, or does not match the requested agent."""


class OutputExistsError(GPDPError):
    """An output already exists and `--force` was not given."""
