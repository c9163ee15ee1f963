#!/usr/bin/env bash
# GPU check of FIRE-VLA in verl 0.9.1 (docs/verl.md, "GPU check"): 2 steps of the documented
# main_ppo command on one GPU, the tiny model and the synthetic parquet; passes when verl's
# metrics show routed answer tokens in the PSD term (actor/fire_psd_tokens > 0) in a step.
#
#   bash bench/gpu_check_verl.sh        (from the repo root, on the GPU machine; < 10 min)
#
# Needs verl 0.9.1 with its vLLM extra (vllm, TransferQueue, qwen_vl_utils) importable by $PY;
# where pip reaches a registry: pip install 'verl[vllm]==0.9.1'. Writes to ${OUT:-/tmp}/gpu_check_verl.
# One GPU holds both of FIRE's pools (trainer + teacher, which verl keeps apart): Ray is started
# with two GPUs that are both device 0 (CUDA_VISIBLE_DEVICES=0,0), so each pool's workers see it.
# Not run yet (no GPU in the session that wrote it): bench/gpu_check_verl.overrides passes verl's
# config checks on CPU, the Ray and vLLM parts are unproven.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
WORK=${OUT:-/tmp}/gpu_check_verl
mkdir -p "$WORK"
exec > >(tee "$WORK/run.log") 2>&1
start=$(date +%s)
fail() { echo "FAIL $*"; ray stop --force >/dev/null 2>&1; exit 1; }

nvidia-smi -L || fail "gpu: nvidia-smi found no GPU"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 VLLM_NO_USAGE_STATS=1 DO_NOT_TRACK=1 PYTHONUNBUFFERED=1
"$PY" -c "import verl, vllm, transfer_queue, qwen_vl_utils; print('INFO verl', verl.__version__, 'vllm', vllm.__version__)" \
    || fail "import: verl 0.9.1 with vllm, TransferQueue and qwen_vl_utils must import (pip install 'verl[vllm]==0.9.1')"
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
ray stop --force >/dev/null 2>&1
# verl's file logger runs in the TaskRunner, a Ray worker: it sees the environment of the node that
# `ray start` made, not main_ppo's, so the logger path goes to `ray start`.
VERL_FILE_LOGGER_PATH=$metrics CUDA_VISIBLE_DEVICES=0,0 ray start --head --num-gpus=2 --num-cpus="$(nproc)" \
    --disable-usage-stats >/dev/null || fail "ray: could not start a head node with 2 GPU slots on device 0"
t0=$(date +%s)
mapfile -t overrides < <(grep -v '^\s*#' bench/gpu_check_verl.overrides | grep -v '^\s*$')
# one device call runs at most 600 s: prep and Ray's start take about a minute
VERL_FILE_LOGGER_PATH=$metrics timeout 480 "$PY" -m verl.trainer.main_ppo --config-path="$PWD/conf/verl" \
    --config-name=fire_vla data.train_files="$WORK/prep/parquet/train.parquet" \
    data.val_files="$WORK/prep/parquet/val.parquet" actor_rollout_ref.model.path="$WORK/prep/model" \
    trainer.default_local_dir="$WORK/ckpt" "${overrides[@]}"
rc=$?
echo "TIME main_ppo $(( $(date +%s) - t0 ))"
ray stop --force >/dev/null 2>&1
(( rc == 124 )) && fail "main_ppo: timed out after 480 s"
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
