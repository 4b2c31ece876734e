#!/usr/bin/env bash
# Qt (PySide6) needs a few Debian libraries even for the offscreen platform, and the session tests
# check files with Debian's HDF5 1.10 tools (hdf5-tools: h5dump, h5stat). Install them when we
# are root on Debian/Ubuntu; otherwise name the ones that are missing and stop.
set -euo pipefail
pkgs=(libgl1 libegl1 libfontconfig1 libglib2.0-0 libdbus-1-3 libxkbcommon0 hdf5-tools)
command -v dpkg-query >/dev/null 2>&1 || { echo "not a Debian system: make sure Qt's libraries (${pkgs[*]}) are installed"; exit 0; }
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then
  echo "installing Debian packages (Qt's libraries, HDF5 tools): ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
else
  echo "Qt needs these Debian packages; install them and run again:" >&2
  echo "  sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
