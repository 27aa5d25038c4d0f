"""Raw sensor logs of a simulated run: what each robot's devices produced, plus the truth.

On disk a log is a directory::

    meta.json          format name and version, world, seed, SimParams, robot ids, beam layout
    robot_<id>.npz     one robot's streams (numpy arrays, names below)

Streams of one robot (``k`` odometry records, ``s`` scans, ``r`` raw UWB samples):

=====================  ===========  =======  ==================================================
array                  shape        dtype    meaning
=====================  ===========  =======  ==================================================
``start_pose``         (3,)         f8       true start pose (x_m, y_m, theta_rad), world frame
``odom_t_s``           (k,)         f8       simulated time of each odometry record
``odom_pose``          (k, 3)       f8       wheel odometry (x_m, y_m, theta_rad), odom frame
``odom_twist``         (k, 2)       f8       odometry twist (v_mps, w_radps)
``true_pose``          (k, 3)       f8       true pose at the same times, world frame
``scan_t_s``           (s,)         f8       time of each LiDAR revolution
``scan_ranges_m``      (s, n)       f4       ranges; ``inf`` = no return
``scan_odom_pose``     (s, 3)       f8       odometry pose at the scan
``scan_true_pose``     (s, 3)       f8       true pose at the scan
``range_t_s``          (r,)         f8       time of each raw two-way-ranging sample
``range_peer``         (r,)         i4       the peer's robot id
``range_m``            (r,)         f8       the measured range; NaN = no reading
``range_true_m``       (r,)         f8       true centre distance
``range_los``          (r,)         ?        line of sight between the two
``collisions``         ()           i8       physics steps in which the robot was blocked
=====================  ===========  =======  ==================================================

Beam ``i`` of every scan points at ``angle_min_rad + i·angle_increment_rad`` (meta.json; ``n_beams``
of them) in the robot frame: counter-clockwise, 0 = forward, the LiDAR at the robot's centre.
The odometry frame of each robot starts at (0, 0, 0) at its start pose. :func:`read_sensor_log`
reads a directory back into a :class:`SensorLog`.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from teamd.errors import ConfigError

__all__ = [
    "LOG_FORMAT",
    "LOG_VERSION",
    "RobotLog",
    "SensorLog",
    "SensorRecorder",
    "read_sensor_log",
]

log = logging.getLogger(__name__)

LOG_FORMAT = "teamd-sensor-log"
LOG_VERSION = 1

FloatArray = npt.NDArray[np.float64]

_ARRAYS: dict[str, tuple[str, int]] = {
    # name: (dtype, trailing width; 0 = 1-D)
    "odom_t_s": ("f8", 0),
    "odom_pose": ("f8", 3),
    "odom_twist": ("f8", 2),
    "true_pose": ("f8", 3),
    "scan_t_s": ("f8", 0),
    "scan_odom_pose": ("f8", 3),
    "scan_true_pose": ("f8", 3),
    "range_t_s": ("f8", 0),
    "range_peer": ("i4", 0),
    "range_m": ("f8", 0),
    "range_true_m": ("f8", 0),
    "range_los": ("?", 0),
}


def _empty(dtype: str, width: int) -> npt.NDArray[Any]:
    return np.zeros((0, width) if width else (0,), dtype=dtype)


@dataclass
class RobotLog:
    """One robot's recorded streams (see the module docstring for names, shapes and units)."""

    robot_id: int
    start_pose: FloatArray
    n_beams: int
    odom_t_s: FloatArray = field(default_factory=lambda: _empty("f8", 0))
    odom_pose: FloatArray = field(default_factory=lambda: _empty("f8", 3))
    odom_twist: FloatArray = field(default_factory=lambda: _empty("f8", 2))
    true_pose: FloatArray = field(default_factory=lambda: _empty("f8", 3))
    scan_t_s: FloatArray = field(default_factory=lambda: _empty("f8", 0))
    scan_ranges_m: npt.NDArray[np.float32] = field(
        default_factory=lambda: np.zeros((0, 0), dtype=np.float32)
    )
    scan_odom_pose: FloatArray = field(default_factory=lambda: _empty("f8", 3))
    scan_true_pose: FloatArray = field(default_factory=lambda: _empty("f8", 3))
    range_t_s: FloatArray = field(default_factory=lambda: _empty("f8", 0))
    range_peer: npt.NDArray[np.int32] = field(default_factory=lambda: _empty("i4", 0))
    range_m: FloatArray = field(default_factory=lambda: _empty("f8", 0))
    range_true_m: FloatArray = field(default_factory=lambda: _empty("f8", 0))
    range_los: npt.NDArray[np.bool_] = field(default_factory=lambda: _empty("?", 0))
    collisions: int = 0

    @property
    def n_scans(self) -> int:
        return int(self.scan_t_s.shape[0])


@dataclass
class SensorLog:
    """All robots' streams of one run and what is needed to interpret them."""

    meta: dict[str, Any]
    beam_angles_rad: FloatArray
    robots: dict[int, RobotLog]

    @property
    def robot_ids(self) -> list[int]:
        return sorted(self.robots)

    def save(self, directory: Path | str) -> Path:
        """Write ``meta.json`` and one ``robot_<id>.npz`` per robot into ``directory``."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        (out / "meta.json").write_text(json.dumps(self.meta, indent=2, sort_keys=True) + "\n")
        for rid, rl in self.robots.items():
            arrays: dict[str, Any] = {name: getattr(rl, name) for name in _ARRAYS}
            arrays["start_pose"] = rl.start_pose
            arrays["scan_ranges_m"] = rl.scan_ranges_m
            arrays["collisions"] = np.array(rl.collisions, dtype=np.int64)
            np.savez_compressed(out / f"robot_{rid}.npz", **arrays)
        log.info("sensor log of %d robots written to %s", len(self.robots), out)
        return out

    @classmethod
    def load(cls, directory: Path | str) -> SensorLog:
        return read_sensor_log(directory)


def read_sensor_log(directory: Path | str) -> SensorLog:
    """Read a log directory written by :meth:`SensorLog.save`.

    Raises :class:`ConfigError` naming the file and the problem for a missing file, another
    format or version, or arrays of the wrong shape.
    """
    src = Path(directory)
    meta_path = src / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{meta_path}: cannot read sensor-log metadata: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != LOG_FORMAT:
        raise ConfigError(f"{meta_path}: not a {LOG_FORMAT} (format={meta.get('format')!r})")
    if meta.get("version") != LOG_VERSION:
        raise ConfigError(
            f"{meta_path}: version {meta.get('version')!r}, this reader knows {LOG_VERSION}"
        )
    try:
        n_beams = int(meta["n_beams"])
        a0 = float(meta["angle_min_rad"])
        da = float(meta["angle_increment_rad"])
        ids = [int(r) for r in meta["robot_ids"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{meta_path}: missing or bad beam layout / robot ids: {exc}") from exc
    beams = a0 + da * np.arange(n_beams, dtype=np.float64)
    robots: dict[int, RobotLog] = {}
    for rid in ids:
        path = src / f"robot_{rid}.npz"
        robots[rid] = _read_robot(path, rid, n_beams)
    return SensorLog(meta=meta, beam_angles_rad=beams, robots=robots)


def _read_robot(path: Path, rid: int, n_beams: int) -> RobotLog:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read robot {rid}'s streams: {exc}") from exc
    missing = sorted({*_ARRAYS, "start_pose", "scan_ranges_m", "collisions"} - set(data))
    if missing:
        raise ConfigError(f"{path}: missing arrays {missing}")
    for name, (_, width) in _ARRAYS.items():
        arr = data[name]
        if (width and (arr.ndim != 2 or arr.shape[1] != width)) or (not width and arr.ndim != 1):
            raise ConfigError(f"{path}: array {name} has shape {arr.shape}")
    ranges = data["scan_ranges_m"]
    n_scans = data["scan_t_s"].shape[0]
    if ranges.shape != (n_scans, n_beams):
        raise ConfigError(
            f"{path}: scan_ranges_m has shape {ranges.shape}, expected ({n_scans}, {n_beams})"
        )
    return RobotLog(
        robot_id=rid,
        start_pose=np.asarray(data["start_pose"], dtype=np.float64),
        n_beams=n_beams,
        scan_ranges_m=ranges.astype(np.float32, copy=False),
        collisions=int(data["collisions"]),
        **{name: data[name] for name in _ARRAYS},
    )


class SensorRecorder:
    """Collects the streams while the simulation runs; :meth:`snapshot` builds a SensorLog.

    Appends are batches (all robots of one step at once), so recording costs a few list
    appends per step; the per-robot arrays are assembled only when asked for.
    """

    def __init__(
        self,
        robot_ids: list[int],
        start_poses: FloatArray,
        beam_angles_rad: FloatArray,
        meta: dict[str, Any],
    ) -> None:
        self.robot_ids = list(robot_ids)
        self._index = {rid: k for k, rid in enumerate(self.robot_ids)}
        self.start_poses = np.array(start_poses, dtype=np.float64)
        self.beam_angles_rad = np.asarray(beam_angles_rad, dtype=np.float64)
        n = self.beam_angles_rad.shape[0]
        inc = float(self.beam_angles_rad[1] - self.beam_angles_rad[0]) if n > 1 else 0.0
        self.meta: dict[str, Any] = {
            "format": LOG_FORMAT,
            "version": LOG_VERSION,
            "robot_ids": self.robot_ids,
            "n_beams": n,
            "angle_min_rad": float(self.beam_angles_rad[0]) if n else 0.0,
            "angle_increment_rad": inc,
            "start_poses": {
                str(r): list(map(float, p)) for r, p in zip(robot_ids, start_poses, strict=True)
            },
            **meta,
        }
        self._odom: list[tuple[float, FloatArray, FloatArray, FloatArray]] = []
        self._scans: list[tuple[float, npt.NDArray[np.intp], FloatArray, FloatArray, FloatArray]]
        self._scans = []
        self._ranges: list[tuple[float, int, int, float, float, bool]] = []
        self._cache: SensorLog | None = None
        self.collisions = np.zeros(len(self.robot_ids), dtype=np.int64)

    def add_odometry(
        self, t_s: float, odom_pose: FloatArray, odom_twist: FloatArray, true_pose: FloatArray
    ) -> None:
        """All robots' odometry (n, 3), twist (n, 2) and true pose (n, 3) at ``t_s``."""
        self._odom.append((t_s, odom_pose.copy(), odom_twist.copy(), true_pose.copy()))
        self._cache = None

    def add_scans(
        self,
        t_s: float,
        indices: npt.NDArray[np.intp],
        ranges_m: FloatArray,
        odom_pose: FloatArray,
        true_pose: FloatArray,
    ) -> None:
        """Scans (m, n) of the robots at ``indices`` (m,) with their odometry and true poses."""
        self._scans.append((t_s, indices.copy(), ranges_m, odom_pose.copy(), true_pose.copy()))
        self._cache = None

    def add_range(
        self,
        t_s: float,
        robot_id: int,
        peer_id: int,
        range_m: float | None,
        true_m: float,
        los: bool,
    ) -> None:
        value = math.nan if range_m is None else range_m
        self._ranges.append((t_s, self._index[robot_id], peer_id, value, true_m, los))
        self._cache = None

    def snapshot(self, t_end_s: float) -> SensorLog:
        if self._cache is not None and self._cache.meta.get("t_end_s") == t_end_s:
            return self._cache
        n_robots = len(self.robot_ids)
        n_beams = self.beam_angles_rad.shape[0]
        robots = {
            rid: RobotLog(
                robot_id=rid,
                start_pose=self.start_poses[k].copy(),
                n_beams=n_beams,
                scan_ranges_m=np.zeros((0, n_beams), dtype=np.float32),
                collisions=int(self.collisions[k]),
            )
            for k, rid in enumerate(self.robot_ids)
        }
        if self._odom:
            t = np.array([o[0] for o in self._odom])
            poses = np.stack([o[1] for o in self._odom], axis=1)  # (n_robots, k, 3)
            twists = np.stack([o[2] for o in self._odom], axis=1)
            truth = np.stack([o[3] for o in self._odom], axis=1)
            for k, rid in enumerate(self.robot_ids):
                rl = robots[rid]
                rl.odom_t_s = t.copy()
                rl.odom_pose = poses[k]
                rl.odom_twist = twists[k]
                rl.true_pose = truth[k]
        if self._scans:
            who = np.concatenate([s[1] for s in self._scans])
            t = np.concatenate([np.full(s[1].shape[0], s[0]) for s in self._scans])
            ranges = np.concatenate([s[2] for s in self._scans]).astype(np.float32)
            odom = np.concatenate([s[3] for s in self._scans])
            truth = np.concatenate([s[4] for s in self._scans])
            for k in range(n_robots):
                sel = who == k
                rl = robots[self.robot_ids[k]]
                rl.scan_t_s = t[sel]
                rl.scan_ranges_m = ranges[sel]
                rl.scan_odom_pose = odom[sel]
                rl.scan_true_pose = truth[sel]
        if self._ranges:
            cols = list(zip(*self._ranges, strict=True))
            t = np.array(cols[0], dtype=np.float64)
            who = np.array(cols[1], dtype=np.intp)
            peer = np.array(cols[2], dtype=np.int32)
            value = np.array(cols[3], dtype=np.float64)
            true_m = np.array(cols[4], dtype=np.float64)
            los = np.array(cols[5], dtype=np.bool_)
            for k in range(n_robots):
                sel = who == k
                rl = robots[self.robot_ids[k]]
                rl.range_t_s = t[sel]
                rl.range_peer = peer[sel]
                rl.range_m = value[sel]
                rl.range_true_m = true_m[sel]
                rl.range_los = los[sel]
        meta = {**self.meta, "t_end_s": t_end_s}
        self._cache = SensorLog(
            meta=meta, beam_angles_rad=self.beam_angles_rad.copy(), robots=robots
        )
        return self._cache
