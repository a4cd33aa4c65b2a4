#!/usr/bin/env bash
# Checks for what the full set-up needs from the system and installs the Debian packages that
# provide it when missing (needs root or sudo and apt-get): the shared libraries open3d loads,
# and Chromium with its WebDriver for the browser tests (tests/browser.py; about 25 s and
# 370 MB to install on Debian 12).
set -euo pipefail
declare -A pkg_for=([libusb-1.0.so.0]=libusb-1.0-0 [libGL.so.1]=libgl1 [libEGL.so.1]=libegl1 [libgomp.so.1]=libgomp1)
missing=()
for lib in "${!pkg_for[@]}"; do
    ldconfig -p | grep -q "$lib" || missing+=("${pkg_for[$lib]}")
done
command -v chromium >/dev/null || missing+=(chromium)
command -v chromedriver >/dev/null || missing+=(chromium-driver)
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}"
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
if ! command -v apt-get >/dev/null; then
    echo "apt-get not found: install ${missing[*]} with your package manager" >&2
    exit 1
fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
