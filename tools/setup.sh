#!/usr/bin/env bash
# Installs, with apt only, what volpaint's build and tests need on a fresh
# Debian 12 machine. Idempotent: when everything is present it does nothing
# but check (well under a second).
set -euo pipefail

PKGS=(
  # Vulkan loader + headers, lavapipe (Mesa's CPU driver), tools, validation
  libvulkan1 libvulkan-dev mesa-vulkan-drivers vulkan-tools vulkan-validationlayers
  # shaderc/glslang/SPIRV-Tools static archives for build.rs (no C++ build from source)
  glslc libshaderc-dev glslang-dev spirv-tools
  # headless display for the viewer tests, and winit's X11 runtime libraries
  xvfb libx11-6 libxcursor1 libxrandr2 libxi6 libxkbcommon-x11-0 libxkbcommon0
  pkg-config cmake
)

missing=()
for p in "${PKGS[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -gt 0 ]; then
  echo "setup.sh: installing ${missing[*]}" >&2
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# A private runtime dir silences the Vulkan loader's warnings under Xvfb.
mkdir -p /tmp/volpaint-xdg && chmod 700 /tmp/volpaint-xdg
echo "setup.sh: system packages ready" >&2
