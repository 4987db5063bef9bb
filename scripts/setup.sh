#!/usr/bin/env bash
# Set up everything on a fresh Debian machine: system libraries, the virtual environment
# .venv in the checkout (created or reused), and the project with its test extras.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)   # open3d
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need_apt+=(libgomp1)         # open3d, torch
ldconfig -p 2>/dev/null | grep -q 'libGL.so.1' || need_apt+=(libgl1)             # opencv/open3d imports
command -v chromium >/dev/null || need_apt+=(chromium)                           # tests/test_report.py (headless)
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -e '.[test]' 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -c "import torch, open3d, pycolmap, kornia, cv2, trimesh" || { echo "setup: imports failed" >&2; exit 1; }
