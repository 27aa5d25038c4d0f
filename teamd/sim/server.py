"""The simulated world as a device server, for agents running as separate OS processes.

``serve_world`` owns one :class:`~teamd.sim.simulation.Simulation` and serves every robot's
devices as :class:`~teamd.sim.hil.HilRobot` ptys under ``link_dir/robot<id>/{pozyx,lidar,opencr}``.
Each robot's ``teamd agent`` then opens them with a hardware device block, exactly as on the
robot. Run it as ``python -m teamd.sim.server --world corridor --robots 4 --link-dir DIR``.

Shared time: ScaledClock is built on ``time.monotonic``, which on Linux is one clock for every
process of the host, so team time ``t = (monotonic() - t0_mono) · speedup`` is the same in all of
them given ``t0_mono`` and ``speedup``. The server writes both into the ready file; an agent's
``[clock] kind = "scaled", speedup, start_mono`` block (see the HIL section of the README) makes
its daemon use the same clock.

Files in ``link_dir``:

- ``ready.json`` once every pty is up (written atomically): ``{"speedup", "t0_mono", "world",
  "seed", "lidar_model", "pid", "robots": {"<id>": {"ports": {...}, "start": [x, y, theta],
  "target_heading_rad", "waypoints"}}}``; the same JSON is printed as one line on stdout.
- ``status.json`` every ``status_period_s`` real seconds and on exit: simulated time, lag
  warnings, each robot's :meth:`HilRobot.status` (watchdog trips, last commanded velocity,
  torque, packets sent, rangings).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
import time
from contextlib import AsyncExitStack
from pathlib import Path

from teamd.errors import ConfigError
from teamd.signals import run_until_signalled
from teamd.sim.hil import HilRobot, LidarModel
from teamd.sim.simulation import SimParams, Simulation
from teamd.sim.world import World, load_world
from teamd.tdma_clock import ScaledClock

log = logging.getLogger(__name__)

__all__ = ["READY_FILE", "STATUS_FILE", "main", "serve_world", "shared_clock"]

READY_FILE = "ready.json"
STATUS_FILE = "status.json"


def shared_clock(speedup: float, t0_mono: float) -> ScaledClock:
    """Team time ``(time.monotonic() - t0_mono) · speedup``: the same in every process."""
    # ScaledClock counts from its construction; start it where t0_mono puts that instant.
    # (The two monotonic reads are microseconds apart: microseconds of team time.)
    return ScaledClock(speedup, start_s=(time.monotonic() - t0_mono) * speedup)


def _write_json(path: Path, data: object) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, default=str), encoding="utf-8")
    os.replace(tmp, path)


async def serve_world(
    world: str | Path | World,
    robots: int,
    seed: int,
    speedup: float,
    link_dir: Path,
    t0_mono: float,
    *,
    lidar_model: LidarModel = "lds01",
    params: SimParams | None = None,
    status_period_s: float = 0.5,
) -> None:
    """Serve ``robots`` robots of ``world`` on ptys under ``link_dir`` until cancelled.

    The simulation's time is :func:`shared_clock` ``(speedup, t0_mono)``; before ``t0_mono``
    team time is negative and the robots stand at their starts.
    """
    if robots < 1:
        raise ConfigError(f"serve_world: robots must be >= 1, got {robots}")
    if not status_period_s > 0:
        raise ConfigError(f"serve_world: status_period_s must be > 0, got {status_period_s}")
    w = world if isinstance(world, World) else load_world(world, seed=seed, n_robots=robots)
    sim = Simulation(w, params, seed=seed, n_robots=robots, record=False)
    clock = shared_clock(speedup, t0_mono)
    link_dir = Path(link_dir)
    link_dir.mkdir(parents=True, exist_ok=True)
    starts = {r.robot_id: r for r in w.scenario.robots}
    hils: dict[int, HilRobot] = {}

    def status() -> dict[str, object]:
        return {
            "t_s": sim.t_s,
            "clock_s": clock.now(),
            "lag_warnings": sim.lag_warnings,
            "robots": {str(rid): h.status() for rid, h in hils.items()},
        }

    async with AsyncExitStack() as stack:
        for rid in sim.robot_ids:
            hils[rid] = await stack.enter_async_context(
                HilRobot(
                    sim,
                    rid,
                    speedup=speedup,
                    lidar_model=lidar_model,
                    link_dir=link_dir / f"robot{rid}",
                )
            )
        stack.callback(lambda: _write_json(link_dir / STATUS_FILE, status()))
        ready = {
            "speedup": speedup,
            "t0_mono": t0_mono,
            "world": w.name,
            "seed": seed,
            "lidar_model": lidar_model,
            "pid": os.getpid(),
            "robots": {
                str(rid): {
                    "ports": h.ports,
                    "start": [starts[rid].x_m, starts[rid].y_m, starts[rid].theta_rad],
                    "target_heading_rad": starts[rid].target_heading_rad,
                    "waypoints": [list(p) for p in starts[rid].waypoints],
                }
                for rid, h in hils.items()
            },
        }
        _write_json(link_dir / READY_FILE, ready)
        log.info("serving %d robots of %s under %s", len(hils), w.name, link_dir)
        print(json.dumps(ready), flush=True)

        async def report() -> None:
            while True:
                _write_json(link_dir / STATUS_FILE, status())
                await asyncio.sleep(status_period_s)

        async with asyncio.TaskGroup() as tg:
            tg.create_task(sim.run(clock), name="simulation")
            tg.create_task(report(), name="status")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m teamd.sim.server",
        description="Serve a simulated world's robots as emulated Pozyx/LDS/OpenCR ptys.",
    )
    p.add_argument("--world", default="corridor", help="corridor, ymaze, lavatube or a .toml")
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speedup", type=float, default=5.0, help="simulated s per real s")
    p.add_argument("--link-dir", type=Path, required=True)
    p.add_argument(
        "--t0-mono",
        type=float,
        default=None,
        help="time.monotonic() instant of team time 0 (default: now)",
    )
    p.add_argument("--lidar-model", choices=("lds01", "lds02"), default="lds01")
    p.add_argument("--status-period", type=float, default=0.5, help="real seconds")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """The server's command line: SIGTERM/SIGINT end it cleanly (exit 0)."""
    args = _parse(argv)
    logging.basicConfig(
        level=max(logging.WARNING - 10 * args.verbose, logging.DEBUG),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    t0 = time.monotonic() if args.t0_mono is None else args.t0_mono

    return run_until_signalled(
        serve_world(
            args.world,
            args.robots,
            args.seed,
            args.speedup,
            args.link_dir,
            t0,
            lidar_model=args.lidar_model,
            status_period_s=args.status_period,
        ),
        "teamd sim server",
    )


if __name__ == "__main__":
    sys.exit(main())
