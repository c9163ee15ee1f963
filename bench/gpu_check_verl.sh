#!/usr/bin/env bash
# GPU check of FIRE-VLA in verl 0.9.1 (docs/verl.md, "GPU check"): 2 steps of the documented
# main_ppo command on one GPU, the tiny model and the synthetic parquet; passes when verl's own
# hf_processor reads the model dir as a Qwen2_5_VLProcessor and verl's metrics show routed answer
# tokens in the PSD term (actor/fire_psd_tokens > 0) in a step of that image batch.
#
#   bash bench/gpu_check_verl.sh stage   keep the carried .whl/{vllm,verl}_parts/part_* in /tmp
#   bash bench/gpu_check_verl.sh run     install what is missing, then the check (< 10 min)
#
# The GPU machine reaches no package registry: verl and vLLM come as wheels staged here by
# bench/stage_vllm_wheels.sh and bench/stage_verl_wheels.sh, one `stage` call per part
# (bench/staged_install.sh), then `run` with both MANIFESTs. Where `import verl, vllm` already
# works, `run` alone is enough. Writes to ${OUT:-/tmp}/gpu_check_verl.
# One GPU holds both of FIRE's pools (trainer + teacher, which verl keeps apart): Ray is started
# with two GPUs that are both device 0 (CUDA_VISIBLE_DEVICES=0,0), so each pool's workers see it.
# Not run yet (no GPU lent so far); on CPU the same main_ppo command runs one step in
# tests/hosts/test_verl_fit.py, and bench/gpu_check_verl.overrides passes verl's config checks.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
SITE=/tmp/verl_site
WORK=${OUT:-/tmp}/gpu_check_verl
mode=${1:-run}
source bench/staged_install.sh
if [[ $mode == stage ]]; then
    stage_part vllm
    stage_part verl
    exit 0
fi
[[ $mode == run ]] || { echo "usage: $0 stage|run"; exit 2; }
mkdir -p "$WORK"
exec > >(tee "$WORK/run.log") 2>&1
start=$(date +%s)
fail() { echo "FAIL $*"; "$PY" -m ray.scripts.scripts stop --force >/dev/null 2>&1; exit 1; }

nvidia-smi -L || fail "gpu: nvidia-smi found no GPU"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 VLLM_NO_USAGE_STATS=1 DO_NOT_TRACK=1 PYTHONUNBUFFERED=1
export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
"$PY" -c "import vllm" 2>/dev/null || install_staged vllm "$SITE" || exit 1
"$PY" -c "import verl, transfer_queue" 2>/dev/null || install_staged verl "$SITE" || exit 1
"$PY" -c "import verl, vllm, transfer_queue, qwen_vl_utils; print('INFO verl', verl.__version__, 'vllm', vllm.__version__)" \
    || fail "import: verl 0.9.1 with vllm, TransferQueue and qwen_vl_utils must import (the missing module is named above)"
# verl finds FIRE through the package's entry points, so the package must be installed
"$PY" -c "from importlib.metadata import entry_points as e; assert 'fire_vla_host' in {p.name for p in e(group='verl.plugins')}" 2>/dev/null \
    || "$PY" -m pip install -q --no-deps --no-build-isolation -e . || fail "install: pip install -e . (no deps)"

t0=$(date +%s)
prep=$("$PY" bench/gpu_check_verl_prep.py --out "$WORK/prep" --device cuda | tail -1) || fail "prep: dataset/model"
echo "INFO prep $prep"
echo "TIME prep $(( $(date +%s) - t0 ))"
# verl treats the model as vision-language only when its own processor loader finds the stock class
"$PY" -c "import sys; from verl.utils import hf_processor; from transformers import Qwen2_5_VLProcessor
p = hf_processor(sys.argv[1]); assert type(p) is Qwen2_5_VLProcessor, type(p); print('PASS hf_processor', type(p).__name__)" \
    "$WORK/prep/model" || fail "processor: verl's hf_processor did not load a Qwen2_5_VLProcessor from the model dir"

metrics=$WORK/metrics.jsonl
rm -f "$metrics"
"$PY" -m ray.scripts.scripts stop --force >/dev/null 2>&1
# verl's file logger runs in the TaskRunner, a Ray worker: it sees the environment of the node that
# `ray start` made, not main_ppo's, so the logger path goes to `ray start`.
VERL_FILE_LOGGER_PATH=$metrics CUDA_VISIBLE_DEVICES=0,0 "$PY" -m ray.scripts.scripts start --head --num-gpus=2 --num-cpus="$(nproc)" \
    --disable-usage-stats >/dev/null || fail "ray: could not start a head node with 2 GPU slots on device 0"
t0=$(date +%s)
mapfile -t overrides < <(grep -v '^\s*#' bench/gpu_check_verl.overrides | grep -v '^\s*$')
# one device call runs at most 600 s: the installs, prep and Ray's start take up to 3 minutes
VERL_FILE_LOGGER_PATH=$metrics timeout 420 "$PY" -m verl.trainer.main_ppo --config-path="$PWD/conf/verl" \
    --config-name=fire_vla data.train_files="$WORK/prep/parquet/train.parquet" \
    data.val_files="$WORK/prep/parquet/val.parquet" actor_rollout_ref.model.path="$WORK/prep/model" \
    trainer.default_local_dir="$WORK/ckpt" "${overrides[@]}"
rc=$?
echo "TIME main_ppo $(( $(date +%s) - t0 ))"
"$PY" -m ray.scripts.scripts stop --force >/dev/null 2>&1
(( rc == 124 )) && fail "main_ppo: timed out after 420 s"
(( rc == 0 )) || fail "main_ppo: exit $rc (the error is above)"

"$PY" - "$metrics" <<'PYEOF' || fail "metrics: no step with actor/fire_psd_tokens > 0"
import json, sys
steps = [json.loads(line) for line in open(sys.argv[1])]
for row in steps:
    data = row["data"]
    print(f"INFO step {row['step']}: fire/psd_tokens={data.get('fire/psd_tokens')} "
          f"actor/fire_psd_tokens={data.get('actor/fire_psd_tokens')} actor/fire_psd_loss={data.get('actor/fire_psd_loss')} "
          f"fire/routed_fraction={data.get('fire/routed_fraction')}")
assert len(steps) == 2, f"{len(steps)} logged steps, want 2"
assert any((row["data"].get("actor/fire_psd_tokens") or 0) > 0 for row in steps)
PYEOF
echo "TIME total $(( $(date +%s) - start ))"
echo "PASS gpu_check_verl"
