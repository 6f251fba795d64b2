#!/usr/bin/env bash
# Install proxytta-edge on this machine as the systemd service `proxytta` (Debian, Ubuntu, Raspberry Pi OS,
# Jetson L4T). Run from a checkout as root:  sudo deploy/install.sh
# Idempotent: running it again upgrades the kit in place, keeps an edited /etc/proxytta/config.toml, and
# restarts the service if it was running.
#
# Environment overrides:
#   PYTHON=python3.11        the interpreter for the venv (the kit needs 3.11)
#   PREFIX=/opt/proxytta     venv in $PREFIX/venv, shipped bundles in $PREFIX/bundles
#   TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"   how torch is installed
#   NO_START=1               install and enable, but do not start the service now
set -euo pipefail

PYTHON=${PYTHON:-python3.11}
PREFIX=${PREFIX:-/opt/proxytta}
TORCH_SPEC=${TORCH_SPEC:-"torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"}
CONF_DIR=/etc/proxytta
STATE_DIR=/var/lib/proxytta
SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=$PREFIX/venv

say() { printf 'install: %s\n' "$*"; }
die() { printf 'install: error: %s\n' "$*" >&2; exit 1; }

[[ $EUID -eq 0 ]] || die "run as root: sudo $0"
[[ -f $SRC/pyproject.toml && -f $SRC/deploy/proxytta.service ]] || die "$SRC is not a proxytta-edge checkout"
command -v "$PYTHON" >/dev/null || die "$PYTHON not found (Debian/Ubuntu: apt install python3.11 python3.11-venv)"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || die "$PYTHON is not Python 3.11"
command -v systemctl >/dev/null || die "systemd is required (in a container use deploy/Dockerfile.cpu instead)"

# 1. a dedicated system user, in the groups that own serial ports and V4L2 cameras
getent group proxytta >/dev/null || groupadd --system proxytta
if ! id -u proxytta >/dev/null 2>&1; then
    useradd --system --gid proxytta --home-dir "$STATE_DIR" --no-create-home --shell /usr/sbin/nologin proxytta
    say "created user proxytta"
fi
for group in dialout video plugdev; do
    if getent group "$group" >/dev/null; then usermod -aG "$group" proxytta; fi
done
install -d -o proxytta -g proxytta -m 0750 "$STATE_DIR"
install -d -m 0755 "$PREFIX" "$CONF_DIR"

# 2. the venv: CPU torch first (so pip never pulls a CUDA build), then the kit from this checkout
[[ -x $VENV/bin/python ]] || { "$PYTHON" -m venv "$VENV"; say "created $VENV"; }
"$VENV/bin/python" -m pip install --quiet --upgrade pip
if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
    # shellcheck disable=SC2086  # TORCH_SPEC is a list of pip arguments
    "$VENV/bin/python" -m pip install --quiet $TORCH_SPEC
fi
# the device install (pyproject's [device]: runtime, OAK, serial sensors, verify, ROS bag recording), without the exporter stack
"$VENV/bin/python" -m pip install --quiet --upgrade "$SRC[device]"
"$VENV/bin/proxytta" --help >/dev/null || die "the installed proxytta command does not start"
say "kit installed in $VENV"

# 3. shipped bundles, config (never overwriting an edited one), unit, udev rules
if [[ -d $SRC/bundles ]]; then
    install -d -m 0755 "$PREFIX/bundles"
    cp -a "$SRC/bundles/." "$PREFIX/bundles/"
fi
install -m 0644 "$SRC/README.md" "$PREFIX/README.md"
if [[ -f $CONF_DIR/config.toml ]]; then
    say "keeping $CONF_DIR/config.toml (the example is at $CONF_DIR/config.example.toml)"
else
    install -m 0644 "$SRC/deploy/config.example.toml" "$CONF_DIR/config.toml"
    say "wrote $CONF_DIR/config.toml: edit its source and bundle for this device"
fi
install -m 0644 "$SRC/deploy/config.example.toml" "$CONF_DIR/config.example.toml"
install -m 0644 "$SRC/deploy/proxytta.service" /etc/systemd/system/proxytta.service
install -m 0644 "$SRC/deploy/99-proxytta.rules" /etc/udev/rules.d/99-proxytta.rules
if command -v udevadm >/dev/null; then
    if ! { udevadm control --reload-rules && udevadm trigger; }; then
        say "udev did not reload (replug the sensors)"
    fi
fi

# 4. enable and (re)start
systemctl daemon-reload
if [[ ${NO_START:-0} == 1 ]]; then
    systemctl enable proxytta.service
    say "enabled; start with: systemctl start proxytta"
elif systemctl is-active --quiet proxytta.service; then
    systemctl enable proxytta.service
    systemctl restart proxytta.service
    say "restarted proxytta with the new version"
else
    systemctl enable --now proxytta.service
    say "started proxytta; follow it with: journalctl -u proxytta -f"
fi
