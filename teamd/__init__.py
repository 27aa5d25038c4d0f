"""teamd: TEAM (Trilateration for Exploration and Mapping) for robot teams over a Zenoh mesh."""

from teamd.errors import TeamdError

__all__ = ["TeamdError", "__version__"]
__version__ = "0.1.0"
