#!/usr/bin/env bash
# Stage verl 0.9.1 for the GPU machine, which reaches no package registry (docs/verl.md, GPU check).
#
# Run HERE (the CPU machine, which reaches PyPI), from the repo root, after
# bench/stage_vllm_wheels.sh (verl's rollout runs on that staged vLLM 0.26.0):
#     bash bench/stage_verl_wheels.sh
# It writes .whl/verl_parts/ (git-ignored): a tar of the wheels verl needs on top of the GPU
# image and the staged vLLM, in parts of one device call each, plus MANIFEST (part names, sha256
# of the whole tar). bench/gpu_check_verl.sh puts both back together there.
#
# What is staged, each at the version the engines venv is green with (constraints-engines.txt),
# without dependencies (pip cannot resolve torch's for this platform), so the list names every
# distribution verl's FIRE run imports that neither the image (IMAGE_HAS) nor the vLLM stage has:
# verl itself, TransferQueue (verl's v1 trainer) and tensordict, torchdata (verl's dataloader),
# datasets (RLHFDataset) and its dill/multiprocess, ray (verl's controller; its dashboard extras
# are left out: the check runs Ray headless), qwen-vl-utils and av (verl's vision path), codetiming.
# Not staged: verl's `vllm` extra pins vllm 0.24.0 with torch 2.11 and transformers 5.9, but verl
# 0.9.1 runs vLLM >= 0.18 (its check, verl/third_party/vllm), so the staged vLLM 0.26.0 (the
# release pinning the image's torch 2.11.0) serves; flash-attn (a 2.8.3 build for the image's
# CUDA and torch is not on PyPI as a wheel), so the check runs verl's sdpa path
# (bench/gpu_check_verl.overrides), the path the CPU tests run.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-/work/main/.venv/bin/python}
OUT=.whl/verl_parts
rm -rf .whl/stage "$OUT" && mkdir -p .whl/stage/wheels "$OUT"
source bench/staging.sh

pin() { grep -iE "^${1//[-_.]/[-_.]}==" constraints-engines.txt || { echo "no pin for $1 in constraints-engines.txt" >&2; exit 1; }; }
STAGED=(verl TransferQueue tensordict pyvers orjson importlib-metadata lazy-importer torchdata datasets dill multiprocess ray
        qwen-vl-utils av codetiming)
mapfile -t WANT < <(for name in "${STAGED[@]}"; do pin "$name"; done)
"$PY" -m pip download -q "${PLATFORM[@]}" --no-deps -d .whl/stage/wheels "${WANT[@]}"
drop_image_wheels .whl/stage/wheels
# verl 0.9.1 declares transformers>=5.5.3,<5.11 (not 5.6.0); the image has 5.17. Staged on top: the
# engines venv's transformers 5.10.4 with its tokenizers and huggingface-hub, which shadow the
# image's in the check's own site dir only (pure Python but tokenizers, which needs no torch), so
# verl runs inside its declared range; vLLM 0.26 accepts it (>=5.5.3).
SHADOW=(transformers tokenizers huggingface-hub)
mapfile -t SHADOWED < <(for name in "${SHADOW[@]}"; do pin "$name"; done)
"$PY" -m pip download -q "${PLATFORM[@]}" --no-deps -d .whl/stage/wheels "${SHADOWED[@]}"
du -h .whl/stage/wheels/*.whl
# Every requirement of a staged wheel must be in the image, in this stage or in the vLLM stage
# (its requirement list and no-deps pins), or be one verl's FIRE run never imports (ABSENT).
ABSENT="wandb pylatexenc mathruler torchcodec nvtx mbridge pre-commit py-spy pytest-asyncio pytest-rerunfailures
        pybind11 tensorboard"
[[ -f bench/staged/vllm.txt ]] || { echo "bench/staged/vllm.txt missing: run bench/stage_vllm_wheels.sh first" >&2; exit 1; }
check_requirements .whl/stage/wheels "$ABSENT" bench/staged/vllm.txt
staged_list .whl/stage/wheels bench/staged/verl.txt
pack_parts .whl/stage "$OUT" verl_wheels bench/gpu_check_verl.sh
echo "with the vLLM parts staged the same way; then: carry [\"$OUT/MANIFEST\", \".whl/vllm_parts/MANIFEST\"]  command: bash bench/gpu_check_verl.sh run"
