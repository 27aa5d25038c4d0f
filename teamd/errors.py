"""The one exception tree of teamd.

Every error raised on purpose by teamd derives from :class:`TeamdError`. The children also
inherit the matching builtin, so callers that catch ``ValueError`` or ``TimeoutError`` keep
working (the python-can pattern).
"""

from __future__ import annotations


class TeamdError(Exception):
    """Root of every error teamd raises on purpose."""


class ConfigError(TeamdError, ValueError):
    """A configuration file or option is invalid; the message names the file, key and reason."""


class GeometryError(TeamdError, ValueError):
    """Anchors and ranges admit no position estimate (too few, coincident, rank-deficient, NaN)."""


class FrameError(TeamdError, ValueError):
    """A byte frame from a device failed framing or checksum validation."""


class WireError(TeamdError, ValueError):
    """A network message is malformed, of a wrong schema version, or disagrees with its key."""


class DeviceError(TeamdError, OSError):
    """A device reported an error, or its port failed."""


class DeviceTimeout(TeamdError, TimeoutError):
    """A device did not answer within its deadline."""


class DeviceDisconnected(DeviceError):
    """The device's port went away (hot-unplug); the driver may reconnect."""


class ScheduleError(TeamdError, ValueError):
    """A TDMA configuration the paper rules out (window too short or too long)."""


class MeshError(TeamdError, RuntimeError):
    """The Zenoh session could not be opened or used."""
