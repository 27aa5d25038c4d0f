"""The simulation's own time as a :class:`teamd.tdma_clock.Clock`.

In ``teamd sim`` the physics follows a ScaledClock, but the agents and the sink wait on
simulated time itself. When the machine cannot keep up, the whole mission then slows down
together, instead of the agents' windows running ahead of the robots they command: a robot whose
window ended on the wall clock but is still driving in simulated time would otherwise be used as
a standing anchor.
"""

from __future__ import annotations

from teamd.sim.simulation import Simulation
from teamd.tdma_clock import Clock

__all__ = ["SimClock"]


class SimClock(Clock):
    def __init__(self, sim: Simulation, pace: Clock) -> None:
        self.sim = sim
        self.pace = pace
        self.speedup = pace.speedup

    def now(self) -> float:
        return self.sim.t_s

    async def sleep_until(self, t_s: float) -> None:
        await self.sim.wait_until(t_s)
