"""The ``teamd`` command line: thin, it loads settings, configures logging and runs a daemon.

Known errors (``TeamdError``) print one line and exit 1 so systemd's ``Restart=on-failure``
behaves; SIGTERM cancels the main task so cleanup (motors stopped, sessions closed) runs.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Coroutine
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from pydantic import ValidationError

from teamd.errors import TeamdError
from teamd.signals import run_until_signalled

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="TEAM: trilateration for exploration and mapping with robot teams over Zenoh.",
)
map_app = typer.Typer(no_args_is_help=True, help="Map files: convert between formats.")
app.add_typer(map_app, name="map")

log = logging.getLogger("teamd")


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * verbose
    # Under systemd journald stamps the time, so plain lines.
    fmt = "%(levelname)s %(name)s: %(message)s"
    if sys.stderr.isatty():
        fmt = "%(asctime)s " + fmt
    logging.basicConfig(level=max(level, logging.DEBUG), format=fmt, stream=sys.stderr)


def _run(coro: Coroutine[Any, Any, int | None]) -> int:
    return run_until_signalled(coro, "teamd")


Verbose = Annotated[int, typer.Option("--verbose", "-v", count=True, help="More log output.")]


@app.command()
def sim(
    world: Annotated[str, typer.Option(help="corridor, ymaze, lavatube, or a scenario .toml")] = (
        "lavatube"
    ),
    robots: Annotated[int, typer.Option(min=1, help="Number of robots.")] = 4,
    duration: Annotated[
        float, typer.Option(help="Simulated seconds (default: the scenario's, 1500 s)")
    ] = 0.0,
    speedup: Annotated[float, typer.Option(min=0.1, help="Simulated seconds per real second.")] = (
        20.0
    ),
    mode: Annotated[str, typer.Option(help="tdma or concurrent")] = "tdma",
    estimator: Annotated[
        str, typer.Option(help="auto (= team, the joint filter), paper, fix, ekf or team")
    ] = "auto",
    lidar_hz: Annotated[float, typer.Option(help="LiDAR rate in Hz (paper: 5, throttled 0.1)")] = (
        5.0
    ),
    lidar_aid: Annotated[
        float, typer.Option(help="team: match scans to the own map at this rate (Hz); 0 = off")
    ] = 0.0,
    seed: Annotated[int, typer.Option(help="Seed of the world and the sensor noise.")] = 0,
    out: Annotated[Path, typer.Option(help="Output directory.")] = Path("teamd-out"),
    hil: Annotated[
        int, typer.Option(help="Robots whose agents use the real drivers over emulated ptys.")
    ] = 0,
    start_sigma: Annotated[
        float,
        typer.Option(min=1e-6, help="How well the robots are told their start positions (m, 1σ)."),
    ] = 0.01,
    start_heading_sigma: Annotated[
        float,
        typer.Option(min=1e-6, help="... and their start headings (rad, 1σ); 0.005 is a jig."),
    ] = 0.005,
    odometry_prior: Annotated[
        str,
        typer.Option(
            help="sim: the robots are told which systematic odometry errors the simulated "
            "bases make (the paper's: none); hardware: a real Burger's priors."
        ),
    ] = "sim",
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    verbose: Verbose = 0,
) -> None:
    """Run the simulated mission: N agents and a sink on loopback Zenoh, one process."""
    from teamd.mission import MissionSettings, run_mission

    _setup_logging(verbose)
    if mode not in ("tdma", "concurrent"):
        raise typer.BadParameter(f"mode must be tdma or concurrent, not {mode!r}")
    m: Literal["tdma", "concurrent"] = "tdma" if mode == "tdma" else "concurrent"
    if odometry_prior not in ("sim", "hardware"):
        raise typer.BadParameter(f"odometry-prior must be sim or hardware, not {odometry_prior!r}")
    prior: Literal["sim", "hardware"] = "sim" if odometry_prior == "sim" else "hardware"
    settings = MissionSettings(
        world=world,
        robots=robots,
        duration_s=duration or None,
        speedup=speedup,
        mode=m,
        estimator=estimator,
        lidar_rate_hz=lidar_hz,
        lidar_aid_hz=lidar_aid,
        seed=seed,
        out_dir=out,
        hil_robots=hil,
        start_sigma_m=start_sigma,
        start_heading_sigma_rad=start_heading_sigma,
        odometry_prior=prior,
        progress=progress,
    )
    raise typer.Exit(_run(run_mission(settings)))


@app.command()
def agent(
    config: Annotated[Path, typer.Option("--config", "-c", help="The robot's TOML config.")],
    verbose: Verbose = 0,
) -> None:
    """Run one robot's daemon (as the systemd service does)."""
    from teamd.config import load_agent_config
    from teamd.daemon import run_agent_daemon

    _setup_logging(verbose)
    try:
        cfg = load_agent_config(config)
    except TeamdError as exc:
        typer.echo(f"teamd: error: {exc}", err=True)
        raise typer.Exit(1) from exc
    raise typer.Exit(_run(run_agent_daemon(cfg)))


@app.command()
def sink(
    config: Annotated[Path, typer.Option("--config", "-c", help="The sink's TOML config.")],
    verbose: Verbose = 0,
) -> None:
    """Run the data sink daemon: merge the team's maps."""
    from teamd.config import load_sink_config
    from teamd.daemon import run_sink_daemon

    _setup_logging(verbose)
    try:
        cfg = load_sink_config(config)
    except TeamdError as exc:
        typer.echo(f"teamd: error: {exc}", err=True)
        raise typer.Exit(1) from exc
    raise typer.Exit(_run(run_sink_daemon(cfg)))


@app.command()
def status(
    connect: Annotated[
        list[str], typer.Option(help="Zenoh endpoint(s) of a team node, e.g. tcp/127.0.0.1:7447")
    ],
    team: Annotated[str, typer.Option(help="Team name.")] = "team",
    timeout: Annotated[float, typer.Option(help="Seconds to listen.")] = 3.0,
    verbose: Verbose = 0,
) -> None:
    """Show a live team as seen over Zenoh."""
    from teamd.daemon import show_status

    _setup_logging(verbose)
    raise typer.Exit(_run(show_status(connect, team, timeout)))


@app.command(name="eval")
def eval_(
    quick: Annotated[
        bool, typer.Option(help="CI subset: corridor, 4 simulated min, < 3 min.")
    ] = False,
    out: Annotated[Path | None, typer.Option(help="Results directory.")] = None,
    docs: Annotated[bool, typer.Option(help="Copy RESULTS.md and figures to docs/.")] = False,
    speedup: Annotated[float, typer.Option(help="Simulated s per real s (0: default).")] = 0.0,
    jobs: Annotated[int, typer.Option(help="Missions / rbpf-slam runs at once (0: 2).")] = 0,
    no_slam: Annotated[bool, typer.Option("--no-slam", help="Skip the MRPT rows.")] = False,
    odometry: Annotated[
        str,
        typer.Option(
            help="paper (Table II, near exact) or budget (1 % wheel scale, 0.05 °/s gyro bias; "
            "--docs writes docs/RESULTS_budget.md)"
        ),
    ] = "paper",
    worlds: Annotated[str, typer.Option(help="Comma-separated worlds (default: all 3).")] = "",
    modes: Annotated[str, typer.Option(help="tdma,concurrent or one of them.")] = "",
    estimators: Annotated[str, typer.Option(help="Of paper,ekf,team (default: all).")] = "",
    verbose: Verbose = 0,
) -> None:
    """Run the paper's experiment matrix against MRPT's rbpf-slam and write RESULTS.md."""
    import os
    import shlex

    from teamd.eval.harness import EvalSettings, publish, run

    _setup_logging(verbose)
    # One BLAS thread per process: the harness runs several processes on few cores. Set
    # before the worker processes start (they inherit it).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    command = "teamd " + shlex.join(sys.argv[1:])
    command = f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']} {command}"
    extra: dict[str, Any] = {"command": command, "slam": not no_slam}
    if speedup > 0:
        extra["speedup"] = speedup
    if jobs > 0:
        extra["jobs"] = jobs
    extra["odometry"] = odometry
    if odometry == "budget":
        extra["slam_diagnosis"] = False  # the proposals' comparison is made on the paper's
    for name, value in (("worlds", worlds), ("modes", modes), ("estimators", estimators)):
        if value:
            extra[name] = tuple(v.strip() for v in value.split(",") if v.strip())
    try:
        s = (
            EvalSettings.quick_subset(out or Path("teamd-eval-quick"), **extra)
            if quick
            else EvalSettings(out_dir=out or Path("teamd-eval"), **extra)
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "settings"
        typer.echo(f"teamd eval: bad setting {where}: {first['msg']}", err=True)
        raise typer.Exit(2) from exc
    try:
        md = run(s)
        if docs:
            md = publish(md, Path("docs"), "RESULTS" if odometry == "paper" else "RESULTS_budget")
    except TeamdError as exc:
        typer.echo(f"teamd eval: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(str(md))


@app.command(
    "sim-server",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
)
def sim_server(ctx: typer.Context) -> None:
    """Serve a simulated world's devices as ptys for separate `teamd agent` processes.

    Options are teamd.sim.server's: --world, --robots, --seed, --speedup, --link-dir, ...
    """
    from teamd.sim.server import main as server_main

    raise typer.Exit(server_main(list(ctx.args)))


@map_app.command("export")
def map_export(
    src: Annotated[Path, typer.Argument(help="A map: .yaml (map_server) or a sink state dir.")],
    dst: Annotated[Path, typer.Argument(help="Output: .yaml (map_server) or .png")],
) -> None:
    """Convert a map between the map_server format, a sink's state directory and PNG."""
    from teamd.daemon import export_map

    try:
        export_map(src, dst)
    except TeamdError as exc:
        typer.echo(f"teamd: error: {exc}", err=True)
        raise typer.Exit(1) from exc


def main() -> None:
    app()


if __name__ == "__main__":
    main()
