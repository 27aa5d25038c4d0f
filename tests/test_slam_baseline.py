"""The MRPT rbpf-slam baseline: output parsers on hand-made files, and (where MRPT is
installed) the whole CARMEN → rawlog → Actions/SF → rbpf-slam chain on a short simulated log."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from teamd.eval import metrics as em
from teamd.eval.slam import (
    MrptError,
    SlamSettings,
    build_converter,
    mrpt_missing,
    parse_limits,
    parse_path,
    parse_times,
    run_rbpf_slam,
    write_config,
)
from teamd.grid import GridConfig, TruthGrid, compare_maps
from teamd.sim.export import write_carmen
from teamd.sim.simulation import run_standalone
from teamd.sim.world import load_world

TIMES = """% time_step  execution_time(ms)  map_size(#frames)  frame_inserted?
%-------------------------------------------------------------------
0 35.3 1 1
1 0.006 1 0
2 12.5 1 0
3 40.0 2 1
"""

PATH = """0 0.000186 -0.000047 0.000000 0.000141 -0.000000 0.000000 1797107183.503819
1 0.1 0.0 0.0 0.01 0.0 0.0 1797107183.503819
3 0.3 0.1 0.0 0.02 0.0 0.0 1797107183.503819
"""


def test_log_times_give_exec_ms_and_inserted_flags(tmp_path: Path) -> None:
    p = tmp_path / "log_times.txt"
    p.write_text(TIMES)
    ms, inserted = parse_times(p)
    np.testing.assert_allclose(ms, [35.3, 0.006, 12.5, 40.0])
    assert inserted.tolist() == [True, False, False, True]


def test_estimated_path_is_x_y_yaw_and_a_missing_step_holds(tmp_path: Path) -> None:
    p = tmp_path / "log_estimated_path.txt"
    p.write_text(PATH)
    path = parse_path(p, 4)
    np.testing.assert_allclose(path[1], [0.1, 0.0, 0.01])
    np.testing.assert_allclose(path[2], path[1])  # step 2 absent from the file
    np.testing.assert_allclose(path[3], [0.3, 0.1, 0.02])
    with pytest.raises(MrptError, match="outside"):
        parse_path(p, 3)


def test_limits_and_malformed_outputs_name_the_file(tmp_path: Path) -> None:
    p = tmp_path / "limits.txt"
    p.write_text("% Grid limits: [x_min x_max y_min y_max]\n-10.0 12.5 -3 4\n")
    assert parse_limits(p) == (-10.0, 12.5, -3.0, 4.0)
    p.write_text("1 1 0 2\n")
    with pytest.raises(MrptError, match="empty map limits"):
        parse_limits(p)
    bad = tmp_path / "log_times.txt"
    bad.write_text("0 1.0 1 1\n1 nan 1 0\n")
    with pytest.raises(MrptError, match=r"log_times.txt:2"):
        parse_times(bad)
    bad.write_text("0 1.0 1 1\n2 1.0 1 0\n")
    with pytest.raises(MrptError, match="steps are not"):
        parse_times(bad)
    with pytest.raises(MrptError, match="cannot read"):
        parse_times(tmp_path / "absent.txt")


def test_config_is_headless_with_the_requested_filter(tmp_path: Path) -> None:
    ini = write_config(
        tmp_path / "c.ini", tmp_path / "sf.rawlog", tmp_path / "out", SlamSettings(particles=7)
    )
    keys = dict(line.split("=", 1) for line in ini.read_text().splitlines() if "=" in line)
    assert keys["sampleSize"] == "7"
    assert keys["PF_algorithm"] == "2"  # pfOptimalProposal
    assert keys["SHOW_PROGRESS_IN_WINDOW"] == "0"
    assert keys["SAVE_3D_SCENE"] == "0"
    assert keys["rawlog_file"] == str(tmp_path / "sf.rawlog")
    assert float(keys["LF_maxRange"]) == 3.5
    assert keys["RANDOM_SEED"] == "0"
    # GMapping's defaults: filter and map update only after 1.0 m or 0.5 rad of odometry.
    assert float(keys["localizeLinDistance"]) == 1.0
    assert float(keys["localizeAngDistance_deg"]) == pytest.approx(math.degrees(0.5), abs=0.01)
    assert float(keys["insertionLinDistance"]) == 1.0


def test_settings_refuse_typos() -> None:
    with pytest.raises(ValueError, match="particle"):
        SlamSettings(particle=5)  # type: ignore[call-arg]


def test_missing_mrpt_is_explained() -> None:
    reason = mrpt_missing()
    if reason is not None:
        assert "apt-get install mrpt-apps" in reason


@pytest.mark.mrpt
def test_rbpf_slam_on_a_simulated_log_tracks_the_robot(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reason = mrpt_missing()
    if reason is not None:
        pytest.skip(reason)
    monkeypatch.chdir(tmp_path)  # relative paths below: rbpf-slam runs in its own work dir
    world = load_world("ymaze", n_robots=1)
    slog = run_standalone(world, seed=2, duration_s=40.0, mode="concurrent")
    rl = slog.robots[slog.robot_ids[0]]
    carmen = write_carmen(slog, rl.robot_id, tmp_path / "robot.log")
    converter = build_converter(tmp_path / "bin")
    assert build_converter(tmp_path / "bin") == converter  # built once
    # PF_algorithm 3 (optimal sampling on the likelihood field) here: the default 2 (ICP on
    # the grid) shortens the path in this corridor-like stem, which is the baseline's own
    # behaviour, not something this test can bound.
    settings = SlamSettings(particles=3, pf_algorithm=3)
    res = run_rbpf_slam(carmen.relative_to(tmp_path), Path("w"), settings, converter, robot_id=0)
    assert res.n_steps == rl.n_scans  # one rawlog step per scan
    assert res.inserted[0]
    assert res.inserted.sum() >= 2
    assert np.all(res.step_ms >= 0)
    team = em.compose_se2(rl.start_pose, res.path_local)
    err = em.position_errors(rl.scan_true_pose[:, :2], team[:, :2])
    travelled = float(np.hypot(*(rl.scan_true_pose[-1, :2] - rl.scan_true_pose[0, :2])))
    assert travelled > 3.0
    odo = em.compose_se2(rl.start_pose, rl.scan_odom_pose)
    err_odo = em.position_errors(rl.scan_true_pose[:, :2], odo[:, :2])
    # In the start-pose frame, so no worse than odometry plus a scan-matching margin.
    assert em.rmse(err) < em.rmse(err_odo) + 0.25
    # Its map, placed by the start pose, agrees with the true walls where it has seen them.
    grid = em.grid_from_probability_image(
        res.map_gray, res.map_limits_m, rl.start_pose, GridConfig(resolution_m=0.05)
    )
    truth = TruthGrid(np.asarray(world.occupied), world.resolution_m, world.origin_xy)
    err_map = compare_maps(grid, truth, tolerance_m=0.1)
    assert err_map.known_error < 0.15
    assert err_map.occupied_precision > 0.6
    assert math.isfinite(err_map.normalised)
