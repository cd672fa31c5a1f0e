#!/usr/bin/env bash
# Download, on a machine with PyPI, the wheels that scripts/gpu_check.sh needs on a GPU machine that has
# Python 3.12 and CUDA torch but no network and no project dependencies (the lent ones here), into .whl/.
# Carry .whl with the working tree; gpu_check.sh installs it first.
#
# What fits: the NeRF benchmark and the recipe on SyntheticPoke (tensordict, torchrl, hydra, gymnasium, POT;
# about 45 MB). What does not: Genesis. genesis-world 1.4.5 alone is an 80 MB wheel and, with quadrants,
# open3d-cpu, pymeshlab and libigl, its stack is about 370 MB, while a lent machine takes 64 MiB a call. So on
# such a machine gpu_check.sh reports the Genesis parts as skipped; a GPU machine with network (or an image
# with genesis-world) runs them all after `pip install -e '.[genesis]'`.
#
#   bash scripts/gpu_wheels.sh        # then: du -sh .whl (must stay under 64 MiB with the working tree)
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qxF "/.whl/" .git/info/exclude 2>/dev/null || echo "/.whl/" >>.git/info/exclude
mkdir -p .whl
py="${PYTHON:-.venv/bin/python}"
platforms=()
for n in 17 27 28 31 34 35; do platforms+=(--platform "manylinux_2_${n}_x86_64"); done
"$py" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    "${platforms[@]}" --platform manylinux2014_x86_64 --platform any -d .whl \
    tensordict==0.15.7 torchrl==0.15.0 hoptorch pyvers orjson hydra-core==1.3.8 omegaconf==2.3.1 \
    gymnasium==1.4.0 farama-notifications POT==0.9.7.post1 2>&1 \
    | grep -v "is ignored" || true
# omegaconf pins antlr4-python3-runtime 4.9.*, published as a source archive only: build its (pure) wheel here
"$py" -m pip wheel -q --no-deps -w .whl antlr4-python3-runtime==4.9.3 2>&1 | grep -v "is ignored" || true
du -sh .whl
