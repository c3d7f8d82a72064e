"""The one exception root of asmcd and drivers.

Every error the project raises on purpose derives from :class:`AsmcdError`, so a
caller (the daemon, the CLI) can catch the project's own failures in one place and
let programming errors propagate. Low-level errors are translated with
``raise ... from err`` so the cause stays in the traceback.
"""

from __future__ import annotations


class AsmcdError(Exception):
    """Root of every error asmcd raises deliberately."""


class ConfigError(AsmcdError, ValueError):
    """A configuration value (file, scenario, CLI option) is missing or invalid.

    ``key`` is the dotted path of the offending key (``controller.period_s``), so
    the message always names what to fix.
    """

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}" if key else reason)


class ControlError(AsmcdError):
    """The control computation cannot go on (non-finite value, invalid state)."""


class SimulationError(AsmcdError):
    """The simulated plant cannot go on (diverged, invalid parameters)."""
