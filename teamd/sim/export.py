"""Sensor logs for other tools: CARMEN logs (MRPT, GMapping) and ROS 2 bags (RViz, slam_toolbox).

CARMEN (one file per robot; baselines.md §2.2). Lines, in time order::

    PARAM robot_front_laser_max <max_m> <t> <host> <t>
    PARAM laser_front_laser_resolution <deg> <t> <host> <t>
    ODOM x y theta tv rv accel <t> <host> <t>
    TRUEPOS x y theta odom_x odom_y odom_theta <t> <host> <t>
    FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta <t> <host> <t>

The beam-angle pitfall: MRPT's ``carmen2rawlog`` places the n beams of a line symmetrically,
from ``-aperture/2`` with spacing ``aperture/(n-1)``, where ``aperture = resolution·n``. The
simulated LiDAR has beams at ``i·Δ`` (``Δ = 360°/n``, i = 0..n-1). We write the resolution
``Δ·(n-1)/n`` (0.997222° for 360 beams), so MRPT's spacing is exactly Δ and its beam k lies at
``-(n-1)Δ/2 + kΔ``; the remaining half-beam offset (n even) goes into the laser pose
(``theta + Δ/2``, i.e. the sensor is mounted 0.5° to the left, which MRPT keeps as the scan's
sensor pose), and the beams are rotated so that beam k of the line is our beam
``(k - floor((n-1)/2)) mod n``. Every beam then lands at its true angle, without resampling.
``laser_line="ROBOTLASER1"`` writes the same scans as ROBOTLASER1 lines instead (explicit
``start_angle``, ``fov = (n-1)Δ`` and ``angular_res = Δ``), exact for readers that step by the
resolution as well as for MRPT. No-return beams are written as the maximum range, which both
MRPT and GMapping treat as "no hit".

ROS 2 bag (rosbag2, sqlite3, via ``rosbags``), per robot ``<ns>`` = ``robot_<id>``:
``/<ns>/scan`` (sensor_msgs/LaserScan, frame ``<ns>/base_scan``), ``/<ns>/odom``
(nav_msgs/Odometry, ``<ns>/odom`` -> ``<ns>/base_footprint``), ``/tf`` (the odometry
transforms), ``/tf_static`` (``base_footprint`` -> ``base_scan``, identity, transient-local)
and ``/<ns>/ground_truth`` (nav_msgs/Odometry in ``map``). With one robot and
``plain_names=True`` the names lose the prefix (``/scan``, ``odom``, ``base_footprint``),
which is what slam_toolbox expects by default.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from teamd.errors import ConfigError
from teamd.sim.logs import RobotLog, SensorLog

__all__ = ["carmen_beam_layout", "write_carmen", "write_carmen_all", "write_rosbag2"]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


def carmen_beam_layout(n_beams: int) -> tuple[npt.NDArray[np.intp], float, float]:
    """How our beams map onto MRPT's symmetric CARMEN layout (see the module docstring).

    Returns ``(order, resolution_deg, yaw_offset_rad)``: CARMEN beam k is our beam
    ``order[k]``; write ``resolution_deg`` as ``laser_front_laser_resolution``; add
    ``yaw_offset_rad`` to the laser pose's theta.
    """
    if n_beams < 2:
        raise ConfigError(f"a CARMEN scan needs at least 2 beams, got {n_beams}")
    step_deg = 360.0 / n_beams
    half = (n_beams - 1) // 2
    order = (np.arange(n_beams) - half) % n_beams
    yaw_offset_rad = math.radians(step_deg) * ((n_beams - 1) / 2.0 - half)
    return order.astype(np.intp), step_deg * (n_beams - 1) / n_beams, yaw_offset_rad


def _check_uniform_beams(beams_rad: FloatArray) -> None:
    n = beams_rad.shape[0]
    expected = 2.0 * math.pi * np.arange(n) / n
    if n < 2 or not np.allclose(beams_rad, expected, atol=1e-9):
        raise ConfigError(
            "CARMEN/ROS export expects the simulator's beam layout i·2π/n (angle_min 0); "
            f"this log has {n} beams from {beams_rad[0] if n else 'none'} rad"
        )


def _robot(log_: SensorLog, robot_id: int) -> RobotLog:
    try:
        return log_.robots[robot_id]
    except KeyError:
        raise ConfigError(f"no robot {robot_id} in this log (robots: {log_.robot_ids})") from None


def write_carmen(
    sensor_log: SensorLog,
    robot_id: int,
    path: Path | str,
    *,
    poses: Literal["odometry", "truth"] = "odometry",
    laser_line: Literal["FLASER", "ROBOTLASER1"] = "FLASER",
    hostname: str | None = None,
) -> Path:
    """Write one robot's scans and odometry as a CARMEN log; returns the path.

    ``poses="odometry"`` (default) puts the robot's wheel odometry in the laser lines, as a
    SLAM front end expects; ``"truth"`` puts the true pose in both pose fields, for building
    a reference map with MRPT's ``carmen2simplemap``.
    """
    rl = _robot(sensor_log, robot_id)
    beams = sensor_log.beam_angles_rad
    _check_uniform_beams(beams)
    n = beams.shape[0]
    order, res_deg, yaw_off = carmen_beam_layout(n)
    max_m = float(sensor_log.meta.get("lidar_max_m", 3.5))
    host = hostname if hostname is not None else f"teamd_r{robot_id}"
    if not host or any(c.isspace() for c in host):
        raise ConfigError(f"CARMEN hostname must be one non-empty word, got {host!r}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)

    entries: list[tuple[float, int, str]] = []
    odom_fmt = "ODOM {:.6f} {:.6f} {:.6f} {:.6f} {:.6f} 0.000000 {t:.6f} {h} {t:.6f}"
    for k in range(rl.odom_t_s.shape[0]):
        t = float(rl.odom_t_s[k])
        x, y, th = rl.odom_pose[k]
        v, w = rl.odom_twist[k]
        entries.append((t, 0, odom_fmt.format(x, y, th, v, w, t=t, h=host)))
        tx, ty, tth = rl.true_pose[k]
        entries.append(
            (
                t,
                1,
                f"TRUEPOS {tx:.6f} {ty:.6f} {tth:.6f} {x:.6f} {y:.6f} {th:.6f} "
                f"{t:.6f} {host} {t:.6f}",
            )
        )
    ranges = np.asarray(rl.scan_ranges_m, dtype=np.float64)[:, order]
    hit = np.isfinite(ranges) & (ranges < max_m)
    # A return just below the maximum must not print as the maximum (that reads "no hit"):
    # keep it one print quantum (1 mm) below.
    ranges = np.where(hit, np.minimum(ranges, max_m - 1e-3), max_m)
    robot_poses = rl.scan_true_pose if poses == "truth" else rl.scan_odom_pose
    row_fmt = " ".join(["%.3f"] * n)
    step = 2.0 * math.pi / n
    half = (n - 1) // 2
    # Beam 0 of a line relative to the laser pose; MRPT ignores it and uses -fov/2, the same.
    start_angle = -(n - 1) / 2.0 * step
    for k in range(rl.n_scans):
        t = float(rl.scan_t_s[k])
        x, y, th = (float(v) for v in robot_poses[k])
        lth = math.atan2(math.sin(th + yaw_off), math.cos(th + yaw_off))
        values = row_fmt % tuple(ranges[k])
        pose_part = f"{x:.6f} {y:.6f} {lth:.6f} {x:.6f} {y:.6f} {th:.6f}"
        if laser_line == "FLASER":
            line = f"FLASER {n} {values} {pose_part} {t:.6f} {host} {t:.6f}"
        else:
            # laser_type 0, start_angle, fov, angular_res, max_range, accuracy 0.01,
            # remission_mode 0, n ranges, 0 remissions, poses, tv rv, safety distances, turn axis.
            line = (
                f"ROBOTLASER1 0 {start_angle:.9f} {(n - 1) * step:.9f} {step:.9f} {max_m:.3f} "
                f"0.01 0 {n} {values} 0 {pose_part} 0.000000 0.000000 0.000000 0.000000 "
                f"0.000000 {t:.6f} {host} {t:.6f}"
            )
        entries.append((t, 2, line))
    entries.sort(key=lambda e: (e[0], e[1]))

    with out.open("w", encoding="ascii") as f:
        f.write(f"# CARMEN log written by teamd: robot {robot_id}, world ")
        f.write(f"{sensor_log.meta.get('world', '?')}, seed {sensor_log.meta.get('seed', '?')}\n")
        f.write(
            f"# {n} beams at i*{360.0 / n:g} deg written in MRPT's symmetric layout: line beam k "
        )
        f.write(
            f"= LiDAR beam (k - {half}) mod {n}; laser theta = robot theta + {yaw_off:.9f} rad\n"
        )
        f.write(f"# poses: {poses}; no-return beams are written as {max_m:g} m (max range)\n")
        for key, value in (
            ("robot_front_laser_max", f"{max_m:g}"),
            ("laser_front_laser_resolution", f"{res_deg:.6f}"),
        ):
            f.write(f"PARAM {key} {value} 0.000000 {host} 0.000000\n")
        for _, _, line in entries:
            f.write(line)
            f.write("\n")
    log.info("CARMEN log of robot %d (%d scans) written to %s", robot_id, rl.n_scans, out)
    return out


def write_carmen_all(sensor_log: SensorLog, directory: Path | str, **kwargs: Any) -> list[Path]:
    """:func:`write_carmen` for every robot, as ``robot_<id>.log`` in ``directory``."""
    d = Path(directory)
    return [
        write_carmen(sensor_log, rid, d / f"robot_{rid}.log", **kwargs)
        for rid in sensor_log.robot_ids
    ]


# --- ROS 2 ----------------------------------------------------------------------------------


def _stamp_ns(t_s: float) -> int:
    return round(t_s * 1e9)


def write_rosbag2(
    sensor_log: SensorLog,
    path: Path | str,
    *,
    robots: Sequence[int] | None = None,
    plain_names: bool = False,
    ground_truth: bool = True,
    distro: Literal["humble", "jazzy"] = "humble",
) -> Path:
    """Write the log as a rosbag2 directory (sqlite3, format version 8); returns the path.

    ``robots`` selects robots (default all). The bag must not exist yet. See the module
    docstring for topics and frames.
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ids = list(sensor_log.robot_ids if robots is None else robots)
    for rid in ids:
        _robot(sensor_log, rid)
    if plain_names and len(ids) != 1:
        raise ConfigError(f"plain_names needs exactly one robot, got {ids}")
    beams = sensor_log.beam_angles_rad
    _check_uniform_beams(beams)
    n = beams.shape[0]
    meta = sensor_log.meta
    max_m = float(meta.get("lidar_max_m", 3.5))
    min_m = float(meta.get("lidar_min_m", 0.12))
    rate_hz = float(meta.get("params", {}).get("lidar_rate_hz", 5.0))

    store = get_typestore(Stores.ROS2_HUMBLE if distro == "humble" else Stores.ROS2_JAZZY)
    T = store.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    LaserScan = T["sensor_msgs/msg/LaserScan"]
    OdometryMsg = T["nav_msgs/msg/Odometry"]
    PoseWithCovariance = T["geometry_msgs/msg/PoseWithCovariance"]
    TwistWithCovariance = T["geometry_msgs/msg/TwistWithCovariance"]
    Pose = T["geometry_msgs/msg/Pose"]
    Point = T["geometry_msgs/msg/Point"]
    Quaternion = T["geometry_msgs/msg/Quaternion"]
    Twist = T["geometry_msgs/msg/Twist"]
    Vector3 = T["geometry_msgs/msg/Vector3"]
    Transform = T["geometry_msgs/msg/Transform"]
    TransformStamped = T["geometry_msgs/msg/TransformStamped"]
    TFMessage = T["tf2_msgs/msg/TFMessage"]

    zero_cov = np.zeros(36, dtype=np.float64)

    def header(t_s: float, frame: str) -> Any:
        ns = _stamp_ns(t_s)
        return Header(
            stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame
        )

    def quat(theta: float) -> Any:
        return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))

    def odom_msg(t_s: float, frame: str, child: str, pose: FloatArray, twist: FloatArray) -> Any:
        return OdometryMsg(
            header=header(t_s, frame),
            child_frame_id=child,
            pose=PoseWithCovariance(
                pose=Pose(
                    position=Point(x=float(pose[0]), y=float(pose[1]), z=0.0),
                    orientation=quat(float(pose[2])),
                ),
                covariance=zero_cov,
            ),
            twist=TwistWithCovariance(
                twist=Twist(
                    linear=Vector3(x=float(twist[0]), y=0.0, z=0.0),
                    angular=Vector3(x=0.0, y=0.0, z=float(twist[1])),
                ),
                covariance=zero_cov,
            ),
        )

    def tf(t_s: float, parent: str, child: str, pose: tuple[float, float, float]) -> Any:
        return TransformStamped(
            header=header(t_s, parent),
            child_frame_id=child,
            transform=Transform(
                translation=Vector3(x=pose[0], y=pose[1], z=0.0), rotation=quat(pose[2])
            ),
        )

    latched = Qos(
        QosHistory.KEEP_LAST,
        1,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        QosTime(0x7FFFFFFF, 0xFFFFFFFF),
        QosTime(0x7FFFFFFF, 0xFFFFFFFF),
        QosLiveliness.AUTOMATIC,
        QosTime(0x7FFFFFFF, 0xFFFFFFFF),
        False,
    )

    out = Path(path)
    if out.exists():
        raise ConfigError(f"{out} exists already; a rosbag2 writer only creates new bags")
    with Writer(out, version=8) as bag:
        c_tf = bag.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        c_static = bag.add_connection(
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            typestore=store,
            offered_qos_profiles=[latched],
        )
        statics = []
        for rid in ids:
            rl = sensor_log.robots[rid]
            prefix = "" if plain_names else f"/robot_{rid}"
            fp = "" if plain_names else f"robot_{rid}/"
            f_odom, f_base, f_scan = f"{fp}odom", f"{fp}base_footprint", f"{fp}base_scan"
            statics.append(tf(0.0, f_base, f_scan, (0.0, 0.0, 0.0)))
            c_scan = bag.add_connection(
                f"{prefix}/scan", "sensor_msgs/msg/LaserScan", typestore=store
            )
            c_odom = bag.add_connection(f"{prefix}/odom", "nav_msgs/msg/Odometry", typestore=store)
            c_gt = (
                bag.add_connection(
                    f"{prefix}/ground_truth", "nav_msgs/msg/Odometry", typestore=store
                )
                if ground_truth
                else None
            )
            intensities_on = np.ones(n, dtype=np.float32)
            for k in range(rl.n_scans):
                t = float(rl.scan_t_s[k])
                r = rl.scan_ranges_m[k].astype(np.float32)
                msg = LaserScan(
                    header=header(t, f_scan),
                    angle_min=0.0,
                    angle_max=float(beams[-1]),
                    angle_increment=float(2.0 * math.pi / n),
                    time_increment=0.0,  # the simulated revolution is instantaneous
                    scan_time=1.0 / rate_hz,
                    range_min=min_m,
                    range_max=max_m,
                    ranges=r,
                    intensities=np.where(np.isfinite(r), intensities_on, np.float32(0.0)),
                )
                bag.write(c_scan, _stamp_ns(t), store.serialize_cdr(msg, LaserScan.__msgtype__))
            for k in range(rl.odom_t_s.shape[0]):
                t = float(rl.odom_t_s[k])
                ns = _stamp_ns(t)
                pose = rl.odom_pose[k]
                msg = odom_msg(t, f_odom, f_base, pose, rl.odom_twist[k])
                bag.write(c_odom, ns, store.serialize_cdr(msg, OdometryMsg.__msgtype__))
                tfm = TFMessage(
                    transforms=[
                        tf(t, f_odom, f_base, (float(pose[0]), float(pose[1]), float(pose[2])))
                    ]
                )
                bag.write(c_tf, ns, store.serialize_cdr(tfm, TFMessage.__msgtype__))
                if c_gt is not None:
                    gt = odom_msg(t, "map", f_base, rl.true_pose[k], rl.odom_twist[k])
                    bag.write(c_gt, ns, store.serialize_cdr(gt, OdometryMsg.__msgtype__))
        bag.write(
            c_static,
            0,
            store.serialize_cdr(TFMessage(transforms=statics), TFMessage.__msgtype__),
        )
    log.info("ROS 2 bag of robots %s written to %s", ids, out)
    return out
