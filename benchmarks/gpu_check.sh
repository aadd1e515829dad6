#!/usr/bin/env bash
# HFBackbone throughput on one CUDA GPU: random Qwen2.5-VL- and Gemma-3-shaped models (about 0.25 B parameters,
# bfloat16, real-sized 448 px images = 256 image tokens, 128-token answers) built locally, no downloads.
# Prints the GPU, one table per model (agent steps/s at B = 1, 4, 8, batched vs one episode at a time), the
# head's share of a step, and a summary table (about 3-4 minutes on an H100); then the cost of an evaluation,
# EmbodiedBench's way against MemCtrl's (benchmarks/eval_cost.py, 8 EB-ALFRED-length episodes five ways, float32 so
# that rounding does not flip a random model's greedy answers, which it checks; not yet timed on a GPU).
#
#   bash benchmarks/gpu_check.sh                  # uses .venv/bin/python
#   PYTHON=python bash benchmarks/gpu_check.sh    # another interpreter
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}

"$PYTHON" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device visible to torch')"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

summary=()
for kind in qwen2_5_vl gemma3; do
  echo
  echo "== ${kind} =="
  log=$(mktemp)
  # 12 layers x 1536 wide (head_dim 128) language model, 8 x 512 vision tower; EB-sized 500 px observations.
  "$PYTHON" benchmarks/backbone_throughput.py --kind "$kind" --device cuda --dtype bfloat16 \
    --hidden-size 1536 --layers 12 --heads 12 --vision-hidden-size 512 --vision-layers 8 \
    --image-side 448 --obs-px 500 --max-new-tokens 128 --steps 2 2>&1 | grep -v "^Loading weights" | tee "$log"
  speedup=$(sed -n 's/^batched_speedup_b8: //p' "$log")
  share=$(sed -n 's/^head_share_b8: \([^ ]*\).*/\1/p' "$log")
  b8=$(awk '$1 == 8 && $2 == "batched" {print $4}' "$log")
  summary+=("$(printf '%-11s %16s %19s %14s' "$kind" "$b8" "$speedup" "$share")")
  rm -f "$log"
done

echo
echo "== summary ($(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)) =="
printf '%-11s %16s %19s %14s\n' model "B=8 steps/s" "batched_speedup_b8" "head share"
printf '%s\n' "${summary[@]}"

echo
echo "== eval cost: EmbodiedBench's way against MemCtrl's (qwen2_5_vl, EB-ALFRED prompt) =="
"$PYTHON" benchmarks/eval_cost.py --device cuda --dtype float32 --hidden-size 1536 --layers 12 --heads 12 \
  --vision-hidden-size 512 --vision-layers 8 --image-side 448 --max-new-tokens 16 2>&1 | grep -v "^Loading weights"
