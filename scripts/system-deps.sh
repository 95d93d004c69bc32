#!/usr/bin/env bash
# System libraries sgtool needs that pip cannot install: open3d >= 0.20 links libusb-1.0.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "installing libusb-1.0-0 (needed by open3d) with apt-get"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
else
  echo "warning: libusb-1.0 not found; open3d may fail to import. Install it with your package manager." >&2
fi
