"""The built-in worlds of the paper's §V, drawn procedurally at 0.05 m.

- ``corridor``: the "infinite corridor", 3 m wide and 150 m long, no obstacles (hard for SLAM).
- ``ymaze``: a stem that forks into two arms, with baffles and pillars that block line of sight
  (hard for TEAM, which falls back on odometry).
- ``lavatube``: a meandering tube 3–8 m wide with rough seeded walls and boulders, forking into
  two branches (the lava-tube-like environment).

Each module has ``build(seed) -> BuiltWorld``; results are cached per (name, seed) and their
arrays are read-only, so repeated loads are cheap and cannot corrupt each other.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

from teamd.errors import ConfigError
from teamd.sim.world import BUILTIN_WORLDS, BuiltWorld

__all__ = ["build_builtin"]


@lru_cache(maxsize=8)
def build_builtin(name: str, seed: int) -> BuiltWorld:
    """Generate a built-in world (deterministic in ``seed``)."""
    from teamd.sim.worlds import corridor, lavatube, ymaze

    builders: dict[str, Callable[[int], BuiltWorld]] = {
        "corridor": corridor.build,
        "ymaze": ymaze.build,
        "lavatube": lavatube.build,
    }
    if name not in builders:
        raise ConfigError(f"unknown built-in world {name!r}: expected one of {BUILTIN_WORLDS}")
    built = builders[name](seed)
    built.occupied.setflags(write=False)
    return built
