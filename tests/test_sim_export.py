"""Exports of the simulator's sensor logs: CARMEN (checked with MRPT) and ROS 2 bags."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.errors import ConfigError
from teamd.sim.export import carmen_beam_layout, write_carmen, write_carmen_all, write_rosbag2
from teamd.sim.logs import SensorLog
from teamd.sim.simulation import run_standalone
from teamd.sim.world import load_world


@pytest.fixture(scope="module")
def sensor_log() -> SensorLog:
    world = load_world("corridor", n_robots=2)
    return run_standalone(world, seed=3, duration_s=8.0, mode="concurrent")


@given(st.integers(min_value=2, max_value=1440))
def test_carmen_layout_puts_every_beam_at_its_true_angle(n: int) -> None:
    # MRPT (CObservation2DRangeScan::getScanAngle): beam k at -aperture/2 + k*aperture/(n-1),
    # aperture = resolution * n, relative to the sensor pose (laser theta - robot theta).
    order, res_deg, yaw_off = carmen_beam_layout(n)
    aperture = math.radians(res_deg) * n
    k = np.arange(n)
    mrpt = -aperture / 2 + k * aperture / (n - 1) + yaw_off
    ours = order * 2 * math.pi / n
    diff = np.angle(np.exp(1j * (mrpt - ours)))
    assert np.abs(diff).max() < 1e-9
    assert sorted(order.tolist()) == list(range(n))


def test_carmen_layout_for_the_lds01() -> None:
    order, res_deg, yaw_off = carmen_beam_layout(360)
    assert res_deg == pytest.approx(0.997222, abs=1e-6)  # baselines.md §2.2
    assert math.degrees(yaw_off) == pytest.approx(0.5)
    assert order[179] == 0  # straight ahead is the middle of the line
    assert order[0] == 181  # the line starts behind-right (-179° after the 0.5° mount)


def parse_carmen(path: Path) -> dict[str, list[list[str]]]:
    out: dict[str, list[list[str]]] = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        tok = line.split()
        out.setdefault(tok[0], []).append(tok[1:])
    return out


def test_carmen_lines_round_trip_the_scans(sensor_log: SensorLog, tmp_path: Path) -> None:
    path = write_carmen(sensor_log, 0, tmp_path / "r0.log")
    lines = path.read_text().splitlines()
    first_laser = next(i for i, ln in enumerate(lines) if ln.startswith("FLASER"))
    assert all(not ln.startswith("PARAM") for ln in lines[first_laser:])
    rec = parse_carmen(path)
    rl = sensor_log.robots[0]
    params = {p[0]: p[1] for p in rec["PARAM"]}
    assert float(params["robot_front_laser_max"]) == 3.5
    assert float(params["laser_front_laser_resolution"]) == pytest.approx(359 / 360, abs=1e-6)
    flaser = rec["FLASER"]
    assert len(flaser) == rl.n_scans == 40
    assert len(rec["ODOM"]) == len(rec["TRUEPOS"]) == rl.odom_t_s.size
    order, _, yaw_off = carmen_beam_layout(360)
    for k in (0, 17, rl.n_scans - 1):
        tok = flaser[k]
        assert int(tok[0]) == 360
        assert len(tok) == 1 + 360 + 6 + 3
        ranges = np.array(tok[1:361], dtype=float)
        expected = np.asarray(rl.scan_ranges_m[k], dtype=float)[order]
        expected = np.where(np.isfinite(expected), np.minimum(expected, 3.499), 3.5)
        assert np.allclose(ranges, expected, atol=5e-4)
        lx, ly, lth, ox, oy, oth = (float(v) for v in tok[361:367])
        assert (lx, ly) == (ox, oy)
        assert (ox, oy, oth) == pytest.approx(tuple(rl.scan_odom_pose[k]), abs=1e-6)
        assert math.remainder(lth - oth - yaw_off, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
        assert float(tok[367]) == pytest.approx(rl.scan_t_s[k], abs=1e-6)
        assert tok[368] == "teamd_r0"
    times = [float(t[-1]) for t in rec["FLASER"]]
    assert times == sorted(times)


def test_carmen_truth_poses_and_all_robots(sensor_log: SensorLog, tmp_path: Path) -> None:
    paths = write_carmen_all(sensor_log, tmp_path, poses="truth")
    assert [p.name for p in paths] == ["robot_0.log", "robot_1.log"]
    rec = parse_carmen(paths[1])
    tok = rec["FLASER"][5]
    assert tuple(float(v) for v in tok[364:367]) == pytest.approx(
        tuple(sensor_log.robots[1].scan_true_pose[5]), abs=1e-6
    )
    with pytest.raises(ConfigError, match="no robot 5"):
        write_carmen(sensor_log, 5, tmp_path / "x.log")
    with pytest.raises(ConfigError, match="hostname"):
        write_carmen(sensor_log, 0, tmp_path / "x.log", hostname="two words")


needs_mrpt = pytest.mark.skipif(
    shutil.which("carmen2rawlog") is None or shutil.which("rawlog-edit") is None,
    reason="MRPT tools not on PATH (Debian: apt-get install mrpt-apps)",
)


def run_tool(*args: str | Path, cwd: Path) -> str:
    proc = subprocess.run(
        [str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=60, check=False
    )
    assert proc.returncode == 0, f"{args[0]} failed ({proc.returncode}): {proc.stderr[-2000:]}"
    return proc.stdout


@pytest.mark.mrpt
@needs_mrpt
@pytest.mark.parametrize("laser_line", ["FLASER", "ROBOTLASER1"])
def test_mrpt_carmen2rawlog_reads_every_scan_at_the_right_angle(
    sensor_log: SensorLog, tmp_path: Path, laser_line: str
) -> None:
    write_carmen(sensor_log, 1, tmp_path / "r1.log", laser_line=laser_line)  # type: ignore[arg-type]
    # Relative names: rawlog-edit 2.5.8 glues an absolute input's directory to the output
    # file name without a separator.
    run_tool("carmen2rawlog", "-i", "r1.log", "-o", "r1.rawlog", "-q", cwd=tmp_path)
    info = run_tool("rawlog-edit", "--info", "-i", "r1.rawlog", cwd=tmp_path)
    counts = dict(re.findall(r"^\s*Sensor.*?:\s+(\S+)\s+/\s+(\d+)\s+/", info, flags=re.M))
    n_scans = sensor_log.robots[1].n_scans
    assert counts == {laser_line: str(n_scans), "ODOMETRY": str(n_scans)}

    described = run_tool(
        "rawlog-edit", "--describe", "--to-index", "1", "-i", "r1.rawlog", cwd=tmp_path
    )
    assert "yaw,pitch,roll)=(0.0000,0.0000,0.0000,0.50deg" in described
    assert 'aperture"): 359.0 deg' in described

    run_tool("rawlog-edit", "--export-2d-scans-txt", "-i", "r1.rawlog", cwd=tmp_path)
    txt = tmp_path / f"r1_{laser_line}.txt"
    rows = np.loadtxt(txt, comments="%")
    assert rows.shape == (n_scans, 1 + 2 * 360)
    order, _, _ = carmen_beam_layout(360)
    ours = np.asarray(sensor_log.robots[1].scan_ranges_m, dtype=float)[:, order]
    valid = rows[:, 361:].astype(bool)
    assert np.array_equal(valid, np.isfinite(ours))
    assert np.allclose(rows[:, 1:361][valid], ours[valid], atol=1e-3)


def test_rosbag2_reads_back_with_rosbags(sensor_log: SensorLog, tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    bag = write_rosbag2(sensor_log, tmp_path / "bag")
    store = get_typestore(Stores.ROS2_HUMBLE)
    r0, r1 = sensor_log.robots[0], sensor_log.robots[1]
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {
            "/tf": r0.odom_t_s.size + r1.odom_t_s.size,
            "/tf_static": 1,
            "/robot_0/scan": r0.n_scans,
            "/robot_0/odom": r0.odom_t_s.size,
            "/robot_0/ground_truth": r0.odom_t_s.size,
            "/robot_1/scan": r1.n_scans,
            "/robot_1/odom": r1.odom_t_s.size,
            "/robot_1/ground_truth": r1.odom_t_s.size,
        }
        scans = [c for c in reader.connections if c.topic == "/robot_1/scan"]
        k = 0
        for conn, t_ns, raw in reader.messages(connections=scans):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            assert t_ns == round(r1.scan_t_s[k] * 1e9)
            assert msg.header.frame_id == "robot_1/base_scan"
            assert msg.angle_increment == pytest.approx(2 * math.pi / 360)
            assert (msg.range_min, msg.range_max) == (pytest.approx(0.12), 3.5)
            assert np.array_equal(msg.ranges, r1.scan_ranges_m[k])
            k += 1
        assert k == r1.n_scans
        odoms = [c for c in reader.connections if c.topic == "/robot_0/odom"]
        conn, _, raw = next(iter(reader.messages(connections=odoms)))
        msg = store.deserialize_cdr(raw, conn.msgtype)
        assert (msg.header.frame_id, msg.child_frame_id) == (
            "robot_0/odom",
            "robot_0/base_footprint",
        )
        q = msg.pose.pose.orientation
        yaw = 2 * math.atan2(q.z, q.w)
        assert (msg.pose.pose.position.x, msg.pose.pose.position.y, yaw) == pytest.approx(
            tuple(r0.odom_pose[0]), abs=1e-9
        )
    with pytest.raises(ConfigError, match="exists already"):
        write_rosbag2(sensor_log, bag)


def test_rosbag2_plain_names_for_one_robot(sensor_log: SensorLog, tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader

    bag = write_rosbag2(sensor_log, tmp_path / "one", robots=[1], plain_names=True)
    with Reader(bag) as reader:
        assert {c.topic for c in reader.connections} == {
            "/tf",
            "/tf_static",
            "/scan",
            "/odom",
            "/ground_truth",
        }
    with pytest.raises(ConfigError, match="exactly one robot"):
        write_rosbag2(sensor_log, tmp_path / "two", plain_names=True)
