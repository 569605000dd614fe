#!/usr/bin/env bash
# Install LiveMap as a systemd service: a virtualenv in /opt/livemap, configuration in /etc/livemap,
# a system user, CURVE keys for this machine (/etc/livemap/keys), and the unit for this machine's role.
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
for model in detector.onnx vae_encoder.onnx; do
  if [ -e "$here/models/$model" ]; then install -m 0644 "$here/models/$model" "$prefix/models/$model"; fi
done
install -d -m 0755 /etc/livemap
if [ ! -e "/etc/livemap/$role.yaml" ]; then
  install -m 0644 "$here/config/$role.yaml" "/etc/livemap/$role.yaml"
  echo "wrote /etc/livemap/$role.yaml: edit it (endpoints, source, models) before starting"
fi
"$prefix/venv/bin/livemap-$role" --config "/etc/livemap/$role.yaml" --print-config >/dev/null

# CURVE keys (security: in the configuration; README, "Deployment"). Made once; never overwritten.
keys=/etc/livemap/keys
install -d -m 0750 -o root -g livemap "$keys"
if [ "$role" = edge ]; then
  key_id=edge
  install -d -m 0750 -o root -g livemap /etc/livemap/enrolled  # one ID.key per enrolled vehicle or reader
else
  key_id=$("$prefix/venv/bin/python" -c 'import sys, yaml; print(yaml.safe_load(open(sys.argv[1]))["vehicle_id"])' \
           "/etc/livemap/$role.yaml")
fi
if [ ! -e "$keys/$key_id.key_secret" ]; then
  "$prefix/venv/bin/livemap" keys new --role "$role" --id "$key_id" --out "$keys"
  chown livemap:livemap "$keys/$key_id.key_secret"  # 0600: the service's user alone reads it
fi
if [ "$role" = edge ]; then
  echo "edge key: give $keys/edge.key to every vehicle (its security.server_public_key);"
  echo "enrol a vehicle: copy its ID.key into /etc/livemap/enrolled/ (remove it to revoke; no restart)"
else
  echo "vehicle key: copy $keys/$key_id.key into the edge's /etc/livemap/enrolled/, and the edge's edge.key"
  echo "to $keys/edge.key here (check security.secret_key in /etc/livemap/$role.yaml names $key_id.key_secret)"
fi
install -m 0644 "$here/systemd/livemap-$role.service" /etc/systemd/system/
systemctl daemon-reload
systemctl enable "livemap-$role.service"
echo "installed; start with: systemctl start livemap-$role && journalctl -fu livemap-$role"
