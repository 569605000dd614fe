#!/usr/bin/env bash
# Install LiveMap as a systemd service: a virtualenv in /opt/livemap, configuration in /etc/livemap,
# a system user, and the unit for this machine's role.
#
#   sudo systemd/install.sh edge      # an edge server
#   sudo systemd/install.sh vehicle   # a vehicle (no torch is installed)
set -euo pipefail
role=${1:-}
case "$role" in
  edge) extras="edge" ;;
  vehicle) extras="vehicle" ;;
  *) echo "usage: $0 edge|vehicle" >&2; exit 2 ;;
esac
[ "$(id -u)" = 0 ] || { echo "$0: run as root (sudo)" >&2; exit 1; }
here=$(cd "$(dirname "$0")/.." && pwd)
prefix=/opt/livemap
python=${PYTHON:-python3}

id livemap >/dev/null 2>&1 || useradd --system --home-dir /var/lib/livemap --shell /usr/sbin/nologin livemap
getent group plugdev >/dev/null && usermod -aG plugdev livemap || true
"$python" -m venv "$prefix/venv"
"$prefix/venv/bin/pip" install --quiet "$here[$extras]"
install -d -m 0755 "$prefix/models"  # the shipped models, where config/<role>.yaml points
for model in detector.onnx vae_encoder.onnx policy.onnx; do
  if [ -e "$here/models/$model" ]; then install -m 0644 "$here/models/$model" "$prefix/models/$model"; fi
done
install -d -m 0755 /etc/livemap
if [ ! -e "/etc/livemap/$role.yaml" ]; then
  install -m 0644 "$here/config/$role.yaml" "/etc/livemap/$role.yaml"
  echo "wrote /etc/livemap/$role.yaml: edit it (endpoints, source, models) before starting"
fi
"$prefix/venv/bin/livemap-$role" --config "/etc/livemap/$role.yaml" --print-config >/dev/null
install -m 0644 "$here/systemd/livemap-$role.service" /etc/systemd/system/
systemctl daemon-reload
systemctl enable "livemap-$role.service"
echo "installed; start with: systemctl start livemap-$role && journalctl -fu livemap-$role"
