"""Range checks of the integer flags of the commands, with the one-line error they all give."""
from __future__ import annotations

from hwysim.errors import ConfigError


def require_at_least(args, minimum: int, *names: str) -> None:
    """Raise a ConfigError for the first flag of `names` (argparse dest names) whose value is below `minimum`.

    Flags left at None (not given, no default) are skipped.
    """
    for name in names:
        value = getattr(args, name)
        if value is not None and value < minimum:
            allowed = "non-negative" if minimum == 0 else f"at least {minimum}"
            raise ConfigError(f"--{name.replace('_', '-')} must be {allowed}, got {value}")
