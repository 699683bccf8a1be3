#!/usr/bin/env bash
# Install everything lidar_registration needs on a fresh Debian/Ubuntu machine (no ROS):
# system libraries for open3d, iproute2 for the DDS namespace tests, and the pinned
# Python environment, then the package itself (editable).
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
if command -v apt-get >/dev/null 2>&1; then
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends \
    libusb-1.0-0 libgl1 libgomp1 iproute2 >/dev/null
fi
python3 -m pip install -q --disable-pip-version-check -r requirements.txt
python3 -m pip install -q --disable-pip-version-check --no-deps -e .
echo "lidar_registration installed: $(command -v lidar-registration)"
