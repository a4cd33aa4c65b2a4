#!/usr/bin/env bash
# Checks for the shared libraries open3d needs and installs the Debian packages
# that provide them when they are missing (needs root or sudo and apt-get).
set -euo pipefail
declare -A pkg_for=([libusb-1.0.so.0]=libusb-1.0-0 [libGL.so.1]=libgl1 [libEGL.so.1]=libegl1 [libgomp.so.1]=libgomp1)
missing=()
for lib in "${!pkg_for[@]}"; do
    ldconfig -p | grep -q "$lib" || missing+=("${pkg_for[$lib]}")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system libraries for open3d: ${missing[*]}"
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
if ! command -v apt-get >/dev/null; then
    echo "apt-get not found: install ${missing[*]} with your package manager" >&2
    exit 1
fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
