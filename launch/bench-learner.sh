#!/usr/bin/env bash
# One full learner update (critic + policy + D), ours against the identical
# PyTorch twin (learner/pytorch/bench_update.py) on the CPU with the same
# thread count and batch.
#
#   launch/bench-learner.sh [--config FILE] [--batch-size N] [--iters N] [--threads N]
#
# PyTorch lives in a cached virtual environment (TORCH_VENV, default
# /root/.venv-torch), created with `pip install torch numpy` when missing.
# The twin runs twice: in f32, and under torch.autocast("cpu", bfloat16).
# Ends with one JSON line:
#   {"profile": ..., "ours_update_ms": ..., "pytorch_update_ms": ..., "ratio": ours/pytorch,
#    "pytorch_bf16_update_ms": ..., "ratio_bf16": ours/pytorch-bf16, "backend", "precision",
#    "gflop_per_update", "gflops", "roof_f32_gflops", "roof_bf16_gflops", "fraction_of_roof",
#    "load_before": ..., "load_after": ..., ...}
# NN_BACKEND / NN_PRECISION select our backend as for every binary.
# (the 1-minute load average before and after: on a shared machine another
# process's load slows both runs, PyTorch's far more, so read a ratio taken
# under load with that in mind).
set -euo pipefail
cd "$(dirname "$0")/.."

config=configs/cpu.toml
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --config) config="$2"; shift 2 ;;
        --batch-size|--iters|--threads) extra+=("$1" "$2"); shift 2 ;;
        *) echo "unknown argument: $1" >&2; exit 2 ;;
    esac
done

cargo build --release -p learner >&2
target_dir=${CARGO_TARGET_DIR:-target}
load_before=$(cut -d' ' -f1 /proc/loadavg)
ours=$("$target_dir/release/learner" bench --config "$config" --json "${extra[@]}" | tail -n 1)

venv=${TORCH_VENV:-/root/.venv-torch}
if ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
    echo "creating $venv (pip install torch numpy; several GB)" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet torch numpy >&2
fi
threads=$("$venv/bin/python" -c 'import json,sys; print(json.loads(sys.argv[1])["threads"])' "$ours")
batch=$("$venv/bin/python" -c 'import json,sys; print(json.loads(sys.argv[1])["batch_size"])' "$ours")
iters=()
for ((i = 0; i < ${#extra[@]}; i += 2)); do
    [[ ${extra[i]} == --iters ]] && iters=(--iters "${extra[i + 1]}")
done
theirs=$("$venv/bin/python" learner/pytorch/bench_update.py --config "$config" \
    --threads "$threads" --batch-size "$batch" "${iters[@]}" | tail -n 1)
theirs_bf16=$("$venv/bin/python" learner/pytorch/bench_update.py --config "$config" \
    --threads "$threads" --batch-size "$batch" --bf16 "${iters[@]}" | tail -n 1)

load_after=$(cut -d' ' -f1 /proc/loadavg)
"$venv/bin/python" - "$ours" "$theirs" "$load_before" "$load_after" "$theirs_bf16" <<'PY'
import json, sys
ours, theirs = json.loads(sys.argv[1]), json.loads(sys.argv[2])
bf16 = json.loads(sys.argv[5])
print(json.dumps({
    "profile": ours["profile"],
    "batch_size": ours["batch_size"],
    "image_size": ours["image_size"],
    "threads": ours["threads"],
    "ours_update_ms": round(ours["update_ms"], 2),
    "pytorch_update_ms": round(theirs["pytorch_update_ms"], 2),
    "ratio": round(ours["update_ms"] / theirs["pytorch_update_ms"], 3),
    "pytorch_bf16_update_ms": round(bf16["pytorch_update_ms"], 2),
    "ratio_bf16": round(ours["update_ms"] / bf16["pytorch_update_ms"], 3),
    "backend": ours["backend"],
    "precision": ours["precision"],
    "gflop_per_update": round(ours["gflop_per_update"], 3),
    "gflops": round(ours["gflops"], 1),
    "roof_f32_gflops": ours["roof_f32_gflops"],
    "roof_bf16_gflops": ours["roof_bf16_gflops"],
    "fraction_of_roof": ours["fraction_of_roof"],
    "torch": theirs["torch"],
    "load_before": float(sys.argv[3]),
    "load_after": float(sys.argv[4]),
}))
PY
