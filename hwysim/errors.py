"""User-facing errors: the CLI prints them as one line and exits non-zero, without a traceback."""


class ConfigError(ValueError):
    """A bad argument or setting; the message names what is wrong and what is allowed."""
