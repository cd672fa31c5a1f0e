#!/usr/bin/env bash
# Create .venv-maniskill2: the separate venv of the optional ManiSkill2 backend (deformnet_envs.backends.maniskill2).
#
#   bash scripts/maniskill2_venv.sh            # from the repository root (or anywhere: it cds there)
#
# Why a venv of its own: mani-skill2 0.5.3 pins numpy<1.24 and sapien==2.2.2, whose wheels exist for
# CPython <= 3.11 only, while the main venv runs numpy 2.x. What was measured when this was written:
#   * torch==2.13.0 (CPU wheel) imports and exchanges arrays with numpy 1.23.5 (torch.from_numpy, .numpy());
#     it declares setuptools>=77.0.3, which pip reports as a conflict with setuptools<70: harmless at run
#     time (only torch.utils.cpp_extension uses setuptools);
#   * mani-skill2 0.5.3 accepts any gymnasium>=0.28.1; it predates gymnasium 1.0, so 0.29.1 is pinned
#     (deformnet-rl itself asks gymnasium>=1.0, hence --no-deps below; the backend uses no 1.x API);
#   * sapien needs the Vulkan loader (Debian: libvulkan1) and a Vulkan device: Mesa's CPU driver
#     (lavapipe) is refused ("Cannot find a suitable rendering device"), so rendering needs a GPU;
#   * the MPM runs only on CUDA, and its warp fork compiles itself with nvcc <= 12 on first use.
# python -c 'from deformnet_envs.backends.maniskill2 import missing_requirements; print(missing_requirements())'
# (inside this venv) lists what the machine still lacks.
#
# Variables: PYTHON (python3.11), VENV (.venv-maniskill2), TORCH_SPEC (torch==2.13.0: always pinned; point
# pip at a CPU wheel index, e.g. PIP_EXTRA_INDEX_URL, where the plain index serves a CUDA build),
# APT=1 to apt-get install libvulkan1 as well.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
VENV=${VENV:-.venv-maniskill2}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}

if [ "${APT:-0}" = 1 ]; then
  SUDO=$([ "$(id -u)" = 0 ] || echo sudo)
  $SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q libvulkan1
fi

"$PYTHON" -c 'import sys; assert sys.version_info[:2] <= (3, 11), f"sapien 2.2.2 has wheels for CPython <= 3.11, got {sys.version}"'
"$PYTHON" -m venv "$VENV"
PIP="$VENV/bin/pip"
# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
"$PIP" install -q "$TORCH_SPEC"
"$PIP" install -q "numpy<1.24" "setuptools<70" "sapien==2.2.2" "mani-skill2==0.5.3" "gymnasium==0.29.1" \
  h5py scipy pytest
# This project without its dependencies (they would pull numpy 2 and torchrl); the backend needs only
# numpy, scipy, h5py, gymnasium and torch (deformnet_rl.cameras).
"$PIP" install -q --no-deps -e .

"$VENV/bin/python" - <<'EOF'
import importlib.metadata as md
for dist in ("torch", "numpy", "setuptools", "sapien", "mani-skill2", "gymnasium", "h5py"):
    print(f"{dist}=={md.version(dist)}")
import numpy as np, torch
assert torch.from_numpy(np.arange(3.0)).sum().item() == 3.0
from deformnet_envs.backends.maniskill2 import missing_requirements
missing = missing_requirements()
print("ManiSkill2 backend:", "ready" if not missing else "missing: " + "; ".join(r.detail for r in missing))
EOF
