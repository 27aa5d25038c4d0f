"""The corridor mission as separate OS processes: a simulation server, 4 agents and a sink.

``python -m teamd.sim.server`` serves every robot's devices as emulated ptys; each robot's agent
is its own process running the real drivers on them; the sink is ``teamd sink``. All talk over
loopback Zenoh on free ports. The agents share the server's clock through ``time.monotonic``
(system-wide on Linux) and the speed-up.

Agents run as ``teamd agent --config robot<i>.toml`` once ``AgentConfig`` has the ``[clock]``
block (the daemon patch in docs/pending/hil.md); until then they run through the local runner
at the bottom of this file (``python tests/test_multiprocess.py agent ...``), which is that patch
applied outside the package, so the multi-process path is exercised either way.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

THIS = Path(__file__).resolve()
REPO = THIS.parents[1]
SPEEDUP = 5.0  # headroom for 6 processes on 2 shared cores
RUN_AFTER_JOIN_S = 40.0  # simulated seconds of mission once the whole team is up


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"cannot write {v} to TOML")
        return repr(v)
    if isinstance(v, str | Path):
        return json.dumps(str(v))
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml(doc: Mapping[str, object]) -> str:
    """A small TOML writer: top-level keys, then one level of tables."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, Mapping)]
    for k, v in doc.items():
        if isinstance(v, Mapping):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def _cli_has_clock() -> bool:
    from teamd.config import AgentConfig

    return "clock" in AgentConfig.model_fields


def _mesh(listen: int, connect: list[int]) -> dict[str, object]:
    return {
        "mode": "router",
        "listen": [f"tcp/127.0.0.1:{listen}"],
        "connect": [f"tcp/127.0.0.1:{p}" for p in connect],
    }


class _Procs:
    """The child processes of one test; anything still running at the end is killed."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, asyncio.subprocess.Process] = {}

    async def start(self, name: str, *args: str, stdout_pipe: bool = False) -> None:
        err = self._log(name)
        try:
            self.procs[name] = await asyncio.create_subprocess_exec(
                sys.executable,
                *args,
                cwd=REPO,
                stdout=asyncio.subprocess.PIPE if stdout_pipe else asyncio.subprocess.DEVNULL,
                stderr=err,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        finally:
            err.close()

    def _log(self, name: str) -> Any:
        return open(self.logs / f"{name}.log", "wb")

    async def stop(self, name: str, timeout_s: float = 20.0) -> int:
        proc = self.procs[name]
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
        return await asyncio.wait_for(proc.wait(), timeout_s)

    async def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.returncode is None:
                proc.kill()
                await proc.wait()

    def tail(self) -> str:
        out = []
        for name in self.procs:
            text = (self.logs / f"{name}.log").read_text(errors="replace")
            out.append(f"--- {name} (rc={self.procs[name].returncode}):\n{text[-3000:]}")
        return "\n".join(out)


def _read_status(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data


async def _wait_file_state(path: Path, pred: Any, timeout_s: float) -> dict[str, Any]:
    """Re-read a JSON file another process rewrites until ``pred(data)``; TimeoutError if not."""
    async with asyncio.timeout(timeout_s):
        while True:
            try:
                data = _read_status(path)
            except (FileNotFoundError, json.JSONDecodeError):
                data = {}
            if data and pred(data):
                return data
            await asyncio.sleep(0.2)  # the server rewrites it every 0.5 s; nothing to wait on


async def _client(settings: Any) -> Any:
    """A Mesh client to a node that may still be starting (retried for up to 60 s)."""
    from teamd.errors import MeshError
    from teamd.mesh import Mesh

    async with asyncio.timeout(60.0):
        while True:
            mesh = Mesh(settings)
            try:
                await mesh.__aenter__()
            except MeshError:
                await asyncio.sleep(0.5)  # the sink's process is still importing
                continue
            await mesh.__aexit__(None, None, None)
            return Mesh(settings)


@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_team_as_separate_processes_maps_and_stops_cleanly(tmp_path: Path) -> None:
    from teamd.grid import OccupancyGrid, compare_maps
    from teamd.mesh import Overflow, free_tcp_port, loopback_settings
    from teamd.sim.server import READY_FILE, STATUS_FILE
    from teamd.sim.world import load_world
    from teamd.wire import Keys

    use_cli = _cli_has_clock()
    links = tmp_path / "ptys"
    out = tmp_path / "sink-out"
    procs = _Procs(tmp_path)
    wall0 = time.monotonic()
    try:
        # 1. The world, its clock starting now.
        t0_mono = time.monotonic()
        await procs.start(
            "server",
            "-m",
            "teamd.sim.server",
            "--world=corridor",
            "--robots=4",
            "--seed=3",
            f"--speedup={SPEEDUP}",
            f"--link-dir={links}",
            f"--t0-mono={t0_mono!r}",
            stdout_pipe=True,
        )
        server = procs.procs["server"]
        assert server.stdout is not None
        line = await asyncio.wait_for(server.stdout.readline(), 60.0)
        assert line, f"server ended before it was ready:\n{procs.tail()}"
        ready = json.loads(line)
        assert ready == json.loads((links / READY_FILE).read_text())
        assert ready["speedup"] == SPEEDUP
        assert ready["t0_mono"] == t0_mono
        robots: dict[str, Any] = ready["robots"]
        assert sorted(robots) == ["0", "1", "2", "3"]

        # 2. Configs: a hardware device block on the served ptys, the shared clock.
        clock_block = {"kind": "scaled", "speedup": SPEEDUP, "start_mono": t0_mono}
        ports = [free_tcp_port() for _ in range(len(robots) + 1)]
        sink_doc: dict[str, object] = {
            "out_dir": str(out),
            "write_period_s": 1.0,
            "mesh": _mesh(ports[0], []),
        }
        if use_cli:
            sink_doc["clock"] = clock_block
        (tmp_path / "sink.toml").write_text(_toml(sink_doc))
        await procs.start(
            "sink", "-m", "teamd.cli", "sink", "--config", str(tmp_path / "sink.toml")
        )
        ids = sorted(int(r) for r in robots)
        for i, rid in enumerate(ids):
            r = robots[str(rid)]
            doc: dict[str, object] = {
                "robot_id": rid,
                "initial_pose": r["start"],
                "target_heading_rad": r["target_heading_rad"],
                "team_members": ids,
                "mesh": _mesh(ports[i + 1], [ports[0]]),
                "devices": {
                    "kind": "hardware",
                    "pozyx_port": r["ports"]["pozyx"],
                    "lidar_port": r["ports"]["lidar"],
                    "lidar_model": ready["lidar_model"],
                    "opencr_port": r["ports"]["opencr"],
                },
            }
            if r["waypoints"]:
                doc["waypoints"] = r["waypoints"]
            if use_cli:
                doc["clock"] = clock_block
            cfg = tmp_path / f"robot{rid}.toml"
            cfg.write_text(_toml(doc))
            if use_cli:
                await procs.start(f"agent{rid}", "-m", "teamd.cli", "agent", "--config", str(cfg))
            else:
                await procs.start(
                    f"agent{rid}",
                    str(THIS),
                    "agent",
                    f"--config={cfg}",
                    f"--speedup={SPEEDUP}",
                    f"--start-mono={t0_mono!r}",
                )

        # 3. Watch the sink's status over the mesh until the team has mapped for a while.
        keys = Keys("team")
        status: dict[str, Any] = {}
        joined_s: float | None = None
        async with await _client(loopback_settings(None, [ports[0]], mode="client")) as mesh:
            sub = mesh.subscribe(keys.sink_status(), maxsize=4, overflow=Overflow.LATEST_PER_KEY)
            async with sub, asyncio.timeout(120.0):
                async for sample in sub:
                    status = json.loads(sample.payload)
                    team_t = (time.monotonic() - t0_mono) * SPEEDUP
                    if joined_s is None and status["alive"] == ids:
                        joined_s = team_t
                    if joined_s is not None and team_t > joined_s + RUN_AFTER_JOIN_S:
                        break
        assert joined_s is not None
        assert status["alive"] == ids
        for rid in ids:
            view = status["robots"][str(rid)]
            assert view["poses"] > 10 * RUN_AFTER_JOIN_S * 0.5, view  # 10 Hz, half survive
            assert view["t"] > joined_s  # fresh, stamped on the shared clock
        assert status["map_area_m2"] > 5.0

        # 4. Real traffic on every robot's ptys, and no firmware watchdog ever fired.
        served = _read_status(links / STATUS_FILE)
        assert served["lag_warnings"] == 0 or served["t_s"] > joined_s
        for rid in ids:
            s = served["robots"][str(rid)]
            assert s["lidar"]["packets_sent"] > 300 * RUN_AFTER_JOIN_S * 0.5
            assert s["opencr"]["velocity_writes"] > 0
            assert s["opencr"]["watchdog_trips"] == 0, s["opencr"]
            assert s["opencr"]["torque_enabled"]
        assert sum(served["robots"][str(r)]["pozyx"]["rangings"] for r in ids) > 50

        # 5. SIGTERM: every agent exits 0 and leaves its motors stopped, torque off.
        for rid in ids:
            assert await procs.stop(f"agent{rid}") == 0, procs.tail()

        def stopped(data: dict[str, Any]) -> bool:
            return all(
                not data["robots"][str(r)]["opencr"]["torque_enabled"]
                and data["robots"][str(r)]["opencr"]["commanded"] == [0.0, 0.0]
                for r in ids
            )

        await _wait_file_state(links / STATUS_FILE, stopped, 10.0)

        # 6. The sink writes the merged map on the way out.
        assert await procs.stop("sink") == 0, procs.tail()
        grid = OccupancyGrid.load_map_server(out / "merged.yaml")
        world = load_world("corridor", seed=3, n_robots=4)
        err = compare_maps(grid, world.occupied, world.resolution_m, world.origin_xy)
        area = grid.explored_area_m2()
        wall_s = time.monotonic() - wall0
        print(
            f"merged map: known error {err.known_error:.3f}, "
            f"precision {err.occupied_precision:.3f}, {area:.1f} m²; wall {wall_s:.1f} s"
        )
        assert grid.explored_area_m2() > 5.0
        # Measured 0.03-0.13 over 6 runs at load 2.6-8: across processes the agents' scaled
        # clocks run ahead of a lagging server, so scans are sometimes placed at stale poses.
        # In-process runs (SimClock) give 2-6 %.
        assert err.known_error < 0.2
        # occupied precision, 12 runs on an idle machine: 0.567-0.671, before and after this
        # session's motion-model change alike (0.6 failed one run in three)
        assert err.occupied_precision > 0.5

        assert await procs.stop("server") == 0, procs.tail()
        assert not (links / "robot0" / "pozyx").exists()  # the ports went with it
    except BaseException:
        print(procs.tail())
        raise
    finally:
        await procs.kill_all()


# ---------------------------------------------------------------------------------------------
# The local agent runner: the proposed daemon patch, applied outside the package.


async def _run_local_agent(config: Path, speedup: float, start_mono: float) -> int:
    from contextlib import AsyncExitStack

    from teamd.agent import Agent, AgentDevices
    from teamd.config import HardwareDevices, load_agent_config
    from teamd.io.base import Lidar
    from teamd.io.lds import LDS01, LDS02
    from teamd.io.opencr import OpenCR
    from teamd.io.pozyx import Pozyx
    from teamd.mesh import Mesh
    from teamd.sim.hil import driver_settings
    from teamd.sim.server import shared_clock

    cfg = load_agent_config(config)
    dev = cfg.devices
    assert isinstance(dev, HardwareDevices)
    clock = shared_clock(speedup, start_mono)
    s = driver_settings(speedup)
    async with AsyncExitStack() as stack:
        radio = await stack.enter_async_context(Pozyx(dev.pozyx_port, s.pozyx, now=clock.now))
        lidar: Lidar = (
            LDS01(dev.lidar_port, now=clock.now)
            if dev.lidar_model == "lds01"
            else LDS02(dev.lidar_port, now=clock.now)
        )
        lidar = await stack.enter_async_context(lidar)
        base = await stack.enter_async_context(OpenCR(dev.opencr_port, s.opencr, now=clock.now))
        mesh = await stack.enter_async_context(Mesh(cfg.mesh))
        await Agent(cfg, AgentDevices(radio, lidar, base), mesh, clock).run()
    return 0


def _local_main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["agent"])
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--speedup", type=float, required=True)
    p.add_argument("--start-mono", type=float, required=True)
    args = p.parse_args()

    async def main() -> int:
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGTERM, signal.SIGINT):
            asyncio.get_running_loop().add_signal_handler(sig, task.cancel)
        try:
            return await _run_local_agent(args.config, args.speedup, args.start_mono)
        except asyncio.CancelledError:
            return 0

    return asyncio.run(main())


if __name__ == "__main__":
    sys.exit(_local_main())
