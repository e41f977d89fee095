#!/usr/bin/env bash
# MuJoCo's CPU rendering backends (OSMesa, and Mesa's software EGL) on Debian / Ubuntu.
# Uses sudo only when not already root (a fresh container has no sudo).
set -euo pipefail
packages=(libosmesa6 libegl1 libgl1 libgl1-mesa-dri)
if ! command -v apt-get >/dev/null; then
  echo "install_gl.sh: no apt-get here; install ${packages[*]} (or your system's OSMesa / Mesa EGL)" >&2
  exit 1
fi
as_root=()
if [ "$(id -u)" -ne 0 ]; then as_root=(sudo); fi
"${as_root[@]}" apt-get update -qq
"${as_root[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${packages[@]}" >/dev/null
echo "install_gl.sh: installed ${packages[*]}"
