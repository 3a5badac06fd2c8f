#!/usr/bin/env bash
# The speed study on one GPU in under 8 minutes, for the short GPU leases this project sometimes gets.
#
#   bash benchmarks/gpu.sh                      # needs a CUDA build of torch in .venv; writes benchmarks/gpu_results.md
#   bash benchmarks/gpu.sh --device cpu         # the same steps on the CPU (quick settings), to test the script
#   OUT=path/to/file.md bash benchmarks/gpu.sh  # another output file
#   PY=/path/to/python bash benchmarks/gpu.sh   # an interpreter other than .venv/bin/python
#
# Steps, each under its own time limit so that the whole stays under 8 minutes (what finished is always written):
#   1. benchmarks/model_speed.py --device cuda --models shipped   FiM vs Vanilla inference (batch 1, 32), training
#      step (batch 32), stage split (CPU and kernel time per fim/<stage> scope), peak CUDA memory, scaling sweeps,
#      and fim_irl / Mamba alone on the GPU (the "components" table)            <= 240 s
#   2. benchmarks/model_speed.py --device cuda --models paper     the paper-size preset, no sweeps  <= 150 s
#   3. benchmarks/irl_speed.py --h2h (CPU-only script: the engine against the dense reference on this machine's
#      CPU), only if at least 100 s are left                                                          <= 90 s
# benchmarks/mamba_speed.py is CPU-only and takes minutes (mambapy's sequential loop), so it is not run here; the
# Mamba stack's GPU figures are in step 1's components table.
#
# Works on a bare machine whose .venv was made by scripts/install.sh: if that torch cannot see a GPU, it says what
# to install and stops (exit 2) instead of failing half way.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${PY:-.venv/bin/python}"  # PY=... picks another interpreter (one with a CUDA torch and the toolkit installed)
out="${OUT:-benchmarks/gpu_results.md}"
device=cuda
if [ "${1:-}" = "--device" ] && [ -n "${2:-}" ]; then device="$2"; fi
budget=470  # seconds for all steps (8 minutes less the start-up and the checks)

if ! command -v "$py" >/dev/null 2>&1; then
    echo "gpu.sh: $py not found; run 'bash scripts/install.sh' first (or set PY=/path/to/python)" >&2
    exit 2
fi
if [ "$device" = "cuda" ]; then
    if ! "$py" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
        tv=$("$py" -c "import torch; print(torch.__version__)" 2>/dev/null || echo "?")
        smi=$(command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L 2>/dev/null | head -1 || echo "no nvidia-smi")
        cat >&2 <<EOF
gpu.sh: torch $tv in .venv sees no CUDA device (nvidia-smi: $smi).
scripts/install.sh installs the CPU build of torch. On a GPU machine install a CUDA build of the same version, e.g.
    $py -m pip install --force-reinstall -c constraints.txt torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126
(pick the cuXXX that the driver supports: 'nvidia-smi' shows its CUDA version; offline, install a downloaded
torch-2.13.0+cuXXX wheel and its nvidia-* wheels with 'pip install --no-index --find-links DIR torch==2.13.0'),
or point PY at an interpreter that has a CUDA torch and the toolkit (PY=/path/to/python bash benchmarks/gpu.sh).
Then rerun this script. To test the script without a GPU: bash benchmarks/gpu.sh --device cpu
EOF
        exit 2
    fi
fi

start=$(date +%s)
tmp=$(mktemp -d)
left() { echo $((budget - ($(date +%s) - start))); }
run_step() {  # name, seconds, command...
    local name=$1 limit=$2
    shift 2
    local avail
    avail=$(left)
    if [ "$avail" -lt 30 ]; then
        echo "skipped: $name (only ${avail} s left)" >>"$tmp/log"
        return
    fi
    [ "$limit" -gt "$avail" ] && limit=$avail
    local t0=$(date +%s)
    timeout --kill-after=10 "$limit" "$@" >"$tmp/$name.stdout" 2>"$tmp/$name.stderr"
    local rc=$?
    echo "$name: rc=$rc after $(($(date +%s) - t0)) s (limit ${limit} s): $*" >>"$tmp/log"
}

if [ "$device" = "cuda" ]; then
    quick=()
    threads=()
else
    quick=(--quick --no-memory --batch-sizes 1 8 --train-batch 8)
    threads=(--threads 1)
fi
run_step model_shipped 240 "$py" benchmarks/model_speed.py --device "$device" --models shipped "${quick[@]}" \
    "${threads[@]}" --out "$tmp/model_shipped.md"
run_step model_paper 150 "$py" benchmarks/model_speed.py --device "$device" --models paper --sweep-batch 0 \
    --no-components "${quick[@]}" "${threads[@]}" --out "$tmp/model_paper.md"
if [ "$(left)" -ge 100 ]; then
    run_step irl_h2h 90 "$py" benchmarks/irl_speed.py --h2h
else
    echo "skipped: irl_h2h ($(left) s left)" >>"$tmp/log"
fi

{
    echo "# FiM speed study on $device (benchmarks/gpu.sh)"
    echo
    echo "$(date -u '+%Y-%m-%d %H:%M UTC'), host $(hostname), $(nproc) CPUs, load average $(cut -d' ' -f1-3 /proc/loadavg)."
    if command -v nvidia-smi >/dev/null 2>&1; then
        echo
        echo '```'
        nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
        echo '```'
    fi
    "$py" -c "import torch; print(f'torch {torch.__version__}, CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}')"
    echo
    echo "Steps (total $(($(date +%s) - start)) s):"
    echo
    sed 's/^/    /' "$tmp/log"
    echo
    for part in model_shipped model_paper; do
        if [ -s "$tmp/$part.md" ]; then
            cat "$tmp/$part.md"
        else
            echo "### $part: no result"
            echo
            echo '```'
            tail -n 20 "$tmp/$part.stderr" 2>/dev/null
            echo '```'
        fi
        echo
    done
    if [ -s "$tmp/irl_h2h.stdout" ]; then
        echo "### fim_irl vs the dense reference on this machine's CPU (benchmarks/irl_speed.py --h2h)"
        echo
        cat "$tmp/irl_h2h.stdout"
    fi
} >"$out"
for part in model_shipped model_paper; do
    [ -s "$tmp/$part.json" ] && cp "$tmp/$part.json" "${out%.md}_$part.json"
done
rm -rf "$tmp"
echo "gpu.sh: wrote $out in $(($(date +%s) - start)) s"
