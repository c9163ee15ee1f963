#!/usr/bin/env bash
# Stage vLLM 0.26.0 for the GPU machine, which reaches no package registry (docs/vllm.md).
#
# Run HERE (the CPU machine, which reaches PyPI), from the repo root:
#     bash bench/stage_vllm_wheels.sh
# It writes .whl/vllm_parts/ (git-ignored): a tar of the wheels the GPU
# image lacks, cut into parts small enough for one device call each (a call carries <= 64 MiB),
# plus MANIFEST (part names, sha256 of the whole tar). bench/gpu_check_vllm.sh puts it back
# together there.
#
# What is staged: vllm==0.26.0 (the release that pins torch 2.11.0, the image's torch) with
# --no-deps, minus two optional kernel libraries it imports inside try/except: the FlashAttention-2
# build (Hopper uses the FA3 one) and the MoE kernels (Qwen2.5-VL is dense). That takes the wheel
# from 290 to about 120 MiB. Then the pure-Python/small dependencies an offline `vllm.LLM` needs,
# resolved by pip, less every distribution the GPU image already has (its list, read 2026-11-17,
# is IMAGE_HAS in bench/staging.sh: shadowing numpy or pillow there could break torch). Heavy optional kernel
# packages (flashinfer, tilelang, cutlass-dsl, ...) and the server-only ones are left out; vLLM
# falls back to its own kernels without them.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-/work/main/.venv/bin/python}
OUT=.whl/vllm_parts
PART_MB=${PART_MB:-56}
rm -rf .whl/stage "$OUT" && mkdir -p .whl/stage/wheels "$OUT"

source bench/staging.sh

# vLLM 0.26.0's own requirements that an offline LLM and verl's vLLM HTTP server import (its
# METADATA, less torch* and the heavy optional kernel packages; uvicorn, from its fastapi[standard],
# serves verl's server, model-hosting-container-standards and OpenTelemetry are imported by vLLM's
# app and tracing).
cat > .whl/stage/requirements.txt <<'EOF'
cachetools
blake3
fastapi<0.137.0,>=0.133.0
starlette>=1.0.1
openai>=2.0.0
pydantic>=2.12.0
prometheus-fastapi-instrumentator>=8.0.0
lm-format-enforcer==0.11.3
llguidance<1.8.0,>=1.7.0
outlines_core==0.2.14
lark==1.2.2
partial-json-parser
jsonschema>=4.23.0
pyzmq>=25.0.0
msgspec
mistral_common[image]>=1.11.5
watchfiles
python-json-logger
pybase64
cbor2
ijson
setproctitle
openai-harmony>=0.0.3
depyf==0.20.0
uvicorn
model-hosting-container-standards<1.0.0,>=0.1.14
opentelemetry-sdk>=1.27.0
opentelemetry-api>=1.27.0
opentelemetry-exporter-otlp>=1.27.0
opentelemetry-semantic-conventions-ai>=0.4.1
EOF
# Pinned by vLLM but depending on torch (whose resolution pip cannot finish for this platform):
# fetched without their dependencies; theirs besides torch/transformers are in the list above.
# xgrammar: imported by vLLM's parsers on the server's import path; 0.2.6 is the newest that takes
# the apache-tvm-ffi vLLM pins (0.2.8 wants >= 0.1.11).
NO_DEPS=("vllm==0.26.0" "compressed-tensors==0.17.0" "loguru" "xgrammar==0.2.6" "apache-tvm-ffi==0.1.10")
# Requirements of staged wheels left out on purpose: the optional GPU kernel packages vLLM imports
# inside try/except (flashinfer, tilelang, cutlass-dsl, quack, tokenspeed-mla, humming,
# cudnn-frontend, fastsafetensors, nvtx), its video decoders (torchcodec, PyNvVideoCodec: images
# only here), and the API-server extras for Anthropic's API and MCP tools. What verl's FIRE run
# imports is checked against the stage by tests/hosts/test_staged_install.py.
ABSENT="flashinfer-python tilelang nvidia-cutlass-dsl quack-kernels tokenspeed-mla humming-kernels
        nvidia-cudnn-frontend fastsafetensors nvtx torchcodec PyNvVideoCodec anthropic mcp"

"$PY" -m pip download -q "${PLATFORM[@]}" -d .whl/stage/wheels -r .whl/stage/requirements.txt
"$PY" -m pip download -q "${PLATFORM[@]}" --no-deps -d .whl/stage/wheels "${NO_DEPS[@]}"
# The recipe's config (hydra-core, omegaconf); hydra's antlr4 runtime exists only as an sdist,
# so it is built into a (pure-Python) wheel here.
"$PY" -m pip download -q "${PLATFORM[@]}" --no-deps -d .whl/stage/wheels "hydra-core==1.3.*" "omegaconf==2.3.*"
"$PY" -m pip wheel -q --no-deps -w .whl/stage/wheels "antlr4-python3-runtime==4.9.3"

drop_image_wheels .whl/stage/wheels
check_requirements .whl/stage/wheels "$ABSENT"
"$PY" - <<'EOF'
import zipfile
from pathlib import Path

wheels = Path(".whl/stage/wheels")
# vLLM minus the optional FA2 and MoE kernels (imported in try/except): a valid wheel, RECORD fixed
DROP = ("vllm/vllm_flash_attn/_vllm_fa2_C.abi3.so", "vllm/_moe_C_stable_libtorch.abi3.so")
(src,) = wheels.glob("vllm-0.26.0-*.whl")
tmp = src.with_suffix(".tmp")
with zipfile.ZipFile(src) as zin, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
    for info in zin.infolist():
        if info.filename in DROP:
            continue
        data = zin.read(info)
        if info.filename.endswith(".dist-info/RECORD"):
            data = b"".join(l for l in data.splitlines(True) if not l.decode().split(",")[0] in DROP)
        zout.writestr(info, data)
tmp.replace(src)            # same name: pip reads the tags from it
for whl in sorted(wheels.glob("*.whl")):
    print(f"{whl.stat().st_size / 2**20:8.1f} MiB  {whl.name}")
EOF

staged_list .whl/stage/wheels bench/staged/vllm.txt
pack_parts .whl/stage "$OUT" vllm_wheels bench/gpu_check_vllm.sh
echo "then: carry [\"$OUT/MANIFEST\"]  command: bash bench/gpu_check_vllm.sh run"
