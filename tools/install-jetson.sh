#!/usr/bin/env bash
# Install avapp as the car's service on a Jetson (run from a checkout, as root):
#
#   sudo tools/install-jetson.sh [--python PATH] [--onnxruntime-wheel WHEEL] [--prefix DIR] [--start] [--dry-run]
#
# 1. a virtual environment in PREFIX/.venv (default /opt/avapp) from a Python >= 3.10
#    (JetPack 6: the system python3.10; JetPack 5: a standalone build, --python);
# 2. the Jetson pins (requirements-jetson.txt: numpy < 2, OpenCV, ONNX Runtime), then
#    NVIDIA's onnxruntime-gpu wheel for this JetPack if given (--onnxruntime-wheel),
#    pyvesc without its broken dependency, and the avapp wheel built from this checkout;
# 3. the avapp user (systemd/avapp.sysusers.conf), the udev rules, /etc/avapp/config.toml
#    (the defaults, only if there is none yet) and the unit, enabled at boot;
#    --start starts it now.
#
# --dry-run prints every command instead of running it.
set -euo pipefail

PREFIX=/opt/avapp
PYTHON=""
ORT_WHEEL=""
START=0
DRY=0
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

usage() { sed -n '2,16p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
die() { echo "install-jetson: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
    case "$1" in
        --python) PYTHON=${2:?--python needs a path}; shift 2 ;;
        --onnxruntime-wheel) ORT_WHEEL=${2:?--onnxruntime-wheel needs a file}; shift 2 ;;
        --prefix) PREFIX=${2:?--prefix needs a directory}; shift 2 ;;
        --start) START=1; shift ;;
        --dry-run) DRY=1; shift ;;
        -h|--help) usage 0 ;;
        *) echo "install-jetson: unknown option $1" >&2; usage 2 ;;
    esac
done

run() {
    if [ "$DRY" = 1 ]; then
        printf '+'; printf ' %q' "$@"; printf '\n'
    else
        "$@"
    fi
}

# The first Python >= 3.10: the one given, else python3.10, python3.11, python3.12, python3.
if [ -z "$PYTHON" ]; then
    for candidate in python3.10 python3.11 python3.12 python3; do
        if command -v "$candidate" >/dev/null && "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 10))'; then
            PYTHON=$(command -v "$candidate")
            break
        fi
    done
    [ -n "$PYTHON" ] || die "no Python >= 3.10 found (JetPack 5 ships 3.8: build one and pass --python PATH)"
fi
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null \
    || die "$PYTHON is not a Python >= 3.10"
"$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
    || die "$PYTHON lacks venv/ensurepip (Ubuntu: apt install python3.10-venv)"
[ -z "$ORT_WHEEL" ] || [ -f "$ORT_WHEEL" ] || die "$ORT_WHEEL: no such wheel"
[ "$DRY" = 1 ] || [ "$(id -u)" = 0 ] || die "run as root (sudo), or with --dry-run to see the steps"

VENV="$PREFIX/.venv"
PIP=("$VENV/bin/python" -m pip install --quiet)
WHEELS=$(mktemp -d)
trap 'rm -rf "$WHEELS"' EXIT

echo "install-jetson: $("$PYTHON" --version 2>&1) into $VENV"
run "$PYTHON" -m venv "$VENV"
run "${PIP[@]}" --upgrade pip
run "${PIP[@]}" -r "$REPO/requirements-jetson.txt"
if [ -n "$ORT_WHEEL" ]; then
    # The GPU build replaces the CPU one of the pins (same module name).
    run "$VENV/bin/python" -m pip uninstall --quiet --yes onnxruntime
    run "${PIP[@]}" --no-deps "$ORT_WHEEL"
fi
run "${PIP[@]}" --no-deps pyvesc==1.0.5
run "$VENV/bin/python" -m pip wheel --quiet --no-deps -w "$WHEELS" "$REPO"
if [ "$DRY" = 1 ]; then
    run "${PIP[@]}" --no-deps --force-reinstall "$WHEELS/avapp-VERSION-py3-none-any.whl"
else
    run "${PIP[@]}" --no-deps --force-reinstall "$WHEELS"/avapp-*.whl
fi

# The service user, its device access and the unit.
run install -D -m 0644 "$REPO/systemd/avapp.sysusers.conf" /etc/sysusers.d/avapp.conf
run systemd-sysusers /etc/sysusers.d/avapp.conf
run install -D -m 0644 "$REPO/systemd/99-avapp.rules" /etc/udev/rules.d/99-avapp.rules
run udevadm control --reload
run udevadm trigger
if [ ! -e /etc/avapp/config.toml ]; then
    # The defaults, with the stable device names the udev rules give.
    run install -d -m 0755 /etc/avapp
    if [ "$DRY" = 1 ]; then
        echo "+ $VENV/bin/python -m avapp.config | sed (udev names) > /etc/avapp/config.toml"
    else
        "$VENV/bin/python" -m avapp.config \
            | sed -e 's#^serial_port = "/dev/ttyACM0"#serial_port = "/dev/avapp-vesc"#' \
                  -e 's#^device = "/dev/input/js0"#device = "/dev/avapp-gamepad"#' \
            > /etc/avapp/config.toml
    fi
fi
UNIT=$WHEELS/avapp.service
sed "s#/opt/avapp/.venv#$VENV#g" "$REPO/systemd/avapp.service" > "$UNIT"
run install -D -m 0644 "$UNIT" /etc/systemd/system/avapp.service
run systemctl daemon-reload
run systemctl enable avapp.service
if [ "$START" = 1 ]; then
    run systemctl restart avapp.service
fi
echo "install-jetson: done. Set the camera ports in /etc/udev/rules.d/99-avapp.rules and check"
echo "/etc/avapp/config.toml, then: $VENV/bin/avapp smoke; systemctl start avapp"
