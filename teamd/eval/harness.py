"""The evaluation harness (``teamd eval``): the paper's experiment matrix against MRPT's RBPF.

:func:`run` runs, with fixed seeds, every combination of world × estimator × LiDAR rate × mode
as a simulated mission (:func:`teamd.mission.mission`), then MRPT's ``rbpf-slam`` on the
reference runs' sensor logs (estimator ``team``; every LiDAR rate for the largest particle
count, 5 Hz for the others), and writes one results directory::

    runs/<world>-<estimator>-<mode>-<rate>hz/   the missions' own outputs (maps, logs, metrics)
    slam/<world>-<mode>-<rate>hz-p<N>/robot_<id>/  rbpf-slam inputs and outputs
    figures/*.png                              the paper's kinds of figures
    results.json                               every number in RESULTS.md
    RESULTS.md                                 tables, figures, targets, the command

How the methods are compared (the same rule for both):

- SLAM paths (the frame of the robot's first scan) go into the team frame by the robot's true
  start pose and its odometry up to that scan (:func:`slam_origin`), as do SLAM's maps; this
  favours SLAM (it is given the frame TEAM has to build).
- Localization error: position error against the truth, per robot and over all robots;
  TEAM at the mission's pose samples, SLAM at every scan.
- Final map error: each method's own map, merged over robots by summing log-odds (TEAM: the
  sink's merged map; SLAM: each robot's final rbpf-slam grid, PNG → log-odds, placed by the start
  pose), compared with the truth by :func:`teamd.grid.compare_maps`.
- Map error over time: both methods' scans replayed at their own pose estimates through one
  grid rule (:class:`teamd.eval.metrics.ScanReplay`).
- CPU per scan: rbpf-slam's ``log_times.txt``; teamd's Localizer and OccupancyGrid timed here
  on the same logs.
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import heapq
import json
import logging
import math
import multiprocessing
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    wait,
)
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from teamd.errors import ConfigError, MeshError
from teamd.eval import metrics as em
from teamd.eval.slam import (
    MrptError,
    SlamResult,
    SlamSettings,
    build_converter,
    mrpt_missing,
    run_rbpf_slam,
)
from teamd.grid import GridConfig, OccupancyGrid, TruthGrid, compare_maps, merge
from teamd.localize import Localizer, PoseHistory
from teamd.mission import MissionSettings, mission
from teamd.sim.export import write_carmen
from teamd.sim.leapfrog import drift_params
from teamd.sim.logs import RobotLog, SensorLog, read_sensor_log
from teamd.sim.robot import SimParams
from teamd.sim.world import World, load_world
from teamd.teamfilter import TeamFilter, TeamMember

__all__ = ["EvalSettings", "run"]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Estimator = Literal["paper", "fix", "ekf", "team"]
Mode = Literal["tdma", "concurrent"]

# UWB: each range is the mean of 10 samples of σ = 0.10 m (paper Table II, eq. (1)).
UWB_SIGMA_M = 0.10
UWB_SAMPLES = 10
CRLB_MIN_ANCHORS = 3
# Instants whose geometry gives a usable fix at all: GDOP ≤ 10 (the usual "moderate" limit).
# Near-collinear anchors make the bound explode (baselines.md §6.2) and its RMS meaningless.
CRLB_MAX_GDOP = 10.0
LOC_BIN_S = 10.0
CRLB_BIN_S = 60.0
REFERENCE_ESTIMATOR: Estimator = "team"
# Estimators that are teamd's own (not the paper's): the targets take the best of them.
TEAMD_ESTIMATORS: tuple[str, ...] = ("ekf", "team")
ODOMETRY_LABEL = "odometry"
# The simulator's wheel odometry with IMU heading errs about 2.4 mm along and 0.04° in heading
# per metre (measured on the matrix's logs); rbpf-slam's motion model gets about twice that
# (CActionRobotMovement2D's Gaussian model: a1 m/m, a2 m/rad, a3 rad/m, a4 rad/rad, floors
# m and deg). MRPT's default (1 %, 1°/m) is 20 times the simulator's odometry error.
SLAM_MOTION_MODEL = (0.005, 0.01, 0.00175, 0.01, 0.005, 0.05)
# With odometry "budget" (1 % wheel scale per robot, gyro bias 0.05 °/s), the same rule: about
# twice that, 2 %·d and 1.8 °/m. The bias acts over time, standing or not: a TDMA robot takes
# about 18 s per metre it drives (4.5 s driving, 3 windows standing), 0.9 ° of drift.
SLAM_MOTION_MODEL_BUDGET = (0.02, 0.01, 0.0314, 0.01, 0.005, 0.05)


class EvalSettings(BaseModel):
    """What ``teamd eval`` runs. Defaults are the full matrix; :meth:`quick` is the CI subset."""

    model_config = ConfigDict(extra="forbid")

    out_dir: Path = Path("teamd-eval")
    worlds: tuple[str, ...] = ("corridor", "ymaze", "lavatube")
    robots: int = Field(4, ge=1)
    duration_s: float = Field(1500.0, gt=0)
    speedup: float = Field(40.0, gt=0)
    seed: int = Field(0, ge=0)
    # The simulated robots' odometry. "paper": the simulator's defaults, the paper's Table II
    # ("odometry variance 0.01 mm", near exact, no systematic error). "budget": the drift
    # issue's realistic errors, a real Burger's: 1 % wheel-radius scale error per robot and a
    # gyro bias of 0.05 °/s (teamd.sim.leapfrog.drift_params). Both methods are set for the
    # odometry they run on: RBPF's motion model follows it (SLAM_MOTION_MODEL_BUDGET), and the
    # TEAM agents are told which systematic errors the bases make (MissionSettings
    # .odometry_prior "sim": with "paper" none, so wheel scale and gyro bias are held at 0;
    # with "budget" both, estimated from a real Burger's priors).
    odometry: Literal["paper", "budget"] = "paper"
    # ``team``: the joint team filter (TDMA: handed over; concurrent: replicated), the default
    # estimator; ``ekf`` (the per-robot filter) is there on request (``--estimators``)
    estimators: tuple[Estimator, ...] = ("paper", "team")
    lidar_rates_hz: tuple[float, ...] = (5.0, 0.1)
    modes: tuple[Mode, ...] = ("tdma", "concurrent")
    slam: bool = True
    slam_particles: tuple[int, ...] = (50, 1)
    # 0 = pfStandardProposal: particles drawn from the odometry motion model, weighted by the
    # likelihood field. MRPT's 2 (pfOptimalProposal, "ICP-based, Grisetti's method") samples
    # from the ICP estimate alone and diverges on these logs; 3 (pfAuxiliaryPFOptimal) tracks
    # worse than 0 at more CPU. The diagnosis rows (``slam_diagnosis``) measure both.
    slam_pf_algorithm: Literal[0, 1, 2, 3] = 0
    slam_motion_model: tuple[float, float, float, float, float, float] | None = SLAM_MOTION_MODEL
    # Also run MRPT's other proposals on one mission (the first of ymaze or the first world,
    # TDMA, top rate, the largest particle count): the baseline's configuration, measured.
    slam_diagnosis: bool = True
    # CPU-heavy jobs at once (missions, rbpf-slam runs): one per core.
    jobs: int = Field(2, ge=1)
    map_checkpoints: int = Field(25, ge=2)
    quick: bool = False
    command: str = ""  # recorded in RESULTS.md; the CLI fills it in

    @model_validator(mode="after")
    def _slam_needs_its_logs(self) -> EvalSettings:
        if self.slam and REFERENCE_ESTIMATOR not in self.estimators:
            raise ValueError(
                f"the SLAM and odometry rows run on the {REFERENCE_ESTIMATOR!r} missions' logs: "
                f"add {REFERENCE_ESTIMATOR!r} to the estimators, or turn SLAM off"
            )
        return self

    def sim_params(self) -> SimParams | None:
        """The missions' simulator parameters (None: the simulator's defaults)."""
        return drift_params() if self.odometry == "budget" else None

    def slam_motion(self) -> tuple[float, float, float, float, float, float] | None:
        """RBPF's motion model: the configured one, the budget's if left at the default."""
        if self.odometry == "budget" and self.slam_motion_model == SLAM_MOTION_MODEL:
            return SLAM_MOTION_MODEL_BUDGET
        return self.slam_motion_model

    @classmethod
    def quick_subset(cls, out_dir: Path = Path("teamd-eval-quick"), **kw: Any) -> EvalSettings:
        """The CI subset: the corridor, 4 simulated minutes at 60×, 1- and 5-particle SLAM."""
        base: dict[str, Any] = {
            "out_dir": out_dir,
            "worlds": ("corridor",),
            "duration_s": 240.0,
            "speedup": 60.0,
            "modes": ("tdma",),
            "slam_particles": (5, 1),
            "map_checkpoints": 6,
            "quick": True,
        }
        base.update(kw)
        return cls(**base)


# --- one method on one run -------------------------------------------------------------------


@dataclass
class MethodResult:
    """One method (TEAM with an estimator, or RBPF with N particles) on one run's logs."""

    label: str
    world: str
    mode: str
    lidar_hz: float
    loc: em.ErrorStats
    loc_per_robot: dict[int, em.ErrorStats]
    loc_curve: tuple[list[float], list[float]]  # bin start s, max error m
    map_final: dict[str, float]
    map_curve: list[em.MapSample]
    map_grid: OccupancyGrid
    extra: dict[str, Any] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "world": self.world,
            "mode": self.mode,
            "lidar_hz": self.lidar_hz,
            "loc": self.loc.as_dict(),
            "loc_per_robot": {str(k): v.as_dict() for k, v in self.loc_per_robot.items()},
            "loc_curve": {"t_s": self.loc_curve[0], "max_m": self.loc_curve[1]},
            "map_final": self.map_final,
            "map_curve": [_sample(x) for x in self.map_curve],
            **self.extra,
        }


def _sample(s: em.MapSample) -> dict[str, float]:
    return {
        "t_s": s.t_s,
        "absolute_pixel_error": s.absolute_pixel_error,
        "normalised": s.normalised,
        "explored_area_m2": s.explored_area_m2,
        "coverage": s.coverage,
        "known_error": s.known_error,
    }


@dataclass
class Run:
    world: str
    estimator: Estimator
    mode: Mode
    lidar_hz: float
    out_dir: Path
    metrics: dict[str, Any]

    @property
    def key(self) -> str:
        return run_key(self.world, self.estimator, self.mode, self.lidar_hz)


def run_key(world: str, estimator: str, mode: str, lidar_hz: float) -> str:
    return f"{world}-{estimator}-{mode}-{lidar_hz:g}hz"


def _read_trajectories(path: Path) -> dict[int, FloatArray]:
    """trajectories.csv → per robot (n, 7): t, true x y θ, est x y θ."""
    rows: dict[int, list[list[float]]] = {}
    with path.open(newline="") as f:
        for rec in csv.DictReader(f):
            rows.setdefault(int(rec["robot"]), []).append(
                [
                    float(rec["t"]),
                    float(rec["true_x"]),
                    float(rec["true_y"]),
                    float(rec["true_theta"]),
                    float(rec["est_x"]),
                    float(rec["est_y"]),
                    float(rec["est_theta"]),
                ]
            )
    if not rows:
        raise ConfigError(f"{path}: no trajectory rows")
    return {rid: np.asarray(v) for rid, v in sorted(rows.items())}


def _loc_summary(
    per_robot_t: dict[int, FloatArray], per_robot_err: dict[int, FloatArray]
) -> tuple[em.ErrorStats, dict[int, em.ErrorStats], tuple[list[float], list[float]]]:
    stats = {rid: em.error_stats(e) for rid, e in per_robot_err.items()}
    all_t = np.concatenate(list(per_robot_t.values()))
    all_e = np.concatenate(list(per_robot_err.values()))
    tb, eb = em.binned(all_t, all_e, LOC_BIN_S, "max")
    return em.error_stats(all_e), stats, (tb.tolist(), eb.tolist())


def _run_result(
    run: Run,
    label: str,
    lidar_hz: float,
    loc: tuple[em.ErrorStats, dict[int, em.ErrorStats], tuple[list[float], list[float]]],
    grid: OccupancyGrid,
    map_curve: list[em.MapSample],
    truths: Truths,
    extra: dict[str, Any],
) -> MethodResult:
    """One method's row on ``run``'s logs: its localisation summary (``_loc_summary``) and
    its final map, scored against ``truths``."""
    stats, per_robot, curve = loc
    return MethodResult(
        label=label,
        world=run.world,
        mode=run.mode,
        lidar_hz=lidar_hz,
        loc=stats,
        loc_per_robot=per_robot,
        loc_curve=curve,
        map_final=_map_final_dict(grid, truths),
        map_curve=map_curve,
        map_grid=grid,
        extra=extra,
    )


def _checkpoints(duration_s: float, n: int) -> FloatArray:
    return np.linspace(duration_s / n, duration_s, n)


def _scan_table(
    slog: SensorLog, poses: dict[int, FloatArray]
) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """All robots' scans in one table: times, robot ids, the given poses, ranges, and whether
    the robot was driving."""
    ts, who, ps, rs, mv = [], [], [], [], []
    for rid in slog.robot_ids:
        rl = slog.robots[rid]
        ts.append(rl.scan_t_s)
        who.append(np.full(rl.n_scans, rid, dtype=np.float64))
        ps.append(poses[rid])
        rs.append(rl.scan_ranges_m)
        if rl.odom_t_s.shape[0]:
            mv.append(em.moving_at(rl.scan_t_s, rl.odom_t_s, rl.odom_twist))
        else:
            mv.append(np.zeros(rl.n_scans, dtype=np.bool_))
    return (
        np.concatenate(ts),
        np.concatenate(who),
        np.concatenate(ps),
        np.concatenate(rs),
        np.concatenate(mv),
    )


def _replay(
    truth: TruthGrid,
    slog: SensorLog,
    poses: dict[int, FloatArray],
    checkpoints_s: FloatArray,
    *,
    agent_rule: bool = False,
    config: GridConfig | None = None,
) -> tuple[list[em.MapSample], em.ScanReplay]:
    """Replay ``slog``'s scans at ``poses`` (per robot, one per scan): the thinned common rule
    for map-error curves, or the agent's own rule (what ``Agent._lidar`` integrates), into
    grids with ``config`` (default: ``GridConfig`` at the truth's resolution)."""
    args = (
        truth,
        slog.beam_angles_rad,
        float(slog.meta.get("lidar_max_m", 3.5)),
        float(slog.meta.get("lidar_min_m", 0.12)),
    )
    if agent_rule:
        replay = em.ScanReplay.agent_rule(*args, config=config)
    else:
        replay = em.ScanReplay(*args, config=config)
    t, who, P, R, moving = _scan_table(slog, poses)
    return replay.run(t, who, P, R, checkpoints_s, moving), replay


@dataclass(frozen=True)
class Truths:
    """The two truth images a map is scored against (:func:`teamd.eval.metrics.visible_truth`).

    ``world``: the whole reachable environment. ``seen``: its part the run's LiDARs covered
    from the true poses (every method on the same logs is held to the same cells)."""

    world: TruthGrid
    seen: TruthGrid


def world_truth(world: World) -> TruthGrid:
    """The reachable free space of ``world`` and its wall faces (the rest truth-unknown)."""
    starts = [(r.x_m, r.y_m) for r in world.scenario.robots]
    return em.visible_truth(np.asarray(world.occupied), world.resolution_m, world.origin_xy, starts)


def seen_truth(whole: TruthGrid, slog: SensorLog) -> TruthGrid:
    """``whole`` restricted to what the log's scans covered from the true poses.

    By the agents' rule, the densest any method here uses: a cell that a method's map may
    rightly know is inside, whichever subset of the scans the method took."""
    poses = {rid: slog.robots[rid].scan_true_pose for rid in slog.robot_ids}
    end = max((float(r.scan_t_s[-1]) for r in slog.robots.values() if r.n_scans), default=0.0)
    _, replay = _replay(whole, slog, poses, np.array([end]), agent_rule=True)
    return em.restrict_truth(whole, em.observed_region(whole, replay.merged()))


def _save_region(path: Path, truth: TruthGrid) -> None:
    free = truth.free if truth.free is not None else ~truth.occupied
    np.savez_compressed(path, occupied=truth.occupied, free=free)


def _load_seen(path: Path, whole: TruthGrid) -> TruthGrid:
    try:
        with np.load(path) as z:
            occ, free = z["occupied"], z["free"]
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the seen-region truth: {exc}") from exc
    if occ.shape != whole.occupied.shape:
        raise ConfigError(f"{path}: truth shape {occ.shape}, world {whole.occupied.shape}")
    return TruthGrid(occ, whole.resolution_m, whole.origin_xy, free=free)


def _map_final_dict(grid: OccupancyGrid, truths: Truths) -> dict[str, float]:
    err = compare_maps(grid, truths.seen)
    # The class figures only: the occupied-cell matching costs two distance transforms of
    # the whole lattice and is reported for the seen region alone.
    whole = em.class_error(truths.world.classes(), em.classes_on_truth(truths.world, grid))
    return {
        "absolute_pixel_error": float(err.absolute_pixel_error),
        "normalised": err.normalised,
        "coverage": err.coverage,
        "known_error": err.known_error,
        "occupied_f1": err.occupied_f1,
        "explored_area_m2": grid.explored_area_m2(),
        "world_absolute_pixel_error": float(whole["absolute_pixel_error"]),
        "world_normalised": float(whole["normalised"]),
        "world_coverage": float(whole["coverage"]),
    }


def _throttled(slog: SensorLog, rate_hz: float) -> SensorLog:
    """``slog`` with only the scans a ``rate_hz`` LiDAR would have delivered (odometry, ranges
    and truth untouched): the paper's throttle experiment, offline."""
    robots = {}
    for rid, rl in slog.robots.items():
        k = em.throttle_indices(rl.scan_t_s, rate_hz)
        robots[rid] = dataclasses.replace(
            rl,
            scan_t_s=rl.scan_t_s[k],
            scan_ranges_m=rl.scan_ranges_m[k],
            scan_odom_pose=rl.scan_odom_pose[k],
            scan_true_pose=rl.scan_true_pose[k],
        )
    params = {**slog.meta.get("params", {}), "lidar_rate_hz": rate_hz}
    return SensorLog({**slog.meta, "params": params}, slog.beam_angles_rad, robots)


def run_truths(run: Run, world: World, slog: SensorLog) -> Truths:
    """The whole-world and seen-region truths of one mission (the seen region saved beside
    its outputs, for the SLAM rows scored later on the same cells)."""
    whole = world_truth(world)
    truths = Truths(whole, seen_truth(whole, slog))
    _save_region(run.out_dir / "seen_truth.npz", truths.seen)
    return truths


def team_results(
    run: Run, world: World, slog: SensorLog, s: EvalSettings, truths: Truths | None = None
) -> list[MethodResult]:
    """TEAM's figures on one mission at the top LiDAR rate, then at each lower rate of
    ``s.lidar_rates_hz`` from the same mission's scans throttled offline (same poses)."""
    traj = _read_trajectories(run.out_dir / "trajectories.csv")
    per_t = {rid: a[:, 0] for rid, a in traj.items()}
    per_e = {rid: em.position_errors(a[:, 1:3], a[:, 4:6]) for rid, a in traj.items()}
    loc, per_robot, curve = _loc_summary(per_t, per_e)
    if truths is None:
        truths = run_truths(run, world, slog)
    cps = _checkpoints(s.duration_s, s.map_checkpoints)

    def poses_of(log_: SensorLog) -> dict[int, FloatArray]:
        # TEAM's pose at each scan, from the mission's pose samples (the agents' estimates).
        return {
            rid: em.interp_poses(log_.robots[rid].scan_t_s, traj[rid][:, 0], traj[rid][:, 4:7])
            for rid in log_.robot_ids
        }

    curve_map, replay = _replay(truths.seen, slog, poses_of(slog), cps)
    _, own = _replay(truths.seen, slog, poses_of(slog), cps[-1:], agent_rule=True)
    merged_yaml = run.out_dir / "merged.yaml"
    if merged_yaml.is_file():
        merged = OccupancyGrid.load_map_server(merged_yaml)
    else:
        # The sink writes no map file when no robot sent a tile (e.g. a very short run).
        log.warning("%s: no merged map; TEAM's map is empty", run.out_dir)
        merged = OccupancyGrid(GridConfig(resolution_m=world.resolution_m))
    own_grid = own.merged()
    own_final = _map_final_dict(own_grid, truths)
    agents = run.metrics.get("agents", {})
    counters = {rid: a.get("counters", {}) for rid, a in agents.items() if isinstance(a, dict)}
    crlb = _crlb(world, traj)
    label = f"TEAM-{run.estimator}"
    top = _run_result(
        run,
        label,
        run.lidar_hz,
        (loc, per_robot, curve),
        merged,
        curve_map,
        truths,
        {
            "estimator": run.estimator,
            "crlb": crlb,
            "agent_counters": counters,
            "wall_s": float(run.metrics.get("wall_s", math.nan)),
            "replay_integrate_ms_median": _median_ms(replay.integrate_s),
            # The agents' rule replayed offline: the 5 Hz reference of the throttle rows,
            # and a check that the replay rebuilds the sink's map.
            "replay_agent_rule": {
                **own_final,
                "integrated": own.integrated,
                "cells_differing_from_sink": _differing_cells(own_grid, merged, truths.seen),
            },
        },
    )
    out = [top]
    for hz in sorted(s.lidar_rates_hz, reverse=True):
        if hz >= run.lidar_hz:
            continue
        lo = _throttled(slog, hz)
        lo_curve, lo_replay = _replay(truths.seen, lo, poses_of(lo), cps, agent_rule=True)
        grid = lo_replay.merged()
        n_scans = sum(r.n_scans for r in lo.robots.values())
        out.append(
            _run_result(
                run,
                label,
                hz,
                (loc, per_robot, curve),
                grid,
                lo_curve,
                truths,
                {
                    "estimator": run.estimator,
                    "crlb": crlb,
                    "derived_from": run.key,
                    "agent_counters": {
                        "all": {"scans": n_scans, "scans_integrated": lo_replay.integrated}
                    },
                    "wall_s": 0.0,
                },
            )
        )
    return out


def odometry_results(
    run: Run, slog: SensorLog, s: EvalSettings, truths: Truths
) -> list[MethodResult]:
    """Dead reckoning on one mission's logs: each robot's wheel odometry placed by its true
    start pose (as the SLAM rows are), its error at every scan, and the map its scans make at
    those poses by the agents' rule (at the top rate, then throttled like TEAM's rows). The
    input every other method starts from."""
    cps = _checkpoints(s.duration_s, s.map_checkpoints)

    def poses_of(log_: SensorLog) -> dict[int, FloatArray]:
        return {
            rid: em.compose_se2(r.start_pose, r.scan_odom_pose) for rid, r in log_.robots.items()
        }

    poses = poses_of(slog)
    per_t = {rid: slog.robots[rid].scan_t_s for rid in slog.robot_ids}
    per_e = {
        rid: em.position_errors(slog.robots[rid].scan_true_pose[:, :2], poses[rid][:, :2])
        for rid in slog.robot_ids
    }
    loc, per_robot, curve = _loc_summary(per_t, per_e)
    out: list[MethodResult] = []
    for hz in sorted(s.lidar_rates_hz, reverse=True):
        if hz > run.lidar_hz:
            continue
        log_ = slog if hz == run.lidar_hz else _throttled(slog, hz)
        p = poses if log_ is slog else poses_of(log_)
        if log_ is slog:
            # The thinned rule for the curve, as every method's curve; the agents' rule for
            # the final map, as TEAM's sink map.
            map_curve, _ = _replay(truths.seen, log_, p, cps)
            _, own = _replay(truths.seen, log_, p, cps[-1:], agent_rule=True)
        else:
            map_curve, own = _replay(truths.seen, log_, p, cps, agent_rule=True)
        grid = own.merged()
        out.append(
            _run_result(
                run,
                ODOMETRY_LABEL,
                hz,
                (loc, per_robot, curve),
                grid,
                map_curve,
                truths,
                {"derived_from": run.key},
            )
        )
    return out


def _differing_cells(a: OccupancyGrid, b: OccupancyGrid, truth: TruthGrid) -> int:
    """Cells of ``truth``'s lattice whose class (unknown/free/occupied) differs between maps."""
    return int(np.count_nonzero(em.classes_on_truth(truth, a) != em.classes_on_truth(truth, b)))


def _median_ms(values_s: Sequence[float]) -> float:
    return float(np.median(values_s) * 1e3) if len(values_s) else 0.0


def _crlb(world: World, traj: dict[int, FloatArray]) -> dict[str, Any]:
    """RMSE against the Cramér–Rao bound where ≥ 3 anchors are in line of sight."""
    sigma = UWB_SIGMA_M / math.sqrt(UWB_SAMPLES)
    ids = sorted(traj)
    n = min(a.shape[0] for a in traj.values())
    if len(ids) < CRLB_MIN_ANCHORS + 1 or n == 0:
        return {"valid_fraction": 0.0, "note": "fewer than 4 robots: no 3-anchor geometry"}
    true = np.stack([traj[r][:n, 1:3] for r in ids])  # (R, n, 2)
    est = np.stack([traj[r][:n, 4:6] for r in ids])
    t = traj[ids[0]][:n, 0]
    all_err, all_bound, all_anchor, all_t = [], [], [], []
    for i in range(len(ids)):
        others = [j for j in range(len(ids)) if j != i]
        P = true[i]
        anchors = np.transpose(true[others], (1, 0, 2))  # (n, k, 2)
        los = np.stack([world.line_of_sight_many(P, true[j]) for j in others], axis=1)  # (n, k)
        bound, valid = em.crlb_series(P, anchors, los, sigma, CRLB_MIN_ANCHORS)
        valid &= bound <= CRLB_MAX_GDOP * sigma
        # The same with the anchors' own position errors folded in: TEAM's anchors are robots
        # placed by their own estimates, so each range carries the anchor's error along the
        # line of sight. Each anchor's error second moment over the CRLB bin (truth minus
        # estimate, from the simulator) enters as range variance uᵀΣu.
        moments = np.stack(
            [em.windowed_second_moment(t, est[j] - true[j], CRLB_BIN_S) for j in others], axis=1
        )
        sigma_a = em.anchor_range_sigma(P, anchors, moments, sigma)
        bound_a, _ = em.crlb_series(P, anchors, los, sigma_a, CRLB_MIN_ANCHORS)
        err = em.position_errors(P, est[i])
        all_err.append(err[valid])
        all_bound.append(bound[valid])
        all_anchor.append(bound_a[valid])
        all_t.append(t[valid])
    e, b, tt = np.concatenate(all_err), np.concatenate(all_bound), np.concatenate(all_t)
    ba = np.concatenate(all_anchor)
    out: dict[str, Any] = {
        "sigma_m": sigma,
        "valid_fraction": float(e.size / (n * len(ids))),
    }
    if e.size == 0:
        return out
    rmse = em.rmse(e)
    bound_rms = em.rmse(b)
    anchor_rms = em.rmse(ba)
    tb, eb = em.binned(tt, e, CRLB_BIN_S, "rms")
    _, bb = em.binned(tt, b, CRLB_BIN_S, "rms")
    _, bab = em.binned(tt, ba, CRLB_BIN_S, "rms")
    ratio_bins = eb / bb
    ratio_bins_a = eb / bab
    out.update(
        {
            "rmse_m": rmse,
            "bound_rms_m": bound_rms,
            "ratio": rmse / bound_rms,
            "bound_with_anchor_errors_rms_m": anchor_rms,
            "ratio_with_anchor_errors": rmse / anchor_rms,
            "curve": {
                "t_s": tb.tolist(),
                "rmse_m": eb.tolist(),
                "bound_m": bb.tolist(),
                "bound_with_anchor_errors_m": bab.tolist(),
            },
            "bins_within_1_5": float(np.mean(ratio_bins <= 1.5)),
            "bins_within_1_5_with_anchor_errors": float(np.mean(ratio_bins_a <= 1.5)),
        }
    )
    return out


def slam_origin(rl: RobotLog) -> FloatArray:
    """Where a robot's rbpf-slam frame sits in the team frame (3,): its pose at the log's
    first scan, i.e. the true start pose composed with the odometry up to that scan.

    rbpf-slam's path and map start at (0, 0, 0) at its first rawlog step (it does not move the
    particles before the map holds a scan); a throttled log's first scan comes 10 s in, when
    the robot may have driven and turned already."""
    if rl.n_scans == 0:
        return np.asarray(rl.start_pose, dtype=np.float64)
    origin: FloatArray = em.compose_se2(rl.start_pose, rl.scan_odom_pose[:1])[0]
    return origin


def slam_result(
    run: Run,
    world: World,
    slog: SensorLog,
    results: dict[int, SlamResult],
    s: EvalSettings,
    truths: Truths,
) -> MethodResult:
    """RBPF's figures from its per-robot runs on ``run``'s logs."""
    per_t, per_e, poses = {}, {}, {}
    grids = []
    cfg = GridConfig(resolution_m=world.resolution_m)
    for rid, res in results.items():
        rl = slog.robots[rid]
        if res.n_steps != rl.n_scans:
            raise MrptError(
                f"robot {rid}: rbpf-slam has {res.n_steps} steps, log {rl.n_scans} scans"
            )
        origin = slam_origin(rl)
        team = em.compose_se2(origin, res.path_local)
        poses[rid] = team
        per_t[rid] = rl.scan_t_s
        per_e[rid] = em.position_errors(rl.scan_true_pose[:, :2], team[:, :2])
        grids.append(em.grid_from_probability_image(res.map_gray, res.map_limits_m, origin, cfg))
    loc, per_robot, curve = _loc_summary(per_t, per_e)
    merged = merge(grids, config=cfg)
    cps = _checkpoints(s.duration_s, s.map_checkpoints)
    curve_map, _ = _replay(truths.seen, slog, poses, cps)
    particles = next(iter(results.values())).particles
    steps = np.concatenate([r.step_ms for r in results.values()])
    ins = np.concatenate([r.inserted for r in results.values()])
    # A step where the PF ran costs milliseconds; one it skips (moved too little) a few µs.
    processed = steps > 0.1
    timing = {
        "steps": int(steps.size),
        "processed_steps": int(processed.sum()),
        "process_scan_ms_mean": float(steps[processed].mean()) if processed.any() else 0.0,
        "process_scan_ms_median": float(np.median(steps[processed])) if processed.any() else 0.0,
        "update_map_ms_mean": float(steps[ins].mean()) if ins.any() else 0.0,
        "per_input_scan_ms_mean": float(steps.mean()),
        "wall_s": float(sum(r.wall_s for r in results.values())),
    }
    return _run_result(
        run,
        f"RBPF-{particles}",
        run.lidar_hz,
        (loc, per_robot, curve),
        merged,
        curve_map,
        truths,
        {"particles": particles, "timing": timing},
    )


def slam_diagnosis_row(
    s: EvalSettings, cfg: _SlamConfig, slog: SensorLog, results: dict[int, SlamResult]
) -> dict[str, Any]:
    """One of MRPT's other configurations on the diagnosis mission: its error over all robots
    (start-pose placed, at every scan) beside the odometry it was given, and its cost."""
    err, odo = [], []
    for rid, res in results.items():
        rl = slog.robots[rid]
        if res.n_steps != rl.n_scans:
            raise MrptError(
                f"robot {rid}: rbpf-slam has {res.n_steps} steps, log {rl.n_scans} scans"
            )
        est = em.compose_se2(slam_origin(rl), res.path_local)
        err.append(em.position_errors(rl.scan_true_pose[:, :2], est[:, :2]))
        dr = em.compose_se2(rl.start_pose, rl.scan_odom_pose)
        odo.append(em.position_errors(rl.scan_true_pose[:, :2], dr[:, :2]))
    steps = np.concatenate([r.step_ms for r in results.values()])
    processed = steps > 0.1
    world, _est, mode, _hz = cfg.run_key.split("-", 3)
    return {
        "world": world,
        "mode": mode,
        "lidar_hz": cfg.lidar_hz,
        "particles": cfg.particles,
        "pf_algorithm": cfg.pf_algorithm,
        "matched": cfg.matched_motion,
        "loc": em.error_stats(np.concatenate(err)).as_dict(),
        "odometry_loc": em.error_stats(np.concatenate(odo)).as_dict(),
        "process_scan_ms_mean": float(steps[processed].mean()) if processed.any() else 0.0,
        "cpu_s": float(steps.sum()) / 1e3,
    }


# --- teamd CPU per scan (Table I) ------------------------------------------------------------


def _range_rounds(
    slog: SensorLog, rid: int, limit: int | None = None
) -> list[tuple[float, list[int], FloatArray, FloatArray]]:
    """Rounds of averaged ranges from the log: per 2 s slot and peer, the mean of the finite
    samples (an agent ranges its anchors one after another, 0.5 s each); a round is a slot
    with ≥ 3 peers; anchors at the peers' true positions. The first ``limit`` rounds only."""
    rl = slog.robots[rid]
    ok = np.isfinite(rl.range_m)
    t, peer, r = rl.range_t_s[ok], rl.range_peer[ok], rl.range_m[ok]
    slot = np.floor(t / 2.0).astype(np.int64)
    found: list[tuple[float, list[int], list[float]]] = []
    for k in np.unique(slot):
        if limit is not None and len(found) >= limit:
            break
        sel = slot == k
        ids = [int(p) for p in np.unique(peer[sel]) if int(p) in slog.robots]
        if len(ids) >= 3:
            ranges = [float(r[sel & (peer == p)].mean()) for p in ids]
            found.append((float(t[sel].mean()), ids, ranges))
    # every peer's true positions at all its rounds in one interpolation
    times: dict[int, list[float]] = {}
    for tk, ids, _ in found:
        for p in ids:
            times.setdefault(p, []).append(tk)
    at: dict[int, dict[float, FloatArray]] = {}
    for p, ts in times.items():
        xy = em.interp_poses(ts, slog.robots[p].odom_t_s, slog.robots[p].true_pose)
        at[p] = dict(zip(ts, xy, strict=True))
    return [
        (tk, ids, np.asarray([at[p][tk][:2] for p in ids]), np.asarray(ranges))
        for tk, ids, ranges in found
    ]


def _team_round_times(slog: SensorLog, sigma_m: float) -> list[float]:
    """``TeamFilter.update_ranges`` per round (s), the ``team`` estimator's "trilaterate":
    one joint filter over the robots, every robot's rounds in time order, each robot's
    odometry predicted up to the round first (untimed), as the agents do."""
    starts: dict[int, tuple[float, float, float]] = {}
    for rid in slog.robot_ids:
        x0, y0, th0 = (float(v) for v in slog.robots[rid].start_pose)
        starts[rid] = (x0, y0, th0)
    team = TeamFilter(
        starts,
        {rid: np.diag([1e-4, 1e-4, 1e-5]) for rid in slog.robot_ids},
    )
    # the rounds with >= 3 ranges can be far apart (a robot alone in a branch): the odometry
    # between them is a long step, not a glitch to relatch on
    members = {rid: TeamMember(team, rid, max_odom_step_m=math.inf) for rid in slog.robot_ids}
    rounds = sorted(
        (tk, rid, peers, r)
        for rid in slog.robot_ids
        for tk, peers, _A, r in _range_rounds(slog, rid, 200)
    )
    tks = [tk for tk, *_ in rounds]
    odom = {
        mid: em.interp_poses(tks, slog.robots[mid].odom_t_s, slog.robots[mid].odom_pose)
        for mid in members
    }
    out: list[float] = []
    for k, (tk, rid, peers, r) in enumerate(rounds):
        for mid, member in members.items():
            x, y, th = (float(v) for v in odom[mid][k])
            member.predict((x, y, th), tk)
        t0 = time.perf_counter()
        team.update_ranges(rid, peers, r, np.full(len(peers), sigma_m))
        out.append(time.perf_counter() - t0)
    return out


def team_cpu(slog: SensorLog, estimator: Estimator, truth: TruthGrid) -> dict[str, float]:
    """teamd's per-scan costs on a run's logs, measured: Localizer.update_ranges per round
    ("trilaterate"), OccupancyGrid.integrate_scan per scan ("update map"), and the agent's
    whole per-scan path, pose lookup in the pose history plus integration ("process scan")."""
    tri: list[float] = []
    upd: list[float] = []
    proc: list[float] = []
    sigma = UWB_SIGMA_M / math.sqrt(UWB_SAMPLES)
    max_m = float(slog.meta.get("lidar_max_m", 3.5))
    min_m = float(slog.meta.get("lidar_min_m", 0.12))
    if estimator == "team":
        tri = _team_round_times(slog, sigma)
    for rid in slog.robot_ids:
        rl = slog.robots[rid]
        if estimator != "team":
            x0, y0, th0 = (float(v) for v in rl.start_pose)
            loc = Localizer((x0, y0, th0), estimator=estimator)
            for tk, _peers, A, r in _range_rounds(slog, rid, 200):
                k = 3 if estimator == "paper" else A.shape[0]
                t0 = time.perf_counter()
                loc.update_ranges(A[:k], r[:k], np.full(k, sigma), tk)
                tri.append(time.perf_counter() - t0)
        grid = OccupancyGrid(GridConfig(resolution_m=truth.resolution_m))
        hist = PoseHistory()
        j = 0
        for k in range(min(rl.n_scans, 400)):
            t_scan = float(rl.scan_t_s[k])
            # The odometry task's pose history, filled up to just past the scan (untimed).
            while j < rl.odom_t_s.shape[0] and rl.odom_t_s[j] <= t_scan + 0.1:
                x, y, th = (float(v) for v in rl.true_pose[j])
                hist.append(float(rl.odom_t_s[j]), (x, y, th))
                j += 1
            t0 = time.perf_counter()
            pose = hist.at(t_scan, 0.1)
            t1 = time.perf_counter()
            if pose is None:
                continue
            grid.integrate_scan(pose, rl.scan_ranges_m[k], slog.beam_angles_rad, max_m, min_m)
            t2 = time.perf_counter()
            upd.append(t2 - t1)
            proc.append(t2 - t0)
    return {
        "trilaterate_ms_median": _median_ms(tri),
        "trilaterate_n": float(len(tri)),
        "update_map_ms_median": _median_ms(upd),
        "process_scan_ms_median": _median_ms(proc),
        "process_scan_ms_mean": float(np.mean(proc) * 1e3) if proc else 0.0,
        "scans_n": float(len(proc)),
    }


# --- orchestration ---------------------------------------------------------------------------


def _mission(s: EvalSettings, world: str, est: Estimator, mode: Mode, hz: float) -> Run:
    out = s.out_dir / "runs" / run_key(world, est, mode, hz)
    if out.exists():
        # A sink resumes from its state directory: a previous run's tiles must not leak in.
        log.info("removing the previous %s", out)
        shutil.rmtree(out)
    ms = MissionSettings(
        world=world,
        robots=s.robots,
        duration_s=s.duration_s,
        speedup=s.speedup,
        mode=mode,
        estimator=est,
        lidar_rate_hz=hz,
        seed=s.seed,
        out_dir=out,
        progress=False,
        sample_hz=10.0,
        sim=s.sim_params(),
    )
    log.info("mission %s", out.name)
    for attempt in (1, 2):
        try:
            result = asyncio.run(mission(ms))
            break
        except MeshError as exc:
            # Free ports are picked per mission; a parallel mission can take one first.
            if attempt == 2:
                raise
            log.warning("mission %s: %s; retrying once on new ports", out.name, exc)
    return Run(world, est, mode, hz, out, dict(result.metrics))


@dataclass
class MissionOutput:
    """What a mission job sends back: its run, TEAM's rows (top rate and throttled), the CPU
    per scan measured on its logs, and where its wall time went."""

    run: Run
    methods: list[MethodResult]
    cpu: dict[str, float]
    mission_s: float
    analysis_s: float
    mission_cpu_s: float
    analysis_cpu_s: float


def mission_job(
    s: EvalSettings, world: str, est: Estimator, mode: Mode, log_level: int = logging.WARNING
) -> MissionOutput:
    """One mission at the top LiDAR rate and TEAM's analysis of it (run in a worker process)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=log_level, format="%(name)s: %(message)s")
    t0, c0 = time.monotonic(), time.process_time()
    run_ = _mission(s, world, est, mode, max(s.lidar_rates_hz))
    t1, c1 = time.monotonic(), time.process_time()
    w = load_world(world, seed=s.seed, n_robots=s.robots)
    slog = read_sensor_log(run_.out_dir / "logs")
    truths = run_truths(run_, w, slog)
    methods = team_results(run_, w, slog, s, truths)
    if est == REFERENCE_ESTIMATOR:
        # The SLAM rows run on these logs: their odometry is the shared input.
        methods += odometry_results(run_, slog, s, truths)
    cpu = team_cpu(slog, est, truths.world)
    return MissionOutput(
        run_,
        methods,
        cpu,
        mission_s=t1 - t0,
        analysis_s=time.monotonic() - t1,
        mission_cpu_s=c1 - c0,
        analysis_cpu_s=time.process_time() - c1,
    )


@dataclass(frozen=True)
class _SlamConfig:
    run_key: str
    particles: int
    lidar_hz: float
    pf_algorithm: int = 0
    matched_motion: bool = True
    diagnosis: bool = False  # one of the diagnosis runs, not a matrix row

    @property
    def name(self) -> str:
        world, _est, mode, _hz = self.run_key.split("-", 3)
        base = f"{world}-{mode}-{self.lidar_hz:g}hz-p{self.particles}"
        if not self.diagnosis:
            return base
        return f"{base}-pf{self.pf_algorithm}-{'matched' if self.matched_motion else 'mrpt'}"


# MRPT's proposals run on the diagnosis mission: (PF_algorithm, matched motion model).
DIAGNOSIS_CONFIGS: tuple[tuple[int, bool], ...] = ((2, False), (2, True), (3, True), (0, False))


def _slam_settings(s: EvalSettings, cfg: _SlamConfig, max_range_m: float = 3.5) -> SlamSettings:
    return SlamSettings(
        particles=cfg.particles,
        pf_algorithm=cfg.pf_algorithm,
        motion_model=s.slam_motion() if cfg.matched_motion else None,
        max_range_m=max_range_m,
    )


def _diagnosis_run(s: EvalSettings) -> tuple[str, Mode] | None:
    """(world, mode) of the mission the SLAM diagnosis runs on: ymaze if in the matrix (its
    robots are the cheapest to run), TDMA if run."""
    if not (s.slam_diagnosis and s.slam_particles and s.worlds and s.modes):
        return None
    world = "ymaze" if "ymaze" in s.worlds else s.worlds[0]
    mode: Mode = "tdma" if "tdma" in s.modes else s.modes[0]
    return world, mode


def _slam_robot(
    s: EvalSettings, slog: SensorLog, cfg: _SlamConfig, rid: int, converter: Path
) -> SlamResult:
    base = s.out_dir / "slam" / cfg.name / f"robot_{rid}"
    settings = _slam_settings(s, cfg, float(slog.meta.get("lidar_max_m", 3.5)))
    carmen = write_carmen(slog, rid, base / "robot.log")
    return run_rbpf_slam(carmen, base, settings, converter, robot_id=rid)


def _slam_configs(s: EvalSettings) -> list[tuple[int, float]]:
    """(particles, LiDAR Hz) of the SLAM rows: every count at the top rate, the largest count
    also at the lower rates."""
    if not s.slam_particles:
        return []
    top_hz, top_p = max(s.lidar_rates_hz), max(s.slam_particles)
    out = [(p, top_hz) for p in sorted(s.slam_particles, reverse=True)]
    out += [(top_p, hz) for hz in sorted(s.lidar_rates_hz, reverse=True) if hz != top_hz]
    return out


class _Scheduler:
    """At most ``jobs`` CPU-heavy jobs at a time: missions in worker processes (a fresh one per
    mission: each opens its own Zenoh sessions), rbpf-slam runs as subprocesses waited on by
    threads. Queued jobs start in priority order (missions, then the costliest SLAM runs)."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs
        self.procs = ProcessPoolExecutor(
            max_workers=jobs, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1
        )
        self.threads = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="rbpf")
        self.queue: list[tuple[tuple[float, ...], int, Callable[[], Future[Any]], Any]] = []
        self.running: dict[Future[Any], Any] = {}
        self._seq = 0

    def push(self, priority: tuple[float, ...], start: Callable[[], Future[Any]], tag: Any) -> None:
        heapq.heappush(self.queue, (priority, self._seq, start, tag))
        self._seq += 1

    def process(self, fn: Callable[..., Any], *args: Any) -> Callable[[], Future[Any]]:
        return lambda: self.procs.submit(fn, *args)

    def thread(self, fn: Callable[..., Any], *args: Any) -> Callable[[], Future[Any]]:
        return lambda: self.threads.submit(fn, *args)

    def next_done(self) -> list[tuple[Any, Future[Any]]]:
        """Start what fits, then wait for at least one job; [] when nothing is left."""
        while self.queue and len(self.running) < self.jobs:
            _, _, start, tag = heapq.heappop(self.queue)
            self.running[start()] = tag
        if not self.running:
            return []
        done, _ = wait(list(self.running), return_when=FIRST_COMPLETED)
        return [(self.running.pop(f), f) for f in done]

    def close(self) -> None:
        for f in self.running:
            f.cancel()
        self.procs.shutdown(wait=True, cancel_futures=True)
        self.threads.shutdown(wait=True, cancel_futures=True)


def run(s: EvalSettings) -> Path:
    """Run the matrix and write the results directory; returns the path of RESULTS.md.

    Missions run only at the top LiDAR rate; the lower rates' rows come from their scans
    throttled offline (the LiDAR feeds only the map and the drive's obstacle check, which the
    paper's throttle experiment also left at full rate). Up to ``s.jobs`` missions and
    rbpf-slam runs go at once.
    """
    t_start = time.monotonic()
    s.out_dir.mkdir(parents=True, exist_ok=True)
    worlds = {w: load_world(w, seed=s.seed, n_robots=s.robots) for w in s.worlds}
    wholes = {w: world_truth(worlds[w]) for w in s.worlds}
    methods: list[MethodResult] = []
    cpu: dict[str, Any] = {}
    skipped: list[str] = []
    wall: dict[str, float] = {}
    busy: dict[str, float] = {}  # CPU s of the same jobs
    reason = mrpt_missing() if s.slam else "SLAM rows disabled (slam=False)"
    converter: Path | None = None
    if reason is None:
        try:
            converter = build_converter(s.out_dir / "bin")
        except MrptError as exc:
            reason = f"MRPT baseline unavailable: {exc}"
    if reason is not None:
        log.warning("%s; the SLAM rows are skipped", reason)
        skipped.append(reason)

    level = logging.getLogger().getEffectiveLevel()
    sched = _Scheduler(s.jobs)
    runs: dict[str, Run] = {}
    slam_done: dict[_SlamConfig, dict[int, SlamResult | None]] = {}
    slam_logs: dict[_SlamConfig, SensorLog] = {}
    diagnosis: list[dict[str, Any]] = []
    try:
        for w in s.worlds:
            for mode in s.modes:
                for est in s.estimators:
                    sched.push(
                        (0.0,),
                        sched.process(mission_job, s, w, est, mode, level),
                        ("mission", run_key(w, est, mode, max(s.lidar_rates_hz))),
                    )
        while batch := sched.next_done():
            for tag, fut in batch:
                if tag[0] == "mission":
                    try:
                        out: MissionOutput = fut.result()
                    except Exception as exc:
                        # A mission that fails (a crash in a worker, a mesh that would not
                        # form) costs its rows, not the matrix: say so in RESULTS.md.
                        log.error("mission %s failed: %s", tag[1], exc)
                        first = (str(exc).splitlines() or [type(exc).__name__])[0]
                        skipped.append(f"mission {tag[1]} failed: {first[:300]}")
                        continue
                    runs[out.run.key] = out.run
                    methods.extend(out.methods)
                    cpu[f"{out.run.world}-{out.run.mode}-TEAM-{out.run.estimator}"] = out.cpu
                    wall[out.run.key] = out.mission_s
                    wall[f"{out.run.key} TEAM analysis"] = out.analysis_s
                    busy[out.run.key] = out.mission_cpu_s
                    busy[f"{out.run.key} TEAM analysis"] = out.analysis_cpu_s
                    if out.run.estimator == REFERENCE_ESTIMATOR and converter is not None:
                        _queue_slam(s, sched, out.run, converter, slam_logs)
                    continue
                _, cfg, rid = tag
                try:
                    res = fut.result()
                except MrptError as exc:
                    log.error("rbpf-slam %s robot %d: %s", cfg.name, rid, exc)
                    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                    skipped.append(f"{cfg.name} robot {rid}: {first[:300]}")
                    slam_done.setdefault(cfg, {})[rid] = None
                else:
                    slam_done.setdefault(cfg, {})[rid] = res
                    wall[f"{cfg.name} robot {rid}"] = res.wall_s
                    # rbpf-slam's own per-step times: its CPU, near enough (one thread).
                    busy[f"{cfg.name} robot {rid}"] = float(res.step_ms.sum()) / 1e3
                slog = slam_logs[cfg]
                if len(slam_done[cfg]) == len(slog.robot_ids):
                    per_robot = {k: v for k, v in slam_done[cfg].items() if v is not None}
                    if cfg.diagnosis:
                        if len(per_robot) == len(slog.robot_ids):
                            diagnosis.append(slam_diagnosis_row(s, cfg, slog, per_robot))
                    elif len(per_robot) == len(slog.robot_ids):
                        run_ = runs[cfg.run_key]
                        seen = _load_seen(run_.out_dir / "seen_truth.npz", wholes[run_.world])
                        truths = Truths(wholes[run_.world], seen)
                        m = slam_result(run_, worlds[run_.world], slog, per_robot, s, truths)
                        m.lidar_hz = cfg.lidar_hz
                        methods.append(m)
                        if cfg.lidar_hz == max(s.lidar_rates_hz):
                            cpu[f"{run_.world}-{run_.mode}-RBPF-{cfg.particles}"] = m.extra[
                                "timing"
                            ]
                    del slam_logs[cfg]
    finally:
        sched.close()
    methods.sort(key=_method_order(s))
    wall_total = time.monotonic() - t_start
    results: dict[str, Any] = {
        "settings": json.loads(s.model_dump_json()),
        "slam_settings": SlamSettings(
            pf_algorithm=s.slam_pf_algorithm, motion_model=s.slam_motion()
        ).model_dump(),
        "slam_diagnosis": sorted(diagnosis, key=lambda d: (d["pf_algorithm"], d["matched"])),
        "command": s.command or _default_command(s),
        "python": sys.version.split()[0],
        "skipped": skipped,
        "methods": [m.row() for m in methods],
        "cpu": cpu,
        "wall_s": {**wall, "total": wall_total},
        "cpu_s": {**busy, "total": sum(busy.values())},
    }
    results["targets"] = targets(results)
    (s.out_dir / "results.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    return write_report(s.out_dir, results, methods, worlds)


def _queue_slam(
    s: EvalSettings,
    sched: _Scheduler,
    run_: Run,
    converter: Path,
    slam_logs: dict[_SlamConfig, SensorLog],
) -> None:
    slog = read_sensor_log(run_.out_dir / "logs")
    matched = s.slam_motion() is not None
    cfgs = [
        _SlamConfig(run_.key, particles, hz, s.slam_pf_algorithm, matched)
        for particles, hz in _slam_configs(s)
    ]
    if _diagnosis_run(s) == (run_.world, run_.mode):
        cfgs += [
            _SlamConfig(run_.key, max(s.slam_particles), run_.lidar_hz, alg, mm, diagnosis=True)
            for alg, mm in DIAGNOSIS_CONFIGS
            if (alg, mm) != (s.slam_pf_algorithm, matched)
        ]
    for cfg in cfgs:
        log_ = slog if cfg.lidar_hz >= run_.lidar_hz else _throttled(slog, cfg.lidar_hz)
        slam_logs[cfg] = log_
        for rid in log_.robot_ids:
            # Matrix rows first (costliest first), the diagnosis runs last.
            sched.push(
                (2.0 if cfg.diagnosis else 1.0, -cfg.particles * _filter_steps(log_.robots[rid])),
                sched.thread(_slam_robot, s, log_, cfg, rid, converter),
                ("slam", cfg, rid),
            )


def _filter_steps(rl: RobotLog) -> float:
    """About how many scans rbpf-slam will run its filter on: one per 0.5 m travelled (its
    localize distance), at most one per scan. Orders the SLAM jobs, costliest first."""
    xy = rl.scan_odom_pose[:, :2]
    travelled = float(np.hypot(*np.diff(xy, axis=0).T).sum()) if rl.n_scans > 1 else 0.0
    return min(float(rl.n_scans), travelled / SlamSettings().localize_lin_m + 1.0)


def _method_order(s: EvalSettings) -> Callable[[MethodResult], tuple[Any, ...]]:
    worlds, modes = list(s.worlds), [str(m) for m in s.modes]
    labels = [f"TEAM-{e}" for e in s.estimators] + [ODOMETRY_LABEL]
    labels += [f"RBPF-{p}" for p in sorted(s.slam_particles, reverse=True)]

    def key(m: MethodResult) -> tuple[Any, ...]:
        lab = labels.index(m.label) if m.label in labels else len(labels)
        return (worlds.index(m.world), modes.index(m.mode), -m.lidar_hz, lab)

    return key


def _default_command(s: EvalSettings) -> str:
    parts = ["teamd", "eval", "--out", shlex.quote(str(s.out_dir))]
    if s.quick:
        parts.append("--quick")
    return " ".join(parts)


# --- targets ---------------------------------------------------------------------------------


def _find(rows: list[dict[str, Any]], **kw: Any) -> dict[str, Any] | None:
    for r in rows:
        if all(r.get(k) == v for k, v in kw.items()):
            return r
    return None


def _ratio(a: dict[str, Any] | None, b: dict[str, Any] | None, key: str) -> float | None:
    """``a``'s final-map figure ``key`` over ``b``'s (None if either is missing or b's is 0)."""
    if not a or not b or key not in a["map_final"] or key not in b["map_final"]:
        return None
    den = float(b["map_final"][key])
    return float(a["map_final"][key]) / den if den > 0 else None


def best_teamd(rows: list[dict[str, Any]], world: str, mode: str, hz: float) -> str:
    """teamd's best estimator on (world, mode) at ``hz``: the one of :data:`TEAMD_ESTIMATORS`
    with the lowest localization RMSE (max error where a row has no RMSE); the reference
    ``TEAM-ekf`` if none ran."""
    best, best_v = f"TEAM-{REFERENCE_ESTIMATOR}", math.inf
    for est in TEAMD_ESTIMATORS:
        r = _find(rows, label=f"TEAM-{est}", world=world, mode=mode, lidar_hz=hz)
        if r is None:
            continue
        v = float(r["loc"].get("rmse_m", r["loc"]["max_m"]))
        if v < best_v:
            best, best_v = f"TEAM-{est}", v
    return best


def targets(results: dict[str, Any], subject: str | None = None) -> list[dict[str, Any]]:
    """Each target of the issue, with the measured ratio and whether it is met (None: the
    rows it needs were not run). TEAM is teamd's best estimator per world and mode
    (:func:`best_teamd`), or the rows labelled ``subject`` (e.g. the odometry, for
    reference)."""
    rows: list[dict[str, Any]] = results["methods"]
    st = results["settings"]
    hz5 = max(st["lidar_rates_hz"])
    hzlo = min(st["lidar_rates_hz"])
    top = f"RBPF-{max(st['slam_particles'])}" if st["slam_particles"] else "RBPF"
    out: list[dict[str, Any]] = []

    def add(name: str, world: str, mode: str, value: float | None, limit: float) -> None:
        out.append(
            {
                "target": name,
                "world": world,
                "mode": mode,
                "ratio": value,
                "limit": limit,
                "met": None if value is None else bool(value <= limit),
            }
        )

    for w in st["worlds"]:
        for mode in st["modes"]:
            team = subject or best_teamd(rows, w, mode, hz5)
            t = _find(rows, label=team, world=w, mode=mode, lidar_hz=hz5)
            b = _find(rows, label=top, world=w, mode=mode, lidar_hz=hz5)
            if w in ("corridor", "lavatube"):
                v = (
                    t["loc"]["max_m"] / b["loc"]["max_m"]
                    if t and b and b["loc"]["max_m"] > 0
                    else None
                )
                add(f"max loc error {team} / {top}", w, mode, v, 0.5)
            if w in ("corridor", "ymaze"):
                lim = 0.72 if w == "corridor" else 1.0
                v = _ratio(t, b, "absolute_pixel_error")
                add(f"map error {team} / {top}", w, mode, v, lim)
                # The same against the whole reachable world: cells no robot saw count for
                # both methods alike, pulling the ratio towards 1.
                v = _ratio(t, b, "world_absolute_pixel_error")
                if v is not None:
                    add(f"map error, whole world, {team} / {top}", w, mode, v, lim)
            ct = results["cpu"].get(f"{w}-{mode}-{team}")
            cb = results["cpu"].get(f"{w}-{mode}-{top}")
            v = None
            if ct and cb and cb["process_scan_ms_mean"] > 0:
                v = ct["process_scan_ms_mean"] / cb["process_scan_ms_mean"]
            add(f"process-scan CPU {team} / {top}", w, mode, v, 0.1)
            lo = _find(rows, label=team, world=w, mode=mode, lidar_hz=hzlo)
            v = None
            if hzlo != hz5 and t and lo:
                # Against the agents' rule replayed at 5 Hz: the throttled map is built by
                # that rule, so both sides differ only in the scans.
                ref = t.get("replay_agent_rule", t["map_final"])["absolute_pixel_error"]
                v = lo["map_final"]["absolute_pixel_error"] / ref if ref > 0 else None
            add(f"map error {team} {hzlo:g} Hz / {hz5:g} Hz", w, mode, v, 1.5)
            v = None
            if t and "ratio" in t.get("crlb", {}):
                v = float(t["crlb"]["ratio"])
            add(f"loc RMSE {team} / CRLB (≥3 LOS anchors)", w, mode, v, 1.5)
            v = None
            if t and "ratio_with_anchor_errors" in t.get("crlb", {}):
                v = float(t["crlb"]["ratio_with_anchor_errors"])
            add(f"loc RMSE {team} / CRLB with anchor errors", w, mode, v, 1.5)
    limit_s = 180.0 if st["quick"] else 1800.0
    add("wall time / limit", "all", "all", results["wall_s"]["total"] / limit_s, 1.0)
    return out


# --- figures and RESULTS.md ------------------------------------------------------------------


def _label(m: MethodResult) -> str:
    return f"{m.label} ({m.lidar_hz:g} Hz)"


def _pick(
    methods: list[MethodResult], label: str, world: str, mode: str, hz: float
) -> MethodResult | None:
    for m in methods:
        if (m.label, m.world, m.mode, m.lidar_hz) == (label, world, mode, hz):
            return m
    return None


def _maps_figure(
    path: Path, panels: list[tuple[str, OccupancyGrid]], truth: TruthGrid, title: str
) -> Path | None:
    import matplotlib.pyplot as plt

    if not panels:
        return None
    view = _crop_truth(truth, [g for _, g in panels])
    images = [(name, grid.render(truth=view)) for name, grid in panels]
    h, w = images[0][1].shape[:2]
    wide = w > 3 * h  # the corridor: stack the maps vertically
    n = len(images)
    if wide:
        fig, axes = plt.subplots(n, 1, figsize=(12, 1.2 + 1.6 * n), squeeze=False)
    else:
        fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.8), squeeze=False)
    for ax, (name, img) in zip(axes.ravel(), images, strict=True):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_axis_off()
    fig.suptitle(title + " (true walls in red)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _crop_truth(
    truth: TruthGrid, grids: Sequence[OccupancyGrid], margin_m: float = 1.0
) -> TruthGrid:
    """``truth`` cut to the maps' extent plus ``margin_m`` (a 150 m corridor of which the team
    mapped 40 m is drawn as those 40 m)."""
    res = truth.resolution_m
    boxes = [b for g in grids if (b := g.bounds_cells(crop=True)) is not None]
    if not boxes:
        return truth
    h, w = truth.occupied.shape
    c_off = round(truth.origin_xy[0] / res)
    r_off = round(truth.origin_xy[1] / res)
    pad = math.ceil(margin_m / res)
    c0 = max(0, min(b[0] for b in boxes) - c_off - pad)
    r0 = max(0, min(b[1] for b in boxes) - r_off - pad)
    c1 = min(w, max(b[2] for b in boxes) - c_off + pad)
    r1 = min(h, max(b[3] for b in boxes) - r_off + pad)
    if c1 <= c0 or r1 <= r0:
        return truth
    free = truth.free if truth.free is not None else ~truth.occupied
    origin = (truth.origin_xy[0] + c0 * res, truth.origin_xy[1] + r0 * res)
    return TruthGrid(truth.occupied[r0:r1, c0:c1], res, origin, free=free[r0:r1, c0:c1])


def _curves_figure(
    path: Path,
    series: list[tuple[str, Sequence[float], Sequence[float]]],
    ylabel: str,
    title: str,
    *,
    second: list[tuple[str, Sequence[float], Sequence[float]]] | None = None,
    second_label: str = "",
) -> Path | None:
    import matplotlib.pyplot as plt

    if not series:
        return None
    rows = 2 if second else 1
    fig, axes = plt.subplots(rows, 1, figsize=(7.5, 3.2 * rows), squeeze=False, sharex=True)
    for name, x, y in series:
        axes[0, 0].plot(np.asarray(x) / 60.0, y, label=name, linewidth=1.2)
    axes[0, 0].set_ylabel(ylabel)
    axes[0, 0].set_title(title, fontsize=10)
    axes[0, 0].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    if second:
        for name, x, y in second:
            axes[1, 0].plot(np.asarray(x) / 60.0, y, label=name, linewidth=1.2)
        axes[1, 0].set_ylabel(second_label)
        axes[1, 0].grid(alpha=0.3)
        axes[1, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("simulated time (min)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(
    out_dir: Path, results: dict[str, Any], methods: list[MethodResult], worlds: dict[str, World]
) -> dict[str, list[Path]]:
    """The paper's kinds of figures, per world and mode; returns {section: [paths]}."""
    import matplotlib

    matplotlib.use("Agg")
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    st = results["settings"]
    hz5, hzlo = max(st["lidar_rates_hz"]), min(st["lidar_rates_hz"])
    top = f"RBPF-{max(st['slam_particles'])}" if st["slam_particles"] else "RBPF"
    one = f"RBPF-{min(st['slam_particles'])}" if st["slam_particles"] else "RBPF"
    ref = f"TEAM-{REFERENCE_ESTIMATOR}"
    out: dict[str, list[Path]] = {}

    def keep(section: str, p: Path | None) -> None:
        if p is not None:
            out.setdefault(section, []).append(p)

    for w in st["worlds"]:
        truth = world_truth(worlds[w])
        for mode in st["modes"]:
            tag = f"{w}_{mode}"
            at5 = [m for m in methods if (m.world, m.mode, m.lidar_hz) == (w, mode, hz5)]
            main = [m for m in at5 if m.label in (top, *(f"TEAM-{e}" for e in st["estimators"]))]
            keep(
                "maps",
                _maps_figure(
                    fig_dir / f"maps_{tag}.png",
                    [(_label(m), m.map_grid) for m in main],
                    truth,
                    f"{w}, {mode}: merged maps",
                ),
            )
            keep(
                "loc",
                _curves_figure(
                    fig_dir / f"loc_error_{tag}.png",
                    [(_label(m), *m.loc_curve) for m in at5],
                    "max position error (m)",
                    f"{w}, {mode}: localization error ({LOC_BIN_S:g} s bins, max over robots)",
                ),
            )
            keep(
                "map",
                _curves_figure(
                    fig_dir / f"map_error_{tag}.png",
                    [
                        (_label(m), [c.t_s for c in m.map_curve],
                         [c.absolute_pixel_error for c in m.map_curve])
                        for m in at5
                    ],
                    "absolute pixel error (cells)",
                    f"{w}, {mode}: map error against the truth (replayed)",
                    second=[
                        (_label(m), [c.t_s for c in m.map_curve],
                         [c.explored_area_m2 for c in m.map_curve])
                        for m in at5
                    ],
                    second_label="explored area (m²)",
                ),
            )  # fmt: skip
            if hzlo != hz5:
                lo = [
                    m
                    for m in (
                        _pick(methods, top, w, mode, hzlo),
                        _pick(methods, ref, w, mode, hzlo),
                    )
                    if m is not None
                ]
                keep(
                    "throttled",
                    _maps_figure(
                        fig_dir / f"throttled_{tag}.png",
                        [(_label(m), m.map_grid) for m in lo],
                        truth,
                        f"{w}, {mode}: LiDAR throttled to {hzlo:g} Hz",
                    ),
                )
            pair = [
                m
                for m in (_pick(methods, one, w, mode, hz5), _pick(methods, ref, w, mode, hz5))
                if m is not None
            ]
            if one != top and len(pair) == 2:
                keep(
                    "one_particle",
                    _maps_figure(
                        fig_dir / f"rbpf1_{tag}.png",
                        [(_label(m), m.map_grid) for m in pair],
                        truth,
                        f"{w}, {mode}: SLAM with {min(st['slam_particles'])} particle beside TEAM",
                    ),
                )
            best = best_teamd(results["methods"], w, mode, hz5)
            team = _pick(methods, best, w, mode, hz5)
            crlb = team.extra.get("crlb", {}) if team else {}
            if "curve" in crlb:
                c = crlb["curve"]
                keep(
                    "crlb",
                    _curves_figure(
                        fig_dir / f"crlb_{tag}.png",
                        [
                            (f"{best} RMSE", c["t_s"], c["rmse_m"]),
                            ("Cramér–Rao bound (true positions)", c["t_s"], c["bound_m"]),
                            (
                                "bound with the anchors' own errors",
                                c["t_s"],
                                c.get("bound_with_anchor_errors_m", c["bound_m"]),
                            ),
                        ],
                        "position RMSE (m)",
                        f"{w}, {mode}: RMSE vs CRLB, ≥ 3 anchors in LOS ({CRLB_BIN_S:g} s bins)",
                    ),
                )
    return out


def _f(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return "∞"
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.0f}"
    return str(x)


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_f(v) for v in r) + " |" for r in rows]
    return lines


def write_report(
    out_dir: Path, results: dict[str, Any], methods: list[MethodResult], worlds: dict[str, World]
) -> Path:
    """Write the figures and RESULTS.md (every number from ``results``); returns its path."""
    figs = write_figures(out_dir, results, methods, worlds)
    st = results["settings"]
    slam_st = results.get("slam_settings", {})
    rows = results["methods"]
    hz5 = max(st["lidar_rates_hz"])
    lo_txt = ", ".join(f"{h:g}" for h in sorted(st["lidar_rates_hz"]) if h != hz5) or "–"
    md: list[str] = ["# teamd evaluation results", ""]
    md += [
        "Generated by `teamd.eval.harness` — do not edit by hand. Command:",
        "",
        "```",
        results["command"],
        "```",
        "",
        f"Matrix: worlds {', '.join(st['worlds'])}; {st['robots']} robots; "
        f"{st['duration_s']:g} simulated s at {st['speedup']:g}× speed-up; seed {st['seed']}; "
        f"{_ODOMETRY_TEXT[st.get('odometry', 'paper')]}; "
        f"estimators {', '.join(st['estimators'])}; LiDAR "
        f"{', '.join(f'{h:g}' for h in st['lidar_rates_hz'])} Hz; modes {', '.join(st['modes'])}; "
        f"SLAM: MRPT rbpf-slam, PF_algorithm {st['slam_pf_algorithm']}, "
        f"{', '.join(str(p) for p in st['slam_particles'])} particles, on the "
        f"`{REFERENCE_ESTIMATOR}` runs' sensor logs, filter and map update every "
        f"{slam_st.get('localize_lin_m', '?')} m / {slam_st.get('localize_ang_deg', '?')}° of "
        f"odometry, motion model {_motion_text(slam_st.get('motion_model'))}. The targets "
        "take teamd's best estimator per world and mode "
        f"({' or '.join(f'`{e}`' for e in TEAMD_ESTIMATORS)}, the lower "
        f"localization RMSE). {st['jobs']} jobs at a time. Total wall time "
        f"{results['wall_s']['total']:.0f} s. The machine is shared with other jobs: CPU "
        "figures are noisy.",
        "",
        "How to read the tables:",
        "",
        f"- **{lo_txt} Hz rows: the {hz5:g} Hz mission's scans throttled offline, same poses.** "
        f"Missions run only at {hz5:g} Hz; the LiDAR feeds no estimator, only the map (and the "
        "drive's obstacle check, which the paper's throttle experiment also left at full rate). "
        "TEAM's throttled map is each scan a LiDAR at that rate would have delivered (the first "
        "one at or after each multiple of its period), integrated at the agent's pose at that "
        "time by the agent's own rule, merged by summing log-odds like the sink; RBPF runs on "
        "the throttled log. Localization of TEAM is the same mission's.",
        "- **Truth.** The simulated worlds store walls as solid areas; the truth image is the "
        "reachable free space plus the wall faces next to it (one cell deep); rock interiors "
        "and unreachable space are truth-unknown. *Map error* (the targets) is the paper's "
        "absolute pixel error against that truth **within the region the team's LiDARs "
        "covered from the true poses** (the same cells for every method on the same logs); "
        "*whole world* counts every reachable cell, so cells no robot ever saw add the same "
        "error to every method.",
        f"- **{ODOMETRY_LABEL}**: dead reckoning, each robot's wheel odometry (IMU heading) "
        "placed by its true start pose like the SLAM rows, on the same logs the SLAM rows "
        "use; its map is its scans at those poses by the agents' rule. Every other method "
        "starts from this input.",
        "",
    ]
    for reason in results["skipped"]:
        md += [f"> **Skipped:** {reason}", ""]
    md += ["## Targets", ""]
    md += _table(
        ["target", "world", "mode", "measured ratio", "limit", "met"],
        [
            (t["target"], t["world"], t["mode"], t["ratio"], t["limit"], t["met"])
            for t in results["targets"]
        ],
    )
    # The same ratios with dead reckoning in TEAM's place: what the input alone scores.
    ref = [
        (o["target"], o["world"], o["mode"],
         o["ratio"], m["ratio"], o["limit"])
        for o, m in zip(targets(results, ODOMETRY_LABEL), results["targets"], strict=True)
        if o["ratio"] is not None and o["world"] != "all"
    ]  # fmt: skip
    if ref:
        md += [
            "",
            "For reference, the same ratios with the odometry row (dead reckoning, the input of "
            "every method) in TEAM's place:",
            "",
        ]
        md += _table(["target", "world", "mode", "odometry's ratio", "TEAM's ratio", "limit"], ref)
    md += ["", "## Localization error (m)", ""]

    def vs_odometry(r: dict[str, Any], key: str) -> float | None:
        o = _find(rows, label=ODOMETRY_LABEL, world=r["world"], mode=r["mode"],
                  lidar_hz=r["lidar_hz"])  # fmt: skip
        return r["loc"][key] / o["loc"][key] if o and o["loc"][key] > 0 else None

    md += _table(
        ["world", "mode", "LiDAR Hz", "method", "max", "mean", "p95", "RMSE", "samples",
         "max / odometry's", "RMSE / odometry's"],
        [
            (r["world"], r["mode"], r["lidar_hz"], r["label"], r["loc"]["max_m"],
             r["loc"]["mean_m"], r["loc"]["p95_m"], r["loc"]["rmse_m"], r["loc"]["n"],
             vs_odometry(r, "max_m"), vs_odometry(r, "rmse_m"))
            for r in rows
        ],
    )  # fmt: skip
    md += [
        "",
        "TEAM at the mission's pose samples (10 Hz, every robot), RBPF and odometry at every "
        "scan (RBPF: mean pose of the particles; both placed by the true start pose, RBPF's frame "
        "through the odometry up to its first scan). The last "
        "two columns divide by the odometry row of the same world and mode (for TEAM, the "
        f"odometry of the `{REFERENCE_ESTIMATOR}` mission: each mission drives its own path).",
        "",
    ]
    md += _diagnosis_section(results)
    md += [
        "## Final map error against the truth",
        "",
    ]
    md += _table(
        ["world", "mode", "LiDAR Hz", "method", "absolute pixel error", "normalised",
         "coverage", "known-cell error", "explored m²", "whole world: abs. error",
         "whole world: coverage"],
        [
            (r["world"], r["mode"], r["lidar_hz"], r["label"],
             int(r["map_final"]["absolute_pixel_error"]), r["map_final"]["normalised"],
             r["map_final"]["coverage"], r["map_final"]["known_error"],
             r["map_final"]["explored_area_m2"],
             int(r["map_final"].get("world_absolute_pixel_error", -1)),
             r["map_final"].get("world_coverage"))
            for r in rows
        ],
    )  # fmt: skip
    checks = [
        (r["world"], r["mode"], r["label"], int(r["replay_agent_rule"]["integrated"]),
         int(r["replay_agent_rule"]["absolute_pixel_error"]),
         int(r["map_final"]["absolute_pixel_error"]),
         r["replay_agent_rule"]["cells_differing_from_sink"])
        for r in rows
        if "replay_agent_rule" in r
    ]  # fmt: skip
    md += [
        "",
        "Absolute pixel error: truth cells whose class (unknown/free/occupied) differs in the "
        "merged map (the paper's metric; unexplored cells count as errors); normalised = "
        "divided by the truth cells; coverage = share of truth-known cells the map classifies; "
        "known-cell error = share of the map's classified cells that are wrong (independent of "
        "coverage). TEAM: the sink's merged map (throttled rows: the offline replay); RBPF: the "
        "robots' final rbpf-slam grids, probability → log-odds, summed. Both maps are "
        "classified alike (free below p = 0.41, occupied above 0.65).",
        "",
        "Check of the offline replay (the agents' rule at the agents' poses, the basis of the "
        f"throttled rows) against the sink's map of the same {hz5:g} Hz mission:",
        "",
    ]
    md += _table(
        ["world", "mode", "method", "scans integrated", "replay abs. error",
         "sink map abs. error", "cells differing"],
        checks,
    )  # fmt: skip
    md += [
        "",
        "## CPU time per scan (ms; the paper's Table I)",
        "",
    ]
    cpu_rows: list[Sequence[Any]] = []
    for key, c in results["cpu"].items():
        if "trilaterate_ms_median" in c:
            cpu_rows.append((key, c["trilaterate_ms_median"], c["update_map_ms_median"],
                             c["process_scan_ms_mean"], int(c["scans_n"])))  # fmt: skip
        else:
            cpu_rows.append((key, "–", c["update_map_ms_mean"], c["process_scan_ms_mean"],
                             c["processed_steps"]))  # fmt: skip
    md += _table(["run / method", "trilaterate", "update map", "process scan", "scans"], cpu_rows)
    md += [
        "",
        "teamd: `Localizer.update_ranges` per round of ranges from the log (median), "
        "`OccupancyGrid.integrate_scan` per scan (median), and the agent's per-scan path (pose "
        "lookup + integration, mean), timed in this process. RBPF: rbpf-slam's own "
        "`log_times.txt`; update map = mean of steps that inserted a frame, process scan = mean "
        "of steps where the filter ran (> 0.1 ms; skipped steps cost a few µs).",
        "",
        "## Localization RMSE against the Cramér–Rao bound",
        "",
    ]
    crlb_rows = []
    for r in rows:
        c = r.get("crlb")
        if c and "ratio" in c:
            if r["lidar_hz"] != hz5:
                continue  # the same mission's poses as the top rate's row
            crlb_rows.append((r["world"], r["mode"], r["label"], c["rmse_m"],
                              c["valid_fraction"], c["bound_rms_m"], c["ratio"],
                              c["bins_within_1_5"], c.get("bound_with_anchor_errors_rms_m"),
                              c.get("ratio_with_anchor_errors"),
                              c.get("bins_within_1_5_with_anchor_errors")))  # fmt: skip
    md += _table(
        ["world", "mode", "method", "RMSE m", "time with ≥ 3 LOS anchors, GDOP ≤ 10",
         "bound (exact anchors) m", "ratio", "60 s bins ≤ 1.5×",
         "bound with anchor errors m", "ratio", "60 s bins ≤ 1.5×"],
        crlb_rows,
    )  # fmt: skip
    md += [
        "",
        f"Bound: √tr((HᵀR⁻¹H)⁻¹) from the true positions of the robots in line of sight, σ = "
        f"{UWB_SIGMA_M:g} m / √{UWB_SAMPLES} per averaged range (baselines.md §6.2), the "
        f"target's definition, at the pose samples with ≥ {CRLB_MIN_ANCHORS} such anchors and "
        f"GDOP ≤ {CRLB_MAX_GDOP:g} (near-collinear anchors, e.g. robots lined up in a corridor, "
        "give bounds of metres that would swamp the RMS). It assumes the anchors' positions "
        "exact, but TEAM's anchors are robots placed by their own estimates. *Bound with "
        "anchor errors*: the anchors' real errors folded in, each anchor's error second "
        f"moment Σ = E[e eᵀ] (estimate minus truth, over the same {CRLB_BIN_S:g} s bin) "
        "added to its range variance along the line of sight u, σ² + uᵀΣu: the hybrid bound "
        "of a fix that treats its anchors' errors as independent noise. A filter that also "
        "fuses odometry over time, or whose error is correlated with its anchors', can go "
        "below it (ratio < 1); neither bound is a floor for the filters, both are the "
        "target's yardstick.",
        "",
        "## Agents' scan handling (TEAM runs)",
        "",
    ]
    agent_rows = []
    for r in rows:
        counters = r.get("agent_counters")
        if not counters:
            continue
        names = ("scans", "scans_integrated", "scans_unsynced", "fixes", "fallbacks")
        tot = {k: sum(int(c.get(k, 0)) for c in counters.values()) for k in names}
        agent_rows.append((r["world"], r["mode"], r["lidar_hz"], r["label"], tot["scans"],
                           tot["scans_integrated"], tot["scans_unsynced"], tot["fixes"],
                           tot["fallbacks"], r.get("wall_s")))  # fmt: skip
    md += _table(
        ["world", "mode", "LiDAR Hz", "method", "scans read", "integrated", "unsynced",
         "fixes", "fallbacks", "mission wall s"],
        agent_rows,
    )  # fmt: skip
    titles = {
        "maps": "Merged maps (SLAM beside TEAM)",
        "loc": "Localization error against time",
        "map": "Map error and explored area against time",
        "throttled": "LiDAR throttled",
        "one_particle": "SLAM with 1 particle beside TEAM",
        "crlb": "RMSE against the Cramér–Rao bound",
    }
    md += ["", "## Figures", ""]
    for section, title in titles.items():
        paths = figs.get(section, [])
        if not paths:
            continue
        md += [f"### {title}", ""]
        md += [f"![{p.stem}](figures/{p.name})" for p in paths]
        md += [""]
    md += ["## Where the time goes (s)", ""]
    busy = results.get("cpu_s", {})
    md += _table(
        ["job", "wall", "CPU"], [(k, v, busy.get(k)) for k, v in results["wall_s"].items()]
    )
    md += [
        "",
        f"Jobs run {st['jobs']} at a time. Mission CPU: the mission's process (agents, sink, "
        "simulator, Zenoh threads); RBPF CPU: the sum of rbpf-slam's own per-step times.",
    ]
    md += [""]
    path = out_dir / "RESULTS.md"
    path.write_text("\n".join(md))
    return path


_ODOMETRY_TEXT: Final = {
    "paper": "odometry as in the paper's Table II (near exact, no systematic error)",
    "budget": "odometry with a real Burger's errors (1 % wheel-radius scale error per robot, "
    "gyro bias 0.05 °/s ± 0.02 °/s)",
}


def _motion_text(model: Sequence[float] | None) -> str:
    if not model:
        return "MRPT's default"
    a1, a2, a3, a4, min_xy, min_phi = model
    return (
        f"σ_xy = {a1:g}·d + {a2:g}·|Δθ|, σ_θ = {math.degrees(a3):g}°/m·d + {a4:g}·|Δθ| "
        f"(at least {min_xy:g} m, {min_phi:g}°; about twice the simulator's odometry error)"
    )


def _diagnosis_section(results: dict[str, Any]) -> list[str]:
    """The RBPF baseline's configuration, measured: MRPT's proposals on one mission."""
    diag = results.get("slam_diagnosis") or []
    if not diag:
        return []
    st = results["settings"]
    d0 = diag[0]
    main = _find(results["methods"], label=f"RBPF-{d0['particles']}", world=d0["world"],
                 mode=d0["mode"], lidar_hz=d0["lidar_hz"])  # fmt: skip
    odo = d0["odometry_loc"]
    names = {0: "standard proposal", 1: "auxiliary PF, standard", 2: "optimal proposal (ICP)",
             3: "auxiliary PF, optimal sampling"}  # fmt: skip
    table: list[Sequence[Any]] = [("odometry (the input)", "–", "–", odo["max_m"],
                                   odo["rmse_m"], "–", "–")]  # fmt: skip
    entries = [
        (d["pf_algorithm"], d["matched"], d["loc"], d["process_scan_ms_mean"], d["cpu_s"], "")
        for d in diag
    ]
    if main is not None:
        t = main.get("timing", {})
        cpu_s = float(t.get("per_input_scan_ms_mean", 0.0)) * float(t.get("steps", 0)) / 1e3
        entries.append((st["slam_pf_algorithm"], st.get("slam_motion_model") is not None,
                        main["loc"], t.get("process_scan_ms_mean"), cpu_s,
                        " **(the matrix's RBPF rows)**"))  # fmt: skip
    for alg, matched, loc, ms, cpu_s, note in sorted(entries, key=lambda e: (e[0], e[1])):
        table.append((f"{alg}: {names.get(alg, '?')}{note}",
                      "matched" if matched else "MRPT default", d0["particles"],
                      loc["max_m"], loc["rmse_m"], ms, cpu_s))  # fmt: skip
    md = [
        "## The RBPF baseline's configuration",
        "",
        f"MRPT's particle-filter algorithms on one mission ({d0['world']}, {d0['mode']}, "
        f"{d0['lidar_hz']:g} Hz, the `{REFERENCE_ESTIMATOR}` run's logs, {d0['particles']} "
        "particles, every robot), against the odometry they are given. Motion model "
        "*MRPT default*: σ_xy = 1 %·d, σ_θ = 1°/m (20× the simulator's odometry error); "
        "*matched*: the matrix's model above.",
        "",
    ]
    md += _table(
        ["PF_algorithm", "motion model", "particles", "max error m", "RMSE m",
         "process scan ms", "CPU s"],
        table,
    )  # fmt: skip
    md += [
        "",
        "Why not `PF_algorithm 2`, MRPT's \"ICP-based (Grisetti's method)\" optimal proposal: "
        "in MRPT's source (`CMultiMetricMapPDF::prediction_and_update_pfOptimalProposal`, "
        "2.5 series) it draws each particle from the ICP estimate alone; odometry is only "
        "ICP's initial guess, "
        "and the fallback to odometry when the match is poor assigns to a copy that is no "
        "longer used, so it never takes effect. In corridors the scan matcher slides towards "
        "the previous pose and the path shortens: its error does not depend on the motion "
        "model at all (compare its two rows). `PF_algorithm 0` samples the motion model and "
        "weights by the likelihood field, so odometry and scans are both used.",
        "",
    ]
    return md


def publish(results_md: Path, docs_dir: Path, stem: str = "RESULTS") -> Path:
    """Copy RESULTS.md and its figures into ``docs_dir`` (``docs/<stem>.md``,
    ``docs/<stem lower-cased>/figures/``; ``docs/RESULTS.md`` and ``docs/results/figures/``
    by default), rewriting the figure links; returns the new file."""
    sub = stem.lower()
    fig_src = results_md.parent / "figures"
    fig_dst = docs_dir / sub / "figures"
    fig_dst.mkdir(parents=True, exist_ok=True)
    for png_path in sorted(fig_src.glob("*.png")):
        shutil.copy2(png_path, fig_dst / png_path.name)
    text = results_md.read_text().replace("](figures/", f"]({sub}/figures/")
    out = docs_dir / f"{stem}.md"
    out.write_text(text)
    return out
