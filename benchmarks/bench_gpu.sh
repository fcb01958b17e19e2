#!/usr/bin/env bash
# Training throughput on a GPU machine, in under 10 minutes: the same benchmark as on the CPU, with
# --device cuda (fp32 vs bf16 autocast; the fused kernels are CPU-only). Needs torch with CUDA in
# the active Python; prints one JSON document. Not part of the tests or the README's commands.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
$PY -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'bench_gpu: no CUDA device visible to torch')"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 540 $PY benchmarks/bench_train.py --device cuda --seconds 5 "$@"
