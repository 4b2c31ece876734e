#!/usr/bin/env bash
# Qt (PySide6) needs a few Debian libraries even for the offscreen platform, more for a real X
# display (its xcb platform plugin: without libxcb-cursor0 `microbrdf gui` aborts with "could not
# load the Qt platform plugin xcb", rc 134), and the session tests check files with Debian's
# HDF5 1.10 tools (hdf5-tools: h5dump, h5stat). Install them when we are root on Debian/Ubuntu;
# otherwise name the ones that are missing and stop. Afterwards, when the venv's PySide6 is
# there, its xcb plugin is checked with ldd: a library still missing is named.
set -euo pipefail
# offscreen (tests, headless screenshots)
pkgs=(libgl1 libegl1 libfontconfig1 libglib2.0-0 libdbus-1-3 libxkbcommon0 hdf5-tools)
# a real X display: what libqxcb.so and libQt6XcbQpa.so.6 link (ldd), and the cursor library
# Qt >= 6.5 loads at start
pkgs+=(libx11-6 libx11-xcb1 libxcb1 libxcb-cursor0 libxcb-icccm4 libxcb-image0 libxcb-keysyms1
       libxcb-randr0 libxcb-render0 libxcb-render-util0 libxcb-shape0 libxcb-shm0 libxcb-sync1
       libxcb-util1 libxcb-xfixes0 libxcb-xinerama0 libxcb-xkb1 libxkbcommon-x11-0)
command -v dpkg-query >/dev/null 2>&1 || { echo "not a Debian system: make sure Qt's libraries (${pkgs[*]}) are installed"; exit 0; }
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -ne 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then
    echo "installing Debian packages (Qt's libraries for offscreen and X displays, HDF5 tools): ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "Qt needs these Debian packages; install them and run again:" >&2
    echo "  sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi
# the xcb plugin of the venv's Qt (a newer PySide6 may link a library the list above lacks)
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
plugin="$(ls "$here"/.venv/lib/python3*/site-packages/PySide6/Qt/plugins/platforms/libqxcb.so 2>/dev/null | head -1 || true)"
if [ -n "$plugin" ] && command -v ldd >/dev/null 2>&1; then
  lost="$(ldd "$plugin" 2>/dev/null | awk '/not found/ {print $1}' | sort -u | tr '\n' ' ')"
  if [ -n "$lost" ]; then
    echo "warning: Qt's xcb platform plugin (a real X display) lacks: $lost" >&2
    echo "  (find the Debian package of each with: apt-file search LIBRARY)" >&2
  fi
fi
exit 0
