"""The project's error hierarchy: messages name the file or key, the field and the problem."""


class UnilactError(Exception):
    """Base class; the CLI prints it as one line and exits with status 2."""


class ConfigError(UnilactError):
    """A bad preset, override or command-line value."""


class DatasetError(UnilactError):
    """A dataset that is missing, malformed or incomplete."""


def did_you_mean(name: str, choices) -> str:
    """' (did you mean 'x'?)' for the closest of `choices`, or '' when none is close."""
    import difflib

    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""
