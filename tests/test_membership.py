"""The team under change: multi-hop chains, a robot killed mid-run, a rogue session's garbage.

Every scenario runs real agents, a real sink and the simulator over real Zenoh routers on
127.0.0.1 (multicast and gossip off, free ports), on a clock 10x faster than real time. The
topology is what each router's ``connect`` says; :class:`Team` builds it from a links function.
As in ``teamd sim``, the physics is paced by a scaled clock and every daemon waits on
simulated time, so a loaded machine slows a scenario down instead of desynchronising it.

Bounds. Each scenario was run several times on a loaded 2-core machine (other test suites
running) while writing this file; the figures quoted next to each bound are the worst seen,
and the bounds leave at least 2.5x that, because the simulation lags a little behind the
clock when the machine is busy and the agents then see slightly stale physics.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import pytest

from teamd.agent import Agent, AgentDevices
from teamd.config import AgentConfig, SimDevices, SinkConfig
from teamd.grid import MergedGrid
from teamd.mesh import Mesh, Overflow, free_tcp_port, loopback_settings
from teamd.mission import step_simulation
from teamd.sim.clock import SimClock
from teamd.sim.simulation import Simulation
from teamd.sim.world import load_world
from teamd.sink import Sink
from teamd.tdma_clock import ScaledClock
from teamd.wire import (
    MAX_TILE_BYTES,
    DropReason,
    Keys,
    PoseMsg,
    RangesMsg,
    TileMsg,
    decode,
)

TEAM = "team"
KEYS = Keys(TEAM)
SPEEDUP = 10.0
WAIT_S = 30.0  # real seconds for an event the team should produce within a few windows

Links = Callable[[int, list[int]], list[int | None]]
"""(robot index, robot ids) -> what that robot's router connects to: robot ids, None = sink."""


def star(i: int, ids: list[int]) -> list[int | None]:
    return [None]


def chain(i: int, ids: list[int]) -> list[int | None]:
    """sink <- robot 0 <- robot 1 <- robot 2 ...: each robot only reaches the one before it."""
    return [None] if i == 0 else [ids[i - 1]]


@dataclass
class RangeLog:
    """Every RangesMsg the team published: (robot, stamp, anchor peers)."""

    rows: list[tuple[int, float, tuple[int, ...]]] = field(default_factory=list)

    def to_peer(self, peer: int, after_s: float) -> list[tuple[int, float, tuple[int, ...]]]:
        return [r for r in self.rows if peer in r[2] and r[1] > after_s]


@dataclass
class Team:
    sim: Simulation
    clock: SimClock
    sink: Sink
    sink_mesh: Mesh
    agents: dict[int, Agent]
    meshes: dict[int, Mesh]
    ports: dict[int | None, int]
    ranges: RangeLog
    errors_m: dict[int, list[tuple[float, float]]]  # (team time, error m)
    tasks: dict[str, asyncio.Task[None]]

    def check(self) -> None:
        """Fail at once if any daemon task died (rather than timing out later)."""
        for name, task in self.tasks.items():
            if task.done() and not task.cancelled() and task.exception() is not None:
                raise AssertionError(f"{name} died") from task.exception()

    async def run_until(self, t_s: float) -> None:
        """Let simulated time reach ``t_s`` (on the team's clock), watching the daemons."""
        # a loaded machine slows the whole team down (it waits on simulated time): allow 3x
        async with asyncio.timeout(3 * self.clock.real_s(t_s - self.clock.now()) + WAIT_S):
            while self.clock.now() < t_s:
                await self.clock.sleep(min(1.0, t_s - self.clock.now()))
                self.check()

    async def eventually(self, predicate: Callable[[], bool]) -> float:
        """Wait until ``predicate`` holds; returns the team time at which it did."""
        async with asyncio.timeout(WAIT_S):
            while not predicate():
                await self.clock.sleep(0.05)
                self.check()
        return self.clock.now()

    async def kill(self, rid: int) -> None:
        """Cancel robot ``rid``'s agent task and close its Zenoh session."""
        task = self.tasks.pop(f"agent-{rid}")
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await self.meshes[rid].aclose()
        self.errors_m.pop(rid, None)

    def max_error_m(self, rid: int, after_s: float = 0.0) -> float:
        return max(e for t, e in self.errors_m[rid] if t >= after_s)


async def _record(team: Team) -> None:
    """Localisation error of every running agent against the simulator's truth, at 2 Hz."""
    while True:
        for rid, agent in team.agents.items():
            if f"agent-{rid}" in team.tasks and agent.ready:
                tx, ty, _ = team.sim.true_pose(rid)
                p = agent.pose
                err = math.hypot(p.x_m - tx, p.y_m - ty)
                team.errors_m.setdefault(rid, []).append((team.clock.now(), err))
        await team.clock.sleep(0.5)


async def _collect_ranges(sub: Any, log: RangeLog) -> None:
    async for sample in sub:
        msg = decode(sample.key, sample.payload, KEYS)
        assert isinstance(msg, RangesMsg)
        log.rows.append((msg.robot, msg.t, tuple(a.peer for a in msg.anchors)))


@contextlib.asynccontextmanager
async def team(
    tmp_path: Path, world_name: str, n_robots: int, links: Links = star
) -> AsyncIterator[Team]:
    world = load_world(world_name, seed=0, n_robots=n_robots)
    sim = Simulation(world, seed=0, n_robots=n_robots, record=False)
    ids = sim.robot_ids
    starts = {r.robot_id: r for r in world.scenario.robots}
    ports: dict[int | None, int] = {None: free_tcp_port(), **{r: free_tcp_port() for r in ids}}
    sink_cfg = SinkConfig(
        team=TEAM, out_dir=tmp_path / "out", state_dir=tmp_path / "state",
        write_period_s=3600.0, mesh=loopback_settings(ports[None]),
    )  # fmt: skip
    settings = {
        rid: loopback_settings(ports[rid], [ports[x] for x in links(i, ids)])
        for i, rid in enumerate(ids)
    }
    tasks: dict[str, asyncio.Task[None]] = {}
    async with contextlib.AsyncExitStack() as stack:
        # routers take ~0.5 s each to open: all at once, before team time starts
        opened = await asyncio.gather(
            *(stack.enter_async_context(Mesh(s)) for s in [sink_cfg.mesh, *settings.values()])
        )
        sink_mesh, meshes = opened[0], dict(zip(ids, opened[1:], strict=True))
        # as `teamd sim` does: the physics paced by a scaled clock, everyone on simulated time
        pace = ScaledClock(SPEEDUP)
        clock = SimClock(sim, pace)
        agents = {}
        for rid in ids:
            st = starts[rid]
            cfg = AgentConfig(
                robot_id=rid, team=TEAM, initial_pose=(st.x_m, st.y_m, st.theta_rad),
                target_heading_rad=st.target_heading_rad, waypoints=st.waypoints,
                team_members=tuple(ids), mesh=settings[rid], devices=SimDevices(world=world_name),
            )  # fmt: skip
            devices = AgentDevices(
                await stack.enter_async_context(sim.radio(rid)),
                await stack.enter_async_context(sim.lidar(rid)),
                await stack.enter_async_context(sim.base(rid)),
            )
            agents[rid] = Agent(cfg, devices, meshes[rid], clock)
        sink = Sink(sink_cfg, sink_mesh, clock)
        ranges_sub = sink_mesh.subscribe(
            KEYS.all_ranges(), maxsize=4096, overflow=Overflow.DROP_OLDEST
        )
        t = Team(sim, clock, sink, sink_mesh, agents, meshes, ports, RangeLog(), {}, tasks)

        def spawn(name: str, coro: Coroutine[Any, Any, None]) -> None:
            tasks[name] = asyncio.create_task(coro, name=name)

        spawn("simulation", step_simulation(sim, pace))
        spawn("sink", sink.run())
        for rid, agent in agents.items():
            spawn(f"agent-{rid}", agent.run())
        spawn("recorder", _record(t))
        spawn("ranges", _collect_ranges(ranges_sub, t.ranges))
        try:
            yield t
        finally:
            for task in tasks.values():
                task.cancel()
            await asyncio.gather(*tasks.values(), return_exceptions=True)
            ranges_sub.close()


def fused_agents(t: Team, rids: list[int]) -> MergedGrid:
    """The map the sink should hold: every listed agent's own grid, fused."""
    ref = MergedGrid(t.sink.merged.config)
    for rid in rids:
        grid = t.agents[rid].grid
        for key in grid.tiles:
            ref.apply(str(rid), key, grid.version(key), grid.encode_tile(key))
    return ref


async def sink_catches_up(t: Team, rids: list[int]) -> None:
    """Ask each robot for what the sink lacks (what a restart or reappearance triggers),
    until the sink holds every tile version the agents have."""

    def complete() -> bool:
        held = t.sink.merged.holdings()
        return all(held.get(str(r), {}) == t.agents[r].grid.versions() for r in rids)

    async with asyncio.timeout(WAIT_S):
        while not complete():
            for rid in rids:
                await t.sink.fetch_missing(rid)


# ------------------------------------------------------------------------------ multi-hop


@pytest.mark.slow
async def test_a_chain_of_robots_relays_poses_and_tiles_to_the_sink(tmp_path: Path) -> None:
    async with team(tmp_path, "corridor", 4, chain) as t:
        ids = sorted(t.agents)
        far = ids[-1]
        sink_zid = t.sink_mesh.zid
        await t.run_until(70.0)
        # the far end has no link to the sink: only its neighbour in the chain
        info = t.meshes[far].info()
        assert sink_zid not in info.routers
        assert sink_zid not in info.peers
        assert len(info.routers) == 1
        # yet its poses and tiles reach the sink over three hops, and are fresh
        view = t.sink.robots[far]
        assert view.alive
        assert view.last_pose is not None
        assert t.clock.now() - view.last_pose.t < 2.0
        assert view.tiles > 0
        # and its map query goes the same way
        await sink_catches_up(t, ids)
        assert t.sink.merged_grid().same_cells(fused_agents(t, ids).merged())
        # the far robot localised from anchors two and three hops away (measured max 0.17 m)
        assert {0, 1} <= {p for r, _, peers in t.ranges.rows if r == far for p in peers}
        assert t.agents[far].counters.fixes >= 3
        for rid in ids:
            assert t.max_error_m(rid) < 0.5, rid


# ------------------------------------------------------------------------------ a robot dies


@pytest.mark.slow
async def test_a_killed_robot_is_dropped_and_the_schedule_reforms(tmp_path: Path) -> None:
    async with team(tmp_path, "corridor", 5) as t:
        ids = sorted(t.agents)
        victim = ids[-1]
        survivors = ids[:-1]
        await t.run_until(55.0)
        # before: the victim is a member, gets windows, and is ranged to as an anchor
        assert all(victim in t.agents[r].schedule.members for r in survivors)
        assert t.ranges.to_peer(victim, after_s=0.0)
        fixes_before = {r: t.agents[r].counters.fixes for r in survivors}
        x_before = {r: t.sim.true_pose(r)[0] for r in survivors}

        t_kill = t.clock.now()
        await t.kill(victim)
        t_seen = await t.eventually(
            lambda: (
                all(victim not in t.agents[r].alive for r in survivors)
                and not t.sink.robots[victim].alive
            )
        )
        # A closed session is noticed at once, not after a lease: the 3 s lease would take
        # ~2.75 s of real time (zenoh.md §4). Measured 0.01-0.25 s real on a loaded machine.
        assert t.clock.real_s(t_seen - t_kill) < 1.5
        await t.run_until(t_seen + 60.0)

        window_s = t.agents[survivors[0]].config.window_s
        for rid in survivors:
            sched = t.agents[rid].schedule
            assert victim not in sched.members
            # no window is given to the victim from one window after the notice on
            owners = {s.owner for s in sched.slots(t_seen + window_s, t_seen + 60.0)}
            assert victim not in owners
            assert owners - {None} == set(survivors)
            assert t.agents[rid].counters.schedule_reforms >= 1
            assert t.agents[rid].neighbours.get(victim) is None
        # the survivors agree on who owns every slot after the change
        probe = [t_seen + window_s * (k + 1.5) for k in range(8)]
        for ts in probe:
            assert len({t.agents[r].schedule.owner_at(ts) for r in survivors}) == 1, ts
        # nobody ranges to the victim once its window of notice has passed (a round that began
        # before the notice may still finish: at most one window)
        assert not t.ranges.to_peer(victim, after_s=t_seen + window_s)
        # every survivor still drives down the corridor in its windows (about 0.2 m/s for a
        # quarter of the time: 3 m in 60 s; measured >= 2.4 m) and keeps getting fixes
        for rid in survivors:
            assert t.sim.true_pose(rid)[0] - x_before[rid] > 1.0, rid
            assert t.agents[rid].counters.fixes >= fixes_before[rid] + 2, rid
            assert t.max_error_m(rid) < 0.5, rid  # measured max 0.16 m


# ------------------------------------------------------------------------------ a rogue session


ROGUE_BASE_ID = 20  # kind i goes on robot 20 + i's keys: no two kinds (nor an honest robot's
# messages) share a key, so a receiver's inbox, which keeps the newest message per key, never
# folds one into another and every kind is counted


def _rogue_payloads() -> list[tuple[str, bytes, DropReason]]:
    def pose(rid: int, **over: object) -> bytes:
        d = PoseMsg(
            robot=rid, t=1.0, seq=1, x=0.0, y=0.0, theta=0.0,
            cov=(1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), source="fix", n_anchors=3,
        ).model_dump()  # fmt: skip
        d.update(over)
        out: bytes = msgpack.packb(d, use_bin_type=True)
        return out

    def tile(rid: int, **over: object) -> bytes:
        d = TileMsg(
            robot=rid, t=1.0, tx=0, ty=0, version=10**6, resolution_m=0.05, tile_cells=64,
            data=b"x",
        ).model_dump()  # fmt: skip
        d.update(over)
        out: bytes = msgpack.packb(d, use_bin_type=True)
        return out

    kinds: list[tuple[str, Callable[[int], bytes], DropReason]] = [
        ("pose", lambda r: b"\xc1garbage", DropReason.MSGPACK),
        ("pose", lambda r: pose(r, v=7), DropReason.VERSION),
        ("pose", lambda r: pose(r, x=math.nan), DropReason.NAN),
        ("pose", lambda r: pose(r, y=-math.inf), DropReason.NAN),
        ("pose", lambda r: pose(r, robot=r + 100), DropReason.KEY_MISMATCH),
        ("pose", lambda r: pose(r, cov=[1, 2]), DropReason.SCHEMA),
        ("tile", lambda r: tile(r, data=b"\0" * (MAX_TILE_BYTES + 1)), DropReason.OVERSIZE),
        ("tile", lambda r: tile(r, robot=r + 100), DropReason.KEY_MISMATCH),
        ("tile", lambda r: tile(r), DropReason.TILE_DATA),  # a huge version of junk bytes
        ("tile", lambda r: tile(r, tile_cells=16), DropReason.SCHEMA),
    ]
    out = []
    for i, (kind, make, reason) in enumerate(kinds):
        rid = ROGUE_BASE_ID + i
        key = KEYS.pose(rid) if kind == "pose" else KEYS.tile(rid, 0, 0)
        out.append((key, make(rid), reason))
    return out


@pytest.mark.slow
async def test_a_rogue_sessions_garbage_is_dropped_and_the_run_is_unaffected(
    tmp_path: Path,
) -> None:
    bad = _rogue_payloads()
    async with team(tmp_path, "corridor", 4) as t:
        ids = sorted(t.agents)
        rogue = Mesh(loopback_settings(None, [t.ports[None]], mode="client"))
        async with rogue:
            await t.run_until(15.0)
            # one bad message every 0.2 s of team time for 40 s, round robin, while the team
            # initialises and maps
            sent = 0
            while t.clock.now() < 55.0:
                key, payload, _ = bad[sent % len(bad)]
                rogue.put(key, payload)
                sent += 1
                await t.clock.sleep(0.2)
                t.check()
        await t.run_until(65.0)
        per_kind = sent // len(bad)
        drops = t.sink.drops
        assert set(drops.as_dict()) == {r.value for _, _, r in bad}  # nothing honest dropped
        assert drops.total <= sent
        for reason in {r for _, _, r in bad}:
            n_sent = sum(1 for i in range(sent) if bad[i % len(bad)][2] is reason)
            assert drops[reason] >= 0.8 * n_sent, (reason, n_sent, drops.as_dict())
        poses_sent = sum(1 for i in range(sent) if "/pose" in bad[i % len(bad)][0])
        for rid in ids:
            agent_drops = t.agents[rid].drops  # the agents hear the pose garbage
            assert agent_drops.total >= 0.8 * poses_sent, agent_drops.as_dict()
            assert agent_drops[DropReason.NAN] >= 0.8 * 2 * per_kind, agent_drops.as_dict()
            assert len(t.agents[rid].neighbours) == len(ids) - 1
        # the map holds exactly the agents' own tiles: nothing of the rogue's got in
        await sink_catches_up(t, ids)
        assert t.sink.merged.holdings() == {str(r): t.agents[r].grid.versions() for r in ids}
        assert t.sink.merged_grid().same_cells(fused_agents(t, ids).merged())
        # and localisation is as good as in a clean run (measured max 0.15 m)
        for rid in ids:
            assert t.agents[rid].counters.fixes >= 3, rid
            assert t.max_error_m(rid) < 0.5, rid
