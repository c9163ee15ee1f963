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
du -h .whl/stage/wheels/*.whl
# Every requirement of a staged wheel must be in the image, in this stage or in the vLLM stage
# (its requirement list and no-deps pins), or be one verl's FIRE run never imports (ABSENT).
ABSENT="wandb pylatexenc mathruler torchcodec nvtx mbridge pre-commit py-spy pytest-asyncio pytest-rerunfailures
        pybind11 tensorboard"
"$PY" - .whl/stage/wheels "$IMAGE_HAS $ABSENT" bench/stage_vllm_wheels.sh <<'PYEOF'
import re, sys, zipfile
from pathlib import Path

from packaging.requirements import Requirement

norm = lambda name: re.sub(r"[-_.]+", "-", name).lower()  # noqa: E731
env = {"python_version": "3.12", "python_full_version": "3.12.0", "sys_platform": "linux", "platform_system": "Linux",
       "platform_machine": "x86_64", "implementation_name": "cpython", "os_name": "posix", "extra": ""}
text = Path(sys.argv[3]).read_text()
vllm_stage = re.findall(r"^([A-Za-z0-9_.-]+)", text.split("<<'EOF'", 1)[1].split("\nEOF", 1)[0], re.M)
vllm_stage += re.findall(r'"([A-Za-z0-9_.-]+)==', text)
have = {norm(n) for n in sys.argv[2].split() + vllm_stage + ["vllm", "hydra-core", "omegaconf", "antlr4-python3-runtime"]}
wheels = sorted(Path(sys.argv[1]).glob("*.whl"))
staged = {norm(w.name.split("-")[0]) for w in wheels}
missing = {}
for whl in wheels:
    with zipfile.ZipFile(whl) as z:
        meta = z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))).decode()
    for line in re.findall(r"^Requires-Dist: (.+)$", meta, re.M):
        req = Requirement(line)
        if (req.marker is None or req.marker.evaluate(env)) and norm(req.name) not in have | staged:
            missing.setdefault(norm(req.name), []).append(whl.name.split("-")[0])
if missing:
    sys.exit("requirements staged nowhere: " + "; ".join(f"{k} (of {', '.join(v)})" for k, v in sorted(missing.items())))
print(f"requirements: every one of the {len(wheels)} staged wheels' is in the image, this stage or the vLLM stage")
PYEOF
pack_parts .whl/stage "$OUT" verl_wheels bench/gpu_check_verl.sh
echo "with the vLLM parts staged the same way; then: carry [\"$OUT/MANIFEST\", \".whl/vllm_parts/MANIFEST\"]  command: bash bench/gpu_check_verl.sh run"
