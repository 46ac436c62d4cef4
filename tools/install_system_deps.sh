#!/usr/bin/env bash
# System packages rrto-slam needs on Debian/Ubuntu: libusb for open3d's import, libgomp for torch/numba
# threads, Vulkan/Mesa for open3d's offscreen renderer, chromium for the viewer's browser test (headless,
# software WebGL). Installs only what is missing.
set -euo pipefail
pkgs=(libusb-1.0-0 libgomp1 libvulkan1 mesa-vulkan-drivers chromium)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "${pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
else
  echo "install_system_deps: not a Debian-like system; make sure ${pkgs[*]} (or equivalents) are installed" >&2
  exit 0
fi
[ ${#missing[@]} -eq 0 ] && exit 0
echo "install_system_deps: installing ${missing[*]}"
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
