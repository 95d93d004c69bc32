#!/usr/bin/env bash
# System packages sgtool needs that pip cannot install:
#   libusb-1.0  open3d >= 0.20 links it (always: `make setup`, so `make demo` and `make test`)
#   chromium    only the viewer's browser test (tests/viewer/test_browser.py) drives it headless:
#               installed with --browser, which `make test` passes; `make demo` never needs it
# Usage: bash scripts/system-deps.sh [--browser]
set -euo pipefail
browser=0
for arg in "$@"; do
  case "$arg" in
    --browser) browser=1 ;;
    *) echo "usage: $0 [--browser]" >&2; exit 2 ;;
  esac
done
missing=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  missing+=(libusb-1.0-0)
fi
if [ "$browser" -eq 1 ] && ! command -v chromium >/dev/null 2>&1 \
    && ! command -v chromium-browser >/dev/null 2>&1; then
  # fonts-dejavu-core: the GUI text in the screenshots
  missing+=(chromium fonts-dejavu-core)
fi
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "installing ${missing[*]} with apt-get (libusb for open3d, chromium for the viewer test)"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
else
  echo "warning: missing ${missing[*]}; install them with your package manager" \
    "(open3d may fail to import without libusb; the viewer's browser test skips without chromium)." >&2
fi
