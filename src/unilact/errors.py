"""The project's error hierarchy: messages name the file or key, the field and the problem."""


class UnilactError(Exception):
    """Base class; the CLI prints it as one line and exits with status 2."""


class ConfigError(UnilactError):
    """A bad preset, override or command-line value."""


class DatasetError(UnilactError):
    """A dataset that is missing, malformed or incomplete."""
