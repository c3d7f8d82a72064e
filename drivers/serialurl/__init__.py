"""pyserial URL handlers of asmcd: ``ndsim://NAME``, an in-process serial line.

pyserial finds a handler for ``scheme://`` as module ``<package>.protocol_<scheme>``
in the packages listed in ``serial.protocol_handler_packages``; :func:`register`
adds this package there (idempotent, and not done at import, so importing has
no side effect). :class:`~drivers.serialurl.protocol_ndsim.InProcessLink` is the
line itself: the host end is the pyserial object a driver opens with
``serial.serial_for_url("ndsim://NAME")``, the device end is held by an emulator.
"""

from __future__ import annotations

import serial

from drivers.serialurl.protocol_ndsim import (
    InProcessLink,
    create_link,
    get_link,
    remove_link,
)

PACKAGE = __name__

__all__ = ["PACKAGE", "InProcessLink", "create_link", "get_link", "register", "remove_link"]


def register() -> None:
    """Make ``serial.serial_for_url`` understand this package's schemes (``ndsim://``)."""
    if PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(PACKAGE)
