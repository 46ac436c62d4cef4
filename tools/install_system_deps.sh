#!/usr/bin/env bash
# System packages rrto-slam needs on Debian/Ubuntu: libusb for open3d's import, libgomp for torch/numba
# threads, Vulkan/Mesa for open3d's offscreen renderer. Then, if it can be had, chromium for the viewer's browser
# test (headless, software WebGL; the test skips with the reason where it is missing). Installs only what is
# missing.
set -euo pipefail
pkgs=(libusb-1.0-0 libgomp1 libvulkan1 mesa-vulkan-drivers)
optional=(chromium)
if ! command -v dpkg-query >/dev/null 2>&1; then
  echo "install_system_deps: not a Debian-like system; make sure ${pkgs[*]} (or equivalents) are installed" >&2
  exit 0
fi
absent() {
  local out=()
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || out+=("$p")
  done
  echo "${out[@]:-}"
}
read -r -a missing <<< "$(absent "${pkgs[@]}")"
read -r -a missing_optional <<< "$(absent "${optional[@]}")"
[ ${#missing[@]} -eq 0 ] && [ ${#missing_optional[@]} -eq 0 ] && exit 0
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
if [ ${#missing[@]} -gt 0 ]; then
  echo "install_system_deps: installing ${missing[*]}"
  $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
if [ ${#missing_optional[@]} -gt 0 ]; then
  echo "install_system_deps: installing ${missing_optional[*]} (optional)"
  $sudo apt-get install -y -qq --no-install-recommends "${missing_optional[@]}" >/dev/null ||
    echo "install_system_deps: could not install ${missing_optional[*]}; the viewer's browser test will skip" >&2
fi
