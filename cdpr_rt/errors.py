"""The one exception tree of cdpr-rt.

Every error the package raises on purpose is a `CdprError`, so a caller (the command line, the service, a test)
can catch the family in one clause and still tell the kinds apart, the way python-can's ``CanError`` does:

- `ConfigError` (also a ``ValueError``): a rig file, an option or a resource it names is wrong. ``key`` is the
  dotted key path (``"tension.t_min"``, ``"can.buses.drives_a.bitrate"``) or the option (``"--vision-port"``),
  ``source`` the file. There is one config error class: the key path says where, not a subclass.
- `TrajectoryError` (also a ``ValueError``): a trajectory fails validation (the sample says which).
- `DecodeError` (also a ``ValueError``): a frame, packet or message from outside is malformed; the reader
  counts it and drops it.
- `RigError` (also a ``RuntimeError``): the rig cannot be armed or run (a device did not answer, refused a
  setting, did not enable in time); ``code`` is the exit code the command line returns.
- `TelemetryError` (also a ``RuntimeError``): telemetry could not start, or no rig is publishing.
- `HubError` (also a ``RuntimeError``): the simulated bus (sim_bus) refused or failed a request.
"""

from __future__ import annotations


class CdprError(Exception):
    """Base of every error cdpr-rt raises on purpose."""


class ConfigError(CdprError, ValueError):
    """A rig file, option or resource is wrong; the message (one line) names the file and the key."""

    def __init__(self, message: str = "", *, key: str | None = None, source: str | None = None):
        super().__init__(message)
        self.key = key
        self.source = source


class TrajectoryError(CdprError, ValueError):
    """A trajectory is not one the controller may follow; the message names the first bad sample."""


class DecodeError(CdprError, ValueError):
    """A frame, packet or message from outside is malformed; the message says how."""


class RigError(CdprError, RuntimeError):
    """The rig cannot be armed or run; ``code`` is the command line's exit code."""

    def __init__(self, message: str = "", code: int = 1):
        super().__init__(message)
        self.code = code


class TelemetryError(CdprError, RuntimeError):
    """Telemetry could not start, or no rig is publishing."""


class HubError(CdprError, RuntimeError):
    """The simulated bus refused or failed a request."""
