#!/usr/bin/env bash
# Installs what a fresh machine lacks: system libraries (open3d needs libusb; MuJoCo renders
# headless through Mesa's EGL) and the pinned Python set of pyproject.toml, this checkout editable.
set -euo pipefail
cd "$(dirname "$0")/.."

SYSTEM_PACKAGES=(libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgles2 libglib2.0-0)
missing=()
for p in "${SYSTEM_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python -m pip install -q --disable-pip-version-check -e '.[test,ray]'
python -m pip check
