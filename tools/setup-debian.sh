#!/usr/bin/env bash
# Installs the Debian packages voxmix needs to build and to run on Vulkan, if missing:
# the Vulkan loader, Mesa's lavapipe (a software Vulkan device, so everything works without
# a GPU), the Khronos validation layer, and Debian's static shaderc/glslang/SPIRV-Tools that
# tools/build.rs links, and for the explorer's tests an X server (Xvfb), xdotool and the X
# libraries winit loads at run time, and Open MPI with libclang for the `mpi` feature's
# distributed runs and their tests (docs/distributed.md). Idempotent: does nothing when everything is present.
set -euo pipefail
PKGS=(mesa-vulkan-drivers libvulkan1 libvulkan-dev vulkan-validationlayers vulkan-tools
      libshaderc-dev glslang-dev glslang-tools spirv-tools pkg-config
      xvfb xdotool libx11-6 libxcursor1 libxi6 libxrandr2 libxkbcommon-x11-0
      openmpi-bin libopenmpi-dev libclang-dev)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "voxmix setup: installing ${missing[*]}" >&2
  SUDO=""
  if [[ $(id -u) -ne 0 ]]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "voxmix setup: cargo not found; install Rust (https://rustup.rs) and re-run" >&2
  exit 1
fi
