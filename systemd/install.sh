#!/usr/bin/env bash
# Install LiveMap as a systemd service: a virtualenv in /opt/livemap, configuration in /etc/livemap,
# a system user, CURVE keys for this machine (/etc/livemap/keys), and the unit for this machine's role.
#
#   sudo systemd/install.sh edge      # an edge server
#   sudo systemd/install.sh vehicle   # a vehicle (no torch; PyPI's onnxruntime and, on x86_64, pyrealsense2)
#   sudo systemd/install.sh jetson    # a vehicle on a Jetson: JetPack's onnxruntime-gpu and librealsense's
#                                     # Python bindings, seen through --system-site-packages
#
# Options: --config FILE installs FILE as /etc/livemap/<role>.yaml (default: config/<role>.yaml; an existing
# /etc/livemap/<role>.yaml is kept); --dry-run prints what it would do (each command, each file written)
# and changes nothing. When the configuration asks for a GPU (data_plane.execution.providers names tensorrt or
# cuda), a drop-in lets the unit reach the GPU's device nodes (/dev/nvidia*, /dev/nvhost-*, /dev/nvmap); the
# nodes are looked for under LIVEMAP_DEV_ROOT (default /dev).
set -euo pipefail

prefix=/opt/livemap
etc=/etc/livemap
units=/etc/systemd/system
python=${PYTHON:-python3}
here=$(cd "$(dirname "$0")/.." && pwd)
dev_root=${LIVEMAP_DEV_ROOT:-/dev}
dry_run=0
config_src=""
role=""
effective_config=""  # the configuration as the daemon reads it (--print-config), set by check_config

usage() { echo "usage: $0 [--dry-run] [--config FILE] edge|vehicle|jetson" >&2; exit 2; }
say() { echo "$0: $*"; }
die() { echo "$0: error: $*" >&2; exit 1; }

# run CMD...: run it, or print it with --dry-run
run() {
  if [ "$dry_run" = 1 ]; then echo "+ $*"; else "$@"; fi
}

# write_file PATH MODE: the content from stdin, or printed between markers with --dry-run
write_file() {
  local path=$1 mode=$2
  if [ "$dry_run" = 1 ]; then
    echo "--- write $path (mode $mode)"
    cat
    echo "--- end $path"
  else
    install -d -m 0755 "$(dirname "$path")"
    local tmp
    tmp=$(mktemp "$path.XXXXXX")
    cat > "$tmp"
    chmod "$mode" "$tmp"
    mv "$tmp" "$path"
  fi
}

parse_args() {
  while [ $# -gt 0 ]; do
    case "$1" in
      --dry-run) dry_run=1 ;;
      --config) [ $# -ge 2 ] || usage; config_src=$2; shift ;;
      edge|vehicle|jetson) [ -z "$role" ] || usage; role=$1 ;;
      *) usage ;;
    esac
    shift
  done
  [ -n "$role" ] || usage
  case "$role" in
    edge) service=edge; extras=edge; venv_flags="" ;;
    vehicle) service=vehicle; extras=vehicle; venv_flags="" ;;
    # no PyPI onnxruntime or pyrealsense2: they would shadow the system's GPU build and librealsense
    jetson) service=vehicle; extras=jetson; venv_flags="--system-site-packages" ;;
  esac
  config_src=${config_src:-$here/config/$service.yaml}
  [ -r "$config_src" ] || die "$config_src: configuration not found"
  if [ "$dry_run" = 0 ] && [ "$(id -u)" != 0 ]; then die "run as root (sudo), or with --dry-run"; fi
}

install_user() {
  if ! id livemap >/dev/null 2>&1; then
    run useradd --system --home-dir /var/lib/livemap --shell /usr/sbin/nologin livemap
  fi
  # plugdev: the RealSense camera (librealsense's udev rules); dialout: a GNSS receiver's serial device;
  # video: a Jetson's GPU nodes
  local group
  for group in plugdev dialout video; do
    if getent group "$group" >/dev/null; then run usermod -aG "$group" livemap; fi
  done
}

install_venv() {
  # shellcheck disable=SC2086  # venv_flags is empty or one flag
  run "$python" -m venv $venv_flags "$prefix/venv"
  run "$prefix/venv/bin/pip" install --quiet "$here[$extras]"
}

# A Jetson's venv uses the system's onnxruntime-gpu and pyrealsense2: say so now if they are missing.
check_system_packages() {
  [ "$role" = jetson ] || return 0
  local probe='import onnxruntime, pyrealsense2; print(" ".join(onnxruntime.get_available_providers()))'
  if [ "$dry_run" = 1 ]; then
    echo "+ $prefix/venv/bin/python -c '$probe'"
    return 0
  fi
  local providers
  providers=$("$prefix/venv/bin/python" -c "$probe") || die "the system's onnxruntime-gpu or pyrealsense2 is \
missing: install NVIDIA's onnxruntime-gpu wheel for this JetPack and build librealsense with \
-DBUILD_PYTHON_BINDINGS=ON (README, Deployment)"
  case " $providers " in
    *" CUDAExecutionProvider "*) say "onnxruntime providers: $providers" ;;
    *) say "warning: this onnxruntime has no CUDA provider ($providers): the models will run on the CPU" ;;
  esac
}

install_config() {
  if [ -e "$etc/$service.yaml" ]; then
    say "keeping $etc/$service.yaml"
    return 0
  fi
  # CURVE on: the shipped examples run from a checkout without keys; an installed service has them (install_keys)
  sed -E 's/^(  curve:) false( .*)?$/\1 true/' "$config_src" | write_file "$etc/$service.yaml" 0644
  say "wrote $etc/$service.yaml from $config_src (security.curve on): edit it (endpoints, origin, source, pose)" \
      "before starting"
}

# the configuration the unit will run, checked by the daemon that reads it
installed_config() {
  if [ "$dry_run" = 0 ] || [ -e "$etc/$service.yaml" ]; then echo "$etc/$service.yaml"; else echo "$config_src"; fi
}

print_config() {
  local module
  case "$service" in edge) module=edge_server.daemon ;; vehicle) module=vehicle_agent.daemon ;; esac
  if [ "$dry_run" = 1 ]; then  # no venv yet: the checkout's own code reads it
    PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" "$python" -m "$module" --config "$(installed_config)" --print-config
  else
    "$prefix/venv/bin/livemap-$service" --config "$(installed_config)" --print-config
  fi
}

check_config() {
  effective_config=$(print_config) || die "$(installed_config): the daemon refuses it (above)"
}

# CURVE keys (the configuration's security section; README, "Deployment"): this machine's pair, made once and
# never overwritten (livemap keys new: the secret 0600, owned by the service's user), and the edge's folder of
# enrolled keys.
install_keys() {
  local keys=$etc/keys key_id
  if [ "$service" = edge ]; then
    key_id=edge
    run install -d -m 0750 -o root -g livemap "$keys" "$etc/enrolled"
  else
    key_id=$(sed -n 's/^vehicle_id: *//p' <<< "$effective_config")
    run install -d -m 0750 -o root -g livemap "$keys"
  fi
  if [ -e "$keys/$key_id.key_secret" ]; then
    say "keeping $keys/$key_id.key_secret"
  else
    run "$prefix/venv/bin/livemap" keys new --role "$service" --id "$key_id" --out "$keys"
    run chown livemap:livemap "$keys/$key_id.key_secret"
  fi
  if [ "$service" = edge ]; then
    say "give $keys/edge.key to every vehicle (its security.server_public_key); enrol a vehicle: copy its" \
        "ID.key into $etc/enrolled/ (remove it to revoke; no restart)"
  else
    say "enrol this vehicle: copy $keys/$key_id.key into the edge's $etc/enrolled/, and the edge's edge.key" \
        "to $keys/edge.key here"
  fi
}

install_unit() {
  write_file "$units/livemap-$service.service" 0644 < "$here/systemd/livemap-$service.service"
}

# whether the configuration (as the daemon read it in check_config) asks for a GPU execution provider
config_wants_gpu() {
  grep -Eq '^ +- (tensorrt|cuda)$' <<< "$effective_config"
}

# the GPU device nodes present: a discrete GPU's /dev/nvidia*, a Jetson's /dev/nvhost-*, /dev/nvmap, /dev/nvgpu/*
gpu_device_nodes() {
  local node
  for node in "$dev_root"/nvidia* "$dev_root"/nvidia-caps/* "$dev_root"/nvhost-* "$dev_root"/nvmap \
              "$dev_root"/nvgpu/*/*; do
    if [ -c "$node" ] || { [ "$dev_root" != /dev ] && [ -f "$node" ]; }; then
      echo "/dev/${node#"$dev_root"/}"
    fi
  done
}

# A drop-in that lets the unit reach the GPU, only where the configuration asks for one.
install_gpu_dropin() {
  local dropin="$units/livemap-$service.service.d/gpu.conf"
  if ! config_wants_gpu; then
    if [ -e "$dropin" ]; then run rm -f "$dropin"; fi
    say "no GPU in $(installed_config): the unit keeps its devices closed"
    return 0
  fi
  local nodes
  nodes=$(gpu_device_nodes)
  if [ -z "$nodes" ]; then
    say "warning: $(installed_config) asks for a GPU but no GPU device nodes are in $dev_root: the models will" \
        "run on the CPU"
    return 0
  fi
  {
    echo "# Written by systemd/install.sh: $(installed_config) asks for a GPU (data_plane.execution.providers)."
    echo "[Service]"
    echo "PrivateDevices=no"
    echo "DevicePolicy=closed"
    local node
    for node in $nodes; do echo "DeviceAllow=$node rw"; done
  } | write_file "$dropin" 0644
  say "the unit may use the GPU: $(echo "$nodes" | tr '\n' ' ')"
}

enable_unit() {
  run systemctl daemon-reload
  run systemctl enable "livemap-$service.service"
  say "installed; start with: systemctl start livemap-$service && journalctl -fu livemap-$service"
}

main() {
  parse_args "$@"
  install_user
  install_venv
  check_system_packages
  install_config
  check_config
  install_keys
  install_unit
  install_gpu_dropin
  enable_unit
}

main "$@"
