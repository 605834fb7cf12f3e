#!/bin/sh
# Install the Debian packages that the tests need: the gimbal sketch built with
# avr-gcc and run under simavr (tests/test_sketch_gimbal.py), and Chromium with
# its driver for the dashboard's browser tests (tests/test_dashboard.py), and
# the GL and GLib libraries that PlantCV's opencv-python loads (tests/test_plantcv.py).
#
# Idempotent and quiet: does nothing when every package is already installed.
# Installs only when run as root on a system with apt-get; otherwise it prints
# the command to run and exits 0, and those tests skip naming what is missing.
set -eu

PACKAGES="gcc make pkg-config gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev chromium chromium-driver libgl1 libglib2.0-0"

missing=""
for package in $PACKAGES; do
    if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
        missing="$missing $package"
    fi
done
[ -z "$missing" ] && exit 0

if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "install-system-deps: missing Debian packages:$missing"
    echo "install-system-deps: run as root: apt-get install -y$missing"
    exit 0
fi

echo "install-system-deps: installing$missing"
export DEBIAN_FRONTEND=noninteractive
# Try the current package lists first; refresh them only if that fails.
# shellcheck disable=SC2086
if ! apt-get install -y -qq --no-install-recommends $missing >/dev/null 2>&1; then
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi
