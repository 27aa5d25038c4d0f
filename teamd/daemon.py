"""Daemon entry points behind the CLI: devices from configuration, systemd notify, the sink.

``run_agent_daemon`` opens the robot's devices named by its config (hardware drivers on serial
ports, which may be the simulator's emulated ptys) and its Zenoh session, then runs the Agent
until cancelled. The agent code is the same for hardware and simulation.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from contextlib import AsyncExitStack
from pathlib import Path

from teamd.agent import Agent, AgentDevices
from teamd.config import AgentConfig, ClockSettings, HardwareDevices, SinkConfig
from teamd.errors import ConfigError, MeshError
from teamd.grid import GridConfig, MergedGrid, OccupancyGrid
from teamd.io.base import Lidar
from teamd.mesh import Mesh, MeshSettings, Overflow
from teamd.sdnotify import Notifier
from teamd.sink import Sink, TileStore
from teamd.tdma_clock import Clock, RealClock, ScaledClock
from teamd.wire import Keys

log = logging.getLogger(__name__)

__all__ = ["export_map", "run_agent_daemon", "run_sink_daemon", "show_status"]


def make_clock(c: ClockSettings) -> Clock:
    if c.kind == "real":
        return RealClock(c.epoch_unix_s)
    start = 0.0 if c.start_mono is None else (time.monotonic() - c.start_mono) * c.speedup
    return ScaledClock(c.speedup, start_s=start)


async def open_hardware(stack: AsyncExitStack, dev: HardwareDevices, clock: Clock) -> AgentDevices:
    from teamd.io.lds import LDS01, LDS02
    from teamd.io.opencr import OpenCR, OpenCRSettings
    from teamd.io.pozyx import Pozyx, PozyxSettings

    # Data polls run at simulated-time rates on a scaled clock; heartbeats and reply timeouts
    # stay in real time (they guard the USB link). With speedup 1 these are the defaults.
    k = clock.speedup

    lidar: Lidar
    if dev.lidar_model == "lds01":
        lidar = LDS01(dev.lidar_port, now=clock.now)
    else:
        lidar = LDS02(dev.lidar_port, now=clock.now)
    radio = await stack.enter_async_context(
        Pozyx(dev.pozyx_port, PozyxSettings(poll_interval_s=0.002 / k), now=clock.now)
    )
    lidar = await stack.enter_async_context(lidar)
    base = await stack.enter_async_context(
        OpenCR(
            dev.opencr_port,
            OpenCRSettings(poll_period_s=0.05 / k, max_sample_age_s=0.1 / k),
            now=clock.now,
        )
    )
    return AgentDevices(radio, lidar, base)


async def run_agent_daemon(cfg: AgentConfig, *, clock: Clock | None = None) -> int:
    clock = clock or make_clock(cfg.clock)
    notifier = Notifier()
    if not isinstance(cfg.devices, HardwareDevices):
        raise ConfigError(
            "devices.kind = 'sim' runs inside `teamd sim`; for separate agent processes on a "
            "simulated world, point a hardware device block at the emulated ptys"
        )
    async with AsyncExitStack() as stack:
        devices = await open_hardware(stack, cfg.devices, clock)
        mesh = await stack.enter_async_context(Mesh(cfg.mesh))
        agent = Agent(cfg, devices, mesh, clock)
        notifier.ready(f"robot {cfg.robot_id} running")
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(agent.run(), name="agent")
                tg.create_task(notifier.watchdog_loop(), name="watchdog")
        finally:
            notifier.stopping()
    return 0


async def run_sink_daemon(cfg: SinkConfig, *, clock: Clock | None = None) -> int:
    clock = clock or make_clock(cfg.clock)
    notifier = Notifier()
    async with Mesh(cfg.mesh) as mesh:
        sink = Sink(cfg, mesh, clock, persist_period_s=cfg.persist_period_s)
        notifier.ready("sink running")
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(sink.run(), name="sink")
                tg.create_task(notifier.watchdog_loop(), name="watchdog")
        finally:
            notifier.stopping()
            sink.write_outputs()
    return 0


async def show_status(connect: list[str], team: str, timeout_s: float) -> int:
    """Print the sink's latest status as JSON; wait up to ``timeout_s`` for a node and a status."""
    keys = Keys(team)
    settings = MeshSettings(mode="client", listen=[], connect=connect)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        try:
            mesh = await Mesh(settings).__aenter__()
            break
        except MeshError:
            if loop.time() >= deadline:
                raise
            await asyncio.sleep(0.25)  # the node is not up yet: poll until the deadline
    try:
        sub = mesh.subscribe(keys.sink_status(), maxsize=4, overflow=Overflow.LATEST_PER_KEY)
        async with sub:
            try:
                async with asyncio.timeout(max(0.1, deadline - loop.time())):
                    async for sample in sub:
                        print(json.dumps(json.loads(sample.payload), indent=2))
                        return 0
            except TimeoutError:
                pass
        print(f"no sink status on {keys.sink_status()} within {timeout_s} s")
        return 1
    finally:
        await mesh.__aexit__(None, None, None)


def export_map(src: Path, dst: Path) -> None:
    """map_server YAML or a sink state directory in; map_server YAML or PNG out."""
    grid: OccupancyGrid
    if src.is_dir():
        merged = MergedGrid(GridConfig())
        for robot, tkey, version, data in TileStore(src).load():
            merged.apply(str(robot), tkey, version, data)
        grid = merged.merged()
    elif src.suffix in (".yaml", ".yml"):
        grid = OccupancyGrid.load_map_server(src)
    else:
        raise ConfigError(f"{src}: expected a map_server .yaml or a sink state directory")
    if dst.suffix in (".yaml", ".yml"):
        grid.save_map_server(dst)
    elif dst.suffix == ".png":
        grid.render_png(dst)
    else:
        raise ConfigError(f"{dst}: output must end in .yaml or .png")
