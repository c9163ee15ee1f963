# Sourced by bench/gpu_check_vllm.sh and bench/gpu_check_verl.sh on the GPU machine (from the repo
# root): wheels staged in parts by bench/staging.sh, put back together and installed.
#
# One device call carries at most 64 MiB, so each part comes in its own `stage` call (carry
# .whl/NAME_parts/MANIFEST and that part); /tmp keeps them between calls only while the machine
# stays warm (30 s after a call), so make the calls back to back.

# stage_part NAME: keep the carried .whl/NAME_parts/part_* in /tmp/NAME_parts.
stage_part() {
    local here=.whl/$1_parts parts=/tmp/$1_parts
    [[ -f $here/MANIFEST ]] || return 0
    mkdir -p "$parts"
    cp "$here"/MANIFEST "$here"/part_* "$parts" 2>/dev/null
    echo "staged $1: $(cd "$parts" && ls part_* 2>/dev/null | tr '\n' ' ')(wanted: $(grep '^part_' "$parts/MANIFEST" | tr '\n' ' '))"
}

# install_staged NAME SITE: every part of NAME's MANIFEST, checked against its sha256, installed
# into SITE with pip (no index, no dependencies: the stage lists them all). Non-zero, after one
# FAIL line naming what is wrong, when a part is missing or the tar does not match.
install_staged() {
    local name=$1 site=$2 parts=/tmp/$1_parts t0
    t0=$(date +%s)
    stage_part "$name" >/dev/null
    [[ -f $parts/MANIFEST ]] || { echo "FAIL install: no staged $name wheels (bash bench/stage_${name}_wheels.sh here, then 'stage' calls)"; return 1; }
    local missing
    missing=$(cd "$parts" && for p in $(grep '^part_' MANIFEST); do [[ -f $p ]] || echo "$p"; done)
    [[ -z $missing ]] || { echo "FAIL install: $name parts not staged: $missing (run 'stage' with each first)"; return 1; }
    (cd "$parts" && cat $(grep '^part_' MANIFEST) > "/tmp/${name}_wheels.tar")
    [[ $(sha256sum "/tmp/${name}_wheels.tar" | cut -d' ' -f1) == "$(awk '/^sha256/ {print $2}' "$parts/MANIFEST")" ]] \
        || { echo "FAIL install: $name tar checksum"; return 1; }
    rm -rf "/tmp/${name}_wheels" && mkdir -p "/tmp/${name}_wheels" && tar -C "/tmp/${name}_wheels" -xf "/tmp/${name}_wheels.tar"
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "/tmp/${name}_wheels"/wheels/*.whl \
        || { echo "FAIL install: pip from the staged $name wheels"; return 1; }
    echo "TIME install_$name $(( $(date +%s) - t0 ))"
}
