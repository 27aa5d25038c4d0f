#!/usr/bin/env bash
# Install teamd on a Raspberry Pi (Raspberry Pi OS / Debian) as a systemd service.
#   sudo deploy/install.sh agent 2     # robot 2 of the team (uses deploy/config/robot2.toml)
#   sudo deploy/install.sh sink        # the data sink
set -euo pipefail
role=${1:?usage: install.sh agent ROBOT_ID | sink}
here=$(cd "$(dirname "$0")" && pwd)
src=$(cd "$here/.." && pwd)
prefix=/opt/teamd

id -u teamd >/dev/null 2>&1 || useradd --system --home-dir /var/lib/teamd --shell /usr/sbin/nologin teamd
usermod -a -G dialout teamd

apt-get install -y python3-venv python3-dev >/dev/null
install -d -m 0755 "$prefix"
python3 -m venv "$prefix/venv"
"$prefix/venv/bin/pip" install --upgrade pip >/dev/null
"$prefix/venv/bin/pip" install "$src"
install -m 0644 "$src/README.md" "$prefix/README.md"
install -d -m 0755 /etc/teamd

case "$role" in
  agent)
    rid=${2:?robot id}
    [ -f /etc/teamd/agent.toml ] || install -m 0644 "$here/config/robot$rid.toml" /etc/teamd/agent.toml
    install -m 0644 "$here/99-teamd.rules" /etc/udev/rules.d/99-teamd.rules
    udevadm control --reload-rules && udevadm trigger
    install -m 0644 "$here/teamd-agent.service" /etc/systemd/system/teamd-agent.service
    unit=teamd-agent.service ;;
  sink)
    [ -f /etc/teamd/sink.toml ] || install -m 0644 "$here/config/sink.toml" /etc/teamd/sink.toml
    install -m 0644 "$here/teamd-sink.service" /etc/systemd/system/teamd-sink.service
    unit=teamd-sink.service ;;
  *) echo "unknown role $role" >&2; exit 2 ;;
esac
systemctl daemon-reload
systemctl enable --now "$unit"
systemctl --no-pager status "$unit" || true
