#!/usr/bin/env bash
# Set up everything from nothing on Debian/Ubuntu with Python 3.11: headless GL libraries (apt),
# a virtual environment in .venv, and the package with its MuJoCo, openpi-protocol, VLM and dev extras.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  if ! ldconfig -p | grep -q libEGL_mesa; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q libegl1 libegl-mesa0 libgl1 libgles2 libosmesa6 >/dev/null
  fi
fi
PY=${PYTHON:-$(command -v python3.11 || command -v python3)}
"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11), f"need Python 3.11, got {sys.version}"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[mujoco,openpi,vlm,dev]"
# openpi's own client, only for the interop tests (it pins numpy<2, so without its dependencies).
.venv/bin/python -m pip install -q --no-deps "openpi-client==0.1.2"
# the json-numpy package OpenVLA-OFT's server uses, only for the codec interop tests (needs only numpy).
.venv/bin/python -m pip install -q --no-deps "json-numpy==2.1.0"
