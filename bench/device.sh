#!/usr/bin/env bash
# The prepared GPU benchmark of issue 14, for a machine with a hardware GPU: render and NLSQ
# frames/s and the image-domain Jacobian step, GPU against the CPU twins, each in one run.
# Short by design (a lent device has minutes): every part has its own time limit, and a bench
# prints each line as it is measured, so a part that runs out leaves the lines it finished and
# the others' numbers.
#
#   bench/device.sh [SUNCAL]        SUNCAL: a release binary (default target/release/suncal)
#
# Reports go to $OUT (the device runner's folder) or ./device-bench: machine.txt (card, driver,
# CPU), render.txt, estimate.txt, image.txt, and each part's exit status in status.txt.
# SUNCAL_DEVICE_SMALL=1 runs tiny sizes (a smoke test of the script itself on any machine).
set -uo pipefail
bin=${1:-target/release/suncal}
out=${OUT:-device-bench}
mkdir -p "$out"
if [[ ! -x "$bin" ]]; then
    echo "bench/device.sh: $bin is not an executable suncal (build it with cargo build --release)" >&2
    exit 2
fi
if [[ -n "${SUNCAL_DEVICE_SMALL:-}" ]]; then
    render_n=200 estimate_n=10000 image_n=4 limit=300
else
    render_n=20000 estimate_n=1000000 image_n=800 limit=150
fi
{
    date -u
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv 2>&1 || echo "nvidia-smi: none"
    lscpu 2>/dev/null | grep -E "Model name|^CPU\(s\)" || nproc
    "$bin" --version
} > "$out/machine.txt" 2>&1
: > "$out/status.txt"
part() {
    local name=$1
    shift
    local t0=$SECONDS
    timeout "$limit" "$bin" bench "$@" > "$out/$name.txt" 2>&1
    echo "$name: exit $? in $((SECONDS - t0)) s" >> "$out/status.txt"
}
part render render --n "$render_n"
part estimate estimate --n "$estimate_n"
part image image --n "$image_n"
cat "$out/status.txt"
