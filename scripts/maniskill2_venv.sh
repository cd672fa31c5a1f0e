#!/usr/bin/env bash
# Set up the optional ManiSkill2 backend (deformnet_envs.backends.maniskill2) on a machine without a GPU:
#
#   bash scripts/maniskill2_venv.sh            # from the repository root (or anywhere: it cds there)
#
# Idempotent: every step checks first and does only what is missing. The README's ordinary setup does
# not need any of this. Steps:
#   1. apt (root or sudo; APT=0 skips it): libvulkan1, libvulkan-dev (the layer's headers), g++,
#      python3-venv and, from
#      Debian's bookworm-backports suite (added to /etc/apt/sources.list.d when missing), Mesa >= 25's
#      mesa-vulkan-drivers (lavapipe, software Vulkan; only 25.0.7 was tried with this setup; Debian 12's own 22.3 was reported insufficient, not re-tested). Note:
#      pulling Mesa from backports also upgrades the machine's OpenGL Mesa libraries (libgl1-mesa-dri,
#      libegl-mesa0, libglx-mesa0, libosmesa6, libgbm1, libdrm*) to the same 25.x.
#   2. .venv-maniskill2 (CPython 3.11; sapien 2.2.2 has no wheels past 3.11), in this order:
#      torch==2.13.0 first and pinned (a CPU wheel; an unpinned torch pulls a multi-GB CUDA build); then
#      numpy<1.24, setuptools<70, sapien==2.2.2, mani-skill2==0.5.3, gymnasium==0.29.1 (mani-skill2 0.5.3
#      predates gymnasium 1.0), h5py, scipy, pytest; then torchrl==0.15.0 and tensordict==0.15.7 with
#      --no-deps (with their deps resolved, pip trades torch 2.13.0 for torch 2.12.1+cu130, because torch
#      2.13.0 declares setuptools>=77.0.3 against setuptools<70; at run time they work with numpy 1.23.5),
#      plus their small deps pyvers, hoptorch, cloudpickle, packaging; then this project with --no-deps
#      (its own deps would pull numpy 2); then the recipe's packages (hydra-core, omegaconf, tqdm,
#      matplotlib, POT, open3d-cpu) under a constraints file that holds torch and numpy where they are.
#   3. the Vulkan layer VK_LAYER_DEFORMNET_hide_semaphore_fd (scripts/vk_hide_semaphore_fd/), built with
#      gcc into .venv-maniskill2/vk_layer/: SAPIEN 2.2.2 asks vkCreateDevice for
#      VK_KHR_external_semaphore_fd, which lavapipe lacks; the layer drops it. The backend enables it
#      (VK_LAYER_PATH, VK_INSTANCE_LAYERS) on its CPU path.
#   4. warp_maniskill's warp.so built for the CPU (g++ only; deformnet_envs.backends.maniskill2_cpu).
#   5. self-check: the versions, missing_requirements() of the CPU path, then one real Pinch step.
# Pip reports "torch 2.13.0+cpu requires setuptools>=77.0.3" as a conflict: harmless at run time (only
# torch.utils.cpp_extension uses setuptools).
#
# Variables: PYTHON (python3.11), VENV (.venv-maniskill2), TORCH_SPEC (torch==2.13.0), APT (1: run the apt
# step when something is missing; 0: skip it), CHECK (1: run the self-check's Pinch step; 0: skip it).
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
VENV=${VENV:-.venv-maniskill2}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
START=$(date +%s)
say() { echo "[maniskill2_venv] $*"; }

# -- 1. system packages ----------------------------------------------------------------------------------
lavapipe_ok() {
  # Mesa >= 25's lavapipe (the version measured to work), the loader and headers, the compilers, and
  # ensurepip for "python -m venv" (Debian's python3-venv).
  "$PYTHON" -c 'import ensurepip' 2>/dev/null || return 1
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 25 && dpkg -s libvulkan1 >/dev/null 2>&1 \
    && [ -f /usr/include/vulkan/vk_layer.h ] && command -v gcc >/dev/null && command -v g++ >/dev/null
}
if [ "${APT:-1}" = 1 ] && ! lavapipe_ok; then
  SUDO=$([ "$(id -u)" = 0 ] || echo sudo)
  . /etc/os-release
  if [ "${VERSION_CODENAME:-}" != bookworm ]; then
    say "this step knows Debian 12 (bookworm) only, found ${PRETTY_NAME:-unknown}: install libvulkan1, libvulkan-dev," \
        "g++ and Mesa >= 25's lavapipe (mesa-vulkan-drivers) yourself, then rerun with APT=0" >&2
    exit 1
  fi
  if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
    say "adding the bookworm-backports suite"
    echo 'deb http://deb.debian.org/debian bookworm-backports main' | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
  fi
  say "apt: libvulkan1 libvulkan-dev g++ gcc python3-venv, mesa-vulkan-drivers from bookworm-backports"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q libvulkan1 libvulkan-dev gcc g++ python3-venv
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers
fi
lavapipe_ok || { say "missing: Mesa >= 25 lavapipe, libvulkan1, libvulkan-dev, gcc, g++ or $PYTHON's ensurepip (python3-venv); rerun with APT=1" >&2; exit 1; }

# -- 2. the venv ---------------------------------------------------------------------------------------------
"$PYTHON" -c 'import sys; assert sys.version_info[:2] <= (3, 11), f"sapien 2.2.2 has wheels for CPython <= 3.11, got {sys.version}"'
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
PY="$VENV/bin/python"
PIP=("$PY" -m pip --disable-pip-version-check)
have() { "$PY" - "$@" <<'EOF'
import importlib.metadata as md, sys
for spec in sys.argv[1:]:
    name, _, want = spec.partition("==")
    try:
        got = md.version(name)
    except md.PackageNotFoundError:
        sys.exit(1)
    if want and got.split("+")[0] != want:
        sys.exit(1)
EOF
}
if ! have "${TORCH_SPEC}"; then "${PIP[@]}" install -q "$TORCH_SPEC"; fi
if ! have sapien==2.2.2 mani-skill2==0.5.3 gymnasium==0.29.1 h5py scipy pytest \
    || ! "$PY" -c 'import numpy, setuptools, sys; sys.exit(not (tuple(map(int, numpy.__version__.split(".")[:2])) < (1, 24) and int(setuptools.__version__.split(".")[0]) < 70))'; then
  "${PIP[@]}" install -q "numpy<1.24" "setuptools<70" "sapien==2.2.2" "mani-skill2==0.5.3" "gymnasium==0.29.1" \
    h5py scipy pytest
fi
if ! have torchrl==0.15.0 tensordict==0.15.7 pyvers hoptorch cloudpickle packaging; then
  "${PIP[@]}" install -q --no-deps "torchrl==0.15.0" "tensordict==0.15.7" "pyvers>=0.2.3,<0.3" "hoptorch>=0.1.4" \
    cloudpickle packaging
fi
# The recipe's own packages (deformnet-rl train ... env.backend=maniskill2), held to this torch and numpy by
# a constraints file: hydra-core, omegaconf, tqdm, matplotlib, POT, open3d-cpu (the clouds' farthest-point
# sampling). wandb is left out: use logger.backend=csv.
if ! have hydra-core omegaconf tqdm matplotlib POT open3d-cpu; then
  CONSTRAINTS=$(mktemp)
  "$PY" -c 'import numpy, torch; print(f"torch=={torch.__version__.split(chr(43))[0]}\nnumpy=={numpy.__version__}")' > "$CONSTRAINTS"
  "${PIP[@]}" install -q -c "$CONSTRAINTS" hydra-core omegaconf tqdm matplotlib POT open3d-cpu
  rm -f "$CONSTRAINTS"
fi
if ! "$PY" -c 'import deformnet_envs, deformnet_rl' 2>/dev/null; then "${PIP[@]}" install -q --no-deps -e .; fi
# Nothing above may have moved torch off the CPU wheel.
have "${TORCH_SPEC}" || { say "torch is not ${TORCH_SPEC} any more: $("$PY" -c 'import torch; print(torch.__version__)')" >&2; exit 1; }

# -- 3. the Vulkan layer -------------------------------------------------------------------------------------
LAYER_SRC=scripts/vk_hide_semaphore_fd
LAYER_DIR="$VENV/vk_layer"
LAYER_SO="$LAYER_DIR/libVkLayer_DEFORMNET_hide_semaphore_fd.so"
mkdir -p "$LAYER_DIR"
if [ ! -f "$LAYER_SO" ] || [ "$LAYER_SRC/vk_hide_semaphore_fd.c" -nt "$LAYER_SO" ]; then
  say "building the Vulkan layer"
  gcc -shared -fPIC -O2 -Wall -Werror -o "$LAYER_SO" "$LAYER_SRC/vk_hide_semaphore_fd.c"
fi
cp "$LAYER_SRC/VkLayer_DEFORMNET_hide_semaphore_fd.json" "$LAYER_DIR/"

# -- 4. warp_maniskill's CPU warp.so -------------------------------------------------------------------------
"$PY" -W ignore -c 'from deformnet_envs.backends.maniskill2_cpu import build_cpu_warp; print("[maniskill2_venv] warp.so:", build_cpu_warp())'

# -- 5. self-check -----------------------------------------------------------------------------------------
"$PY" -W ignore - <<'EOF'
import importlib.metadata as md
for dist in ("torch", "numpy", "setuptools", "sapien", "mani-skill2", "gymnasium", "torchrl", "tensordict", "h5py"):
    print(f"[maniskill2_venv] {dist}=={md.version(dist)}")
import numpy as np, torch
assert torch.from_numpy(np.arange(3.0)).sum().item() == 3.0
from deformnet_envs.backends.maniskill2 import missing_requirements
missing = missing_requirements(device="cpu")
if missing:
    raise SystemExit("[maniskill2_venv] ManiSkill2 backend (cpu) missing: " + "; ".join(r.detail for r in missing))
print("[maniskill2_venv] requirements of the CPU path: all found")
EOF
if [ "${CHECK:-1}" = 1 ]; then
  say "self-check: two real Pinch steps (a first run compiles warp's CPU kernels in the first step)"
  "$PY" -W ignore -m deformnet_envs.maniskill2_check --tasks Pinch --steps 2 --views 2 --resolution 64 \
    > "$VENV/self_check.json"
  "$PY" - "$VENV/self_check.json" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))[0]
assert r["finite"] and not r["crashed"], r
d = r["fused_to_particles"]["mean_mm"]
steps = ", ".join(f"{t:.2f}" for t in r["step_s"])
print(f"[maniskill2_venv] Pinch steps: {steps} s; fused points to the nearest particle: {d:.1f} mm (mean)")
EOF
fi
say "ready in $(( $(date +%s) - START )) s: $VENV"
