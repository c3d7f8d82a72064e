"""Driver errors: a small tree under the project's root :class:`~asmcd.errors.AsmcdError`."""

from __future__ import annotations

from asmcd.errors import AsmcdError, ConfigError


class DriverError(AsmcdError):
    """A device driver failed; the message says which device and why."""


class DriverConfigError(DriverError, ConfigError):
    """A driver was configured with an impossible value (names the key)."""

    def __init__(self, key: str, reason: str) -> None:
        ConfigError.__init__(self, key, reason)


class DeviceTimeoutError(DriverError, TimeoutError):
    """The device did not answer within its deadline."""


class ProtocolError(DriverError):
    """Bytes or frames from the device do not follow the protocol."""


class DeviceFaultError(DriverError):
    """The device reports a fault (valve fault state, EMCY, encoder error)."""
