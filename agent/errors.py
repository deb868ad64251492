"""The errors a user sees, on the ground floor (no imports): the command line catches them
without loading numpy, the drivers or the maps, so ``pe-agent --help`` starts at once.

:mod:`agent.ports` and :mod:`agent.maps.aria` re-export them where their users look.
"""


class DriverError(RuntimeError):
    """A driver could not do what was asked; the message says what and how to fix it."""


class DeviceNotFound(DriverError):
    """The configured port or device does not exist."""


class PermissionDeniedOnPort(DriverError):
    """The port exists but this user may not open it (usually: not in the dialout group)."""


class ProtocolError(DriverError):
    """The device answered with something the protocol does not allow."""


class MapFormatError(ValueError):
    """The file is not a map we can read; the message names the file and line."""
