#!/usr/bin/env bash
# The first checks to run on a GPU machine (none has run here yet), in one go, each part under its own time
# limit so that one slow part cannot eat the others:
#
#   1. the NeRF training step (benchmarks/nerf.py) on CUDA and on the same machine's CPU;
#   2. one env step of each Genesis task on gs.gpu and on gs.cpu (benchmarks/envs.py; one backend per process);
#   3. one round of the Pinch paper preset on CUDA (models and simulator), cut to fit: 8 random trajectories,
#      no MPC round, 2 test episodes; its stage wall times are printed from metrics.json.
#
# Parts 2 and 3 need Genesis. Where it is not installed they are reported as skipped (never silently) and part 3
# runs the same round on SyntheticPoke instead, which exercises the recipe's CUDA path without a simulator.
#
#   bash scripts/gpu_check.sh [OUT_DIR]          # default: results/gpu_check; PYTHON=... picks the interpreter
#   GPU_CHECK_DRY_RUN=1 bash scripts/gpu_check.sh  # on a CPU machine: every part on the CPU, small, to check
#                                                  # that the script itself runs (~10 min on 2 cores)
#   GPU_CHECK_PARTS="nerf round" bash scripts/gpu_check.sh   # only some of the parts (default: nerf envs round)
#
# Every part's output goes to OUT_DIR/<part>.log and a summary to OUT_DIR/summary.txt. On a GPU each part gets
# 2 min and the round 4 min, so the whole run ends within 12 min (8 where Genesis is missing).
set -u
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
out="${1:-results/gpu_check}"
mkdir -p "$out"
py="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
dry="${GPU_CHECK_DRY_RUN:-0}"
parts=" ${GPU_CHECK_PARTS:-nerf envs round} "
want() { [[ "$parts" == *" $1 "* ]]; }
summary="$out/summary.txt"
# A GPU machine without network (the lent ones here): the wheels scripts/gpu_wheels.sh put in .whl, then this
# project itself, into a folder of their own (the interpreter's site-packages may be read-only)
if ! "$py" -c "import tensordict, torchrl, hydra, ot" 2>/dev/null && ls .whl/*.whl >/dev/null 2>&1; then
    "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/gpu_site .whl/*.whl \
        || { echo "installing the carried wheels failed" >&2; exit 1; }
    export PYTHONPATH="/tmp/gpu_site${PYTHONPATH:+:$PYTHONPATH}"
fi
if ! "$py" -c "import deformnet_rl, deformnet_recipes" 2>/dev/null; then
    "$py" -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/gpu_site_project . \
        || { echo "installing deformnet-rl failed" >&2; exit 1; }
    export PYTHONPATH="/tmp/gpu_site_project${PYTHONPATH:+:$PYTHONPATH}"
fi
: >"$summary"
note() { echo "$*" | tee -a "$summary"; }

if [ "$dry" = 1 ]; then
    dev=cpu; nerf_args=(--repeats 1 --steps 1); env_args=(--tasks Poke --repeats 1); budget=600
else
    # at most 12 min in all (8 without Genesis), so that it fits one 10-minute call on a lent machine without it
    dev=cuda; nerf_args=(--repeats 2 --steps 3 --bf16); env_args=(--repeats 2); budget=120
    if ! "$py" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
        note "no CUDA device visible to torch ($py): nothing to check (GPU_CHECK_DRY_RUN=1 checks the script on a CPU)"
        exit 1
    fi
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$summary"
fi
note "torch $("$py" -c 'import torch; print(torch.__version__)'), device $dev, output in $out"

part() {  # part NAME SECONDS COMMAND...: run it under a time limit, log it, record how it ended
    local name=$1 limit=$2; shift 2
    local t0=$SECONDS
    timeout "$limit" "$@" >"$out/$name.log" 2>&1
    local rc=$?
    local how="ok"
    [ $rc -eq 124 ] && how="stopped at its ${limit} s limit"
    [ $rc -ne 0 ] && [ $rc -ne 124 ] && how="failed (exit $rc), see $out/$name.log"
    note "== $name: $how, $((SECONDS - t0)) s"
    grep -v -E "frontend_ir|^\s*$" "$out/$name.log" | tail -n "${TAIL:-12}" | tee -a "$summary"
}

# 1. NeRF step: the device, then the same machine's CPU (only ratios within one machine mean anything)
if want nerf; then
    part nerf_$dev "$budget" "$py" benchmarks/nerf.py --device $dev "${nerf_args[@]}"
    [ "$dev" = cuda ] && part nerf_cpu "$budget" "$py" benchmarks/nerf.py --device cpu --repeats 1 --steps 2
fi

has_genesis=0
"$py" -c "import genesis" 2>/dev/null && has_genesis=1
if [ $has_genesis = 1 ]; then
    # 2. one step per task on each Genesis backend, each in its own process
    want envs && part envs_$dev "$budget" "$py" benchmarks/envs.py --device $dev "${env_args[@]}"
    want envs && [ "$dev" = cuda ] && part envs_cpu "$budget" "$py" benchmarks/envs.py --device cpu --repeats 1
    task=pinch; preset=paper
else
    note "== envs: skipped, Genesis is not installed for $py (pip install -e '.[genesis]')"
    task=synthetic_poke; preset=paper
fi

# 3. one round of the paper preset, cut to fit the time (the dry run: SyntheticPoke at the cpu preset, a few
# updates; the paper's sizes take hours on a CPU)
trajectories=8; episodes=2; updates=()
# (one value per key: hydra rejects an override list that names a key twice)
[ "$dry" = 1 ] && { task=synthetic_poke; preset=cpu; trajectories=4; episodes=1
                    updates=(representation.updates=4 dynamics.updates=4); }
round=(task=$task preset=$preset device=$dev env.sim_device=$dev seed=0 logger.backend=csv
       collect.random_trajectories=$trajectories collect.rounds=0 evaluation.episodes=$episodes
       evaluation.video=false "${updates[@]}" output_dir="$out/round_${task}_${preset}")
want round && PYTHONUNBUFFERED=1 part "round_${task}_${preset}" $((budget * 2)) "$py" -m deformnet_recipes.cli train "${round[@]}"
stages="$out/round_${task}_${preset}/metrics.json"
if [ -f "$stages" ]; then
    "$py" - "$stages" <<'EOF' | tee -a "$summary"
import json, sys
m = json.load(open(sys.argv[1]))
t = m.get("stages", {}).get("seconds", {})
print("stage wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in t.items()) if t else "no stage times in metrics.json")
EOF
fi
note "summary: $summary"
