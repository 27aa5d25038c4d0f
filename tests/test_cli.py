"""The teamd command line: map export, status over Zenoh, and clear errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from teamd.cli import app
from teamd.grid import GridConfig, MergedGrid, OccupancyGrid
from teamd.mapio import read_map_server
from teamd.png import read_png
from teamd.sink import TileStore

runner = CliRunner()


def _room_grid() -> OccupancyGrid:
    g = OccupancyGrid(GridConfig())
    angles = np.deg2rad(np.arange(360.0))
    ranges = np.full(360, 2.0)
    g.integrate_scan((0.0, 0.0, 0.0), ranges, angles, max_range=3.5)
    return g


def test_map_export_yaml_to_png(tmp_path: Path) -> None:
    g = _room_grid()
    g.save_map_server(tmp_path / "m.yaml")
    res = runner.invoke(app, ["map", "export", str(tmp_path / "m.yaml"), str(tmp_path / "m.png")])
    assert res.exit_code == 0, res.output
    img = read_png(tmp_path / "m.png")
    assert img.shape[0] > 50
    assert img.shape[1] > 50


def test_map_export_state_dir_to_yaml(tmp_path: Path) -> None:
    g = _room_grid()
    store = TileStore(tmp_path / "state")
    store.append([(3, key, g.version(key), g.encode_tile(key)) for key in sorted(g.tiles)])
    res = runner.invoke(app, ["map", "export", str(tmp_path / "state"), str(tmp_path / "out.yaml")])
    assert res.exit_code == 0, res.output
    exported = read_map_server(tmp_path / "out.yaml")
    direct = MergedGrid(GridConfig())
    for key in sorted(g.tiles):
        direct.apply("3", key, g.version(key), g.encode_tile(key))
    ref = tmp_path / "ref.yaml"
    direct.merged().save_map_server(ref)
    assert np.array_equal(exported.occupancy, read_map_server(ref).occupancy)
    assert int((exported.occupancy == 100).sum()) > 100


def test_map_export_rejects_unknown_formats(tmp_path: Path) -> None:
    (tmp_path / "m.txt").write_text("x")
    res = runner.invoke(app, ["map", "export", str(tmp_path / "m.txt"), str(tmp_path / "o.png")])
    assert res.exit_code == 1
    assert "expected a map_server .yaml" in res.output


def test_agent_with_bad_config_exits_1_with_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text("robot_id = 0\nwindw_s = 5\n")
    res = runner.invoke(app, ["agent", "--config", str(cfg)])
    assert res.exit_code == 1
    assert "windw_s" in res.output
    assert str(cfg) in res.output


def test_sim_rejects_bad_mode() -> None:
    res = runner.invoke(app, ["sim", "--mode", "sometimes"])
    assert res.exit_code != 0
    assert "tdma or concurrent" in res.output


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--odometry", "sloppy"], "odometry"),
        (["--modes", "tdma,flying"], "modes.1"),
        (["--estimators", "paper,kalman"], "estimators.1"),
        (["--estimators", "paper,ekf"], "settings"),  # the SLAM rows need the team missions
    ],
)
def test_eval_rejects_bad_settings_before_running(
    args: list[str], named: str, tmp_path: Path
) -> None:
    res = runner.invoke(app, ["eval", "--out", str(tmp_path / "ev"), *args])
    assert res.exit_code == 2, res.output
    assert f"bad setting {named}" in res.output
    assert not (tmp_path / "ev").exists()  # nothing ran


def test_eval_budget_settings_and_where_they_publish(tmp_path: Path) -> None:
    from teamd.eval.harness import (
        SLAM_MOTION_MODEL,
        SLAM_MOTION_MODEL_BUDGET,
        EvalSettings,
        publish,
    )

    paper = EvalSettings()
    assert paper.sim_params() is None
    assert paper.slam_motion() == SLAM_MOTION_MODEL
    budget = EvalSettings(odometry="budget")
    sim = budget.sim_params()
    assert sim is not None
    assert (sim.wheel_scale_error_sigma, sim.gyro_bias_radps) == pytest.approx(
        (0.01, np.radians(0.05))
    )
    # RBPF's model follows the odometry: about twice its error per metre
    assert budget.slam_motion() == SLAM_MOTION_MODEL_BUDGET
    assert SLAM_MOTION_MODEL_BUDGET[0] == pytest.approx(2 * sim.wheel_scale_error_sigma)
    assert EvalSettings(odometry="budget", slam_motion_model=None).slam_motion() is None
    # a results directory published under its own name, figure links rewritten
    res = tmp_path / "ev"
    (res / "figures").mkdir(parents=True)
    (res / "figures" / "a.png").write_bytes(b"png")
    (res / "RESULTS.md").write_text("![a](figures/a.png)\n")
    out = publish(res / "RESULTS.md", tmp_path / "docs", "RESULTS_budget")
    assert out == tmp_path / "docs" / "RESULTS_budget.md"
    assert out.read_text() == "![a](results_budget/figures/a.png)\n"
    assert (tmp_path / "docs" / "results_budget" / "figures" / "a.png").read_bytes() == b"png"


def test_status_reads_a_live_sink(tmp_path: Path) -> None:
    from teamd.mesh import free_tcp_port

    port = free_tcp_port()
    cfg = tmp_path / "sink.toml"
    cfg.write_text(
        f'team = "st"\nout_dir = "{tmp_path / "out"}"\nstatus_period_s = 0.5\n'
        f'[mesh]\nmode = "router"\nlisten = ["tcp/127.0.0.1:{port}"]\nconnect = []\n'
    )
    sink = subprocess.Popen(
        [sys.executable, "-m", "teamd.cli", "sink", "--config", str(cfg)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        res = subprocess.run(
            [
                sys.executable, "-m", "teamd.cli", "status",
                "--connect", f"tcp/127.0.0.1:{port}", "--team", "st", "--timeout", "20",
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )  # fmt: skip
    finally:
        sink.terminate()
        rc = sink.wait(timeout=20)
    assert res.returncode == 0, res.stdout + res.stderr
    status = json.loads(res.stdout)
    assert status["robots"] == {}
    assert status["alive"] == []
    assert status["drops"] == {}
    assert rc == 0


@pytest.mark.parametrize("bad", ["", "   "])
def test_serial_port_names_are_validated(bad: str) -> None:
    from teamd.errors import DeviceError
    from teamd.io.serial_port import normalise_port

    with pytest.raises(DeviceError, match="non-empty"):
        normalise_port(bad)
