"""Settings of the daemons, loaded from TOML files.

Every model forbids unknown keys: a typo in a config file is an error naming the file, the key
and the reason, never silently ignored. ``load_agent_config`` and ``load_sink_config`` are what
``teamd agent --config`` and ``teamd sink --config`` call.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from teamd.errors import ConfigError, ScheduleError
from teamd.localize import OdomNoise
from teamd.mesh import MeshSettings

__all__ = [
    "AgentConfig",
    "ClockSettings",
    "HardwareDevices",
    "SimDevices",
    "SinkConfig",
    "load_agent_config",
    "load_sink_config",
]

_ODOM = OdomNoise()  # the hardware defaults of the systematic odometry priors


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class HardwareDevices(_Strict):
    """The TurtleBot3 Burger's devices on serial ports (udev names from deploy/99-teamd.rules)."""

    kind: Literal["hardware"] = "hardware"
    pozyx_port: str | None = "/dev/pozyx"  # None: find by USB vendor id 0483
    lidar_port: str = "/dev/lds"
    lidar_model: Literal["lds01", "lds02"] = "lds01"
    opencr_port: str = "/dev/opencr"


class SimDevices(_Strict):
    """Simulated devices (the agent code is the same; only this block differs)."""

    kind: Literal["sim"] = "sim"
    world: str = "lavatube"
    seed: int = 0


class ClockSettings(_Strict):
    """Team time: real (robots), or scaled (processes serving one simulated world on a host)."""

    kind: Literal["real", "scaled"] = "real"
    speedup: Annotated[float, Field(gt=0)] = 1.0
    start_mono: float | None = None  # time.monotonic() at team time 0 (the sim server's t0_mono)
    epoch_unix_s: float | None = None  # RealClock epoch; None: team time is Unix time


class AgentConfig(_Strict):
    """One robot's daemon: ``teamd agent --config robot0.toml``."""

    robot_id: Annotated[int, Field(ge=0, le=65535)]
    team: str = "team"
    mode: Literal["tdma", "concurrent"] = "tdma"
    window_s: Annotated[float, Field(gt=0)] = 5.0
    buffer_s: Annotated[float, Field(ge=0)] = 0.3
    # "team": the joint filter over the whole team: in TDMA handed from mover to mover
    # (teamd.teamfilter), in concurrent mode replicated on every robot from everyone's raw
    # odometry and ranges (teamd.replica). "auto" (the default) is "team"; "ekf" is the
    # per-robot filter, "paper" the paper's centroid trilateration, "fix" a fix per round
    estimator: Literal["auto", "paper", "fix", "ekf", "team"] = "auto"
    # estimator "team": every round of the mover's window goes into the joint filter, moving
    # or not; > 0 stops the drive this long before the window's buffer so the window also ends
    # with rounds taken standing (3 anchors x 10 samples at the Pozyx's 20 Hz = 1.5 s a round)
    team_stop_round_s: Annotated[float, Field(ge=0)] = 0.0
    # estimator "team": fuse the rounds taken while driving too (False: only those taken
    # standing, which needs team_stop_round_s > 0)
    team_moving_rounds: bool = True
    # estimator "team": a moving round's range sigmas are scaled by this. Its ranges are right
    # against the truth (lavatube, seed 1: residual mean 1 mm, sigma 3.2 cm for a modelled
    # 3.6 cm), but fused at face value they pulled the team off across the tube (RMSE 1.21 m,
    # max 2.84 m against 0.21 m / 0.48 m at 3x; standing rounds only: 0.07 m / 0.28 m): their
    # errors are not independent of the heading and timing they are corrected with
    team_moving_sigma_factor: Annotated[float, Field(ge=1.0, le=100.0)] = 3.0
    # estimator "team": how long a mover waits, at the start of its window, for the joint state
    # its predecessor published at the end of its own; after that it goes on with what it holds
    # (counted as team_handover_late)
    team_handover_wait_s: Annotated[float, Field(ge=0)] = 0.5
    # estimator "team": match the mover's scans to its own map (teamd.scanaid) at most this
    # often and fuse the cross-track/heading constraint into the joint filter; 0 = off
    lidar_aid_hz: Annotated[float, Field(ge=0, le=20)] = 0.0
    # Where the base's odometry heading comes from (teamd.localize.OdomNoise.heading): the
    # TurtleBot3 firmware's IMU yaw, or the wheels (use_imu: false).
    odom_heading: Literal["imu", "wheels"] = "imu"
    # The base's systematic odometry errors, which the fusing filters estimate as states: the
    # wheel-radius scale error (1 sigma, relative), the gyro's initial yaw-rate bias (1 sigma)
    # and its random walk (rad/s/sqrt(s)). The defaults are a real Burger's. 0 says the base
    # has none (calibrated out, or the paper's simulated odometry): the state then stays at 0.
    odom_scale_sigma: Annotated[float, Field(ge=0, le=0.2)] = _ODOM.scale_sigma
    gyro_bias_sigma_radps: Annotated[float, Field(ge=0, le=0.1)] = _ODOM.gyro_bias_sigma_radps
    gyro_bias_walk_radps: Annotated[float, Field(ge=0, le=0.01)] = _ODOM.bias_walk_radps
    ranging_samples: Annotated[int, Field(ge=1, le=100)] = 10
    # The radio's per-sample range sigma (the paper's UWB model, 0.1 m): a burst's mean range
    # counts with max(spread, uwb_sigma_m)/sqrt(n) (teamd.localize.burst_sigma).
    uwb_sigma_m: Annotated[float, Field(gt=0, le=5.0)] = 0.1
    sync_timeout_s: Annotated[float, Field(gt=0)] = 0.1
    pose_rate_hz: Annotated[float, Field(gt=0)] = 10.0
    map_rate_hz: Annotated[float, Field(gt=0)] = 1.0
    odom_rate_hz: Annotated[float, Field(gt=0)] = 20.0
    max_anchors: Annotated[int, Field(ge=3)] = 6
    anchor_max_age_s: Annotated[float, Field(gt=0)] = 2.0
    # Known initial pose in the team frame (x_m, y_m, theta_rad); None: the frame comes from
    # pairwise ranges (paper §III-A).
    initial_pose: tuple[float, float, float] | None = None
    # False: the heading of initial_pose is unknown; the robot finds it (and, with unknown
    # positions, the frame's handedness) from a short L-shaped move (paper §III-A).
    initial_heading_known: bool = True
    # How well initial_pose is known (1 sigma): its position, and its heading when known. The
    # team's common heading is unobservable to ranges, so in concurrent mode this sigma is what
    # holds it: at 0.05 rad the simulated corridor team's track bent 0.65 m in 10 minutes, at
    # 0.005 rad 0.18 m (README "Drift"). Give what the placement achieves (a jig, a mark).
    initial_sigma_m: Annotated[float, Field(gt=0, le=10.0)] = 0.05
    initial_heading_sigma_rad: Annotated[float, Field(gt=0, le=math.pi)] = 0.05
    init_move_m: Annotated[float, Field(gt=0.05, le=2.0)] = 0.3
    # With known initial positions: estimate a UWB range offset from the known distances in the
    # first window and subtract it afterwards (paper §III-A "sensor auto-calibration").
    range_bias: Literal["off", "global", "pair"] = "global"
    target_heading_rad: float = 0.0
    waypoints: tuple[tuple[float, float], ...] = ()
    team_members: tuple[int, ...] = ()
    grid_resolution_m: Annotated[float, Field(gt=0)] = 0.05
    state_dir: Path | None = None
    clock: ClockSettings = Field(default_factory=ClockSettings)
    mesh: MeshSettings = Field(default_factory=MeshSettings)
    devices: HardwareDevices | SimDevices = Field(
        default_factory=HardwareDevices, discriminator="kind"
    )

    @model_validator(mode="before")
    @classmethod
    def _resolve_auto(cls, data: object) -> object:
        # resolved here, so every reader of the config sees the estimator that runs
        if isinstance(data, dict) and data.get("estimator", "auto") == "auto":
            data = {**data, "estimator": "team"}
        return data

    @model_validator(mode="after")
    def _schedule_allowed(self) -> AgentConfig:
        # The paper's bounds on W (Table III): longer than collecting the ranges, shorter than
        # driving out of radio range. TdmaSchedule raises ScheduleError; here it is a config error.
        from teamd.tdma_clock import ScheduleLimits, TdmaSchedule

        try:
            TdmaSchedule(
                [self.robot_id],
                window_s=self.window_s,
                buffer_s=self.buffer_s,
                mode=self.mode,
                limits=ScheduleLimits(range_samples=self.ranging_samples),
            )
        except ScheduleError as exc:
            raise ValueError(str(exc)) from exc
        return self

    @model_validator(mode="after")
    def _team_needs_turns(self) -> AgentConfig:
        drive_s = self.window_s - self.buffer_s
        if (
            self.estimator == "team"
            and self.mode == "tdma"
            and (self.team_stop_round_s + self.team_handover_wait_s >= drive_s)
        ):
            raise ValueError(
                f"team_stop_round_s {self.team_stop_round_s} + team_handover_wait_s"
                f" {self.team_handover_wait_s} leave no time to drive in a {self.window_s} s"
                " window"
            )
        return self

    @field_validator("initial_pose")
    @classmethod
    def _finite_pose(
        cls, v: tuple[float, float, float] | None
    ) -> tuple[float, float, float] | None:
        if v is not None and not all(math.isfinite(c) for c in v):
            raise ValueError("initial_pose must be finite")
        return v

    @field_validator("team")
    @classmethod
    def _team_name(cls, v: str) -> str:
        if not v or not all(c.isalnum() or c in "-_" for c in v):
            raise ValueError("team must be letters, digits, '-' or '_'")
        return v


class SinkConfig(_Strict):
    """The data sink's daemon: ``teamd sink --config sink.toml``."""

    team: str = "team"
    out_dir: Path = Path("teamd-out")
    state_dir: Path | None = None
    # real seconds between map writes (only when the map changed)
    write_period_s: Annotated[float, Field(gt=0)] = 5.0
    # a received tile reaches disk within this many seconds (one fsync per batch)
    persist_period_s: Annotated[float, Field(gt=0)] = 2.0
    status_period_s: Annotated[float, Field(gt=0)] = 1.0
    grid_resolution_m: Annotated[float, Field(gt=0)] = 0.05
    clock: ClockSettings = Field(default_factory=ClockSettings)
    mesh: MeshSettings = Field(default_factory=MeshSettings)


_M = TypeVar("_M", bound=BaseModel)


def _load(path: Path, model: type[_M]) -> _M:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: config file not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '<top>'}: {err['msg']}"
            for err in exc.errors()
        )
        raise ConfigError(f"{path}: {problems}") from exc


def load_agent_config(path: Path) -> AgentConfig:
    return _load(path, AgentConfig)


def load_sink_config(path: Path) -> SinkConfig:
    return _load(path, SinkConfig)
