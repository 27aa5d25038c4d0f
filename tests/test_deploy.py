"""deploy/: the systemd units parse, the example configs validate, and a daemon speaks sd_notify."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from teamd.config import AgentConfig, SinkConfig, load_agent_config, load_sink_config
from teamd.errors import ConfigError
from teamd.sdnotify import Notifier

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


@pytest.mark.parametrize("unit", ["teamd-agent.service", "teamd-sink.service"])
def test_units_verify(unit: str, tmp_path: Path) -> None:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    text = (DEPLOY / unit).read_text()
    assert "Type=notify" in text
    assert "WatchdogSec=" in text
    assert "Restart=on-failure" in text
    assert "NoNewPrivileges=yes" in text
    assert "ProtectSystem=strict" in text
    assert "StateDirectory=teamd" in text
    # verify checks that ExecStart exists; point it at this checkout's teamd.
    exe = shutil.which("teamd") or str(Path(sys.executable).with_name("teamd"))
    (tmp_path / unit).write_text(text.replace("/opt/teamd/venv/bin/teamd", exe))
    res = subprocess.run(
        ["systemd-analyze", "verify", str(tmp_path / unit)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stderr


def test_agent_unit_runs_in_dialout() -> None:
    text = (DEPLOY / "teamd-agent.service").read_text()
    assert "SupplementaryGroups=dialout" in text
    assert "User=teamd" in text


def test_udev_rules_name_the_three_devices() -> None:
    rules = (DEPLOY / "99-teamd.rules").read_text()
    for name in ("pozyx", "lds", "opencr"):
        assert f'SYMLINK+="{name}"' in rules
    assert 'ATTRS{idVendor}=="0483"' in rules


@pytest.mark.parametrize("rid", [0, 1, 2, 3])
def test_example_robot_configs_validate(rid: int) -> None:
    cfg = load_agent_config(DEPLOY / "config" / f"robot{rid}.toml")
    assert cfg.robot_id == rid
    assert cfg.team_members == (0, 1, 2, 3)
    assert cfg.mesh.mode == "router"
    assert cfg.devices.kind == "hardware"


def test_example_sink_config_validates() -> None:
    cfg = load_sink_config(DEPLOY / "config" / "sink.toml")
    assert isinstance(cfg, SinkConfig)
    assert cfg.state_dir is not None


def test_config_typo_names_file_and_key(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("robot_id = 1\nwindow_seconds = 5\n")
    with pytest.raises(ConfigError) as ei:
        load_agent_config(p)
    assert str(p) in str(ei.value)
    assert "window_seconds" in str(ei.value)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("robot_id = -1\n", "robot_id"),
        ("robot_id = 1\nwindow_s = 0\n", "window_s"),
        ("robot_id = 1\nwindow_s = 0.4\n", "too short"),
        ("robot_id = 1\nwindow_s = 120\n", "too long"),
        ("robot_id = 1\ninitial_pose = [0.0, nan, 0.0]\n", "initial_pose"),
        ("robot_id = 1\nteam = 'a/b'\n", "team"),
        ("robot_id = 1\n[devices]\nkind = 'gazebo'\n", "devices"),
        ("robot_id = [\n", "TOML"),
        ("robot_id = 1\nmode = 'together'\n", "mode"),
        ("robot_id = 1\nestimator = 'team'\nteam_stop_round_s = 4.8\n", "no time to drive"),
        ("robot_id = 1\nuwb_sigma_m = 0\n", "uwb_sigma_m"),
        ("robot_id = 1\nodom_heading = 'compass'\n", "odom_heading"),
        ("robot_id = 1\ninitial_sigma_m = 0\n", "initial_sigma_m"),
        ("robot_id = 1\ninitial_heading_sigma_rad = nan\n", "initial_heading_sigma_rad"),
        ("robot_id = 1\ninitial_heading_sigma_rad = 4.0\n", "initial_heading_sigma_rad"),
        ("robot_id = 1\nodom_scale_sigma = -0.01\n", "odom_scale_sigma"),
        ("robot_id = 1\ngyro_bias_sigma_radps = nan\n", "gyro_bias_sigma_radps"),
        ("robot_id = 1\ngyro_bias_walk_radps = 1.0\n", "gyro_bias_walk_radps"),
    ],
)
def test_bad_config_values(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_agent_config(p)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_agent_config(tmp_path / "nope.toml")


def test_agent_config_defaults_are_the_papers() -> None:
    cfg = AgentConfig(robot_id=0)
    assert cfg.window_s == 5.0
    assert cfg.buffer_s == 0.3
    assert cfg.ranging_samples == 10
    assert cfg.sync_timeout_s == 0.1
    assert cfg.pose_rate_hz == 10.0
    assert cfg.map_rate_hz == 1.0


def _notify_socket(tmp_path: Path) -> tuple[socket.socket, str]:
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(0.5)
    return s, path


def test_notifier_sends_datagrams(tmp_path: Path) -> None:
    sock, path = _notify_socket(tmp_path)
    with sock:
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
        assert n.enabled
        assert n.watchdog_s == 2.0
        assert n.ready("hello")
        assert sock.recv(256) == b"READY=1\nSTATUS=hello"
    assert not Notifier({}).notify("READY=1")


def test_notifier_ignores_watchdog_for_other_pid() -> None:
    n = Notifier({"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert n.watchdog_s is None


def test_sink_daemon_sends_ready_and_watchdog(tmp_path: Path) -> None:
    from teamd.mesh import free_tcp_port

    sock, path = _notify_socket(tmp_path)
    port = free_tcp_port()
    cfg = tmp_path / "sink.toml"
    cfg.write_text(
        f'team = "t"\nout_dir = "{tmp_path / "out"}"\nstate_dir = "{tmp_path / "state"}"\n'
        f'[mesh]\nmode = "router"\nlisten = ["tcp/127.0.0.1:{port}"]\nconnect = []\n'
    )
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="400000")
    proc = subprocess.Popen(
        [sys.executable, "-m", "teamd.cli", "sink", "--config", str(cfg)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    got: list[bytes] = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and got.count(b"WATCHDOG=1") < 2:
            try:
                got.append(sock.recv(256))
            except TimeoutError:
                if proc.poll() is not None:
                    break
        assert any(m.startswith(b"READY=1") for m in got), (got, proc.stderr)
        assert got.count(b"WATCHDOG=1") >= 2, got
        ready_at = next(i for i, m in enumerate(got) if m.startswith(b"READY=1"))
        assert ready_at < got.index(b"WATCHDOG=1"), got
    finally:
        proc.terminate()
        try:
            rc = proc.wait(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
            assert proc.stderr is not None
            proc.stderr.close()
            sock.close()
    assert rc == 0
